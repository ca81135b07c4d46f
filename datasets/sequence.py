"""One interface for every sequence format: a camera stream, an IMU, a ground truth.

The rest of the product sees a recorded sequence only through :class:`Sequence`:

- ``camera``: a :class:`CameraStream` (frame timestamps, calibration, images decoded on
  request, frame selection), or None;
- ``imu``: :class:`ImuData` (timestamps, angular rate and specific force in the body
  frame), or None;
- ``groundtruth_cam0()``: the camera's poses in the world frame, i.e. the ground truth
  moved through the camera's calibration (written once, per format), or None;
- ``describe()``: the summary that ``mono-slam dataset info`` prints.

A format is one file in ``datasets/formats/``: a subclass of :class:`Sequence` with a
``format`` name and the class methods ``detect(path)`` and ``open(path)``. Defining the
subclass registers it; :func:`open_sequence` imports every module of
``datasets.formats`` and opens the path with the first format that recognises it.

Frames: ``world`` is the ground truth's frame, ``body`` the IMU's, and a camera's
``bTc`` maps camera coordinates into the body frame.
"""

from __future__ import annotations

import functools
import importlib
import pkgutil
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import cv2
import numpy as np

from mono_slam.datasets.camera import CameraSensor
from mono_slam.datasets.csvio import LineStats
from mono_slam.datasets.errors import ImageError, InputError, MissingPathError
from mono_slam.datasets.trajectory import Trajectory, path_length


# --------------------------------------------------------------------------- streams
@dataclass
class CameraStream:
    """One camera: frame timestamps, image files in one folder, calibration; images are
    decoded on request, one frame at a time. Frames listed but absent from the folder are
    counted (:attr:`missing`), never hidden."""

    folder: Path  # where the format keeps the camera (its sensor.yaml, data.csv, ...)
    image_dir: Path  # the image files
    sensor: CameraSensor
    timestamps: np.ndarray  # int64 ns
    filenames: list[str]  # inside image_dir, one per timestamp
    on_disk: np.ndarray  # bool per listed frame
    stats: LineStats = field(default_factory=LineStats)

    @property
    def frames(self) -> int:
        return int(self.timestamps.size)

    @property
    def frames_on_disk(self) -> int:
        return int(self.on_disk.sum())

    @property
    def missing(self) -> int:
        return self.frames - self.frames_on_disk

    def image_path(self, index: int) -> Path:
        return self.image_dir / self.filenames[index]

    def image(self, index: int) -> np.ndarray:
        """Decode frame ``index`` as an 8-bit grey (H, W) array; ImageError if bad or missing."""
        path = self.image_path(index)
        if not self.on_disk[index]:
            raise ImageError(path, "image listed in the frame list is not on disk")
        return load_grey_image(path, (self.sensor.model.width, self.sensor.model.height))

    def export_frames(self, indices: np.ndarray, folder: Path) -> tuple[Path, list[str]]:
        """The frames as image files, for a tool that reads files (COLMAP): these are files
        already, so nothing is written; a stream that is not files writes them into ``folder``."""
        return self.image_dir, [self.filenames[i] for i in indices]

    def select(
        self, start_s: float | None = None, end_s: float | None = None, every: int = 1, on_disk: bool = False
    ) -> np.ndarray:
        """Indices of the frames from ``start_s`` to ``end_s`` (seconds after the first
        frame, both included), every ``every``-th; with ``on_disk``, only those whose image
        file exists (counted before taking every N-th)."""
        t = (self.timestamps - self.timestamps[0]) * 1e-9 if self.frames else np.zeros(0)
        keep = self.on_disk.copy() if on_disk else np.ones(self.frames, bool)
        if start_s is not None:
            keep &= t >= start_s
        if end_s is not None:
            keep &= t <= end_s
        return np.flatnonzero(keep)[:: max(1, every)]


