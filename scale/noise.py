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


def measured_position_noise(sTc: Trajectory) -> float:
    """Position noise of a pose source in its own units, from second differences:
    ``x[k+1] - 2 x[k] + x[k-1]`` of white noise has variance 6 sigma^2, while smooth motion
    contributes only ``a dt^2``. Median absolute deviation, so outliers do not count."""
    d2 = sTc.positions[2:] - 2.0 * sTc.positions[1:-1] + sTc.positions[:-2]
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0) * 1.4826
    return float(np.sqrt(np.mean(mad**2)) / np.sqrt(6.0))
