"""Pose sources: whatever turns a sequence into up-to-scale camera poses ``sTc``.

One interface (:class:`PoseSource`), one result type (:class:`PoseSourceResult`), one
registry (:data:`SOURCES`) that the configuration's choices, the pipeline and the
command line all read:

=========  ============================================  ==========================
name       what                                          where
=========  ============================================  ==========================
mono       the inverse-depth EKF MonoSLAM (the paper's)  mono_slam.frontend.slam
colmap     pycolmap's incremental SfM                    mono_slam.frontend.colmap
file       a trajectory file (TUM or EuRoC CSV)          this file
=========  ============================================  ==========================

A new pose source is one file with a :class:`PoseSource` subclass and one entry here
(``"name": "module:Class"``, imported only when that source is used, so that an optional
dependency costs nothing to the others). The outputs of every source are written by
:func:`write_outputs`: ``trajectory.tum`` and ``trajectory.csv`` (the poses, SLAM frame,
up to scale), ``frames.csv`` (one row per frame, with its ``tracked`` flag), and
``map.csv`` when the source has a map.
"""

from __future__ import annotations

import importlib
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from collections.abc import Sequence as Sequence_
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mono_slam.datasets.atomic import atomic_write_text
from mono_slam.datasets.errors import DatasetError, InputError
from mono_slam.datasets.poses import FrameObserver, FrameTable, PoseSourceResult, segment_starts
from mono_slam.datasets.ranges import bounded
from mono_slam.datasets.sequence import GAP_FACTOR, Sequence, SequenceOptions, open_sequence
from mono_slam.datasets.trajio import read_poses, write_euroc_csv, write_tum
from mono_slam.frontend.backend import BackendConfig
from mono_slam.frontend.tracker import TrackerConfig

SOURCES: dict[str, str] = {
    "mono": "mono_slam.frontend.slam:MonoSlam",
    "colmap": "mono_slam.frontend.colmap:Colmap",
    "file": "mono_slam.frontend.sources:TrajectoryFile",
}

Progress = Callable[[int, int, str], Any]  # (frames done, frames in all, a short status)


@dataclass
class ColmapConfig:
    max_features: int = 2048  # SIFT features per image
    overlap: int = 10  # sequential matching: each image with the next N
    vocab_tree: str | None = None  # a COLMAP vocabulary-tree file enables loop detection
    threads: int = 2


@dataclass
class FrontendConfig:
    source: str = "mono"  # a key of SOURCES
    start_s: float | None = bounded(None, 0.0)  # seconds after the first frame
    end_s: float | None = bounded(None, 0.0)
    every: int = 1  # every N-th frame
    lost_frames: int = 5  # mono: untracked frames in a row (features in view) before the map is re-initialised
    # mono: the map's scale is lost (a new segment) after this many tracked frames on fewer than
    # anchor_min_known inliers of known depth (mono_slam.frontend.slam.ScaleAnchor); 0: never
    anchor_lost_frames: int = bounded(10, 0.0)
    anchor_min_known: int = 3
    # mono: the map is mirrored (its inverse depths below zero, its motion run backwards) when at
    # least this many inliers are known behind the camera and more than are known in front, for
    # lost_frames tracked frames in a row; it is then lost and re-initialised, and those frames
    # are left out of the trajectory (0: never)
    mirror_min_behind: int = bounded(3, 0.0)
    poses: str | None = None  # file: the trajectory file
    # mono: frames read and decoded this many ahead on a thread of their own (0: in line, one by one)
    prefetch: int = bounded(4, 0.0)
    # mono: a gap of frames (a spacing beyond gap_factor times the median, the rule of
    # `dataset info`'s gaps) is bridged by the gyroscope's rotation when the sequence has an IMU
    # (mono_slam.frontend.gyro)
    gyro_gaps: bool = True
    # mono: between frames without a gap, the gyroscope's mean rate measures the EKF's angular
    # velocity (once its bias is known): on a fast turn the EKF otherwise takes rotation for
    # translation, its new features' parallax contradicts it and their depths never converge
    # (docs/frontend.md, "Fast turns: the gyroscope's rate at every frame")
    gyro_frames: bool = True
    gap_factor: float = bounded(GAP_FACTOR, 1.0, low_open=True)
    # mono: the scale across a gap of frames is not to be trusted when the median of the
    # low-innovation inliers of the gap_check_frames frames after it is below gap_min_inliers
    # and the map goes on (mono_slam.frontend.health.GapWatch); 0 frames: never
    gap_check_frames: int = bounded(6, 0.0)
    gap_min_inliers: float = bounded(8.0, 0.0)
    # mono: a frame among those after a gap held by fewer inliers and rescued matches than this
    # is left out of the trajectory (frames.csv: untracked; the EKF goes on): its pose is the
    # EKF's guess across the gap (docs/frontend.md, "A keyframe on few observations"); 0: never
    gap_min_observations: int = bounded(10, 0)
    # and (with a back end) the frames from such a gap on are a new segment, which joins the map
    # before where its places are recognised (its scale then verified) or keeps a scale of its own
    gap_new_segment: bool = True
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)  # mono: a keyframe bundle adjustment behind it
    colmap: ColmapConfig = field(default_factory=ColmapConfig)

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise InputError(f"'frontend.source': expected one of {list(SOURCES)}, got {self.source!r}")
        if self.start_s is not None and self.end_s is not None and self.end_s <= self.start_s:
            raise InputError(f"'frontend.end_s' ({self.end_s:g} s) must come after 'frontend.start_s' "
                             f"({self.start_s:g} s)")  # fmt: skip


