"""The GTSAM smoother on the real MH IMU: the evidence of docs/scale.md, deviation 16.

For each flight of ``--data`` (MH_01 / 03 / 05: the real imu0 and ground truth), the
simulated SLAM box at scale 2 (1 cm noise), the smoother's relative scale error:

- at 2 and 5 Hz keyframes, with the IMU low-passed at 10 Hz (the default), at 5 Hz, or not;
- with the IMU's clock shifted by -30 .. +30 ms (a time offset would show as a trend);
- on the flight's motion with a synthesized IMU: ideal, and with the real IMU's content
  above 4 Hz (the rotors' vibration) added, without the low-pass.

Run: ``.venv/bin/python benchmarks/bench_smoother.py [--data ../shared/data/euroc]`` (about
2 minutes).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d

from mono_slam.datasets.sequence import ImuData, open_sequence
from mono_slam.datasets.synthetic.imu import synthesize_imu
from mono_slam.datasets.synthetic.motion import SplineTrajectory
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.eval.paper.slambox import constant_scale, simulate_slam
from mono_slam.scale.smoother import smooth_scale

FLIGHTS = ("MH_01_easy", "MH_03_medium", "MH_05_difficult")
TRUE_SCALE = 2.0


def box(gt: Trajectory, bTc: np.ndarray, cam_t: np.ndarray) -> Trajectory:
    cam_t = cam_t[(cam_t >= gt.timestamps_ns[0]) & (cam_t <= gt.timestamps_ns[-1])]
    return simulate_slam(gt, bTc, cam_t, constant_scale(TRUE_SCALE), np.random.default_rng([0, 5]))[0]


def error(sTc: Trajectory, imu: ImuData, bTc: np.ndarray, **kw: object) -> str:
    r = smooth_scale(sTc, imu, bTc, **kw)  # type: ignore[arg-type]
    return f"{100 * (r.scale / TRUE_SCALE - 1):+.2f} %"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("MONO_SLAM_DATA", "../shared/data/euroc")))
    args = ap.parse_args()
    print("smoother scale error on the real IMU, SLAM box at scale 2 (docs/scale.md, deviation 16)")
    for name in FLIGHTS:
        seq = open_sequence(args.data / name)
        gt, imu, bTc = seq.groundtruth_body(), seq.imu, seq.bTc
        assert gt is not None and imu is not None and seq.camera is not None
        sTc = box(gt, bTc, seq.camera.timestamps)
        print(f"{name}:")
        for kf in (10, 4):
            cells = [f"low-pass {c or 'none'}: {error(sTc, imu, bTc, keyframe_every=kf, imu_lowpass_hz=c)}"
                     for c in (10.0, 5.0, None)]  # fmt: skip
            print(f"  keyframes every {kf} poses: " + ", ".join(cells))
        shifted = [f"{ms:+d} ms: {error(sTc, ImuData(imu.timestamps_ns + ms * 1_000_000, imu.gyro, imu.accel), bTc)}"
                   for ms in (-30, -15, 0, 15, 30)]  # fmt: skip
        print("  IMU clock shifted: " + ", ".join(shifted))
        spline = SplineTrajectory.fit(gt.timestamps_ns, gt.positions, gt.rotations)
        t = imu.timestamps_ns[(imu.timestamps_ns >= spline.start_ns) & (imu.timestamps_ns <= spline.end_ns)]
        m = spline.sample(t)
        sTc_s = box(Trajectory(t, m.position, m.rotation.as_quat()), bTc, seq.camera.timestamps)
        ideal = synthesize_imu(spline, t, None, np.random.default_rng(1))
        k = np.searchsorted(imu.timestamps_ns, t)
        vib_a = imu.accel[k] - gaussian_filter1d(imu.accel[k], 10, axis=0)
        vib_w = imu.gyro[k] - gaussian_filter1d(imu.gyro[k], 10, axis=0)
        clean = ImuData(t, ideal.gyro, ideal.accel)
        shaken = ImuData(t, ideal.gyro + vib_w, ideal.accel + vib_a)
        print(f"  synthesized IMU on the flight's motion, no low-pass, keyframes every 10: ideal "
              f"{error(sTc_s, clean, bTc, imu_lowpass_hz=None)}, with the real vibration "
              f"{error(sTc_s, shaken, bTc, imu_lowpass_hz=None)}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
