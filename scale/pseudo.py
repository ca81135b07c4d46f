"""The scale measured from the INS, for the paper's literal reading of the SVSF family.

Sect. 3.3 sets ``H_v = H_i = I16`` and corrects each state by its own error component
(``H+ = I16``, the Moore-Penrose inverse), but the measurement vectors (eqs. 8, 11, 20)
hold a zero in the slot of lambda: read literally, the scale would be "measured" as 0,
or (erratum 4, docs/scale.md) never corrected. This module gives that slot a
measurement the paper's eq. (20) implies: the INS position, integrated from the IMU
(eq. 12), against the SLAM position over the same interval.

For three vision times ``t0 < t1 < t2`` (``t2`` the current pose, ``t1`` and ``t0`` about
``window_s / 2`` and ``window_s`` before it), the combination

    c(p) = [p(t2) - p(t0)] - (t2 - t0) / (t1 - t0) [p(t1) - p(t0)]

removes the unknown initial velocity from a trajectory ``p``: for the INS it is the same
combination of the double integral ``D(t)`` of the navigation-frame acceleration from
``t0`` with zero initial velocity. With the SLAM positions ``x`` (SLAM units) and
``c(p) = lambda c(x)``, the least-squares scale is ``lambda_m = c_ins . c_x / |c_x|^2``.
Its sigma is propagated from the SLAM position noise and the accelerometer noise; where
``|c_x|`` is below ``min_snr`` times its own noise the motion does not show the scale and
no measurement is made (NaN).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mono_slam.scale.inertial import displacement
from mono_slam.scale.model import GRAVITY_N


def nav_acceleration(imu_t: np.ndarray, accel_v: np.ndarray, vision_t: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """a_n = C_b^n(phi) f + g (eq. 12) at the IMU times, the attitude interpolated from the
    vision poses' Euler angles (ZYX, unwrapped before interpolating)."""
    unwrapped = np.unwrap(phi, axis=0)
    phi_i = np.column_stack([np.interp(imu_t, vision_t, unwrapped[:, k]) for k in range(3)])
    R = Rotation.from_euler("ZYX", phi_i[:, ::-1])
    return R.apply(accel_v) + GRAVITY_N


def scale_pseudo_measurements(
    vision_t: np.ndarray, x: np.ndarray, phi: np.ndarray, imu_t: np.ndarray, accel_v: np.ndarray,
    sigma_x: float, sigma_accel: float, sigma_attitude: float = 0.005, window_s: float = 2.0,
    min_snr: float = 10.0,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(lambda_m, sigma) per vision pose; NaN where there is no window or too little motion.

    ``x`` (N, 3) SLAM positions in navigation axes, ``phi`` (N, 3) attitudes, ``sigma_x``
    the SLAM position noise (SLAM units), ``sigma_accel`` the accelerometer's white noise
    per sample (m/s^2, at the IMU's rate), ``sigma_attitude`` (rad) the attitude error that
    leaks gravity into the integrated acceleration.
    """
    n = vision_t.size
    lam, sig = np.full(n, np.nan), np.full(n, np.nan)
    a = nav_acceleration(imu_t, accel_v, vision_t, phi)
    ts = (imu_t - imu_t[0]) * 1e-9
    dt = np.diff(ts, prepend=ts[0])
    tv = (vision_t - imu_t[0]) * 1e-9
    inside = (vision_t >= imu_t[0]) & (vision_t <= imu_t[-1])
    # the displacement and velocity change from the IMU's first sample at each pose (scale.inertial);
    # from any t0 on, D(t) = Pv(t) - Pv(t0) - Vv(t0) (t - t0)
    Pv, Vv = displacement(ts, a, 0.0, tv)
    g = float(np.linalg.norm(GRAVITY_N))
    half = window_s / 2
    rate = 1.0 / max(float(np.median(dt[1:])), 1e-6) if dt.size > 1 else 200.0
    for k in range(n):
        if not inside[k]:
            continue
        i0 = int(np.searchsorted(tv, tv[k] - window_s))
        i1 = int(np.searchsorted(tv, tv[k] - half))
        if i0 >= i1 or i1 >= k or not (inside[i0] and inside[i1]) or tv[k] - tv[i0] < 0.9 * window_s:
            continue
        r = (tv[k] - tv[i0]) / (tv[i1] - tv[i0])
        # D(j) = P(t_j) - P(t0) - V(t0) (t_j - t0): the double integral from t0, at rest at t0
        D_k, D_1 = (Pv[j] - Pv[i0] - Vv[i0] * (tv[j] - tv[i0]) for j in (k, i1))
        c_ins = D_k - r * D_1
        c_x = (x[k] - x[i0]) - r * (x[i1] - x[i0])
        norm2 = float(c_x @ c_x)
        noise_x = sigma_x * np.sqrt(1.0 + (r - 1.0) ** 2 + r**2)  # the three positions' noise in c_x
        if norm2 <= (min_snr * noise_x) ** 2:
            continue
        T = tv[k] - tv[i0]
        # white accelerometer noise twice integrated, and gravity leaking through the attitude
        # error (independent per pose: averaged over the window's poses)
        leak = sigma_attitude / np.sqrt(k - i0 + 1) * g * T**2 / 2
        noise_ins = np.hypot(sigma_accel / np.sqrt(rate) * T**1.5, leak)
        lam[k] = float(c_ins @ c_x) / norm2
        # d lambda = lambda |d c_x| / |c_x| + |d c_ins| / |c_x| (never zero: noise_ins > 0)
        sig[k] = np.hypot(abs(lam[k]) * noise_x, noise_ins) / np.sqrt(norm2)
    return lam, sig
