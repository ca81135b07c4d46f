"""The online fixed-lag smoother: the offline smoother's factors, one keyframe at a time.

The factors are :class:`scale.smoother.ScaleGraph`'s (IMU preintegration with bias random
walk, the pose factor tying each SLAM pose to the metric body pose through the scale ``s``
and the SLAM-to-world transform ``T``, the gauge priors); the solver is GTSAM's
``IncrementalFixedLagSmoother`` (iSAM2 over a window of ``window_s`` seconds of keyframes,
the keyframes that leave it marginalised into a prior on what stays). ``s`` and ``T`` never
leave: each update stamps them with the newest time. With ``scale_walk`` or ``frame_walk``
set, each keyframe has a scale and a frame of its own, tied to the previous keyframe's by a
random walk, so that the window follows a pose source whose scale or frame drifts (with
both at 0, the default, the model is the offline smoother's).

Causality. Keyframe ``k`` is solved once the IMU up to ``t_k`` has been low-passed, i.e.
``lowpass_delay_s`` (0.25 s at 200 Hz) after ``t_k``; its scale and sigma are emitted then.
The first ``init_s`` seconds of keyframes are solved in one batch (Levenberg-Marquardt, from
the motion fit of those seconds) when the last of them arrives: nothing is emitted before.
Two metric trajectories: the live one places each pose with the newest estimate available at
its time (poses before the first estimate get the first one), the final one each pose with the
last estimate of its map (what the smoother knows when the run ends; no further solve).

A new segment (a re-initialised front end: a new map with a scale and frame of its own)
starts the smoother anew from the segment's first keyframe, with its own ``s`` and ``T`` and
the body's velocity carried into it by the IMU from the last solved keyframe (its prior
loosening with the time carried: the velocity is metric and goes on across a new map, where
a short map's own motion fit does not show its scale);
so does a failure of the incremental solver (GTSAM's ``IndeterminantLinearSystemException``
on an ill-conditioned window), recorded as a reset with the previous scale as first guess.

Its vision NIS, for the consistency monitor, is the new pose factor's whitened residual at
the state predicted by the IMU from the previous keyframe, against the pose noise plus the
previous keyframe's marginal pose and velocity covariance and the preintegration's:
``e^T (I + J P J^T)^-1 e`` on whitened residuals, 6 dof.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial.transform import Rotation

from mono_slam.datasets import cancel
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.scale.filters.base import EstimatorFailedError, ScaleEstimator
from mono_slam.scale.resets import FilterReset, Reset

if TYPE_CHECKING:
    from mono_slam.scale.history import ScaleHistory


# m/s per second: how fast the prior on a velocity carried across a new map's gap loosens (an
# accelerometer bias of 0.1 m/s^2 and a tilt of 1 deg, 0.17 m/s^2, with a margin)
CARRIED_VELOCITY_GROWTH = 0.3


@dataclass
class _Output:
    """What the smoother emits, one entry per solved keyframe."""

    t_ns: list[int] = field(default_factory=list)
    available_ns: list[int] = field(default_factory=list)
    scale: list[float] = field(default_factory=list)
    sigma: list[float] = field(default_factory=list)
    wTs: list[Any] = field(default_factory=list)  # gtsam.Pose3
    nis: list[float] = field(default_factory=list)
    resets: list[tuple[int, Reset]] = field(default_factory=list)
    # the newest solved keyframe's time, navigation state and bias: where a new map's body starts
    last: tuple[int, Any, Any] | None = None


class FixedLagSmoother(ScaleEstimator):
    name = "fixed-lag"
    label = "fixed-lag smoother (online)"

    def run(self, problem: Any) -> ScaleHistory:  # a scale.estimate.ScaleRun
        from mono_slam.scale.history import ScaleHistory
        from mono_slam.scale.noise import measured_imu_noise
        from mono_slam.scale.smoother import lowpass_delay_s, lowpass_imu

        assert problem.poses is not None and problem.imu is not None and problem.bTc is not None
        cfg = problem.cfg.fixed_lag
        start = time.perf_counter()
        poses = problem.poses
        raw_noise = measured_imu_noise(problem.imu)  # before the low-pass (scale.smoother.ScaleGraph)
        imu = lowpass_imu(problem.imu, cfg.imu_lowpass_hz) if cfg.imu_lowpass_hz > 0 else problem.imu
        delay_ns = int(lowpass_delay_s(problem.imu) * 1e9) if cfg.imu_lowpass_hz > 0 else 0
        seg = problem.segments if problem.segments is not None else np.zeros(len(poses), np.int64)
        out = _Output()
        for n, sid in enumerate(np.unique(seg)):
            idx = np.flatnonzero(seg == sid)
            if n > 0:
                out.resets.append((int(poses.timestamps_ns[idx[0]]), Reset.NEW_SEGMENT))
            hint: float | None = None  # a new map has a scale of its own
            while idx.size >= 2 * cfg.keyframe_every:
                n_emitted = len(out.scale)
                done = _smooth(poses.subset(idx), imu, problem, hint, delay_ns, raw_noise, out)
                if done >= idx.size:
                    break
                hint = out.scale[-1] if out.scale and n_emitted < len(out.scale) else None  # failed: again from there
                out.resets.append((int(poses.timestamps_ns[idx[done]]), Reset.SMOOTHER_RESTARTED))
                idx = idx[done:]
        if not out.scale:
            raise EstimatorFailedError("the smoother never had a well-posed window (too few keyframes, or a scale the "
                                  "motion does not show)")  # fmt: skip
        runtime = time.perf_counter() - start
        avail = np.asarray(out.available_ns, np.int64)
        # live: every pose with the newest estimate available at its time
        live = np.clip(np.searchsorted(avail, poses.timestamps_ns, side="right") - 1, 0, len(out.scale) - 1)
        final = _last_of_each_map(np.asarray(out.t_ns, np.int64), poses.timestamps_ns, seg, live)
        Y = np.zeros((len(poses), 16))
        Y[:, 15] = np.asarray(out.scale)[live]
        t0, t1 = int(poses.timestamps_ns[0]), int(poses.timestamps_ns[-1])
        steps = int(np.sum((imu.timestamps_ns >= t0) & (imu.timestamps_ns <= t1))) + len(poses)
        return ScaleHistory(
            filter=self.name, t_ns=np.asarray(out.t_ns, np.int64), scale=np.asarray(out.scale),
            sigma=np.asarray(out.sigma), vision_t_ns=poses.timestamps_ns.copy(), vision_states=Y,
            nis_vision=np.asarray(out.nis), nis_imu=np.full(len(out.scale), np.nan), saturated_fraction=0.0,
            steps=steps, runtime_s=runtime, resets=[FilterReset(t, self.name, why) for t, why in out.resets],
            origin_ns=problem.origin_ns, metric_live=_placed(poses, out, live), metric_final=_placed(poses, out, final),
            nis_t_ns=np.asarray(out.t_ns, np.int64),
        )  # fmt: skip


def _last_of_each_map(t_emit: np.ndarray, t_pose: np.ndarray, seg: np.ndarray, live: np.ndarray) -> np.ndarray:
    """For each pose, the last estimate emitted within its map's time span (its keyframes), or
    its ``live`` one where the map had none (too short to be solved on its own)."""
    idx = live.copy()
    for sid in np.unique(seg):
        mine = seg == sid
        inside = np.flatnonzero((t_emit >= t_pose[mine][0]) & (t_emit <= t_pose[mine][-1]))
        if inside.size:
            idx[mine] = inside[-1]
    return idx


def _placed(poses: Trajectory, out: _Output, idx: np.ndarray) -> Trajectory:
    """The camera poses in the navigation frame, pose ``n`` through estimate ``idx[n]``'s scale
    and SLAM-to-world transform: ``wTc = wTs (sRc, s sPc)``."""
    wRs = np.array([T.rotation().matrix() for T in out.wTs])[idx]
    wps = np.array([T.translation() for T in out.wTs])[idx]
    positions = np.einsum("nij,nj->ni", wRs, np.asarray(out.scale)[idx][:, None] * poses.positions) + wps
    rotations = Rotation.from_matrix(wRs) * poses.rotations
    return Trajectory(poses.timestamps_ns, positions, rotations.as_quat(), "nav", "cam0")


def _smooth(poses: Trajectory, imu: Any, problem: Any, hint: float | None, delay_ns: int,
            raw_noise: tuple[float, float], out: _Output) -> int:  # fmt: skip
    """The smoother over ``poses`` (one map; ``imu`` low-passed, ``raw_noise`` measured before);
    appends what it emits to ``out`` and returns how many of the poses it got through (all of
    them, or the keyframe where iSAM2 failed)."""
    import gtsam

    from mono_slam.scale.smoother import (
        S_KEY,
        T_KEY,
        VELOCITY_SIGMA,
        B,
        ScaleGraph,
        SmootherSettings,
        V,
        X,
        first_guess,
    )

    cfg = problem.cfg.fixed_lag
    alignment, bTc = problem.alignment, problem.bTc
    assert bTc is not None
    settings = SmootherSettings(cfg.keyframe_every, cfg.sigma_position_m, cfg.sigma_rotation, problem.cfg.imu,
                                imu_lowpass_hz=cfg.imu_lowpass_hz or None)  # fmt: skip
    t0 = int(poses.timestamps_ns[0])
    kf = np.arange(0, len(poses), cfg.keyframe_every)
    t_kf = poses.timestamps_ns[kf]
    # the batch start: the first init_s seconds, longer while their motion does not show the scale
    init_s, guess = cfg.init_s, None
    while guess is None:
        n_init = min(max(3, int(np.searchsorted(t_kf, t0 + int(init_s * 1e9), side="right"))), kf.size)
        guess = first_guess(poses.subset(poses.timestamps_ns <= t_kf[n_init - 1]), imu, bTc, alignment, init_s)
        if n_init == kf.size:
            break
        init_s *= 2.0
    s0, v0 = guess if guess is not None else (hint or 1.0, np.zeros(3))
    if hint is not None and hint > 0:
        s0 = hint
    g = ScaleGraph(poses, imu, bTc, alignment, settings, s0, kf, raw_noise)
    v_sigma = VELOCITY_SIGMA
    if out.last is not None and out.last[0] < t0:
        # a map after another (or a restart after a failure): its first velocity is the body's,
        # carried by the IMU from the last solved keyframe (metric and in the navigation frame, the
        # velocity goes on across a new map), looser the longer it is carried. The motion fit of a
        # short map's own seconds put a 1.5 s map (SLAM unit 2 m) at 0.98 and its velocity prior
        # held it there, 9 sigma off
        t_last, nav, bias = out.last
        v0 = np.asarray(g.preintegrate_between(t_last, t0, bias).predict(nav, bias).velocity())
        v_sigma = VELOCITY_SIGMA + CARRIED_VELOCITY_GROWTH * (t0 - t_last) * 1e-9
    walking = cfg.scale_walk > 0 or cfg.frame_walk > 0

    def s_key(k: int) -> int:
        return int(gtsam.symbol("s", k)) if walking else S_KEY

    def t_key(k: int) -> int:
        return int(gtsam.symbol("t", k)) if walking else T_KEY

    def walk_factors(k: int) -> list[Any]:
        """The random walks of the scale and the frame from keyframe k - 1 to k."""
        dt = max((t_kf[k] - t_kf[k - 1]) * 1e-9, 1e-3)
        sig_s = max(cfg.scale_walk * s0 * np.sqrt(dt), 1e-9 * s0)
        sig_r = max(cfg.frame_walk * np.sqrt(dt), 1e-9)
        # the frame's translation follows what a scale change moves at the keyframe's distance
        dist = s0 * float(np.linalg.norm(poses.positions[kf[k]] - alignment.slam_origin))
        sig_t = max(cfg.scale_walk * np.sqrt(dt) * dist, 1e-6)
        return [
            gtsam.BetweenFactorVector(s_key(k - 1), s_key(k), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, sig_s)),
            gtsam.BetweenFactorPose3(t_key(k - 1), t_key(k), gtsam.Pose3(),
                                     gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, sig_r), np.full(3, sig_t)])),
        ]  # fmt: skip

    # --- the first init_s seconds in one batch
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    T0 = g.initial_transform()
    x_init = []
    for k in range(n_init):
        if k == 0 or walking:
            values.insert(s_key(k), np.array([s0]))
            values.insert(t_key(k), T0)
        x0 = g.body_pose(k, T0, s0)
        x_init.append(x0)
        values.insert(X(k), x0)
        values.insert(B(k), g.bias0)
        graph.add(g.pose_factor(k, X(k), t_key(k), s_key(k)))
        if k > 0:
            graph.add(g.imu_factor(k - 1, g.preintegrate(k - 1)))
            if walking:
                for f in walk_factors(k):
                    graph.add(f)
    tk = (t_kf[:n_init] - t_kf[0]) * 1e-9
    pos = np.array([p.translation() for p in x_init])
    vel = np.gradient(pos, tk, axis=0) if n_init > 1 else np.zeros((1, 3))
    vel[0] = v0
    for k in range(n_init):
        values.insert(V(k), vel[k])
    for f in g.priors(x_init[0], v0, v_sigma):
        graph.add(f)
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(50)
    est = gtsam.LevenbergMarquardtOptimizer(graph, values, lm).optimize()

    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.01)
    params.setFactorization("QR")  # sturdier than Cholesky on the windows a hover makes ill-conditioned
    smoother = gtsam.IncrementalFixedLagSmoother(cfg.window_s, params)
    stamps: dict[Any, Any] = {}
    for k in range(n_init):
        ts = (t_kf[k] - t0) * 1e-9
        for key in (X(k), V(k), B(k), *((s_key(k), t_key(k)) if walking else ())):
            stamps[key] = ts
    if not walking:
        stamps[S_KEY] = stamps[T_KEY] = (t_kf[n_init - 1] - t0) * 1e-9
    try:
        smoother.update(graph, est, stamps)
    except RuntimeError:
        return int(kf[1])

    def emit(k: int, estimate: Any, nis_k: float) -> None:
        if not float(estimate.atVector(s_key(k))[0]) > 0:
            raise RuntimeError("a non-positive scale")  # diverged: start again from here
        out.t_ns.append(int(t_kf[k]))
        out.available_ns.append(int(t_kf[k]) + delay_ns)
        out.scale.append(float(estimate.atVector(s_key(k))[0]))
        out.sigma.append(float(np.sqrt(max(smoother.marginalCovariance(s_key(k))[0, 0], 0.0))))
        out.wTs.append(estimate.atPose3(t_key(k)))
        out.nis.append(nis_k)
        x = estimate.atPose3(X(k))
        out.last = (int(t_kf[k]), gtsam.NavState(x.rotation(), x.translation(), estimate.atVector(V(k))),
                    estimate.atConstantBias(B(k)))  # fmt: skip

    try:
        emit(n_init - 1, est, np.nan)
    except RuntimeError:
        return int(kf[n_init - 1])
    # --- then one keyframe at a time
    for k in range(n_init, kf.size):
        cancel.check()  # a safe point: between keyframes
        cur = smoother.calculateEstimate()
        xp, vp, bp = cur.atPose3(X(k - 1)), cur.atVector(V(k - 1)), cur.atConstantBias(B(k - 1))
        pim = g.preintegrate(k - 1, bp)
        pred = pim.predict(gtsam.NavState(xp.rotation(), xp.translation(), vp), bp)
        xk = pred.pose()
        factors, new = gtsam.NonlinearFactorGraph(), gtsam.Values()
        new.insert(X(k), xk)
        new.insert(V(k), pred.velocity())
        new.insert(B(k), bp)
        pose_f = g.pose_factor(k, X(k), t_key(k), s_key(k))
        factors.add(g.imu_factor(k - 1, pim))
        factors.add(pose_f)
        ts = (t_kf[k] - t0) * 1e-9
        stamps = {X(k): ts, V(k): ts, B(k): ts}
        if walking:
            new.insert(s_key(k), cur.atVector(s_key(k - 1)))
            new.insert(t_key(k), cur.atPose3(t_key(k - 1)))
            for f in walk_factors(k):
                factors.add(f)
            stamps[s_key(k)] = stamps[t_key(k)] = ts
        else:
            stamps[S_KEY] = stamps[T_KEY] = ts
        try:
            plain = g.pose_factor(k, X(k), t_key(k), s_key(k), robust=False)
            nis_k = _predicted_nis(smoother, plain, xk, cur.atPose3(t_key(k - 1)), cur.atVector(s_key(k - 1)),
                                   X(k - 1), V(k - 1), X(k), t_key(k), s_key(k), pim,
                                   (t_kf[k] - t_kf[k - 1]) * 1e-9)  # fmt: skip
            smoother.update(factors, new, stamps)
            emit(k, smoother.calculateEstimate(), nis_k)
        except RuntimeError:  # iSAM2 on an ill-conditioned window: the caller starts again here
            return int(kf[k])
    return len(poses)


def _predicted_nis(smoother: Any, pose_f: Any, xk: Any, T: Any, s: np.ndarray, x_prev: int, v_prev: int, x_key: int,
                   t_key: int, s_key: int, pim: Any, dt: float) -> float:  # fmt: skip
    """The NIS of the new pose factor at the IMU's prediction (see the module docstring)."""
    import gtsam

    probe = gtsam.Values()
    probe.insert(x_key, xk)
    probe.insert(t_key, T)
    probe.insert(s_key, s)
    whitened = pose_f.whitenedError(probe)
    J = pose_f.linearize(probe).jacobian()[0][:, :6]  # whitened, on X
    Pp = smoother.marginalCovariance(x_prev) + pim.preintMeasCov()[:6, :6]
    Rk = xk.rotation().matrix()
    Pp[3:, 3:] += dt * dt * Rk.T @ smoother.marginalCovariance(v_prev) @ Rk  # the velocity's share
    return float(whitened @ np.linalg.solve(np.eye(6) + J @ Pp @ J.T, whitened))
