"""A plain folder of images with a calibration beside it (``--calib``: a Kalibr camchain or
a EuRoC sensor.yaml): the sequence of a camera with no dataset layout around it.

The frames are the folder's image files. Their times come from their names, or from
``--rate`` (frames per second, the first frame at 0 s, in the order of the names):

- ``1403636579763555584.png`` (16 digits or more): nanoseconds, as EuRoC names its images;
- ``1311868164.363181.png``: seconds with a fraction, as TUM RGB-D does;
- ``000042.png`` or any other name: a frame number or no time at all, so ``--rate`` is
  needed (one line says so).

A ground truth, if any, is a trajectory file of the camera given with ``--gt``. Tried only
when no other format recognises the folder, and only on a folder with no sub-folders (a
folder of sequences with a picture in it stays a folder of sequences).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from mono_slam.datasets.camera import frame_rate_hz, read_calibration
from mono_slam.datasets.errors import DatasetError, MissingPathError
from mono_slam.datasets.sequence import CameraSequence, CameraStream, SequenceOptions
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.datasets.trajio import parse_seconds, read_trajectory

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".tif", ".tiff")
NANOSECOND_DIGITS = 16  # a name of this many digits or more is a time in ns (EuRoC: 19)


def image_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def _natural(name: str) -> list[object]:
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", name)]


def frame_times(folder: Path, names: list[str], rate_hz: float | None) -> tuple[list[str], np.ndarray, str]:
    """The frames in time order, their times (int64 ns) and where the times came from."""
    if rate_hz is not None:
        names = sorted(names, key=_natural)
        return names, np.round(np.arange(len(names)) * 1e9 / rate_hz).astype(np.int64), f"--rate {rate_hz:g} Hz"
    stems = [Path(n).stem for n in names]
    if all(re.fullmatch(r"\d+", s) and len(s) >= NANOSECOND_DIGITS for s in stems):
        t = np.array([int(s) for s in stems], np.int64)
        how = "the file names (nanoseconds)"
    elif all(re.fullmatch(r"\d+\.\d+", s) for s in stems):
        t = np.array([parse_seconds(s, folder / n, k + 1, "file name") for k, (s, n) in enumerate(zip(stems, names,
                      strict=True))], np.int64)  # fmt: skip
        how = "the file names (seconds)"
    else:
        example = next((n for n, s in zip(names, stems, strict=True) if not re.fullmatch(r"\d+(\.\d+)?", s)
                        or ("." not in s and len(s) < NANOSECOND_DIGITS)), names[0])  # fmt: skip
        raise DatasetError(folder / example, "the image names give no times (nanoseconds or seconds.fraction): "
                           "give the frame rate with --rate")  # fmt: skip
    order = np.argsort(t, kind="stable")
    t = t[order]
    if t.size > 1 and np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise DatasetError(folder / names[order[k + 1]], f"the same time as {names[order[k]]}")
    return [names[i] for i in order], t, how


class ImageFolder(CameraSequence):
    format = "images"
    label = "folder of images"
    expects = "image files (png, jpg, ...) with --calib"
    priority = 1

    times_from = ""  # where the frames' times came from (module docstring)

    @classmethod
    def detect(cls, path: Path) -> bool:
        return path.is_dir() and not any(p.is_dir() for p in path.iterdir()) and len(image_files(path)) >= 2

    @classmethod
    def open(cls, path: Path, options: SequenceOptions) -> ImageFolder:
        root = path.resolve()
        if not options.calib:
            raise MissingPathError(root, "a plain folder of images needs a calibration: give --calib camchain.yaml "
                                   "(Kalibr) or a EuRoC sensor.yaml")  # fmt: skip
        names, stamps, how = frame_times(root, image_files(root), options.rate_hz)
        sensor = read_calibration(options.calib, options.rate_hz or frame_rate_hz(stamps, 1.0))
        stamps = sensor.on_imu_clock(stamps)
        camera = CameraStream(root, root, sensor, stamps, names, np.ones(len(names), bool))
        seq = cls(root, camera, camera_groundtruth(options))
        seq.times_from = how
        return seq

    def describe(self) -> dict[str, Any]:
        info = super().describe()
        info["times_from"] = self.times_from
        return info


def camera_groundtruth(options: SequenceOptions) -> Trajectory | None:
    """``--gt``: the camera's poses in a trajectory file (TUM or EuRoC CSV), on the frames' clock."""
    if not options.groundtruth:
        return None
    gt = Path(options.groundtruth)
    if not gt.is_file():
        raise MissingPathError(gt, "ground-truth file not found")
    return read_trajectory(gt, "cam0")
