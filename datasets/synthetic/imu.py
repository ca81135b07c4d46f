"""Synthetic imu0 samples from a smooth trajectory, with the ADIS16448 noise model.

Model (continuous-time densities from imu0/sensor.yaml; discrete at rate ``f``)::

    gyro  = w_b + b_g + n_g,   n_g ~ N(0, (sigma_g sqrt(f))^2),   b_g' = sigma_bg sqrt(dt) N(0, 1) per step
    accel = f_b + b_a + n_a,   n_a ~ N(0, (sigma_a sqrt(f))^2),   b_a' = sigma_ba sqrt(dt) N(0, 1) per step

where ``w_b`` is the body angular rate and ``f_b = bRw (a - g)`` the specific force.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mono_slam.datasets.formats.euroc import ImuNoise
from mono_slam.datasets.synthetic.motion import SplineTrajectory

ADIS16448 = ImuNoise(
    gyroscope_noise_density=1.6968e-04,
    gyroscope_random_walk=1.9393e-05,
    accelerometer_noise_density=2.0e-3,
    accelerometer_random_walk=3.0e-3,
)


@dataclass(frozen=True)
class ImuSamples:
    timestamps: np.ndarray  # (N,) int64 ns
    gyro: np.ndarray  # (N, 3) rad/s
    accel: np.ndarray  # (N, 3) m/s^2
    gyro_bias: np.ndarray  # (N, 3) the true bias in the samples
    accel_bias: np.ndarray  # (N, 3)


def synthesize_imu(
    traj: SplineTrajectory,
    timestamps: np.ndarray,
    noise: ImuNoise | None,
    rng: np.random.Generator,
    initial_gyro_bias: np.ndarray | None = None,
    initial_accel_bias: np.ndarray | None = None,
) -> ImuSamples:
    """IMU readings at ``timestamps``; ``noise=None`` gives the ideal readings (zero bias)."""
    m = traj.sample(timestamps)
    gyro, accel = m.angular_rate.copy(), m.specific_force()
    n = timestamps.size
    if noise is None:
        zeros = np.zeros((n, 3))
        return ImuSamples(timestamps, gyro, accel, zeros, zeros.copy())
    dt = np.diff(timestamps.astype(np.float64) * 1e-9, prepend=np.nan)
    rate = 1.0 / float(np.median(dt[1:])) if n > 1 else 200.0
    dt[0] = 0.0
    bg0 = np.zeros(3) if initial_gyro_bias is None else np.asarray(initial_gyro_bias, float)
    ba0 = np.zeros(3) if initial_accel_bias is None else np.asarray(initial_accel_bias, float)
    bg = bg0 + np.cumsum(noise.gyroscope_random_walk * np.sqrt(dt)[:, None] * rng.standard_normal((n, 3)), axis=0)
    ba = ba0 + np.cumsum(noise.accelerometer_random_walk * np.sqrt(dt)[:, None] * rng.standard_normal((n, 3)), axis=0)
    gyro += bg + noise.gyroscope_noise_density * np.sqrt(rate) * rng.standard_normal((n, 3))
    accel += ba + noise.accelerometer_noise_density * np.sqrt(rate) * rng.standard_normal((n, 3))
    return ImuSamples(timestamps, gyro, accel, bg, ba)
