"""A video file (``.mp4``, ``.avi``, ``.mkv``, ``.mov``, ...) with ``--calib`` (a Kalibr
camchain or a EuRoC sensor.yaml), decoded with OpenCV's FFmpeg.

The frames' times are the container's presentation times (OpenCV's ``CAP_PROP_POS_MSEC``
of each frame; the first frame is usually at 0 s), or ``--rate`` frames per second from 0
where the user says so. A ground truth (``--gt``, a trajectory file of the camera) must be
on that clock: ``evaluate --offset`` moves one that is not. Frames are decoded in order as
the front end asks for them, never the video whole.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from mono_slam.datasets.camera import frame_rate_hz, read_calibration
from mono_slam.datasets.errors import DatasetError, ImageError, MissingPathError
from mono_slam.datasets.formats.images import camera_groundtruth
from mono_slam.datasets.sequence import CameraSequence, SequenceOptions, StreamedCameraStream

VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm", ".mpg", ".mpeg")


def _grey(frame: np.ndarray) -> np.ndarray:
    if frame.ndim == 3:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2GRAY if frame.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return frame


def open_capture(path: Path) -> cv2.VideoCapture:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise DatasetError(path, "does not open as a video (not a video, or a codec OpenCV's FFmpeg lacks)")
    return cap


def presentation_times(path: Path) -> np.ndarray:
    """Each frame's presentation time, int64 ns, from one pass over the container (frames
    grabbed, not converted)."""
    cap = open_capture(path)
    times = []
    try:
        while cap.grab():
            times.append(round(cap.get(cv2.CAP_PROP_POS_MSEC) * 1e6))
    finally:
        cap.release()
    if not times:
        raise DatasetError(path, "holds no frame that decodes")
    t = np.asarray(times, np.int64)
    if t.size > 1 and np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise DatasetError(path, f"frame {k}'s presentation time does not increase ({t[k - 1]} then {t[k]} ns): "
                           "give the frame rate with --rate")  # fmt: skip
    return t


@dataclasses.dataclass
class VideoCameraStream(StreamedCameraStream):
    def frames_from_start(self) -> Iterator[np.ndarray | ImageError]:
        cap = open_capture(self.folder)
        try:
            while True:
                ok, frame = cap.read()
                if not ok:
                    return
                yield _grey(frame) if frame.dtype == np.uint8 else ImageError(self.folder, f"{frame.dtype} pixels")
        finally:
            cap.release()


class VideoFile(CameraSequence):
    format = "video"
    label = "video file"
    expects = "a video file (mp4, avi, mkv, ...) with --calib"

    @classmethod
    def detect(cls, path: Path) -> bool:
        return path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES

    @classmethod
    def open(cls, path: Path, options: SequenceOptions) -> VideoFile:
        root = path.resolve()
        if not options.calib:
            raise MissingPathError(root, "a video needs a calibration: give --calib camchain.yaml (Kalibr) or a EuRoC "
                                   "sensor.yaml")  # fmt: skip
        stamps = presentation_times(root)
        if options.rate_hz is not None:
            stamps = np.round(np.arange(stamps.size) * 1e9 / options.rate_hz).astype(np.int64)
        sensor = read_calibration(options.calib, options.rate_hz or frame_rate_hz(stamps, 1.0))
        stamps = sensor.on_imu_clock(stamps)
        names = [f"{k:06d}" for k in range(stamps.size)]
        camera = VideoCameraStream(root, root, sensor, stamps, names, np.ones(stamps.size, bool))
        return cls(root, camera, camera_groundtruth(options))

    @property
    def name(self) -> str:
        return self.root.stem
