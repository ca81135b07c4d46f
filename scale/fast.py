"""The multi-rate fusion loop compiled with numba: the same four corrections as
:mod:`scale.filters`, about 10x faster.

:mod:`scale.filters` is the readable reference (one class per filter, plain numpy);
this module is its compiled twin for long runs and Monte-Carlo studies. Python's
per-call overhead caps the reference at ~12,000 steps/s on one core (30 small numpy
calls per step); compiled, a step costs a few microseconds. ``tests/test_scale_fast.py``
runs both on the same inputs and requires them to agree, resets included (by their codes,
:class:`scale.resets.Reset`).

Exploits what the reference leaves general: both measurement matrices select rows of
the state (eqs. 7 and 10), so ``H P = P[rows]`` and ``K H`` scatters K's columns. The
state layout is :mod:`scale.model`'s (``X0``, ``V0``, ... where each block starts).

The loop's inputs, settings and outputs are three named tuples (:class:`KernelInputs`,
:class:`KernelParams`, :class:`KernelOutput`): a field cannot be passed in the wrong place.
"""

from __future__ import annotations

import logging
import os
from typing import NamedTuple

import numpy as np
from numba import njit

from mono_slam.datasets.sequence import GRAVITY
from mono_slam.scale.filters.base import Kernel
from mono_slam.scale.model import A0, DPHI0, IMU_ROWS, LAM, N_STATES, PHI0, V0, VISION_ROWS, X0
from mono_slam.scale.resets import Reset

# the branches of _correct, one per scale.filters.base.Kernel (a filter declares its own)
EKF, SVSF, SVSF_EKF, ASVSF = (int(k) for k in (Kernel.EKF, Kernel.SVSF, Kernel.SVSF_EKF, Kernel.ASVSF))
# reset codes, as plain ints for the compiled code
R_NAN_STATE, R_DIVERGENT, R_NONPOSITIVE, R_NAN_COV, R_CHOLESKY, R_REANCHORED, R_SEGMENT, R_SINGULAR = (
    int(r) for r in (Reset.NAN_STATE, Reset.DIVERGENT, Reset.NONPOSITIVE_VARIANCE, Reset.NAN_COVARIANCE,
                     Reset.CHOLESKY, Reset.REANCHORED, Reset.NEW_SEGMENT, Reset.SINGULAR_INNOVATION)
)  # fmt: skip


class KernelInputs(NamedTuple):
    """The merged measurement stream of :func:`scale.fusion.run_fusion`."""

    times: np.ndarray  # (E,) int64 ns, the events in time order
    kinds: np.ndarray  # (E,) int64: 0 vision, 1 IMU
    row: np.ndarray  # (E,) int64: the row of each event in its sensor's arrays
    t0: int  # the first vision pose's time
    vision_z: np.ndarray  # (N, 6)
    imu_gyro: np.ndarray  # (M, 3)
    imu_accel: np.ndarray  # (M, 3)
    seg_lam: np.ndarray  # (N,) the scale a new segment starts from (NaN: keep it)
    seg_sigma: np.ndarray  # (N,) its sigma (NaN: not a segment's first pose)
    vision_sigma: np.ndarray  # (N,) a position sigma replacing R_v's (NaN: R_v's)


class KernelParams(NamedTuple):
    """The filter and its settings (scale.config.ScaleConfig, scale.filters.base.SVSFParams)."""

    kind: int  # a Kernel
    q: np.ndarray  # (16,) process noise densities
    R_v: np.ndarray  # (6, 6)
    R_i: np.ndarray  # (6, 6)
    P0: np.ndarray  # (16, 16)
    lam0: float
    v0: np.ndarray  # (3,) the first pose's velocity (navigation frame, m/s); a reset restarts at rest
    lam_lo: float
    lam_hi: float
    gamma: float
    pi: float
    psi_sig: float
    psi_max_sig: float
    pi_weighted: bool
    check_every: int
    gate: float
    reanchor_after: int


