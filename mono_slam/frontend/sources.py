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
from typing import Any, ClassVar, Protocol

import numpy as np

from datasets.atomic import atomic_write_text
from datasets.camera import PinholeRadtan
from datasets.errors import DatasetError, InputError
from datasets.ranges import bounded
from datasets.sequence import Sequence, SequenceOptions, open_sequence
from datasets.trajectory import Trajectory
from datasets.trajio import read_poses, write_euroc_csv, write_tum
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
    lost_frames: int = 5  # mono: frames without inliers before the map is re-initialised
    # mono: the map's scale is lost (a new segment) after this many tracked frames on fewer than
    # anchor_min_known inliers of known depth (mono_slam.frontend.slam.ScaleAnchor); 0: never
    anchor_lost_frames: int = bounded(10, 0.0)
    anchor_min_known: int = 3
    poses: str | None = None  # file: the trajectory file
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)  # mono: a keyframe bundle adjustment behind it
    colmap: ColmapConfig = field(default_factory=ColmapConfig)

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise InputError(f"'frontend.source': expected one of {list(SOURCES)}, got {self.source!r}")
        if self.start_s is not None and self.end_s is not None and self.end_s <= self.start_s:
            raise InputError(f"'frontend.end_s' ({self.end_s:g} s) must come after 'frontend.start_s' "
                             f"({self.start_s:g} s)")  # fmt: skip


# ----------------------------------------------------------------------------- the result
@dataclass
class FrameTable:
    """One row per frame the source looked at; ``t_ns`` and ``tracked`` always, then the
    source's own columns (inliers, milliseconds per step, ...)."""

    columns: tuple[str, ...]
    rows: list[tuple[Any, ...]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.columns[:2] != ("t_ns", "tracked"):
            raise InputError(f"a frame table starts with t_ns, tracked; got {self.columns[:2]}")

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def tracked(self) -> np.ndarray:
        return np.array([bool(r[1]) for r in self.rows], bool)

    def with_column(self, name: str, values: np.ndarray) -> FrameTable:
        """A copy with one more column (one value per row)."""
        return FrameTable((*self.columns, name), [(*r, v) for r, v in zip(self.rows, values.tolist(), strict=True)])

    def csv(self, note: str = "") -> str:
        def cell(x: Any) -> str:
            return f"{x:.3f}" if isinstance(x, float) else str(int(x) if isinstance(x, bool) else x)

        lines = ["# " + ",".join(self.columns) + (f" ({note})" if note else "")]
        lines += [",".join(cell(x) for x in r) for r in self.rows]
        return "\n".join(lines) + "\n"


@dataclass
class PoseSourceResult:
    """What every pose source returns."""

    source: str
    trajectory: Trajectory  # sTc at the tracked frames: SLAM frame, up to scale
    frames: FrameTable
    # timestamps (ns) of the re-initialisations (mono: the frame at which it gave up its map;
    # colmap: the first image of each further model, which is not in the trajectory)
    reinitialised: list[int] = field(default_factory=list)
    runtime_s: float = 0.0
    skipped: list[str] = field(default_factory=list)  # "<file>: <why>" of frames that could not be read
    interrupted: bool = False  # stopped by Ctrl-C: what is here is what was done
    map_points: np.ndarray | None = None  # (N, 3) SLAM frame, when the source keeps a map
    ms_per_frame: dict[str, float] = field(default_factory=dict)  # where the time goes, if measured
    log: list[str] = field(default_factory=list)  # what the source wants in the run's log (COLMAP's own lines)
    # times (ns) from which the trajectory's poses belong to a new map, with a scale of its
    # own (a re-initialised front end); a segment continues the SLAM frame of the one before
    map_starts: list[int] = field(default_factory=list)
    # the source's own check of its scale (mono_slam.frontend.health: trusted, why, ...); None
    # where the source has none
    health: dict[str, Any] | None = None
    # times (ns) from which the map had lost its scale (mono: ScaleAnchor); each also starts a segment
    scale_lost: list[int] = field(default_factory=list)

    def segment_of(self, timestamps_ns: np.ndarray) -> np.ndarray:
        """The segment (map) id of each time: how many maps began at or before it."""
        return np.searchsorted(np.asarray(self.map_starts, np.int64), np.asarray(timestamps_ns, np.int64),
                               side="right").astype(np.int64)  # fmt: skip

    @property
    def segments(self) -> np.ndarray:
        """The segment id of each pose of the trajectory."""
        return self.segment_of(self.trajectory.timestamps_ns)

    @property
    def tracked_fraction(self) -> float:
        """Tracked (or registered) frames over the frames asked for: a frame skipped (missing,
        corrupt, of another size) is not tracked."""
        asked = len(self.frames) + len(self.skipped)
        return float(self.frames.tracked.sum()) / asked if asked else 0.0

    @property
    def frames_per_s(self) -> float | None:
        return len(self.frames) / self.runtime_s if self.runtime_s > 0 and len(self.frames) else None

    def summary(self) -> dict[str, Any]:
        """The figures a report shows of a pose source (JSON-ready)."""
        return {"source": self.source, "frames": len(self.frames), "tracked_fraction": self.tracked_fraction,
                "reinitialised": len(self.reinitialised), "skipped": len(self.skipped),
                "runtime_s": self.runtime_s, "frames_per_s": self.frames_per_s, "ms_per_frame": self.ms_per_frame,
                "interrupted": self.interrupted, "skipped_frames": self.skipped[:50],
                "health": self.health, "scale_lost_s": self._seconds(self.scale_lost)}  # fmt: skip

    def _seconds(self, times_ns: list[int]) -> list[float]:
        t0 = int(self.trajectory.timestamps_ns[0]) if len(self.trajectory) else 0
        return [(t - t0) * 1e-9 for t in times_ns]

    def warnings(self) -> list[str]:
        """What the source says of its own scale, a line each: the times its map lost it, and
        its check's verdict when that is not to be trusted."""
        out = []
        if self.scale_lost:
            at = ", ".join(f"{t:.1f}" for t in self._seconds(self.scale_lost)[:5])
            out.append(f"the map lost its scale {len(self.scale_lost)} time(s) (at {at} s: tracked on features of "
                       "unknown depth only); each starts a new segment with a scale of its own")  # fmt: skip
        if self.health is not None and self.health["trusted"] is False:
            out.append(f"the front end's scale is not to be trusted: {self.health['why']}")
        return out


# ----------------------------------------------------------------------------- the interface
@dataclass
class FrameEvent:
    """What a frame-by-frame source saw at one frame, for observers (a viewer's recording)."""

    t_ns: int
    image_path: Path
    tracked: bool
    position: np.ndarray  # camera centre, SLAM frame
    quaternion_xyzw: np.ndarray  # camera orientation, SLAM frame
    view: Any  # mono_slam.frontend.tracker.FrameView: predictions, matches, verdicts
    map_points: np.ndarray  # (N, 3) SLAM frame
    camera: PinholeRadtan


class FrameObserver(Protocol):
    def on_frame(self, event: FrameEvent) -> None: ...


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
        starts = [int(traj.timestamps_ns[i]) for i in np.flatnonzero(np.diff(seg)) + 1] if seg is not None else []
        table = FrameTable(("t_ns", "tracked"), [(int(t), True) for t in traj.timestamps_ns])
        return PoseSourceResult(self.name, traj, table, runtime_s=time.perf_counter() - t0, map_starts=starts)
