"""What the poses and the IMU say about each other before any filter runs.

Two checks, each a closed-form fit with no filter in it, in the spirit of VINS-Mono's
visual-inertial alignment (Qin, Li and Shen, IEEE T-RO 34(4), 2018, Sect. V):

1. **The rotation rates** (:func:`compare_rotation_rates`). The poses' body-frame angular
   rate (from consecutive ``sRb = sRc cRb``) against the gyroscope averaged over the same
   intervals, for IMU clock offsets within +-``max_offset_s``: at each offset the best
   affine map ``w_gyro = M w_poses + b`` by least squares, the offset with the smallest
   residual kept and refined to a fraction of a sample. ``M`` should be the identity:
   its polar factor tells a turned or mirrored axis set, its singular values a unit (a
   gyroscope in deg/s reads 57.3 times the poses' rate), ``b`` is the gyroscope's bias;
   the residual says whether the two rotations are the same motion at all.

2. **The motion** (:func:`fit_motion`). Over a window of poses, the metric body position
   ``lambda p_k - sRb_k r`` (``r`` the camera's lever arm) against the specific force
   rotated into the SLAM frame by the poses and integrated twice::

       lambda p_k - P0 - v0 tau_k - tau_k^2 / 2 g_s + M_k b_a = D_k + sRb_k r

   with ``D_k = int int sRb f``, ``M_k = int int sRb`` and ``tau_k = t_k - t_0``: linear in
   the scale, the initial position and velocity, gravity in SLAM axes (then held to
   9.81 m/s^2 on its tangent plane) and the accelerometer's bias (with a prior, tight by
   default: over the first seconds of a flight the bias and gravity's direction are hardly
   separable, and a free bias moved the direction by 1-4 deg on the MH replays). It
   gives the gravity direction (the SLAM-to-navigation rotation, from motion rather than
   from a resting first pose), a first scale with its sigma (``scale_sigma / scale`` large:
   the motion does not show the scale, e.g. a constant velocity or a pure rotation) and
   how much of the IMU's manoeuvre the poses explain (``explained``; near 0 for poses that
   are not the IMU's motion).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from mono_slam.datasets.sequence import GRAVITY, ImuData
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.scale.inertial import displacement, running_integrals


@dataclass(frozen=True)
class RateComparison:
    """The gyroscope against the poses' rotation (see the module docstring)."""

    time_offset_s: float  # IMU clock minus the poses' clock: subtract it from the IMU's stamps
    gyro_bias: np.ndarray  # rad/s, body frame
    gain: float  # M's scale along the poses' rotation: 1 for rad/s, 57.3 for deg/s
    gain_spread: float  # largest / smallest singular value of M (1: one unit on every axis)
    axes_deg: float  # angle of M's polar factor (0: the gyroscope's axes are the poses')
    mirrored: bool  # M's polar factor is a reflection
    sign_flipped: bool  # ... and that reflection is -I: the gyroscope's sign
    explained: float  # 1 - residual / spread of the gyroscope's rate (1: the same motion)
    residual: float  # RMS rad/s of the affine fit
    rotation_rms: float  # RMS of the poses' rate (rad/s): how much rotation there was to compare
    intervals: int

    @property
    def enough_rotation(self) -> bool:
        return self.rotation_rms >= 0.05 and self.intervals >= 40