class KernelOutput(NamedTuple):
    scale: np.ndarray
    sigma: np.ndarray
    nis_imu: np.ndarray
    vis_states: np.ndarray
    vis_t: np.ndarray
    nis_vis: np.ndarray
    n_sat: int
    n_comp: int
    reset_t: np.ndarray
    reset_code: np.ndarray
    n_gated: int


@njit(cache=True)
def _reanchor(Y: np.ndarray, P: np.ndarray, z: np.ndarray, P0: np.ndarray, rows: np.ndarray) -> None:
    """:func:`scale.fusion.reanchor` in place."""
    for a in range(6):
        Y[rows[a]] = z[a]
    for a in range(6):
        ra = rows[a]
        for b in range(N_STATES):
            P[ra, b] = 0.0
            P[b, ra] = 0.0
    for a in range(6):
        for b in range(6):
            P[rows[a], rows[b]] = P0[rows[a], rows[b]]


@njit(cache=True)
def _new_segment(Y: np.ndarray, P: np.ndarray, z: np.ndarray, P0: np.ndarray, rows: np.ndarray, lam: float,
                 sigma: float) -> None:  # fmt: skip
    """:func:`scale.fusion.new_segment` in place."""
    _reanchor(Y, P, z, P0, rows)
    if np.isfinite(lam):
        Y[LAM] = lam
    for b in range(N_STATES):
        P[LAM, b] = 0.0
        P[b, LAM] = 0.0
    P[LAM, LAM] = sigma**2


@njit(cache=True)
def _log_reset(reset_t: np.ndarray, reset_code: np.ndarray, n: int, t: int, code: int) -> int:
    """Record a reset (its time and a code of scale.resets.Reset); the count after it."""
    reset_t[n] = t
    reset_code[n] = code
    return n + 1


