"""Inputs and outputs of the scale module: read poses and an IMU, write scale histories."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mono_slam.datasets.atomic import atomic_open
from mono_slam.datasets.errors import DatasetError, MissingPathError, MonoSlamError
from mono_slam.datasets.formats.euroc import EUROC_bTc0, read_imu
from mono_slam.datasets.sequence import ImuData, formats, open_sequence
from mono_slam.datasets.trajio import ns_to_seconds_str, read_poses, write_formats, write_tum
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.consistency import flagged_at
from mono_slam.scale.estimate import ScaleRun, estimate_scale
from mono_slam.scale.frames import ImuError
from mono_slam.scale.history import ScaleHistory


@dataclass(frozen=True)
class ImuSource:
    imu: ImuData
    bTc: np.ndarray
    bTc_from: str  # where T_BS came from
    path: Path  # the IMU's file (or its sequence folder), for messages


def read_imu_source(path: str | Path) -> ImuSource:
    """``path``: a sequence folder of any format with an IMU, or a EuRoC ``imu0/`` folder
    or its ``data.csv``.

    The camera's ``T_BS`` is the sequence's (:attr:`datasets.sequence.Sequence.bTc`); a lone
    EuRoC ``imu0/`` outside any sequence folder gets EuRoC's published calibration, and
    the source says so.
    """
    path = Path(path)
    if not path.exists():
        raise MissingPathError(path, "IMU path not found")
    if any(cls.detect(path) for cls in formats().values()):
        seq = open_sequence(path)
        if seq.imu is None:
            raise MissingPathError(seq.root, f"no IMU in this {seq.label} sequence")
        return ImuSource(seq.imu, seq.bTc, seq.bTc_from, seq.root)
    stream = read_imu(path.parent if path.is_file() else path)
    imu = ImuData(stream.timestamps, stream.gyro, stream.accel)
    return ImuSource(imu, EUROC_bTc0, "EuRoC's published cam0 calibration (no sequence folder around imu0)",
                     stream.folder / "data.csv")  # fmt: skip


def write_scale_csv(path: Path, h: ScaleHistory) -> None:
    """t, lambda, the reported sigma, the estimator's own sigma, and whether the consistency
    monitor or the cross-check called the estimate inconsistent at that time (1) or not (0)."""
    own = h.sigma if h.sigma_filter is None else h.sigma_filter
    bad = flagged_at(h, h.t_ns)
    with atomic_open(path) as f:
        f.write("# t [s], lambda [m per SLAM unit], sigma, sigma of the estimator itself, inconsistent\n")
        for t, lam, s, s_own, b in zip(h.t_ns, h.scale, h.sigma, own, bad, strict=True):
            f.write(f"{ns_to_seconds_str(int(t))},{lam:.9g},{s:.6g},{s_own:.6g},{int(b)}\n")


def write_outputs(out: Path, run: ScaleRun, formats: tuple[str, ...] = ()) -> list[Path]:
    """Per estimator ``<name>/scale.csv``, its metric ``trajectory.tum`` (every pose with the
    last scale of its map) and ``trajectory_live.tum`` (each pose as placed while it ran), and
    each in ``formats`` (:func:`datasets.trajio.write_formats`); the paths written."""
    written = []
    for name, h in run.histories.items():
        folder = out / name
        write_scale_csv(folder / "scale.csv", h)
        written.append(folder / "scale.csv")
        for file, live in (("trajectory.tum", False), ("trajectory_live.tum", True)):
            metric = run.metric(name, live=live)
            write_tum(folder / file, metric)
            written += [folder / file, *write_formats(folder / file, metric, formats)]
    return written


def run_scale(poses: Path, imu: Path, out: Path, filters: list[str], cfg: ScaleConfig, formats: tuple[str, ...] = ()
              ) -> tuple[ScaleRun, ImuSource]:  # fmt: skip
    """``mono-slam scale``: the poses file and the IMU in, each filter's scale history and
    metric trajectory out (``out/<filter>/``)."""
    traj, segments = read_poses(poses)  # our trajectory.csv marks the maps of a re-initialised front end
    source = read_imu_source(imu)
    try:
        run = estimate_scale(traj, source.imu, source.bTc, filters, cfg, segments)
    except ImuError as e:  # the IMU's own data: name its file
        raise DatasetError(source.path, str(e)) from None
    except MonoSlamError as e:  # the poses do not fit the IMU (no overlap, too few, no motion, ...)
        raise DatasetError(poses, str(e)) from None
    write_outputs(out, run, formats)
    return run, source
