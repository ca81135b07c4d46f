"""Scale estimation from any up-to-scale pose source, as a recipe of named steps.

alignment = align_frames(poses, imu)          # scale.frames
inputs    = fusion_inputs(alignment, ...)     # measurements in the nav / vehicle frames
history   = run_fusion(filter, inputs, cfg)   # scale.fusion, once per filter
metric    = metric_trajectory(history, ...)   # lambda(t) * x(t) as camera poses
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from datasets.trajectory import Trajectory
from scale.config import ScaleConfig
from scale.filters import make_filter
from scale.frames import FrameAlignment, align_frames
from scale.fusion import FusionInputs, ScaleHistory, run_fusion
from scale.model import LAM


@dataclass(frozen=True)
class ImuData:
    timestamps_ns: np.ndarray
    gyro: np.ndarray  # body frame, rad/s
    accel: np.ndarray  # body frame, m/s^2 (specific force)


def fusion_inputs(alignment: FrameAlignment, sTc: Trajectory, imu: ImuData) -> FusionInputs:
    gyro_v, accel_v = alignment.imu_in_vehicle(imu.timestamps_ns, imu.gyro, imu.accel)
    return FusionInputs(sTc.timestamps_ns, alignment.vision_measurements(sTc), imu.timestamps_ns, gyro_v, accel_v)


def metric_trajectory(history: ScaleHistory, alignment: FrameAlignment) -> Trajectory:
    """Camera poses in the navigation frame with metric positions lambda(t) x(t) (causal)."""
    Y = history.vision_states
    positions = Y[:, 0:3] * Y[:, LAM : LAM + 1]
    rotations = alignment.camera_rotation_nav(Y[:, 9:12])
    return Trajectory(history.vision_t_ns, positions, rotations.as_quat(), "nav", "cam0")


@dataclass
class ScaleRun:
    alignment: FrameAlignment
    histories: dict[str, ScaleHistory]

    def metric(self, name: str) -> Trajectory:
        return metric_trajectory(self.histories[name], self.alignment)


def measured_imu_noise(imu: ImuData, smoothing_samples: float = 10.0) -> tuple[float, float]:
    """RMS (over axes) of the accelerometer and gyro above ~4 Hz at 200 Hz: what the motion
    model cannot explain, i.e. vibration and white noise."""
    from scipy.ndimage import gaussian_filter1d

    a = imu.accel - gaussian_filter1d(imu.accel, smoothing_samples, axis=0)
    w = imu.gyro - gaussian_filter1d(imu.gyro, smoothing_samples, axis=0)
    return float(np.sqrt(np.mean(a**2))), float(np.sqrt(np.mean(w**2)))


def estimate_scale(
    sTc: Trajectory, imu: ImuData, bTc: np.ndarray, filters: list[str], cfg: ScaleConfig | None = None
) -> ScaleRun:
    cfg = copy.deepcopy(cfg or ScaleConfig())
    if cfg.measurement.imu_from_data and imu.timestamps_ns.size > 100:
        sa, sg = measured_imu_noise(imu)
        cfg.measurement.acceleration = max(cfg.measurement.acceleration, sa)
        cfg.measurement.attitude_rate = max(cfg.measurement.attitude_rate, sg)
    alignment = align_frames(sTc, imu.timestamps_ns, imu.gyro, imu.accel, bTc, cfg.rest_s)
    inputs = fusion_inputs(alignment, sTc, imu)
    histories = {name: run_fusion(make_filter(name, cfg.svsf), inputs, cfg) for name in filters}
    return ScaleRun(alignment, histories)