@njit(cache=True)
def _cholesky(S: np.ndarray) -> tuple[np.ndarray, bool]:
    m = S.shape[0]
    L = np.zeros((m, m))
    for i in range(m):
        for j in range(i + 1):
            s = S[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:
                    return L, False
                L[i, i] = np.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    return L, True


@njit(cache=True)
def _solve_spd(S: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, bool]:
    """S^-1 B by Cholesky, and whether S was positive definite (if not, the caller resets,
    as the numpy loop does on :func:`scale.kalman.solve_spd`'s LinAlgError)."""
    L, ok = _cholesky(S)
    X = B.copy()
    if not ok:
        return X, False
    m = S.shape[0]
    for c in range(B.shape[1]):
        for i in range(m):
            s = X[i, c]
            for k in range(i):
                s -= L[i, k] * X[k, c]
            X[i, c] = s / L[i, i]
        for i in range(m - 1, -1, -1):
            s = X[i, c]
            for k in range(i + 1, m):
                s -= L[k, i] * X[k, c]
            X[i, c] = s / L[i, i]
    return X, True


@njit(cache=True)
def _wrap(a: float) -> float:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@njit(cache=True)
def _predict(Y: np.ndarray, P: np.ndarray, T: float, q: np.ndarray) -> None:
    """Eqs. (2)-(4) in place: F P F^T + diag(q) T with F of eq. (3), by row and column operations."""
    lam = Y[LAM]
    a, b = T / lam, 0.5 * T * T / lam
    c = np.empty(3)
    for i in range(3):
        c[i] = -(T * Y[V0 + i] + 0.5 * T * T * Y[A0 + i]) / (lam * lam)
    n = N_STATES
    # rows: FP (the source rows V, A, DPHI and LAM are read before they are changed)
    for i in range(3):
        for j in range(n):
            P[X0 + i, j] += a * P[V0 + i, j] + b * P[A0 + i, j] + c[i] * P[LAM, j]
    for i in range(3):
        for j in range(n):
            P[V0 + i, j] += T * P[A0 + i, j]
            P[PHI0 + i, j] += T * P[DPHI0 + i, j]
    # columns: (FP) F^T
    for j in range(3):
        for i in range(n):
            P[i, X0 + j] += a * P[i, V0 + j] + b * P[i, A0 + j] + c[j] * P[i, LAM]
    for j in range(3):
        for i in range(n):
            P[i, V0 + j] += T * P[i, A0 + j]
            P[i, PHI0 + j] += T * P[i, DPHI0 + j]
    for i in range(n):
        P[i, i] += q[i] * T
    for i in range(3):
        Y[X0 + i] += a * Y[V0 + i] + b * Y[A0 + i]
        Y[V0 + i] += T * Y[A0 + i]
        Y[PHI0 + i] += T * Y[DPHI0 + i]


@njit(cache=True)
def _imu_z(phi: np.ndarray, f: np.ndarray, w: np.ndarray) -> np.ndarray:
    cr, sr = np.cos(phi[0]), np.sin(phi[0])
    cp, sp = np.cos(phi[1]), np.sin(phi[1])
    cy, sy = np.cos(phi[2]), np.sin(phi[2])
    tp = sp / cp
    z = np.empty(6)
    z[0] = cy * cp * f[0] + (cy * sp * sr - sy * cr) * f[1] + (cy * sp * cr + sy * sr) * f[2]
    z[1] = sy * cp * f[0] + (sy * sp * sr + cy * cr) * f[1] + (sy * sp * cr - cy * sr) * f[2]
    z[2] = -sp * f[0] + cp * sr * f[1] + cp * cr * f[2] - GRAVITY
    z[3] = w[0] + sr * tp * w[1] + cr * tp * w[2]
    z[4] = cr * w[1] - sr * w[2]
    z[5] = sr / cp * w[1] + cr / cp * w[2]
    return z


@njit(cache=True)
def _residual(z: np.ndarray, Y: np.ndarray, rows: np.ndarray, angles: bool) -> np.ndarray:
    """e = z - H Y, the attitude rows (3:6 of the vision measurement) wrapped."""
    e = np.empty(rows.size)
    for j in range(rows.size):
        e[j] = z[j] - Y[rows[j]]
    if angles:
        for j in range(3, 6):
            e[j] = _wrap(e[j])
    return e


@njit(cache=True)
def _nis(Y: np.ndarray, P: np.ndarray, z: np.ndarray, rows: np.ndarray, R: np.ndarray) -> tuple[float, bool]:
    """The vision NIS before the update (for the gate): e^T (H P H^T + R)^-1 e, and whether
    S was positive definite."""
    e = _residual(z, Y, rows, True)
    S = np.empty((6, 6))
    for a in range(6):
        for b in range(6):
            S[a, b] = P[rows[a], rows[b]] + R[a, b]
    sol, ok = _solve_spd(S, e.reshape(6, 1).copy())
    nis = 0.0
    for a in range(6):
        nis += e[a] * sol[a, 0]
    return nis, ok


@njit(cache=True)
def _correct(
    kind: int, Y: np.ndarray, P: np.ndarray, z: np.ndarray, rows: np.ndarray, R: np.ndarray,
    angles: bool, e_prev: np.ndarray, gamma: float, pi: float, psi_sig: float, psi_max_sig: float,
    pi_weighted: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, float, bool]:  # fmt: skip
    """One correction; the last output says whether every covariance it inverted was
    positive definite (if not, the others are not to be used: the caller resets)."""
    m, n = rows.size, N_STATES
    e = _residual(z, Y, rows, angles)
    HP = np.empty((m, n))
    for j in range(m):
        HP[j] = P[rows[j]]
    HPHt = np.empty((m, m))
    for j in range(m):
        for k in range(m):
            HPHt[j, k] = HP[j, rows[k]]
    S = HPHt + R
    rhs = np.empty((m, n + 1))
    rhs[:, :n] = HP
    rhs[:, n] = e
    sol, ok = _solve_spd(S, rhs)
    if not ok:
        return Y, P, e, 0, np.nan, False
    K_kf = sol[:, :n].T.copy()
    s_inv_e = sol[:, n].copy()
    nis = float(e @ s_inv_e)
    n_sat = 0
    use_kf = kind == EKF
    delta = np.empty(m)
    limit = np.empty(m)
    if not use_kf:
        psi = np.empty(m)
        A = np.empty(m)
        for j in range(m):
            psi[j] = psi_sig * np.sqrt(R[j, j])
            A[j] = abs(e[j]) + gamma * abs(e_prev[j])
        if kind == SVSF:
            for j in range(m):
                delta[j] = A[j] * min(1.0, max(-1.0, e[j] / psi[j]))
                limit[j] = A[j] / psi[j]
                if abs(e[j]) > psi[j]:
                    n_sat += 1
        elif kind == SVSF_EKF:
            for j in range(m):
                if abs(e[j]) > psi[j]:
                    n_sat += 1
            if n_sat == 0 and not pi_weighted:
                use_kf = True
            else:
                d_kf = HPHt @ s_inv_e
                for j in range(m):
                    d_s = A[j] * min(1.0, max(-1.0, e[j] / psi[j]))
                    k_j = K_kf[rows[j], j]
                    outside = abs(e[j]) > psi[j]
                    if pi_weighted:  # EKF weighted by Pi inside, the SVSF force outside
                        delta[j] = d_s if outside else pi * d_kf[j] + (1.0 - pi) * d_s
                        limit[j] = A[j] / psi[j] if outside else pi * k_j + (1.0 - pi) * A[j] / psi[j]
                    else:  # the EKF inside, Pi-weighted outside
                        delta[j] = min(A[j], max(-A[j], pi * d_kf[j] + (1.0 - pi) * d_s)) if outside else d_kf[j]
                        limit[j] = k_j
        else:  # ASVSF: eq. (38) inside the bound psi_max, eq. (22) with psi_max beyond it
            y = HPHt @ s_inv_e
            ShI_t, ok = _solve_spd(HPHt, S.T.copy())  # (S (H P H^T)^-1)^T: diag(Psi_opt) = diag(ShI) o A
            if not ok:
                return Y, P, e, 0, np.nan, False
            ShI = ShI_t.T
            for j in range(m):
                A[j] = max(A[j], 1e-15)
                y[j] /= A[j]
                psi_max = psi_max_sig * np.sqrt(R[j, j])
                if ShI[j, j] * A[j] > psi_max:
                    delta[j] = A[j] * min(1.0, max(-1.0, e[j] / psi_max))
                    limit[j] = A[j] / psi_max
                    n_sat += 1
                else:
                    delta[j] = A[j] * min(1.0, max(-1.0, y[j]))
                    limit[j] = K_kf[rows[j], j]
                    if abs(y[j]) > 1.0:
                        n_sat += 1
            if n_sat == 0:
                use_kf = True
    if use_kf:
        K = K_kf
        dY = K_kf @ e
    else:
        Hp_t, ok = _solve_spd(HPHt, HP)
        if not ok:
            return Y, P, e, 0, np.nan, False
        Hp = Hp_t.T.copy()
        K = np.empty((n, m))
        for j in range(m):
            r = limit[j] if abs(e[j]) < 1e-12 else delta[j] / e[j]
            for i in range(n):
                K[i, j] = Hp[i, j] * r
        dY = Hp @ delta
    Yn = Y + dY
    IKH = np.eye(n)
    for j in range(m):
        for i in range(n):
            IKH[i, rows[j]] -= K[i, j]
    Pn = IKH @ P @ IKH.T + K @ R @ K.T
    Pn = 0.5 * (Pn + Pn.T)
    return Yn, Pn, _residual(z, Yn, rows, angles), n_sat, nis, True


@njit(cache=True)
def _check(Y: np.ndarray, P: np.ndarray, lam_lo: float, lam_hi: float, full: bool) -> int:
    """:func:`scale.fusion._check`: 0, or the code of the reason to reset."""
    if not np.isfinite(Y.sum()):
        return R_NAN_STATE
    if not (lam_lo < Y[LAM] < lam_hi):
        return R_DIVERGENT
    if P[LAM, LAM] <= 0:
        return R_NONPOSITIVE
    if full:
        if not np.isfinite(P.sum()):
            return R_NAN_COV
        _, ok = _cholesky(P)
        if not ok:
            return R_CHOLESKY
    return 0


@njit(cache=True)
def _initial(z: np.ndarray, lam0: float, v: np.ndarray) -> np.ndarray:
    """:func:`scale.fusion.initial_state`: the pose ``z``, velocity ``v``, lambda_0."""
    Y = np.zeros(N_STATES)
    for a in range(6):
        Y[VISION_ROWS[a]] = z[a]
    for a in range(3):
        Y[V0 + a] = v[a]
    Y[LAM] = lam0
    return Y


@njit(cache=True)
def run_kernel(inp: KernelInputs, p: KernelParams) -> KernelOutput:
    """The loop of :func:`scale.fusion.run_fusion` (same event order, same safeguards)."""
    n_ev = inp.times.size
    n_imu = 0
    n_vis = 1
    for k in range(n_ev):
        if inp.kinds[k] == 1:
            n_imu += 1
        else:
            n_vis += 1
    rows_v = VISION_ROWS
    rows_i = IMU_ROWS
    scale = np.empty(n_imu)
    sigma = np.empty(n_imu)
    nis_imu = np.empty(n_imu)
    vis_states = np.empty((n_vis, N_STATES))
    vis_t = np.empty(n_vis, np.int64)
    nis_vis = np.empty(n_vis)
    reset_t = np.empty(2 * n_ev + 1, np.int64)  # at most a segment and a failure per event
    reset_code = np.empty(2 * n_ev + 1, np.int64)
    n_resets = 0

    Y = _initial(inp.vision_z[0], p.lam0, p.v0)
    P = p.P0.copy()
    e_v = np.zeros(6)
    e_i = np.zeros(6)
    vis_states[0] = Y
    vis_t[0] = inp.t0
    nis_vis[0] = np.nan
    t_last = inp.t0
    last_vision = 0
    k_imu = 0
    k_vis = 1
    n_sat = 0
    n_comp = 0
    n_gated = 0
    run_gated = 0
    for step in range(1, n_ev + 1):
        t = inp.times[step - 1]
        kd = inp.kinds[step - 1]
        i = inp.row[step - 1]
        T = (t - t_last) * 1e-9
        if T > 0:
            _predict(Y, P, T, p.q)
        t_last = t
        if kd == 0 and np.isfinite(inp.seg_sigma[i]):  # the first pose of a new map: a new scale
            _new_segment(Y, P, inp.vision_z[i], p.P0, rows_v, inp.seg_lam[i], inp.seg_sigma[i])
            e_v = np.zeros(6)
            e_i = np.zeros(6)
            n_resets = _log_reset(reset_t, reset_code, n_resets, t, R_SEGMENT)
            run_gated = 0
        code = 0
        nis = np.nan
        gated = False
        R_v = p.R_v
        if kd == 0 and np.isfinite(inp.vision_sigma[i]):  # scale.fusion.vision_R
            R_v = p.R_v.copy()
            for a in range(3):
                R_v[a, a] = inp.vision_sigma[i] ** 2
        if kd == 0 and p.gate > 0:
            nis0, ok = _nis(Y, P, inp.vision_z[i], rows_v, R_v)
            if not ok:
                code = R_SINGULAR
            elif nis0 > p.gate:
                gated = True
                n_gated += 1
                run_gated += 1
                if run_gated >= p.reanchor_after:
                    _reanchor(Y, P, inp.vision_z[i], p.P0, rows_v)
                    e_v = np.zeros(6)
                    e_i = np.zeros(6)
                    n_resets = _log_reset(reset_t, reset_code, n_resets, t, R_REANCHORED)
                    run_gated = 0
                    last_vision = i
                vis_t[k_vis] = t
                vis_states[k_vis] = Y
                nis_vis[k_vis] = nis0
                k_vis += 1
            else:
                run_gated = 0
        if gated:
            continue
        if code == 0:
            if kd == 0:
                Yn, Pn, e_post, s, nis, ok = _correct(
                    p.kind,
                    Y,
                    P,
                    inp.vision_z[i],
                    rows_v,
                    R_v,
                    True,
                    e_v,
                    p.gamma,
                    p.pi,
                    p.psi_sig,
                    p.psi_max_sig,
                    p.pi_weighted,
                )
                if ok and p.kind != EKF:
                    e_v = e_post
            else:
                z = _imu_z(Y[PHI0 : PHI0 + 3], inp.imu_accel[i], inp.imu_gyro[i])
                Yn, Pn, e_post, s, nis, ok = _correct(
                    p.kind, Y, P, z, rows_i, p.R_i, False, e_i, p.gamma, p.pi, p.psi_sig, p.psi_max_sig, p.pi_weighted
                )
                if ok and p.kind != EKF:
                    e_i = e_post
            if ok:
                Y, P = Yn, Pn
                n_sat += s
                n_comp += 6
                code = _check(Y, P, p.lam_lo, p.lam_hi, step % p.check_every == 0)
            else:
                code = R_SINGULAR
        if code != 0:
            n_resets = _log_reset(reset_t, reset_code, n_resets, t, code)
            e_v = np.zeros(6)
            e_i = np.zeros(6)
            Y = _initial(inp.vision_z[last_vision], p.lam0, np.zeros(3))  # a restart knows no velocity
            P = p.P0.copy()
            nis = np.nan
        if kd == 0:
            last_vision = i
            vis_t[k_vis] = t
            vis_states[k_vis] = Y
            nis_vis[k_vis] = nis
            k_vis += 1
        else:
            scale[k_imu] = Y[LAM]
            sigma[k_imu] = np.sqrt(max(P[LAM, LAM], 0.0))
            nis_imu[k_imu] = nis
            k_imu += 1
    return KernelOutput(scale, sigma, nis_imu, vis_states, vis_t, nis_vis, n_sat, n_comp, reset_t[:n_resets],
                        reset_code[:n_resets], n_gated)  # fmt: skip


_warm = False


def _compiled_before() -> bool:
    """Whether numba's on-disk cache holds the kernel already (in the package's
    ``__pycache__``, or a user-wide cache when site-packages is read-only)."""
    try:
        return os.path.exists(run_kernel._cache._cache_file._index_path)  # type: ignore[attr-defined]
    except AttributeError:  # another numba's internals: say nothing rather than guess
        return True


def warm_up() -> None:
    """Compile :func:`run_kernel` (or load it from numba's cache) once per process, on two
    events with the argument types of a real run, so that a run's steps/s time the filter
    and not the compiler (in a fresh install the first call compiles for 20-30 s)."""
    global _warm
    if _warm:
        return
    if not _compiled_before():
        logging.getLogger(__name__).warning(
            "compiling the scale filters' loop (numba; first use only, about 30 s; cached in %s)",
            run_kernel._cache.cache_path)  # type: ignore[attr-defined]  # fmt: skip
    eye6, eye16 = np.eye(6), np.eye(N_STATES)
    inp = KernelInputs(np.array([1, 2], np.int64), np.array([1, 0], np.int64), np.array([0, 1], np.int64), 0,
                       np.zeros((2, 6)), np.zeros((1, 3)), np.zeros((1, 3)), np.full(2, np.nan), np.full(2, np.nan),
                       np.full(2, np.nan))  # fmt: skip
    par = KernelParams(EKF, np.full(N_STATES, 1e-6), 1e-4 * eye6, 1e-2 * eye6, eye16, 1.0, np.zeros(3), 1e-3, 1e3,
                       0.5, 0.9, 3.0, 20.0, False, 200, 0.0, 20)  # fmt: skip
    run_kernel(inp, par)
    _warm = True
