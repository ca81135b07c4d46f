"""The noise of the inputs, measured from the data themselves: what the filters' R and
the smoothers' densities are never tighter than (docs/scale.md, deviation 13)."""

from __future__ import annotations

import numpy as np

from mono_slam.datasets.sequence import ImuData
from mono_slam.datasets.trajectory import Trajectory


def measured_imu_noise(imu: ImuData, smoothing_samples: float = 10.0) -> tuple[float, float]:
    """RMS (over axes) of the accelerometer and gyro above ~4 Hz at 200 Hz: what the motion
    model cannot explain, i.e. vibration and white noise."""
    from scipy.ndimage import gaussian_filter1d

    a = imu.accel - gaussian_filter1d(imu.accel, smoothing_samples, axis=0)
    w = imu.gyro - gaussian_filter1d(imu.gyro, smoothing_samples, axis=0)
    return float(np.sqrt(np.mean(a**2))), float(np.sqrt(np.mean(w**2)))


def measured_jerk_density(imu: ImuData, smoothing_samples: float = 10.0, horizon_s: float = 0.25) -> float:
    """The density ((m/s^2)^2 / s) of a white jerk that would move the accelerometer as the
    manoeuvres do: the variance of the smoothed acceleration's increments over ``horizon_s``
    (the same ~4 Hz smoothing as :func:`measured_imu_noise`, which leaves the vibration out)
    divided by ``horizon_s``, averaged over the axes (a random walk of density q has increments of
    variance q T). Gravity and a constant bias cancel in the increments. The smoothing (a
    Gaussian of ``s`` seconds) takes ``2 s / sqrt(pi)`` from T: a white jerk of density q reads
    ``q (1 - 2 s / (sqrt(pi) T))``, 0.77 q with the defaults (tested), which the margin that
    multiplies it (``ProcessNoise.jerk_margin``) absorbs."""
    from scipy.ndimage import gaussian_filter1d

    if imu.timestamps_ns.size < 3:
        return 0.0
    dt = float(np.median(np.diff(imu.timestamps_ns))) * 1e-9
    k = max(1, round(horizon_s / dt))
    if imu.timestamps_ns.size <= k:
        return 0.0
    a = gaussian_filter1d(imu.accel, smoothing_samples, axis=0)
    d = a[k:] - a[:-k]
    return float(np.mean(np.var(d, axis=0)) / (k * dt))


def measured_position_noise(sTc: Trajectory) -> float:
    """Position noise of a pose source in its own units, from second differences:
    ``x[k+1] - 2 x[k] + x[k-1]`` of white noise has variance 6 sigma^2, while smooth motion
    contributes only ``a dt^2``. Median absolute deviation, so outliers do not count."""
    d2 = sTc.positions[2:] - 2.0 * sTc.positions[1:-1] + sTc.positions[:-2]
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0) * 1.4826
    return float(np.sqrt(np.mean(mad**2)) / np.sqrt(6.0))
