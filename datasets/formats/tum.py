"""TUM RGB-D folders as downloaded (Sturm et al., IROS 2012).

``rgb.txt`` lists ``timestamp filename`` (seconds; the files under ``rgb/``, colour, read as
grey); ``groundtruth.txt`` holds ``timestamp tx ty tz qx qy qz qw`` at 100 Hz, the pose of
the colour camera's optical centre, so it is the camera's ground truth as it stands;
``accelerometer.txt`` is the Kinect's accelerometer alone: with no gyroscope there is no IMU
for the scale. The colour camera's published calibration (five distortion coefficients) is
chosen from the folder's name (``freiburg1``, ``freiburg2``, ``freiburg3``); ``--calib FILE``
(a sensor.yaml) gives another.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from mono_slam.datasets.camera import CameraSensor, PinholeRadtan, read_calibration
from mono_slam.datasets.csvio import check_column_count, check_timestamps, read_data_lines
from mono_slam.datasets.errors import ConfigError, MissingPathError, ParseError
from mono_slam.datasets.sequence import CameraSequence, CameraStream, SequenceOptions
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.datasets.trajio import parse_seconds, read_tum

# the colour cameras' published intrinsics and distortion (k1, k2, p1, p2, k3), 640x480
KINECTS = {
    "freiburg1": PinholeRadtan(517.306408, 516.469215, 318.643040, 255.313989, 640, 480,
                               (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)),
    "freiburg2": PinholeRadtan(520.908620, 521.007327, 325.141442, 249.701764, 640, 480,
                               (0.231222, -0.784899, -0.003257, -0.000105, 0.917205)),
    "freiburg3": PinholeRadtan(535.4, 539.2, 320.1, 247.6, 640, 480),  # its images come undistorted
}  # fmt: skip
RATE_HZ = 30.0


def kinect_of(name: str) -> str | None:
    """``freiburg2`` for ``rgbd_dataset_freiburg2_desk`` (or ``fr2_desk``)."""
    m = re.search(r"(?:freiburg|fr)([123])", name.lower())
    return f"freiburg{m.group(1)}" if m else None


class TumRgbd(CameraSequence):
    format = "tum"
    label = "TUM RGB-D"
    expects = "rgb.txt with rgb/ beside it"

    def __init__(self, root: Path, camera: CameraStream, groundtruth: Trajectory | None, accelerometer: bool) -> None:
        super().__init__(root, camera, groundtruth)
        self._accelerometer = accelerometer

    @classmethod
    def detect(cls, path: Path) -> bool:
        return path.is_dir() and (path / "rgb.txt").is_file()

    @classmethod
    def open(cls, path: Path, options: SequenceOptions) -> TumRgbd:
        root = path.resolve()
        if options.calib:
            sensor = read_calibration(options.calib, RATE_HZ)
        else:
            kinect = kinect_of(root.name)
            if kinect is None:
                raise ConfigError(root, "cannot tell the Kinect (freiburg1, 2 or 3) from the folder's name: give its "
                                  "calibration with --calib FILE (a sensor.yaml)")  # fmt: skip
            sensor = CameraSensor(KINECTS[kinect], RATE_HZ, np.eye(4))
        data = read_data_lines(root / "rgb.txt", None)
        check_column_count(data, 2, None)
        stamps = np.empty(len(data.lines), np.int64)
        names: list[str] = []
        for k, (line, row) in enumerate(zip(data.lines, data.line_numbers, strict=True)):
            t, name = line.split()
            stamps[k] = parse_seconds(t, data.path, int(row), file_kind="rgb.txt")
            if name.startswith("/") or ".." in Path(name).parts:
                raise ParseError(data.path, f"bad image file name {name[:40]!r}", row=int(row))
            names.append(Path(os.path.normpath(name)).as_posix())  # ./rgb/x.png and rgb//x.png are rgb/x.png
        check_timestamps(data.path, stamps, data.line_numbers)
        folders = {str(Path(n).parent) for n in names}
        present = {f"{d}/{f}" if d != "." else f for d in folders if (root / d).is_dir() for f in os.listdir(root / d)}
        on_disk = np.fromiter((n in present for n in names), bool, len(names))
        camera = CameraStream(root, root, sensor, stamps, names, on_disk, data.stats)
        gt_file = Path(options.groundtruth) if options.groundtruth else root / "groundtruth.txt"
        if options.groundtruth and not gt_file.is_file():
            raise MissingPathError(gt_file, "ground-truth file not found")
        gt = read_tum(gt_file, "world", "cam0") if gt_file.is_file() else None
        return cls(root, camera, gt, (root / "accelerometer.txt").is_file())

    def why_no_imu(self) -> str:
        return "accelerometer.txt has no gyroscope" if self._accelerometer else "no accelerometer.txt"