@dataclass
class StreamedCameraStream(CameraStream):
    """A camera whose frames are not files but decoded in order from a container (a ROS
    bag, a video): :meth:`frames_from_start` yields them one by one, so a run holds one
    frame at a time; a request for an earlier frame starts the container again."""

    _cursor: Any = field(default=None, repr=False, compare=False)

    def frames_from_start(self) -> Iterator[np.ndarray | ImageError]:
        """The frames from the first, as 8-bit grey images, or the ImageError of one that is
        bad (yielded, not raised: the frames after it still come)."""
        raise NotImplementedError

    def image_path(self, index: int) -> Path:
        """Not a file: a name for the frame (``container/index``), for logs and recordings."""
        return self.image_dir / f"{index:06d}"

    def image(self, index: int) -> np.ndarray:
        if self._cursor is None or index < self._cursor[0]:
            self.close()
            self._cursor = [0, self.frames_from_start()]
        at, frames = self._cursor
        img = None
        while at <= index:
            img = next(frames, None)
            if img is None:
                self.close()
                raise ImageError(self.folder, f"frame {index} of {self.frames} is missing (a truncated file?)")
            at += 1
        self._cursor[0] = at
        if isinstance(img, ImageError):
            raise img
        assert img is not None
        size = (self.sensor.model.width, self.sensor.model.height)
        if (img.shape[1], img.shape[0]) != size:
            raise ImageError(self.folder, f"frame {index} is {img.shape[1]}x{img.shape[0]}, the calibration says "
                             f"{size[0]}x{size[1]}")  # fmt: skip
        return img

    def export_frames(self, indices: np.ndarray, folder: Path) -> tuple[Path, list[str]]:
        folder.mkdir(parents=True, exist_ok=True)
        names = []
        for k in indices:
            names.append(f"{int(self.timestamps[k])}.png")
            cv2.imwrite(str(folder / names[-1]), self.image(int(k)))
        return folder, names

    def close(self) -> None:
        if self._cursor is not None:
            self._cursor[1].close()  # a generator's close runs its finally: the container is closed
            self._cursor = None

    def __getstate__(self) -> dict[str, Any]:  # an open container does not pickle: the copy starts again
        state = dict(self.__dict__)
        state["_cursor"] = None
        return state


