"""Scale estimation from any up-to-scale pose source, as a recipe of named steps.

alignment = align_frames(poses, imu)          # scale.frames
inputs    = fusion_inputs(alignment, ...)     # measurements in the nav / vehicle frames
history   = run_fusion(filter, inputs, cfg)   # scale.fusion, once per filter
metric    = metric_trajectory(history, ...)   # lambda(t) * x(t) as camera poses
"""

from __future__ import annotations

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


def estimate_scale(
    sTc: Trajectory, imu: ImuData, bTc: np.ndarray, filters: list[str], cfg: ScaleConfig | None = None
) -> ScaleRun:
    cfg = cfg or ScaleConfig()
    alignment = align_frames(sTc, imu.timestamps_ns, imu.gyro, imu.accel, bTc, cfg.rest_s)
    inputs = fusion_inputs(alignment, sTc, imu)
    histories = {name: run_fusion(make_filter(name, cfg.svsf), inputs, cfg) for name in filters}
    return ScaleRun(alignment, histories)