class PoseSource(ABC):
    """Turns an opened sequence into a :class:`PoseSourceResult`; a source that works frame by
    frame tells its ``observers`` what each frame saw (:class:`FrameEvent`)."""

    name: ClassVar[str] = ""
    needs_images: ClassVar[bool] = True  # a camera stream with images on disk

    def __init__(self, cfg: FrontendConfig, work_dir: Path | None = None,
                 observers: Sequence_[FrameObserver] = ()) -> None:  # fmt: skip
        self.cfg = cfg
        self.work_dir = work_dir  # where the source may keep files of its own (COLMAP's database)
        self.observers = list(observers)

    def frames(self, seq: Sequence, on_disk: bool = False) -> np.ndarray:
        """The camera frames the configuration selects."""
        if seq.camera is None:
            raise DatasetError(seq.root, f"no camera in this sequence: the {self.name} front end needs one")
        idx = seq.camera.select(self.cfg.start_s, self.cfg.end_s, self.cfg.every, on_disk=on_disk)
        if idx.size == 0:
            cam = seq.camera
            span = (cam.timestamps[-1] - cam.timestamps[0]) * 1e-9 if cam.frames else 0.0
            raise DatasetError(cam.folder, f"no frames to track: the selection (start {self.cfg.start_s}, end "
                               f"{self.cfg.end_s}, every {self.cfg.every}) is empty; the camera has "
                               f"{cam.frames} frames over {span:.1f} s")  # fmt: skip
        return idx

    @abstractmethod
    def run(self, seq: Sequence, progress: Progress | None = None) -> PoseSourceResult: ...


def source_class(name: str) -> type[PoseSource]:
    try:
        module, cls = SOURCES[name].split(":")
    except KeyError:
        raise InputError(f"unknown pose source {name!r}; choose from {', '.join(SOURCES)}") from None
    found: type[PoseSource] = getattr(importlib.import_module(module), cls)
    return found


def make_source(cfg: FrontendConfig, work_dir: Path | None = None, **options: Any) -> PoseSource:
    """The configured pose source; ``options`` go to its constructor (``video=`` for mono)."""
    return source_class(cfg.source)(cfg, work_dir, **options)


def run_source(
    seq: Sequence | str | Path, out: str | Path, cfg: FrontendConfig, progress: Progress | None = None,
    sequence: SequenceOptions | None = None, **options: Any,
) -> PoseSourceResult:  # fmt: skip
    """Run the configured pose source on ``seq`` (an opened sequence, or a folder to open
    with ``sequence``'s options), its work files in ``out``, and write its outputs there."""
    out = Path(out)
    opened = seq if isinstance(seq, Sequence) else open_sequence(seq, sequence)
    result = make_source(cfg, out, **options).run(opened, progress)
    write_outputs(out, result)
    return result


# what write_outputs may write into its folder
OUTPUT_FILES = ("trajectory.tum", "trajectory.csv", "frames.csv", "map.csv")


def write_outputs(out: Path, result: PoseSourceResult) -> list[Path]:
    """trajectory.tum / .csv, frames.csv, map.csv (atomically); the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    if len(result.trajectory):
        write_tum(out / "trajectory.tum", result.trajectory)
        write_euroc_csv(out / "trajectory.csv", result.trajectory, result.segments)
        written += [out / "trajectory.tum", out / "trajectory.csv"]
    frames = result.frames.with_column("segment", result.segment_of(np.array([r[0] for r in result.frames.rows])))
    atomic_write_text(out / "frames.csv", frames.csv("interrupted" if result.interrupted else ""))
    written.append(out / "frames.csv")
    if result.map_points is not None:
        pts = result.map_points
        atomic_write_text(out / "map.csv", "# x,y,z (SLAM frame)\n" + "".join(
            f"{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}\n" for p in pts))  # fmt: skip
        written.append(out / "map.csv")
    return written


# ----------------------------------------------------------------------------- the file source
class TrajectoryFile(PoseSource):
    """Poses that some other system made: a TUM file or EuRoC CSV (``frontend.poses``)."""

    name = "file"
    needs_images = False

    def run(self, seq: Sequence, progress: Progress | None = None) -> PoseSourceResult:
        if not self.cfg.poses:
            raise InputError("frontend.source 'file' needs frontend.poses (a TUM file or EuRoC CSV)")
        t0 = time.perf_counter()
        traj, seg = read_poses(self.cfg.poses)
        starts = [int(traj.timestamps_ns[i]) for i in segment_starts(seg)]
        table = FrameTable(("t_ns", "tracked"), [(int(t), True) for t in traj.timestamps_ns])
        return PoseSourceResult(self.name, traj, table, runtime_s=time.perf_counter() - t0, map_starts=starts)
