"""Simulated camera/IMU runs for the paper's Sect. 4 study (and the tests).

Ground truth: a generated MAV flight (:func:`datasets.synthetic.motion.generate_flight`,
at rest for the first 3 s so that the frames can be aligned); IMU at 200 Hz with the
ADIS16448 noise of the paper's Sect. 3.1.1 (white noise and bias random walks, read as
the densities they are: discrete sigma = density x sqrt(200 Hz)); SLAM poses at 20 Hz
from the simulated SLAM box (sigma_v = 0.01 m) with a scale profile lambda(t).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mono_slam.datasets.formats.euroc import EUROC_bTc0
from mono_slam.datasets.sequence import ImuData
from mono_slam.datasets.synthetic.imu import ADIS16448, synthesize_imu
from mono_slam.datasets.synthetic.motion import generate_flight
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.eval.paper.slambox import ScaleProfile, constant_scale, simulate_slam


@dataclass(frozen=True)
class SimulatedRun:
    groundtruth: Trajectory  # wTb at 200 Hz
    imu: ImuData
    poses: Trajectory  # up-to-scale sTc at 20 Hz
    true_scale: np.ndarray  # lambda(t) at the pose times (what the SLAM box used)
    bTc: np.ndarray


def simulate_run(
    duration_s: float = 60.0,
    seed: int = 0,
    scale: ScaleProfile | None = None,
    imu_noise: bool = True,
    sigma_position: float = 0.01,
    camera_rate_hz: float = 20.0,
) -> SimulatedRun:
    flight = generate_flight(duration_s, seed)
    imu_t = np.arange(flight.start_ns, flight.end_ns + 1, 5_000_000, dtype=np.int64)
    motion = flight.sample(imu_t)
    gt = Trajectory(imu_t, motion.position, motion.rotation.as_quat())
    rng = np.random.default_rng([seed, 4242])
    imu = synthesize_imu(flight, imu_t, ADIS16448 if imu_noise else None, rng)
    step = round(200.0 / camera_rate_hz)
    poses, lam = simulate_slam(gt, EUROC_bTc0, imu_t[::step], scale or constant_scale(1.0), rng, sigma_position)
    return SimulatedRun(gt, ImuData(imu_t, imu.gyro, imu.accel), poses, lam, EUROC_bTc0)
