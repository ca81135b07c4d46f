"""The paper's 16-state model: process model (1)-(3), measurement models (6)-(13).

State ``Y`` (16), all in the gravity-aligned navigation frame ``n`` (z up):

=========  =====  ==========================================================
slice      name   meaning
=========  =====  ==========================================================
0:3        x      position of the camera, SLAM units (metric = lambda * x)
3:6        v      velocity, m/s
6:9        a      acceleration, m/s^2
9:12       phi    Euler angles (roll, pitch, yaw) of the vehicle frame, ZYX
12:15      dphi   Euler angle rates, rad/s
15         lam    scale lambda, metres per SLAM unit
=========  =====  ==========================================================

Euler convention (ZYX, our reading of the paper, which does not name one; docs/scale.md 8): ``C_n^v = Rz(yaw) Ry(pitch)
Rx(roll)`` and ``dphi = E(phi) w_v`` with ``w_v`` the angular rate in the vehicle frame.
The *vehicle* frame is the IMU body frame turned once so that its at-rest "up" is +z
(see :mod:`scale.frames`); EuRoC's IMU x axis points up, which would put ZYX pitch only
22 degrees from gimbal lock.
"""

from __future__ import annotations

import math

import numpy as np

from mono_slam.datasets.sequence import GRAVITY

N_STATES = 16
X0, V0, A0, PHI0, DPHI0, LAM = 0, 3, 6, 9, 12, 15  # where each block starts (the compiled loop indexes by these)
X, V, A, PHI, DPHI = (slice(k, k + 3) for k in (X0, V0, A0, PHI0, DPHI0))
GRAVITY_N = np.array([0.0, 0.0, -GRAVITY])  # g in the navigation frame (z up)

# rows of Y that each sensor measures (eq. 7 and eq. 10): a measurement holds only
# what the sensor measures: the paper's eqs. (8), (11), (20) fill the other slots with zeros,
# which with H = I16 would be read as measurements of v, a, lambda = 0 (docs/scale.md 4)
VISION_ROWS = np.array([0, 1, 2, 9, 10, 11])
IMU_ROWS = np.array([6, 7, 8, 12, 13, 14])


def per_block(x: float, v: float, a: float, phi: float, dphi: float, lam: float) -> np.ndarray:
    """A 16-vector with one value per block of the layout above (diagonals of Q, P0)."""
    out = np.empty(N_STATES)
    out[X], out[V], out[A], out[PHI], out[DPHI], out[LAM] = x, v, a, phi, dphi, lam
    return out


def selection_matrix(rows: np.ndarray) -> np.ndarray:
    H = np.zeros((rows.size, N_STATES))
    H[np.arange(rows.size), rows] = 1.0
    return H


H_VISION = selection_matrix(VISION_ROWS)  # eq. (7)
H_IMU = selection_matrix(IMU_ROWS)  # eq. (10)


def predict_state(Y: np.ndarray, T: float) -> np.ndarray:
    """Eq. (2): constant acceleration and Euler rate; position advances by (vT + aT^2/2) / lambda."""
    Yn = Y.copy()
    Yn[X] += (T * Y[V] + 0.5 * T * T * Y[A]) / Y[LAM]
    Yn[V] += T * Y[A]
    Yn[PHI] += T * Y[DPHI]
    return Yn


_I3 = np.arange(3)
_EYE16 = np.eye(N_STATES)


def process_jacobian(Y: np.ndarray, T: float) -> np.ndarray:
    """Eq. (3): dF/dY at ``Y``; the only non-linear term is the position's 1/lambda."""
    lam = Y[LAM]
    F = _EYE16.copy()
    F[_I3, _I3 + 3] = T / lam
    F[_I3, _I3 + 6] = 0.5 * T * T / lam
    F[_I3 + 3, _I3 + 6] = T
    F[_I3 + 9, _I3 + 12] = T
    F[0:3, LAM] = -(T * Y[V] + 0.5 * T * T * Y[A]) / (lam * lam)
    return F


def rotation_nv(phi: np.ndarray) -> np.ndarray:
    """C_n^v of eq. (12): vehicle to navigation frame, ZYX Euler (roll, pitch, yaw)."""
    cr, sr = math.cos(phi[0]), math.sin(phi[0])
    cp, sp = math.cos(phi[1]), math.sin(phi[1])
    cy, sy = math.cos(phi[2]), math.sin(phi[2])
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def euler_rate_matrix(phi: np.ndarray) -> np.ndarray:
    """E of eq. (13): d(roll, pitch, yaw)/dt = E(phi) w_v for ZYX Euler angles."""
    cr, sr = math.cos(phi[0]), math.sin(phi[0])
    cp = math.cos(phi[1])
    tp = math.tan(phi[1])
    return np.array([[1.0, sr * tp, cr * tp], [0.0, cr, -sr], [0.0, sr / cp, cr / cp]])


def imu_measurement(phi: np.ndarray, accel_v: np.ndarray, gyro_v: np.ndarray) -> np.ndarray:
    """Eqs. (12)-(13): nav-frame acceleration from specific force, Euler rates from gyro.

    With EuRoC's sign (at rest the accelerometer reads +g up), ``a_n = C f + g_n`` with
    ``g_n = (0, 0, -g)`` pointing down.
    """
    z = np.empty(6)
    z[0:3] = rotation_nv(phi) @ accel_v + GRAVITY_N
    z[3:6] = euler_rate_matrix(phi) @ gyro_v
    return z


def wrap_angle(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi
