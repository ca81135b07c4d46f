"""Smooth body trajectories for synthetic sequences: generated, or fitted to real ground truth.

Everything the generator writes (images, IMU, ground truth) is evaluated from one
:class:`SplineTrajectory`, so the three are consistent by construction: the IMU's
specific force and angular rate are the exact derivatives of the poses the images
are rendered from.

- Position: a quintic B-spline (scipy), so acceleration is smooth (C3).
- Rotation: scipy's :class:`~scipy.spatial.transform.RotationSpline` (cubic in the
  rotation vector, C2); its angular rate is in the body frame.

A real ground truth is fitted by least squares with knots every ``knot_spacing_s``
(the EuRoC Vicon/Leica ground truth is noisy at the mm level; differentiating it
twice as is would give an IMU full of noise). Frames: ``wTb``, world ``w`` z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline, make_lsq_spline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation, RotationSpline

from mono_slam.datasets.errors import InputError
from mono_slam.datasets.formats.euroc import EUROC_bTc0
from mono_slam.datasets.sequence import GRAVITY as STANDARD_GRAVITY

GRAVITY = np.array([0.0, 0.0, -STANDARD_GRAVITY])  # world frame, m/s^2


@dataclass(frozen=True)
class MotionSample:
    """Body state at times ``t`` (seconds since the spline's epoch ``t0_ns``)."""

    position: np.ndarray  # (N, 3) wPb
    velocity: np.ndarray  # (N, 3) world frame
    acceleration: np.ndarray  # (N, 3) world frame
    rotation: Rotation  # wRb
    angular_rate: np.ndarray  # (N, 3) body frame, rad/s

    def specific_force(self) -> np.ndarray:
        """What an ideal accelerometer reads, body frame: ``bRw (a - g)``."""
        return self.rotation.inv().apply(self.acceleration - GRAVITY)


class SplineTrajectory:
    """A smooth body trajectory ``wTb(t)`` with analytic derivatives."""

    def __init__(self, t0_ns: int, position: BSpline, rotation: RotationSpline, t_start: float, t_end: float) -> None:
        self.t0_ns = int(t0_ns)
        self._pos = position
        self._vel = position.derivative(1)
        self._acc = position.derivative(2)
        self._rot = rotation
        self.t_start = float(t_start)
        self.t_end = float(t_end)

    @property
    def start_ns(self) -> int:
        return self.t0_ns + round(self.t_start * 1e9)

    @property
    def end_ns(self) -> int:
        return self.t0_ns + round(self.t_end * 1e9)

    def seconds(self, timestamps_ns: np.ndarray) -> np.ndarray:
        return (np.asarray(timestamps_ns, np.int64) - self.t0_ns).astype(np.float64) * 1e-9

    def sample(self, timestamps_ns: np.ndarray) -> MotionSample:
        t = self.seconds(timestamps_ns)
        if t.size and (t.min() < self.t_start - 1e-9 or t.max() > self.t_end + 1e-9):
            raise ValueError("time outside the fitted trajectory")
        return MotionSample(self._pos(t), self._vel(t), self._acc(t), self._rot(t), self._rot(t, 1))

    @classmethod
    def interpolate(cls, timestamps_ns: np.ndarray, positions: np.ndarray, rotations: Rotation) -> SplineTrajectory:
        """Through every sample exactly (for densely sampled, noise-free motion)."""
        ts = np.asarray(timestamps_ns, np.int64)
        t = (ts - ts[0]).astype(np.float64) * 1e-9
        return cls(int(ts[0]), make_interp_spline(t, positions, k=5), RotationSpline(t, rotations), t[0], t[-1])

    @classmethod
    def fit(
        cls,
        timestamps_ns: np.ndarray,
        positions: np.ndarray,
        rotations: Rotation,
        knot_spacing_s: float = 0.1,
        rotation_smoothing_s: float = 0.02,
    ) -> SplineTrajectory:
        """Least-squares fit to noisy poses (real ground truth).

        Position: quintic least-squares spline, interior knots every
        ``knot_spacing_s``. Rotation: quaternions made sign-continuous, smoothed by a
        Gaussian of ``rotation_smoothing_s``, then a RotationSpline through them at the
        knot spacing. Raises ValueError if the data has a gap no spline can bridge.
        """
        ts = np.asarray(timestamps_ns, np.int64)
        t = (ts - ts[0]).astype(np.float64) * 1e-9
        k = 5
        n_int = max(0, int(np.floor(t[-1] / knot_spacing_s)) - 1)
        interior = np.linspace(t[0], t[-1], n_int + 2)[1:-1]
        knots = np.concatenate([np.full(k + 1, t[0]), interior, np.full(k + 1, t[-1])])
        try:
            pos = make_lsq_spline(t, positions, knots, k=k)
        except (ValueError, np.linalg.LinAlgError) as e:
            raise InputError(
                f"cannot fit a spline to the positions ({e}); is there a gap in the ground truth?"
            ) from None
        q = rotations.as_quat()
        flip = np.cumprod(np.where(np.einsum("ij,ij->i", q[1:], q[:-1]) < 0, -1.0, 1.0))
        q[1:] *= flip[:, None]
        dt = float(np.median(np.diff(t)))
        qs = gaussian_filter1d(q, max(rotation_smoothing_s / dt, 1e-3), axis=0, mode="nearest")
        step = max(1, round(knot_spacing_s / 2 / dt))
        idx = np.unique(np.r_[np.arange(0, len(t), step), len(t) - 1])
        rot = RotationSpline(t[idx], Rotation.from_quat(qs[idx]))
        return cls(int(ts[0]), pos, rot, t[0], t[-1])


# ------------------------------------------------------------------------------ generation
def _smoothstep5(x: np.ndarray) -> np.ndarray:
    """0 -> 1 with zero first and second derivatives at both ends."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def body_rotation_from_thrust(acc: np.ndarray, heading: np.ndarray, tilt_deg: float = 20.0) -> Rotation:
    """MAV attitude: the thrust axis along ``a - g``, the camera looking along ``heading``.

    The sensor body is mounted like EuRoC's: body x close to "up" (at rest the
    accelerometer reads +9.81 on x), body z (the camera's optical axis, given
    EuRoC's T_BS) looking forward and ``tilt_deg`` down.
    """
    up = acc - GRAVITY
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    h = np.stack([np.cos(heading), np.sin(heading), np.zeros_like(heading)], axis=1)
    fwd = h - np.einsum("ij,ij->i", h, up)[:, None] * up
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    a = np.deg2rad(tilt_deg)
    bz = np.cos(a) * fwd - np.sin(a) * up
    bx = np.sin(a) * fwd + np.cos(a) * up
    by = np.cross(bz, bx)
    return Rotation.from_matrix(np.stack([bx, by, bz], axis=2))


def generate_flight(
    duration_s: float,
    seed: int,
    rest_s: float = 3.0,
    start_ns: int = 1_600_000_000_000_000_000,
    sample_rate_hz: float = 400.0,
) -> SplineTrajectory:
    """A smooth MAV-like flight: at rest for ``rest_s``, take-off, then a Lissajous-like
    tour (about 5 x 4 x 1.5 m; for seeds 0-2 the peak acceleration is 2.8-3.8 m/s^2
    and the peak angular rate 0.6-0.75 rad/s) so that the metric scale is observable
    from the IMU. Deterministic in ``seed``.
    """
    rng = np.random.default_rng([seed, 1009])
    # sample 1 s past the end so that the end effects of differentiation stay outside
    n = round((duration_s + 1.0) * sample_rate_hz) + 1
    t = np.linspace(0.0, duration_s + 1.0, n)
    s = t - rest_s
    ramp = _smoothstep5(s / 4.0)  # motion fades in over 4 s: zero velocity, acceleration, jerk at rest
    amp = np.array([2.5, 2.0, 0.35]) * rng.uniform(0.85, 1.15, 3)
    period = np.array([11.0, 7.3, 5.1]) * rng.uniform(0.9, 1.1, 3)
    phase = rng.uniform(0, 2 * np.pi, 3)
    w = 2 * np.pi / period
    f = amp * (np.sin(w * np.maximum(s, 0)[:, None] + phase) - np.sin(phase))
    f += 0.15 * amp * (np.sin(2.3 * w * np.maximum(s, 0)[:, None] + 2 * phase) - np.sin(2 * phase))
    takeoff = 0.8 * _smoothstep5(s / 3.0)
    pos = np.array([0.0, 0.0, 0.3]) + ramp[:, None] * f
    pos[:, 2] += takeoff
    yaw0 = rng.uniform(-np.pi, np.pi)
    yaw = yaw0 + ramp * (
        0.6 * np.sin(2 * np.pi * np.maximum(s, 0) / 13.0) + 0.25 * np.sin(2 * np.pi * np.maximum(s, 0) / 5.3 + 1.0)
    )
    # acceleration for the attitude: differentiate the dense samples twice (exact enough
    # for an attitude that only has to look like a MAV's; the IMU uses the spline below)
    acc = np.gradient(np.gradient(pos, t, axis=0), t, axis=0)
    rot = body_rotation_from_thrust(acc, yaw)
    ts = start_ns + np.round(t * 1e9).astype(np.int64)
    spline = SplineTrajectory.interpolate(ts, pos, rot)
    spline.t_end = float(duration_s)
    return spline


def hand_turn(
    deg_per_frame: float, rate_hz: float = 20.0, jerk_rad: float = 0.0, duration_s: float = 12.0
) -> tuple[np.ndarray, np.ndarray, Rotation]:
    """A hand-held camera turning about the vertical, sampled at 200 Hz: at rest 2 s, a 1 s
    ramp, then a steady turn of ``deg_per_frame`` at ``rate_hz``, with a hand's jerk on top
    (a 1.3 Hz yaw and a 2 Hz roll oscillation of ``jerk_rad``; their angular acceleration
    is tens of rad/s^2) and a few centimetres of sway. Returns ``t`` (s), ``wpb``, ``wRb``
    (EuRoC's body: x up, so the camera looks level)."""
    t = np.arange(0.0, duration_s, 0.005)
    omega = np.radians(deg_per_frame) * rate_hz
    ramp = np.clip((t - 2.0) / 1.0, 0.0, 1.0)
    moving = t > 2.0
    yaw = np.cumsum(omega * ramp * ramp * (3 - 2 * ramp)) * 0.005 + jerk_rad * np.sin(2 * np.pi * 1.3 * t) * moving
    roll = (0.02 + jerk_rad) * np.sin(2 * np.pi * 2.0 * t) * moving
    level = Rotation.from_euler("y", -90, degrees=True)
    R = Rotation.from_euler("z", yaw[:, None]) * Rotation.from_euler("x", roll[:, None]) * level
    p = np.column_stack([0.05 * np.sin(2 * np.pi * 0.3 * t), 0.03 * np.sin(2 * np.pi * 0.5 * t), np.zeros_like(t)])
    return t, p * moving[:, None] + np.array([0.0, 0.0, 1.5]), R


def circle_flight(
    turns: float = 1.15, period_s: float = 25.0, radius_m: float = 1.5, rest_s: float = 2.0
) -> tuple[np.ndarray, np.ndarray, Rotation]:
    """A camera carried round a circle, looking out from its centre, sampled at 200 Hz: at
    rest ``rest_s``, a 2 s ramp, then ``turns`` turns of ``period_s`` each (more than one comes
    back to where it started: a loop), bobbing 10 cm up and down. Returns ``t`` (s), ``wpb``
    and ``wRb`` of EuRoC's body (its camera looks level and outward)."""
    t = np.arange(0.0, rest_s + turns * period_s + 1.0, 0.005)
    ramp = np.clip((t - rest_s) / 2.0, 0.0, 1.0)
    ramp = ramp * ramp * (3 - 2 * ramp)
    theta = np.cumsum(2 * np.pi / period_s * ramp) * 0.005
    R = Rotation.from_euler("z", theta[:, None]) * Rotation.from_euler("y", -90, degrees=True)
    view = (R.as_matrix() @ EUROC_bTc0[:3, :3])[:, :, 2]  # the camera's optical axis in the world
    p = radius_m * view + np.array([0.0, 0.0, 1.5])
    p[:, 2] += 0.1 * np.sin(2 * np.pi * t / 7.0) * ramp
    return t, p, R
