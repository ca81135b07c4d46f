"""What a pose source hands on: its result (trajectory, per-frame table, its check of its
own scale) and, frame by frame, what it saw (for observers such as a viewer's recording).

These types sit in the bottom layer so that the evaluation reads a pose source's result and
the recording observes its frames without importing the front end (docs/architecture.md);
the sources themselves are :mod:`mono_slam.frontend.sources`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from mono_slam.datasets.camera import Pinhole
from mono_slam.datasets.errors import InputError
from mono_slam.datasets.trajectory import Trajectory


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


def segment_starts(segments: np.ndarray | None) -> np.ndarray:
    """The index of each pose that begins a segment (a map) after the first, from one segment
    id per pose (non-decreasing); none for None (one map). The inverse of
    :meth:`PoseSourceResult.segment_of`."""
    if segments is None:
        return np.zeros(0, np.int64)
    return np.flatnonzero(np.diff(np.asarray(segments)) != 0) + 1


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
    def scale_segments(self) -> np.ndarray | None:
        """What the scale step takes as segments: :attr:`segments` when the source made more
        than one map, else None (one map, one scale)."""
        return self.segments if self.map_starts else None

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
            rejoined = sum(t not in self.map_starts for t in self.scale_lost)  # the maps after them joined
            then = ("each starts a new segment with a scale of its own" if not rejoined else
                    f"{len(self.scale_lost) - rejoined} start a new segment with a scale of its own, {rejoined} "
                    "joined the map before by its places (one segment)")  # fmt: skip
            out.append(f"the map lost its scale {len(self.scale_lost)} time(s) (at {at} s: tracked on features of "
                       f"unknown depth only); {then}")  # fmt: skip
        if self.health is not None and self.health["trusted"] is False:
            out.append(f"the front end's scale is not to be trusted: {self.health['why']}")
        return out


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
    camera: Pinhole
    image: np.ndarray | None = None  # the frame as the source decoded it (the recording encodes it, not the file again)


class FrameObserver(Protocol):
    def on_frame(self, event: FrameEvent) -> None: ...
