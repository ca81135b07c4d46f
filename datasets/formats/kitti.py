"""KITTI odometry sequences as downloaded (Geiger et al., CVPR 2012).

``sequences/NN/`` holds ``image_0/`` (left grey; or ``image_2/``, left colour, read as grey)
with ``000000.png``, ``000001.png``, ...; ``times.txt`` (one time in seconds per frame);
``calib.txt`` (``P0:`` .. ``P3:``, 3x4 row-major projections of the rectified cameras: the
images have no distortion). The ground truth, ``poses/NN.txt`` beside the ``sequences``
folder (or ``--gt FILE``), holds one 3x4 row-major pose of camera 0 per frame; the colour
camera's is moved through its baseline. There is no IMU in the odometry benchmark.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mono_slam.datasets.camera import CameraSensor, PinholeRadtan, check_intrinsics, frame_rate_hz, read_calibration
from mono_slam.datasets.errors import MissingPathError, ParseError
from mono_slam.datasets.sequence import CameraSequence, CameraStream, SequenceOptions
from mono_slam.datasets.trajio import read_kitti_poses, read_kitti_times


def read_projections(path: Path) -> dict[str, np.ndarray]:
    """``calib.txt``: name -> 3x4 matrix, for every ``NAME: 12 numbers`` row."""
    if not path.is_file():
        raise MissingPathError(path, "file not found")
    out: dict[str, np.ndarray] = {}
    for row, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        name, _, rest = line.partition(":")
        try:
            values = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise ParseError(path, f"{name.strip()}: not 12 numbers", row=int(row)) from None
        if values.size != 12 or not np.all(np.isfinite(values)):
            raise ParseError(path, f"{name.strip()}: expected 12 finite numbers, found {values.size}", row=int(row))
        if name.strip() in out:
            raise ParseError(path, f"{name.strip()}: given twice", row=int(row))
        out[name.strip()] = values.reshape(3, 4)
    return out


def image_size(folder: Path, names: list[str], sample: int = 5) -> tuple[int, int]:
    """The image size of a sequence without a calibration file that says it: the most common
    among the first ``sample`` images that decode (one odd or corrupt first frame does not
    decide it); one line naming the folder when none decodes."""
    sizes: list[tuple[int, int]] = []
    for n in names:
        image = cv2.imread(str(folder / n), cv2.IMREAD_UNCHANGED)
        if image is not None:
            sizes.append((int(image.shape[1]), int(image.shape[0])))
            if len(sizes) == sample:
                break
    if not sizes:
        raise MissingPathError(folder, f"none of its {len(names)} images decodes: no image size to take")
    return max(set(sizes), key=sizes.count)


class KittiOdometry(CameraSequence):
    format = "kitti"
    label = "KITTI odometry"
    expects = "image_0/ (or image_2/), times.txt and calib.txt"

    @classmethod
    def detect(cls, path: Path) -> bool:
        return path.is_dir() and (path / "times.txt").is_file() and (path / "calib.txt").is_file() and any(
            (path / d).is_dir() for d in ("image_0", "image_2"))  # fmt: skip

    @classmethod
    def open(cls, path: Path, options: SequenceOptions) -> KittiOdometry:
        root = path.resolve()
        folder, key = (root / "image_0", "P0") if (root / "image_0").is_dir() else (root / "image_2", "P2")
        stamps, _ = read_kitti_times(root / "times.txt")
        names = [f"{k:06d}.png" for k in range(stamps.size)]
        present = {p.name for p in folder.iterdir()}
        on_disk = np.fromiter((n in present for n in names), bool, len(names))
        P = read_projections(root / "calib.txt")
        if key not in P:
            raise ParseError(root / "calib.txt", f"no {key}: line for the camera of {folder.name}/")
        rate = frame_rate_hz(stamps, 10.0)
        if options.calib:
            sensor = read_calibration(options.calib, rate)
        else:
            width, height = image_size(folder, [n for n, ok in zip(names, on_disk, strict=True) if ok])
            K = P[key][:, :3]
            check_intrinsics(root / "calib.txt", f"{key}'s", float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                             float(K[1, 2]), width, height)  # fmt: skip
            model = PinholeRadtan(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)
            sensor = CameraSensor(model, rate, np.eye(4))
        camera = CameraStream(folder, folder, sensor, stamps, names, on_disk)
        default_gt = root.parent.parent / "poses" / f"{root.name}.txt"
        gt_file = Path(options.groundtruth) if options.groundtruth else default_gt
        if options.groundtruth and not gt_file.is_file():
            raise MissingPathError(gt_file, "ground-truth file not found")
        gt = read_kitti_poses(gt_file, stamps) if gt_file.is_file() else None
        if gt is not None and key != "P0":  # camera 2 sits at its baseline from camera 0, along x
            c0Tc = np.eye(4)
            c0Tc[0, 3] = -P[key][0, 3] / P[key][0, 0] + P["P0"][0, 3] / P["P0"][0, 0] if "P0" in P else 0.0
            gt = gt.transformed(xTy=c0Tc, child="cam0")
        return cls(root, camera, gt)

    def why_no_imu(self) -> str:
        return "the odometry benchmark has none"