def body_rates(sTc: Trajectory, cRb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The poses' mean body-frame angular rate over each interval between consecutive
    poses: (interval starts, ends (ns), rates (rad/s)); intervals longer than three times
    the median (a gap, a lost frame) are left out."""
    sRb = sTc.rotations * Rotation.from_matrix(cRb)
    t = sTc.timestamps_ns
    dt = np.diff(t) * 1e-9
    keep = dt <= 3.0 * np.median(dt)
    w = (sRb[:-1].inv() * sRb[1:]).as_rotvec() / dt[:, None]
    return t[:-1][keep], t[1:][keep], w[keep]


def _interval_means(t_s: np.ndarray, G: np.ndarray, a_s: np.ndarray, b_s: np.ndarray) -> np.ndarray:
    """The mean of a signal over [a, b] from its running integral G."""
    ga = np.stack([np.interp(a_s, t_s, G[:, k]) for k in range(G.shape[1])], axis=1)
    gb = np.stack([np.interp(b_s, t_s, G[:, k]) for k in range(G.shape[1])], axis=1)
    return (gb - ga) / (b_s - a_s)[:, None]


def _affine_fit(wp: np.ndarray, wg: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """M, b minimising |wg - M wp - b|^2 (least squares; a tiny ridge keeps M defined along a
    direction the poses never turn about); the relative residual."""
    A = np.hstack([wp, np.ones((wp.shape[0], 1))])
    ridge = 1e-9 * max(float(np.sum(wp**2)), 1e-12)
    X = np.linalg.solve(A.T @ A + np.diag([ridge] * 3 + [0.0]), A.T @ wg)
    res = wg - A @ X
    spread = float(np.sum((wg - wg.mean(axis=0)) ** 2))
    return X[:3].T, X[3], float(np.sum(res**2)) / max(spread, 1e-300)


def compare_rotation_rates(
    sTc: Trajectory, imu: ImuData, bTc: np.ndarray, max_offset_s: float = 0.5, step_s: float = 0.005
) -> RateComparison | None:
    """The gyroscope against the poses' rotation; None when fewer than 10 pose intervals
    fall inside the IMU's span."""
    ta, tb, wp = body_rates(sTc, bTc[:3, :3].T)
    ti = (imu.timestamps_ns - imu.timestamps_ns[0]) * 1e-9
    a_s = (ta - imu.timestamps_ns[0]) * 1e-9
    b_s = (tb - imu.timestamps_ns[0]) * 1e-9
    inside = (a_s - max_offset_s >= ti[0]) & (b_s + max_offset_s <= ti[-1])
    if inside.sum() < 10:
        inside = (a_s >= ti[0]) & (b_s <= ti[-1])
        max_offset_s = 0.0
        if inside.sum() < 10:
            return None
    # no interval across a gap of the IMU (its integral there would be a straight line)
    step = float(np.median(np.diff(ti)))
    gaps = np.flatnonzero(np.diff(ti) > 3.0 * step)
    for g in gaps:
        inside &= (b_s + max_offset_s < ti[g]) | (a_s - max_offset_s > ti[g + 1])
    if inside.sum() < 10:
        return None
    a_s, b_s, wp = a_s[inside], b_s[inside], wp[inside]
    G, _ = running_integrals(ti, imu.gyro)

    def cost(d: float) -> float:
        return _affine_fit(wp, _interval_means(ti, G, a_s + d, b_s + d))[2]

    d = 0.0
    if max_offset_s > 0:  # a coarse search, then a fine one around its best, then a parabola
        for lo, hi, step in ((-max_offset_s, max_offset_s, step_s), (-step_s, step_s, step_s / 10)):
            offsets = d + np.arange(lo, hi + 1e-12, step)
            costs = np.array([cost(x) for x in offsets])
            k = int(np.argmin(costs))
            d = float(offsets[k])
        if 0 < k < offsets.size - 1:
            c0, c1, c2 = costs[k - 1 : k + 2]
            denom = c0 - 2 * c1 + c2
            if denom > 0:
                d += float(np.clip(0.5 * (c0 - c2) / denom, -1, 1)) * step
    wg = _interval_means(ti, G, a_s + d, b_s + d)
    M, bias, rel = _affine_fit(wp, wg)
    U, S, Vt = np.linalg.svd(M)
    polar = U @ Vt
    mirrored = bool(np.linalg.det(polar) < 0)
    proper = -polar if mirrored else polar
    angle = float(np.degrees(Rotation.from_matrix(proper).magnitude()))
    sign_flipped = mirrored and angle < 20.0
    if mirrored and not sign_flipped:  # a reflection that is not -I: the angle of the rotation part
        angle = float(np.degrees(Rotation.from_matrix(polar @ np.diag([1.0, 1.0, -1.0])).magnitude()))
    res = wg - wp @ M.T - bias
    # the gain along the rotation the poses made (a direction they never turn about says nothing)
    C = np.cov(wp.T) if wp.shape[0] > 3 else np.eye(3)
    gain = float(np.trace(polar.T @ M @ C) / max(np.trace(C), 1e-300))
    return RateComparison(
        time_offset_s=d, gyro_bias=bias, gain=abs(gain), gain_spread=float(S.max() / max(S.min(), 1e-12)),
        axes_deg=angle, mirrored=mirrored, sign_flipped=sign_flipped, explained=1.0 - rel,
        residual=float(np.sqrt(np.mean(np.sum(res**2, axis=1)))),
        rotation_rms=float(np.sqrt(np.mean(np.sum(wp**2, axis=1)))), intervals=int(wp.shape[0]),
    )  # fmt: skip


@dataclass(frozen=True)
class MotionFit:
    """The visual-inertial alignment of a window of poses (see the module docstring)."""

    t0_ns: int
    t1_ns: int
    scale: float  # metres per SLAM unit
    scale_sigma: float  # from the fit's covariance and residual
    up_s: np.ndarray  # unit vector "up" (against gravity) in the SLAM frame
    velocity_s: np.ndarray  # body velocity at t0, metric, SLAM axes
    accel_bias: np.ndarray  # m/s^2, body frame
    residual_m: float  # RMS of the fit, metres
    manoeuvre_m: float  # RMS of what the IMU says beyond gravity and a constant velocity, metres
    poses: int

    @property
    def explained(self) -> float:
        """How much of the IMU's manoeuvre the poses explain: 1 - (residual / manoeuvre)^2."""
        return 1.0 - (self.residual_m / self.manoeuvre_m) ** 2 if self.manoeuvre_m > 0 else 0.0

    @property
    def relative_sigma(self) -> float:
        return self.scale_sigma / abs(self.scale) if self.scale != 0 else np.inf


def _tangent_basis(u: np.ndarray) -> np.ndarray:
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(u, a)
    b1 /= np.linalg.norm(b1)
    return np.column_stack([b1, np.cross(u, b1)])


def fit_motion(
    sTc: Trajectory, imu: ImuData, bTc: np.ndarray, bias_prior: float = 0.01, noise_m: float = 0.01
) -> MotionFit | None:
    """The alignment over all of ``sTc`` (cut it to the window wanted); the IMU must cover
    it. ``bias_prior``: sigma (m/s^2) of the accelerometer bias's zero-mean prior, against
    a position noise of ``noise_m`` metres per pose (re-estimated from the first fit's
    residual). None if fewer than 10 poses or 50 IMU samples fall in the window."""
    t0, t1 = int(sTc.timestamps_ns[0]), int(sTc.timestamps_ns[-1])
    i = (imu.timestamps_ns >= t0 - 10_000_000) & (imu.timestamps_ns <= t1 + 10_000_000)
    if len(sTc) < 10 or i.sum() < 50 or imu.timestamps_ns[0] > t0 or imu.timestamps_ns[-1] < t1:
        return None
    cRb = bTc[:3, :3].T
    r = bTc[:3, 3]
    tp = (sTc.timestamps_ns - t0) * 1e-9
    ti = (imu.timestamps_ns[i] - t0) * 1e-9
    sRb_poses = sTc.rotations * Rotation.from_matrix(cRb)
    sRb = Slerp(tp, sRb_poses)(np.clip(ti, tp[0], tp[-1])).as_matrix()
    f = imu.accel[i]
    D, _ = displacement(ti, np.einsum("nij,nj->ni", sRb, f), 0.0, tp)
    Mb, _ = displacement(ti, sRb, 0.0, tp)  # (N, 3, 3): the double integral of sRb
    n = tp.size
    rhs = (D + sRb_poses.apply(r)).reshape(-1)
    cols_fixed = np.zeros((3 * n, 7))  # P0, v0 and lambda
    for k in range(3):
        cols_fixed[k::3, 1 + k] = -1.0
        cols_fixed[k::3, 4 + k] = -tp
    cols_fixed[:, 0] = sTc.positions.reshape(-1)
    G = -0.5 * np.repeat(tp**2, 3)[:, None] * np.tile(np.eye(3), (n, 1))  # columns of g_s
    Bcols = Mb.reshape(3 * n, 3)  # columns of b_a

    def solve(A: np.ndarray, y: np.ndarray, sigma_m: float) -> tuple[np.ndarray, np.ndarray]:
        prior = np.zeros((3, A.shape[1]))
        prior[:, -3:] = np.eye(3) * (sigma_m / bias_prior)
        Aw = np.vstack([A, prior])
        yw = np.concatenate([y, np.zeros(3)])
        scale = np.linalg.norm(Aw, axis=0)
        scale[scale == 0] = 1.0
        x, *_ = np.linalg.lstsq(Aw / scale, yw, rcond=None)
        x = x / scale
        return x, y - A @ x

    # unconstrained gravity first, then |g| held at GRAVITY on its tangent plane (Gauss-Newton)
    sigma_m = noise_m
    x, res = solve(np.hstack([cols_fixed, G, Bcols]), rhs, sigma_m)
    g = x[7:10]
    if not np.all(np.isfinite(g)) or np.linalg.norm(g) < 1e-6:
        return None
    u = -g / np.linalg.norm(g)  # up
    for _ in range(4):
        B = _tangent_basis(u)
        A = np.hstack([cols_fixed, G @ (-GRAVITY * B), Bcols])
        y = rhs - G @ (-GRAVITY * u)
        x, res = solve(A, y, sigma_m)
        u = u + B @ x[7:9]
        u /= np.linalg.norm(u)
        sigma_m = max(float(np.sqrt(np.mean(res**2))), 1e-4)
    B = _tangent_basis(u)
    A = np.hstack([cols_fixed, G @ (-GRAVITY * B), Bcols])
    y = rhs - G @ (-GRAVITY * u)
    x, res = solve(A, y, sigma_m)
    prior = np.zeros((3, A.shape[1]))
    prior[:, -3:] = np.eye(3) * (sigma_m / bias_prior)
    Aw = np.vstack([A, prior])
    try:
        cov = sigma_m**2 * np.linalg.inv(Aw.T @ Aw)
        lam_sigma = float(np.sqrt(max(cov[0, 0], 0.0)))
    except np.linalg.LinAlgError:
        lam_sigma = np.inf
    # the manoeuvre: what the IMU says beyond P0, v0, gravity and the bias, without the poses
    _, res0 = solve(A[:, 1:], y, sigma_m)
    return MotionFit(
        t0_ns=t0, t1_ns=t1, scale=float(x[0]), scale_sigma=lam_sigma, up_s=u, velocity_s=x[4:7],
        accel_bias=x[9:12], residual_m=float(np.sqrt(np.mean(res**2))),
        manoeuvre_m=float(np.sqrt(np.mean(res0**2))), poses=n,
    )  # fmt: skip
