"""The accelerometer's error in the band the preintegration sums, against the ground truth:
the evidence for measuring the smoothers' IMU noise before the low-pass (docs/scale.md, "What
bounds the fixed-lag smoother"; ``scale.smoother.ScaleGraph``).

For each flight of ``--data`` (MH_01 / 03 / 05: the real imu0 and ground truth): the ground
truth's positions low-passed at 4 Hz (zero phase) and differentiated twice, rotated into the
body frame with gravity, against the accelerometer through the same low-pass; a 30 s moving
average removed as the bias; Welch densities per axis in bands from 0.05 to 3.5 Hz (above
~2 Hz the ground truth's own noise, differentiated twice, takes a share). Beside them, the
white-noise density the smoothers take from the data (``scale.noise.measured_imu_noise``),
on the raw IMU and on the IMU through the 10 Hz low-pass.

Run: ``.venv/bin/python benchmarks/bench_imu_noise.py [--data ../shared/data/euroc]`` (a few
seconds).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
from scipy.signal import butter, filtfilt, welch

from mono_slam.datasets.sequence import GRAVITY, open_sequence
from mono_slam.scale.noise import measured_imu_noise
from mono_slam.scale.smoother import lowpass_imu

FLIGHTS = ("MH_01_easy", "MH_03_medium", "MH_05_difficult")
BANDS_HZ = ((0.05, 0.2), (0.2, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 3.5))
BAND_LIMIT_HZ = 4.0  # both signals through this zero-phase low-pass before they are compared
BIAS_WINDOW_S = 30.0  # the moving average removed as the accelerometer's (slow) bias


def accel_error(root: Path, name: str) -> tuple[np.ndarray, float]:
    """The band-limited accelerometer error (N x 3, m/s^2) at the IMU's rate, and that rate."""
    seq = open_sequence(root / name)
    gt, imu = seq.groundtruth_body(), seq.imu
    t = imu.timestamps_ns
    inside = (t > gt.timestamps_ns[0] + 2e9) & (t < gt.timestamps_ns[-1] - 2e9)  # away from the ends
    rate = 1e9 / float(np.median(np.diff(t)))
    g = gt.interpolate(t[inside])
    b, a = butter(4, BAND_LIMIT_HZ, fs=rate)
    p = filtfilt(b, a, g.positions, axis=0)
    acc_w = np.gradient(np.gradient(p, 1 / rate, axis=0), 1 / rate, axis=0)
    specific_force = np.einsum("nji,nj->ni", g.rotations.as_matrix(), acc_w + np.array([0.0, 0.0, GRAVITY]))
    e = filtfilt(b, a, imu.accel[inside], axis=0) - specific_force
    k = int(BIAS_WINDOW_S * rate)
    kernel = np.ones(k) / k
    bias = np.stack([np.convolve(np.pad(e[:, j], (k // 2, k - k // 2 - 1), mode="edge"), kernel, mode="valid")
                     for j in range(3)], axis=1)  # fmt: skip
    return e - bias, rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("MONO_SLAM_DATA", "../shared/data/euroc")))
    args = ap.parse_args()
    print("accelerometer error density per axis (m/s^2/sqrt(Hz)) against the ground truth, and the smoothers' measure")
    for name in FLIGHTS:
        e, rate = accel_error(args.data, name)
        f, P = welch(e, fs=rate, nperseg=4096, axis=0)
        imu = open_sequence(args.data / name).imu
        raw = measured_imu_noise(imu)[0] / np.sqrt(rate)
        low = measured_imu_noise(lowpass_imu(imu, 10.0))[0] / np.sqrt(rate)
        print(f"{name}: measured above ~4 Hz on the raw IMU {raw:.4f}, after the 10 Hz low-pass {low:.4f}")
        for lo, hi in BANDS_HZ:
            band = (f >= lo) & (f < hi)
            density = np.sqrt(np.mean(P[band], axis=0) / 2.0)  # one-sided PSD -> two-sided density
            print(f"  {lo:4.2f}-{hi:4.2f} Hz: " + " ".join(f"{d:.4f}" for d in density))


if __name__ == "__main__":
    main()
