"""Inputs and outputs of ``mono-slam scale``: read poses and IMU, write scale histories."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datasets.atomic import atomic_open
from datasets.camera import read_camera_yaml
from datasets.errors import MissingPathError
from datasets.euroc import find_mav0, read_imu
from datasets.synthetic.calibration import EUROC_bTc0
from datasets.trajio import ns_to_seconds_str, write_tum
from scale.estimate import ImuData, ScaleRun


@dataclass(frozen=True)
class ImuSource:
    imu: ImuData
    bTc: np.ndarray
    bTc_from: str  # where T_BS came from (a file, or "EuRoC default")


def read_imu_source(path: str | Path) -> ImuSource:
    """``path``: an imu0/data.csv, an imu0/ folder, or a EuRoC sequence folder.

    cam0's T_BS comes from the sequence's cam0/sensor.yaml when there is one, otherwise
    from EuRoC's published calibration (and the source says so).
    """
    path = Path(path)
    if not path.exists():
        raise MissingPathError(path, "IMU path not found")
    if path.is_file():
        folder = path.parent
    elif (path / "data.csv").is_file() and path.name.startswith("imu"):
        folder = path
    else:
        folder = find_mav0(path) / "imu0"
        if not folder.is_dir():
            raise MissingPathError(folder, "no imu0/ in this sequence")
    stream = read_imu(folder)
    cam_yaml = folder.parent / "cam0" / "sensor.yaml"
    if cam_yaml.is_file():
        bTc, origin = read_camera_yaml(cam_yaml).bTc, str(cam_yaml)
    else:
        bTc, origin = EUROC_bTc0, "EuRoC default (no cam0/sensor.yaml beside imu0)"
    return ImuSource(ImuData(stream.timestamps, stream.gyro, stream.accel), bTc, origin)


def write_scale_csv(path: Path, t_ns: np.ndarray, scale: np.ndarray, sigma: np.ndarray) -> None:
    with atomic_open(path) as f:
        f.write("# t [s], lambda [m per SLAM unit], sigma\n")
        for t, lam, s in zip(t_ns, scale, sigma, strict=True):
            f.write(f"{ns_to_seconds_str(int(t))},{lam:.9g},{s:.6g}\n")


def write_outputs(out: Path, run: ScaleRun) -> list[Path]:
    written = []
    for name, h in run.histories.items():
        folder = out / name
        write_scale_csv(folder / "scale.csv", h.t_ns, h.scale, h.sigma)
        write_tum(folder / "trajectory.tum", run.metric(name))
        written += [folder / "scale.csv", folder / "trajectory.tum"]
    return written