def load_grey_image(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an 8-bit grey image (colour is converted to grey); check its size."""
    buf = np.fromfile(path, dtype=np.uint8) if path.is_file() else None
    if buf is None:
        raise ImageError(path, "image file not found")
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise ImageError(path, "image does not decode (corrupt or truncated file?)")
    if img.dtype != np.uint8:
        raise ImageError(path, f"image has {img.dtype} pixels, expected 8-bit")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise ImageError(path, f"image is {img.shape[1]}x{img.shape[0]}, the calibration says {size[0]}x{size[1]}")
    return img


GRAVITY = 9.81  # m/s^2: the magnitude of gravity, everywhere in the product


@dataclass(frozen=True)
class ImuData:
    """An IMU's samples: ``gyro`` (rad/s) and ``accel`` (specific force, m/s^2), body
    frame. At rest the accelerometer reads about ``GRAVITY`` along the body's "up"."""

    timestamps_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def __post_init__(self) -> None:
        n = self.timestamps_ns.size
        if self.gyro.shape != (n, 3) or self.accel.shape != (n, 3):
            raise InputError(f"imu: {n} timestamps but gyro {self.gyro.shape} and accel {self.accel.shape}")
        for name, arr in (("gyro", self.gyro), ("accel", self.accel)):
            bad = ~np.isfinite(arr)
            if bad.any():
                raise InputError(f"imu {name} sample {int(np.argwhere(bad)[0, 0])} is not finite")
        if n > 1 and np.any(np.diff(self.timestamps_ns) <= 0):
            k = int(np.flatnonzero(np.diff(self.timestamps_ns) <= 0)[0]) + 1
            raise InputError(f"imu timestamps not increasing at sample {k}")


# --------------------------------------------------------------------------- the interface
@dataclass
class SequenceOptions:
    """What a user may add to a folder as downloaded (``--calib``, ``--gt``, a bag's topics)."""

    calib: str | None = None  # a Kalibr camchain or a EuRoC sensor.yaml over the format's own calibration
    groundtruth: str | None = None  # a ground-truth file where the format's own place has none
    image_topic: str | None = None  # a bag's camera topic, where it holds several
    imu_topic: str | None = None  # a bag's IMU topic, where it holds several
    gt_topic: str | None = None  # a bag's ground-truth topic, where it holds several
    rate_hz: float | None = None  # frames per second of a folder of images or a video, from 0 s (--rate)

    def __post_init__(self) -> None:
        if self.rate_hz is not None and not (0 < self.rate_hz < 1e4):
            raise InputError(f"sequence.rate_hz: frames per second in (0, 10000), got {self.rate_hz:g}")


FORMATS: dict[str, type[Sequence]] = {}


class Sequence(ABC):
    """A recorded sequence, whatever its layout on disk. Subclasses register themselves."""

    format: ClassVar[str] = ""  # short name: "euroc"
    label: ClassVar[str] = ""  # for messages: "EuRoC ASL"
    expects: ClassVar[str] = ""  # what a folder of this format holds, for the 'not recognised' error
    # formats are tried by priority, lowest first: a bag file inside a EuRoC folder is a bag (-1),
    # and a folder is a plain folder of images (1) only when no layout claims it
    priority: ClassVar[int] = 0

    root: Path

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.__dict__.get("format"):
            FORMATS[cls.format] = cls

    @classmethod
    @abstractmethod
    def detect(cls, path: Path) -> bool:
        """Whether ``path`` (an existing file or folder) is, or is inside, a sequence of this format."""

    @classmethod
    def locate(cls, path: Path) -> Path:
        """The sequence's own folder for a ``path`` this format detects (the same
        sequence reached by two paths locates to one folder)."""
        return path.resolve()

    @classmethod
    @abstractmethod
    def open(cls, path: Path, options: SequenceOptions) -> Sequence:
        """Open and validate; a :class:`~datasets.errors.DatasetError` names the bad file and row."""

    @property
    @abstractmethod
    def camera(self) -> CameraStream | None: ...

    @property
    @abstractmethod
    def imu(self) -> ImuData | None: ...

    @abstractmethod
    def groundtruth_cam0(self) -> Trajectory | None:
        """The camera's poses ``wTc`` in the ground truth's world frame (None: no ground
        truth with orientation)."""

    def groundtruth_body(self) -> Trajectory | None:
        """The body's (IMU's) poses ``wTb = wTc cTb``; a format that records the body's
        ground truth returns it as recorded."""
        gt = self.groundtruth_cam0()
        return None if gt is None else gt.transformed(xTy=np.linalg.inv(self.bTc), child="body")

    @property
    def name(self) -> str:
        return self.root.name

    @property
    def bTc(self) -> np.ndarray:
        """body (IMU) <- camera; the identity without a camera (a format may know better)."""
        return self.camera.sensor.bTc if self.camera is not None else np.eye(4)

    @property
    def bTc_from(self) -> str:
        """Where :attr:`bTc` comes from, for reports."""
        return f"the camera calibration of {self.root}" if self.camera is not None else "identity (no camera)"

    def why_no_imu(self) -> str:
        """Why :attr:`imu` is None, in a few words (for the scale step's one line)."""
        return "no IMU"

    def missing_sensors(self) -> list[str]:
        return [name for name, s in (("camera", self.camera), ("imu", self.imu)) if s is None] + (
            ["ground truth"] if self.groundtruth_cam0() is None else []
        )

    def describe(self) -> dict[str, Any]:
        """Sensors, counts, time spans, rates, gaps: what ``dataset info`` prints."""
        info: dict[str, Any] = {"name": self.name, "format": self.format, "path": str(self.root)}
        if self.camera is not None:
            c, m = self.camera, self.camera.sensor.model
            info["cam0"] = {
                "frames": c.frames, "frames_on_disk": c.frames_on_disk, "missing_images": c.missing,
                **stream_timing(c.timestamps), "nominal_rate_hz": c.sensor.rate_hz,
                "resolution": [m.width, m.height], "intrinsics": [m.fx, m.fy, m.cx, m.cy],
                "distortion": list(m.distortion), "skipped_lines": vars(c.stats),
            }  # fmt: skip
        if self.imu is not None:
            info["imu0"] = {"samples": int(self.imu.timestamps_ns.size), **stream_timing(self.imu.timestamps_ns)}
        gt = self.groundtruth_cam0()
        if gt is not None:
            info["groundtruth"] = {"kind": "groundtruth", "samples": len(gt), "has_orientation": True,
                                   **self.groundtruth_timing(gt.timestamps_ns, gt.positions)}  # fmt: skip
        else:
            info["groundtruth"] = {"kind": None, "samples": 0, "columns": 0}
        info["sensors"] = [k for k in ("cam0", "imu0") if k in info] + (["groundtruth"] if gt is not None else [])
        info["missing"] = self.missing_sensors()
        return info

    def groundtruth_timing(self, timestamps: np.ndarray, positions: np.ndarray) -> dict[str, Any]:
        """Timing and path length of a ground-truth stream, and how it lines up with the camera."""
        out: dict[str, Any] = {**stream_timing(timestamps), "path_length_m": round(path_length(positions), 3)}
        if self.camera is not None and self.camera.frames and timestamps.size:
            t0 = self.camera.timestamps[0]
            out["starts_after_first_frame_s"] = round(max(0.0, float(timestamps[0] - t0) * 1e-9), 6)
            out["frames_before_groundtruth"] = int(np.sum(self.camera.timestamps < timestamps[0]))
        return out


class CameraSequence(Sequence):
    """A sequence of a camera and, optionally, the camera's own ground truth; no IMU (TUM
    RGB-D, KITTI odometry, a folder of images). ``bTc`` is the identity: the ground truth is
    the camera's."""

    def __init__(self, root: Path, camera: CameraStream, groundtruth: Trajectory | None) -> None:
        self.root, self._camera, self._gt = root, camera, groundtruth

    @property
    def camera(self) -> CameraStream | None:
        return self._camera

    @property
    def imu(self) -> ImuData | None:
        return None

    def groundtruth_cam0(self) -> Trajectory | None:
        return self._gt

    @property
    def bTc_from(self) -> str:
        return f"identity: the ground truth of a {self.label} sequence is the camera's"


GAP_FACTOR = 1.5  # a gap in a stream: an interval beyond this many times the median one


def gap_threshold_ns(timestamps: np.ndarray, gap_factor: float = GAP_FACTOR) -> float:
    """The interval (ns) beyond which two consecutive ``timestamps`` have a gap between them:
    ``gap_factor`` times the median interval; infinite for fewer than two."""
    return gap_factor * float(np.median(np.diff(timestamps))) if timestamps.size > 1 else float("inf")


def stream_timing(timestamps: np.ndarray, gap_factor: float = GAP_FACTOR) -> dict[str, Any]:
    """Start, end, duration, measured rate and gaps (:func:`gap_threshold_ns`)."""
    n = int(timestamps.size)
    out: dict[str, Any] = {"start_ns": int(timestamps[0]) if n else None, "end_ns": int(timestamps[-1]) if n else None}
    if n < 2:
        out.update(duration_s=0.0, rate_hz=None, gaps=0, max_gap_s=None)
        return out
    d = np.diff(timestamps)
    median = float(np.median(d))
    gaps = np.flatnonzero(d > gap_threshold_ns(timestamps, gap_factor))
    out.update(
        duration_s=round(float(timestamps[-1] - timestamps[0]) * 1e-9, 6),
        rate_hz=round(1e9 / median, 3),
        gaps=int(gaps.size),
        max_gap_s=round(float(d.max()) * 1e-9, 6),
    )
    if gaps.size:
        out["first_gap_at_ns"] = int(timestamps[gaps[0]])
    return out


# --------------------------------------------------------------------------- the factory
@functools.cache
def _import_formats() -> None:
    """Import every module of ``datasets.formats``: each defines (and so registers) a format."""
    package = importlib.import_module("mono_slam.datasets.formats")
    for module in pkgutil.iter_modules(package.__path__):
        importlib.import_module(f"{package.__name__}.{module.name}")


def formats() -> dict[str, type[Sequence]]:
    """The registered formats in the order they are tried (by ``priority``)."""
    _import_formats()
    return dict(sorted(FORMATS.items(), key=lambda item: item[1].priority))


def locate_sequence(path: str | Path) -> Path | None:
    """The resolved folder of the sequence at ``path``, or None if no format detects one."""
    path = Path(path)
    if not path.exists():
        return None
    for cls in formats().values():
        if cls.detect(path):
            return cls.locate(path)
    return None


def open_sequence(path: str | Path, options: SequenceOptions | None = None) -> Sequence:
    """Open ``path`` with the first format that recognises it."""
    path = Path(path)
    if not path.exists():
        raise MissingPathError(path, "no such file or folder")
    known = formats()
    for cls in known.values():
        if cls.detect(path):
            return cls.open(path, options or SequenceOptions())
    what = "is a file, not a sequence folder" if path.is_file() else "not a sequence folder"
    hints = "; ".join(f"{cls.label}: {cls.expects}" for cls in FORMATS.values())  # in the order they were defined
    raise MissingPathError(path, f"{what} of any known format ({hints})")
