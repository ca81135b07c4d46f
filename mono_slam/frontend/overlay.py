"""Pictures of what the front end tracked: per-frame overlays, as PNG files or one video.

Colours (BGR): green, a low-innovation inlier of 1-point RANSAC; yellow, a rescued
high-innovation inlier; red, a match rejected by both; grey, the 95 % search ellipse of a
feature that was not found; blue crosses, corners that entered the map this frame.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from mono_slam.datasets.atomic import atomic_write_bytes, follow_umask
from mono_slam.frontend.matching import CHI2_2_95
from mono_slam.frontend.tracker import FrameView

GREEN, YELLOW, RED, GREY, BLUE = (60, 200, 60), (0, 220, 255), (40, 40, 230), (150, 150, 150), (255, 140, 0)


def draw(image: np.ndarray, view: FrameView, text: str = "") -> np.ndarray:
    """The frame in colour with every visible feature's ellipse, match and verdict."""
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    for k, fid in enumerate(view.ids):
        uv, S = view.uv[k], view.S[k]
        w, V = np.linalg.eigh(S)
        axes = tuple(round(a) for a in np.sqrt(CHI2_2_95 * np.maximum(w, 0.0)))
        angle = float(np.degrees(np.arctan2(V[1, 1], V[0, 1])))
        colour = GREY
        if fid in view.matches:
            colour = GREEN if fid in view.inliers else YELLOW if fid in view.rescued else RED
            m = view.matches[fid]
            cv2.circle(out, (round(m[0]), round(m[1])), 3, colour, -1, cv2.LINE_AA)
        cv2.ellipse(out, (round(uv[0]), round(uv[1])), axes[::-1], angle, 0, 360, colour, 1, cv2.LINE_AA)
    for c in view.new:
        cv2.drawMarker(out, (int(c[0]), int(c[1])), BLUE, cv2.MARKER_CROSS, 9, 1)
    if text:
        cv2.putText(out, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


class ImageSequenceWriter:
    """One PNG per frame, ``<t_ns>.png``, each written atomically."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def write(self, t_ns: int, frame: np.ndarray) -> None:
        ok, buf = cv2.imencode(".png", frame)
        if ok:
            atomic_write_bytes(self.folder / f"{t_ns}.png", buf.tobytes())

    def close(self, complete: bool = True) -> None:
        pass


class VideoWriter:
    """An MP4 (mp4v) written to a temporary file and renamed when closed."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=".mp4", dir=self.path.parent)
        os.close(fd)
        self.tmp = Path(tmp)
        fourcc = cv2.VideoWriter_fourcc(*"mp4v")  # type: ignore[attr-defined]
        self.writer = cv2.VideoWriter(str(self.tmp), fourcc, fps, size)
        if not self.writer.isOpened():
            self.tmp.unlink(missing_ok=True)
            raise OSError(f"{self.path}: OpenCV cannot write MP4 video here (use --overlay-dir for PNG frames)")

    def write(self, t_ns: int, frame: np.ndarray) -> None:
        self.writer.write(frame)

    def close(self, complete: bool = True) -> None:
        self.writer.release()
        follow_umask(self.tmp)  # mkstemp makes it private; a video is for sharing
        os.replace(self.tmp, self.path)
