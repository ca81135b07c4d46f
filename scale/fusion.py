"""Multi-rate fusion (eq. 5): predict to each measurement's own time, correct with its sensor.

IMU samples (200 Hz) and vision poses (20 Hz, or irregular) are merged in time order.
For each: ``T = t - T_a`` (eq. 5), the prediction (eqs. 1-4, ``Q = diag(q) T``), then the
correction of the chosen estimator with that sensor's measurement. The scale and its
variance are recorded after every IMU step.

Safeguards: after each step the state and covariance must be finite, the scale inside
its bounds, and (every ``check_every`` steps) P must be positive definite (a Cholesky
factorisation). Otherwise the event is recorded (time, filter, reason) and the filter is
re-initialised at the last vision pose, rather than carrying on with garbage. Optionally
(``Safeguards.vision_gate_nis``, off by default) a vision pose whose innovation is
implausible is gated out, and a jump that persists is re-anchored (:func:`reanchor`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from mono_slam.datasets.errors import InputError
from mono_slam.datasets.poses import segment_starts
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.filters.base import Estimator, Kernel, Measurement
from mono_slam.scale.history import ScaleHistory
from mono_slam.scale.kalman import solve_spd
from mono_slam.scale.model import (
    H_IMU,
    H_VISION,
    LAM,
    N_STATES,
    PHI,
    VISION_ROWS,
    V,
    imu_measurement,
    predict_state,
    process_jacobian,
)  # fmt: skip
from mono_slam.scale.resets import FilterReset, Reset


@dataclass(frozen=True)
class FusionInputs:
    """Measurements in the navigation / vehicle frames (see :mod:`scale.frames`)."""

    vision_t: np.ndarray  # (N,) int64 ns
    vision_z: np.ndarray  # (N, 6): x_n (SLAM units), phi (rad)
    imu_t: np.ndarray  # (M,) int64 ns
    imu_gyro_v: np.ndarray  # (M, 3) rad/s, vehicle frame, bias-corrected
    imu_accel_v: np.ndarray  # (M, 3) m/s^2, vehicle frame
    # Segments (maps of a re-initialised front end, each with a scale of its own): the id of
    # each vision pose (None: one map), and the scale to start each new segment from, at its
    # first pose (NaN: keep the estimate; its sigma is reset all the same)
    vision_segment: np.ndarray | None = None
    segment_scale: np.ndarray | None = None
    # the first pose's velocity (navigation frame, m/s) when the run does not start at rest
    # (from the motion fit, scale.initial); None: at rest
    initial_velocity: np.ndarray | None = None
    # per vision pose, a position sigma (SLAM units) that replaces R's (the pose source's own
    # uncertainty); None, or NaN for a pose: R's
    vision_sigma: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.vision_t.size < 2:
            raise InputError("need at least two vision poses")
        if self.imu_t.size == 0:
            raise InputError("no IMU samples")
        for name, arr in (("vision", self.vision_z), ("imu gyro", self.imu_gyro_v), ("imu accel", self.imu_accel_v)):
            if not np.all(np.isfinite(arr)):
                row = int(np.argwhere(~np.isfinite(arr))[0, 0])
                raise InputError(f"{name} sample {row} is not finite")
        if self.vision_segment is not None and self.vision_segment.shape != self.vision_t.shape:
            raise InputError(f"{self.vision_segment.size} segment ids for {self.vision_t.size} vision poses")

    def segment_starts(self) -> np.ndarray:
        """Indices of the vision poses that begin a new segment (never the first pose)."""
        return segment_starts(self.vision_segment)

    def from_pose(self, i: int) -> FusionInputs:
        """The measurements from vision pose ``i`` on (one segment's start, say)."""
        t = int(self.vision_t[i])
        k = self.imu_t >= t
        seg = self.vision_segment[i:] if self.vision_segment is not None else None
        sig = self.vision_sigma[i:] if self.vision_sigma is not None else None
        return FusionInputs(self.vision_t[i:], self.vision_z[i:], self.imu_t[k], self.imu_gyro_v[k],
                            self.imu_accel_v[k], seg, vision_sigma=sig)  # fmt: skip


@dataclass(frozen=True)
class ScaleRows:
    """The literal reading's vision measurement: the pose and lambda measured from the INS
    (:mod:`scale.pseudo`), a 7th row selecting lambda, where the motion shows the scale."""

    lam: np.ndarray  # per vision pose; NaN where there is no measurement
    sigma: np.ndarray
    R_v: np.ndarray
    angle_rows: np.ndarray

    @classmethod
    def make(cls, inputs: FusionInputs, R_v: np.ndarray, R_i: np.ndarray, angle_rows: np.ndarray) -> ScaleRows:
        from mono_slam.scale.pseudo import scale_pseudo_measurements

        lam, sigma = scale_pseudo_measurements(
            inputs.vision_t, inputs.vision_z[:, :3], inputs.vision_z[:, 3:], inputs.imu_t, inputs.imu_accel_v,
            float(np.sqrt(R_v[0, 0])), float(np.sqrt(R_i[0, 0])), sigma_attitude=float(np.sqrt(R_v[3, 3])),
        )  # fmt: skip
        return cls(lam, sigma, R_v, np.r_[angle_rows, False])

    def with_scale(self, m: Measurement, i: int) -> Measurement:
        if not np.isfinite(self.lam[i]):
            return m
        R = np.zeros((7, 7))
        R[:6, :6] = self.R_v
        R[6, 6] = self.sigma[i] ** 2
        return Measurement(m.sensor, np.r_[m.z, self.lam[i]], H_VISION_SCALE, R, self.angle_rows)


H_VISION_SCALE = np.vstack([H_VISION, np.eye(N_STATES)[LAM]])


def segment_priors(inputs: FusionInputs, cfg: ScaleConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per vision pose, the scale and sigma a new segment starts from (NaN sigma: not a
    segment's first pose; NaN scale: keep the estimate): ``inputs.segment_scale`` with half
    of it as sigma (a guess from the motion, like lambda_0's), else the initial sigma."""
    n = inputs.vision_t.size
    lam, sigma = np.full(n, np.nan), np.full(n, np.nan)
    for i in inputs.segment_starts():
        guess = inputs.segment_scale[i] if inputs.segment_scale is not None else np.nan
        lam[i] = guess
        sigma[i] = 0.5 * guess if np.isfinite(guess) else cfg.initial.sigma_scale
    return lam, sigma


def vision_R(R_v: np.ndarray, sigma: np.ndarray, i: int) -> np.ndarray:
    """R of vision pose ``i``: ``R_v``, its position block replaced by ``sigma[i]^2`` where finite."""
    if not np.isfinite(sigma[i]):
        return R_v
    R = R_v.copy()
    R[[0, 1, 2], [0, 1, 2]] = sigma[i] ** 2
    return R


def initial_state(z: np.ndarray, lam0: float, velocity: np.ndarray | None = None) -> np.ndarray:
    """Y0 at the vision pose ``z``: that pose, ``velocity`` (None: at rest), lambda_0; the
    acceleration and the rates start at zero."""
    Y = np.zeros(N_STATES)
    Y[VISION_ROWS] = z
    if velocity is not None:
        Y[V] = velocity
    Y[LAM] = lam0
    return Y


def new_segment(Y: np.ndarray, P: np.ndarray, z: np.ndarray, P0: np.ndarray, lam: float, sigma: float
                ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The first pose of a new map: position and attitude re-anchored on it (:func:`reanchor`),
    lambda set to ``lam`` (NaN: kept) with variance ``sigma^2`` and no correlation; velocity,
    acceleration and rates (metric, in the navigation frame) carry over."""
    Y, P = reanchor(Y, P, z, P0)
    if np.isfinite(lam):
        Y[LAM] = lam
    P[LAM, :] = 0.0
    P[:, LAM] = 0.0
    P[LAM, LAM] = sigma**2
    return Y, P


def vision_nis(Y: np.ndarray, P: np.ndarray, m: Measurement) -> float:
    """The NIS of a measurement before the update: e^T (H P H^T + R)^-1 e (LinAlgError if
    that covariance is not positive definite)."""
    e = m.residual(Y)
    S = m.H @ P @ m.H.T + m.R
    return float(e @ solve_spd(S, e[:, None])[:, 0])


def reanchor(Y: np.ndarray, P: np.ndarray, z: np.ndarray, P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position and attitude set to the vision pose ``z``, their rows and columns of P to
    the initial ones; velocity, acceleration, rates and the scale keep their estimates."""
    Y, P = Y.copy(), P.copy()
    Y[VISION_ROWS] = z
    P[VISION_ROWS, :] = 0.0
    P[:, VISION_ROWS] = 0.0
    P[VISION_ROWS, VISION_ROWS] = P0[VISION_ROWS, VISION_ROWS]
    return Y, P


def run_fusion(
    estimator: Estimator, inputs: FusionInputs, cfg: ScaleConfig | None = None, origin_ns: int | None = None
) -> ScaleHistory:
    """One filter over the merged measurements; ``origin_ns`` (default: the first vision
    measurement) is t = 0 of the history's times."""
    cfg = cfg or ScaleConfig()
    origin = int(inputs.vision_t[0]) if origin_ns is None else int(origin_ns)
    estimator.reset()
    q = cfg.process_of(estimator.name).diagonal()
    R_v, R_i = cfg.measurement.vision(), cfg.measurement.imu()
    P0 = cfg.initial.covariance()
    angle_rows = np.array([False, False, False, True, True, True])
    lam_lo, lam_hi = cfg.safeguards.scale_min * cfg.initial.scale, cfg.safeguards.scale_max * cfg.initial.scale

    t0 = int(inputs.vision_t[0])
    imu_start = int(np.searchsorted(inputs.imu_t, t0, side="right"))
    # merged event list: (time, kind, index); vision before IMU at equal times
    times = np.concatenate([inputs.vision_t[1:], inputs.imu_t[imu_start:]])
    kinds = np.concatenate(
        [np.zeros(inputs.vision_t.size - 1, np.int8), np.ones(inputs.imu_t.size - imu_start, np.int8)]
    )
    index = np.concatenate([np.arange(1, inputs.vision_t.size), np.arange(imu_start, inputs.imu_t.size)])
    order = np.lexsort((kinds, times))

    kernel = estimator.compiled_kernel()
    if cfg.backend == "numba" and kernel is not None and not estimator.literal:
        return _run_compiled(estimator, kernel, inputs, cfg, times[order], kinds[order], index[order], t0, imu_start,
                             origin)  # fmt: skip

    scale_rows = ScaleRows.make(inputs, R_v, R_i, angle_rows) if estimator.literal else None
    seg_lam, seg_sigma = segment_priors(inputs, cfg)
    vision_sigma = inputs.vision_sigma if inputs.vision_sigma is not None else np.full(inputs.vision_t.size, np.nan)
    Y, P = initial_state(inputs.vision_z[0], cfg.initial.scale, inputs.initial_velocity), P0.copy()
    t_last = t0
    last_vision = 0
    n_imu = inputs.imu_t.size - imu_start
    scale, sigma, nis_imu = np.empty(n_imu), np.empty(n_imu), np.empty(n_imu)
    vis_states, nis_vis = [Y.copy()], [np.nan]
    vis_t = [t0]
    resets: list[FilterReset] = []
    saturated = total_components = 0
    k_imu = 0
    start = time.perf_counter()
    times_l, kinds_l, index_l = times[order].tolist(), kinds[order].tolist(), index[order].tolist()
    check_every = cfg.safeguards.check_every
    gate, reanchor_after = cfg.safeguards.vision_gate_nis, cfg.safeguards.reanchor_after
    gated = run_gated = 0
    for step in range(1, order.size + 1):
        t, kind, i = times_l[step - 1], kinds_l[step - 1], index_l[step - 1]
        T = (t - t_last) * 1e-9
        if T > 0:
            F = process_jacobian(Y, T)
            Y = predict_state(Y, T)
            P = F @ P @ F.T
            P[np.diag_indices(N_STATES)] += q * T
        t_last = t
        reason: tuple[Reset, str] | None = None
        if kind == 0:
            m = Measurement("vision", inputs.vision_z[i], H_VISION, vision_R(R_v, vision_sigma, i), angle_rows)
            if np.isfinite(seg_sigma[i]):  # the first pose of a new map: a new scale
                Y, P = new_segment(Y, P, inputs.vision_z[i], P0, seg_lam[i], seg_sigma[i])
                estimator.reset()
                resets.append(FilterReset(t, estimator.name, Reset.NEW_SEGMENT))
                run_gated = 0
            if scale_rows is not None:
                m = scale_rows.with_scale(m, i)
            if gate > 0:
                try:
                    nis0 = vision_nis(Y, P, m)
                except np.linalg.LinAlgError:
                    reason = (Reset.SINGULAR_INNOVATION, "")
                else:
                    if nis0 > gate:  # not used; a persistent jump is re-anchored
                        gated += 1
                        run_gated += 1
                        if run_gated >= reanchor_after:
                            Y, P = reanchor(Y, P, inputs.vision_z[i], P0)
                            estimator.reset()
                            resets.append(FilterReset(t, estimator.name, Reset.REANCHORED))
                            run_gated = 0
                            last_vision = i
                        vis_t.append(t)
                        vis_states.append(Y.copy())
                        nis_vis.append(nis0)
                        continue
                    run_gated = 0
        else:
            z = imu_measurement(Y[PHI], inputs.imu_accel_v[i], inputs.imu_gyro_v[i])
            m = Measurement("imu", z, H_IMU, R_i)
        nis = math.nan
        if reason is None:
            try:
                r = estimator.correct(Y, P, m)
            except np.linalg.LinAlgError:  # S (or H P H^T) not positive definite: reset as for any other failure
                reason = (Reset.SINGULAR_INNOVATION, "")
            else:
                Y, P, nis = r.Y, r.P, r.nis
                saturated += int(r.saturated.sum())
                total_components += r.saturated.size
                reason = _check(Y, P, lam_lo, lam_hi, step % check_every == 0)
        if reason is not None:
            resets.append(FilterReset(t, estimator.name, *reason))
            estimator.reset()
            Y, P, nis = initial_state(inputs.vision_z[last_vision], cfg.initial.scale), P0.copy(), math.nan
        if kind == 0:
            last_vision = i
            vis_t.append(t)
            vis_states.append(Y.copy())
            nis_vis.append(nis)
        else:
            scale[k_imu], sigma[k_imu] = Y[LAM], np.sqrt(max(P[LAM, LAM], 0.0))
            nis_imu[k_imu] = nis
            k_imu += 1
    runtime = time.perf_counter() - start
    return ScaleHistory(
        filter=estimator.name, t_ns=inputs.imu_t[imu_start:], scale=scale, sigma=sigma,
        vision_t_ns=np.asarray(vis_t, np.int64), vision_states=np.asarray(vis_states), nis_vision=np.asarray(nis_vis),
        nis_imu=nis_imu, saturated_fraction=saturated / max(total_components, 1), steps=int(order.size),
        runtime_s=runtime, resets=resets, skipped_imu=imu_start, gated_vision=gated, origin_ns=origin,
    )  # fmt: skip


def _run_compiled(
    estimator: Estimator, kernel: Kernel, inputs: FusionInputs, cfg: ScaleConfig, times: np.ndarray,
    kinds: np.ndarray, index: np.ndarray, t0: int, imu_start: int, origin: int,
) -> ScaleHistory:  # fmt: skip
    """The same loop, compiled (:mod:`scale.fast`)."""
    from mono_slam.scale import fast

    fast.warm_up()  # the compile (or cache load) is not the filter's time
    p = estimator.params
    seg_lam, seg_sigma = segment_priors(inputs, cfg)
    inp = fast.KernelInputs(
        times=times.astype(np.int64), kinds=kinds.astype(np.int64), row=index.astype(np.int64), t0=t0,
        vision_z=np.ascontiguousarray(inputs.vision_z), imu_gyro=np.ascontiguousarray(inputs.imu_gyro_v),
        imu_accel=np.ascontiguousarray(inputs.imu_accel_v), seg_lam=seg_lam, seg_sigma=seg_sigma,
        vision_sigma=np.full(inputs.vision_t.size, np.nan) if inputs.vision_sigma is None else
        np.asarray(inputs.vision_sigma, np.float64),
    )  # fmt: skip
    par = fast.KernelParams(
        kind=int(kernel), q=cfg.process_of(estimator.name).diagonal(), R_v=cfg.measurement.vision(),
        R_i=cfg.measurement.imu(),
        P0=cfg.initial.covariance(), lam0=cfg.initial.scale,
        v0=np.zeros(3) if inputs.initial_velocity is None else np.asarray(inputs.initial_velocity, np.float64),
        lam_lo=cfg.safeguards.scale_min * cfg.initial.scale, lam_hi=cfg.safeguards.scale_max * cfg.initial.scale,
        gamma=p.gamma, pi=p.pi, psi_sig=p.psi_sigmas, psi_max_sig=p.psi_max_sigmas,
        pi_weighted=p.combined == "pi-weighted", check_every=cfg.safeguards.check_every,
        gate=cfg.safeguards.vision_gate_nis, reanchor_after=cfg.safeguards.reanchor_after,
    )  # fmt: skip
    start = time.perf_counter()
    o = fast.run_kernel(inp, par)
    runtime = time.perf_counter() - start
    resets = [FilterReset(int(t), estimator.name, Reset(int(c))) for t, c in zip(o.reset_t, o.reset_code, strict=True)]
    return ScaleHistory(
        filter=estimator.name, t_ns=inputs.imu_t[imu_start:], scale=o.scale, sigma=o.sigma, vision_t_ns=o.vis_t,
        vision_states=o.vis_states, nis_vision=o.nis_vis, nis_imu=o.nis_imu,
        saturated_fraction=o.n_sat / max(o.n_comp, 1), steps=int(times.size), runtime_s=runtime, resets=resets,
        skipped_imu=imu_start, gated_vision=int(o.n_gated), origin_ns=origin,
    )  # fmt: skip


def _check(Y: np.ndarray, P: np.ndarray, lam_lo: float, lam_hi: float, full: bool) -> tuple[Reset, str] | None:
    """Cheap checks every step (a NaN in P reaches Y at the next correction); the
    covariance in full every ``check_every`` steps. The reason to reset, or None."""
    if not math.isfinite(Y.sum()):
        return Reset.NAN_STATE, ""
    if not (lam_lo < Y[LAM] < lam_hi):
        return Reset.DIVERGENT, f"{Y[LAM]:.4g}"
    if P[LAM, LAM] <= 0:
        return Reset.NONPOSITIVE_VARIANCE, ""
    if full:
        if not math.isfinite(P.sum()):
            return Reset.NAN_COVARIANCE, ""
        try:
            np.linalg.cholesky(P)
        except np.linalg.LinAlgError:
            return Reset.CHOLESKY, ""
    return None
