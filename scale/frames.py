"""Frames: from an up-to-scale SLAM trajectory and a resting IMU to the navigation frame.

- body ``b``: the IMU frame (EuRoC imu0); cam0's ``T_BS`` is ``bTc``.
- vehicle ``v``: the body turned once, by the smallest rotation, so that the at-rest
  specific force (which points up) is +z. Its ZYX Euler angles are the filter's phi.
- navigation ``n``: gravity-aligned, z up, origin at the first SLAM pose; its yaw is
  free (fixed by the smallest rotation taking the SLAM frame's "up" to +z).
- SLAM ``s``: whatever frame (and scale) the pose source uses; poses are ``sTc``.

At rest the accelerometer reads ``f_b = C_bn (0, 0, +g)``, so its mean direction is "up"
in the body. Through the first SLAM pose, up in the SLAM frame is ``sRb(0) u_b``; the
rotation ``R_ns`` maps it to +z: the SLAM-to-navigation rotation is estimated once, from the
accelerometer while the vehicle rests at the start and cam0's T_BS.
The gyroscope bias is the mean rate at rest.

Lever arm (a deviation from the paper, which assumes "the same gravity centre"): the
state's position is the camera's (that is what SLAM measures), so the IMU's specific
force is transported from the body origin to the camera centre ``r = bPc`` (6.7 cm on
EuRoC), ``f_c = f_b + alpha x r + w x (w x r)``, with ``alpha`` the derivative of the
bias-corrected gyro. This needs no scale (``r`` is metric) and keeps the paper's linear
measurement model; without it the scale is biased by up to about 1 % on MAV motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from mono_slam.datasets.errors import MonoSlamError
from mono_slam.datasets.sequence import GRAVITY
from mono_slam.datasets.trajectory import Trajectory


class AlignmentError(MonoSlamError):
    """The inputs cannot be aligned (no overlap in time, no resting IMU samples...)."""


class ImuError(AlignmentError):
    """The IMU's own data cannot give a scale (no gravity at rest, gaps, too short): a
    reader names the IMU's file, not the poses'."""


def rotation_between(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The smallest rotation R with R u parallel to w (both non-zero)."""
    u = u / np.linalg.norm(u)
    w = w / np.linalg.norm(w)
    axis = np.cross(u, w)
    s, c = np.linalg.norm(axis), float(u @ w)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(np.pi * perp / np.linalg.norm(perp)).as_matrix()
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix()


@dataclass(frozen=True)
class FrameAlignment:
    R_vb: np.ndarray  # vehicle <- body
    R_ns: np.ndarray  # navigation <- SLAM
    slam_origin: np.ndarray  # SLAM position of the first pose
    gyro_bias: np.ndarray  # rad/s, body frame
    rest_samples: int
    rest_is_static: bool  # False if the "rest" window was visibly moving
    bTc: np.ndarray
    accel_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m/s^2, body frame

    def vision_measurements(self, sTc: Trajectory) -> np.ndarray:
        """Eq. (8) without the zero padding: (N, 6) = [x_n (SLAM units), phi (ZYX of C_nv)]."""
        x_n = (sTc.positions - self.slam_origin) @ self.R_ns.T
        C_nb = Rotation.from_matrix(self.R_ns) * sTc.rotations * Rotation.from_matrix(self.bTc[:3, :3].T)
        C_nv = C_nb * Rotation.from_matrix(self.R_vb.T)
        yaw_pitch_roll = C_nv.as_euler("ZYX")
        return np.hstack([x_n, yaw_pitch_roll[:, ::-1]])

    def imu_in_vehicle(
        self, t_ns: np.ndarray, gyro_b: np.ndarray, accel_b: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Bias-corrected rate and camera-centre specific force, in the vehicle frame."""
        w = gyro_b - self.gyro_bias
        r = self.bTc[:3, 3]
        if w.shape[0] > 2:
            alpha = np.gradient(w, t_ns.astype(np.float64) * 1e-9, axis=0)
        else:
            alpha = np.zeros_like(w)
        f_c = accel_b + np.cross(alpha, r) + np.cross(w, np.cross(w, r))
        return w @ self.R_vb.T, f_c @ self.R_vb.T

    def camera_rotation_nav(self, phi: np.ndarray) -> Rotation:
        """C_nc from the filter's Euler angles (N, 3)."""
        C_nv = Rotation.from_euler("ZYX", phi[:, ::-1])
        return C_nv * Rotation.from_matrix(self.R_vb) * Rotation.from_matrix(self.bTc[:3, :3])


def align_frames(
    sTc: Trajectory, imu_t: np.ndarray, gyro_b: np.ndarray, accel_b: np.ndarray, bTc: np.ndarray, rest_s: float = 1.0
) -> FrameAlignment:
    if len(sTc) < 2:
        raise AlignmentError("the pose trajectory needs at least two poses")
    t0 = max(int(sTc.timestamps_ns[0]), int(imu_t[0]))
    if t0 > min(int(sTc.timestamps_ns[-1]), int(imu_t[-1])):
        raise AlignmentError("the poses and the IMU do not overlap in time")
    rest = (imu_t >= t0 - int(0.5 * rest_s * 1e9)) & (imu_t <= t0 + int(rest_s * 1e9))
    if rest.sum() < 10:
        raise AlignmentError(f"fewer than 10 IMU samples in the first {rest_s} s of the poses")
    f = accel_b[rest]
    w = gyro_b[rest]
    up_b = f.mean(axis=0)
    if np.linalg.norm(up_b) < 0.5 * GRAVITY:
        raise ImuError(f"the accelerometer reads {np.linalg.norm(up_b):.2f} m/s^2 at rest, not about {GRAVITY:g}: "
                       "no specific force in m/s^2 (an all-zero, or a mis-scaled, IMU)")  # fmt: skip
    static = bool(np.linalg.norm(f - up_b, axis=1).max() < 1.5 and np.abs(np.linalg.norm(up_b) - GRAVITY) < 0.5)
    R_vb = rotation_between(up_b, np.array([0.0, 0.0, 1.0]))
    k0 = int(np.argmin(np.abs(sTc.timestamps_ns - t0)))
    sRb0 = sTc.rotations[k0].as_matrix() @ bTc[:3, :3].T
    R_ns = rotation_between(sRb0 @ up_b, np.array([0.0, 0.0, 1.0]))
    return FrameAlignment(R_vb, R_ns, sTc.positions[k0].copy(), w.mean(axis=0), int(rest.sum()), static, bTc)
