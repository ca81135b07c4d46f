"""Run the front end over a EuRoC sequence and write its outputs (the I/O around :mod:`tracker`).

Outputs in ``out``: ``trajectory.tum`` and ``trajectory.csv`` (EuRoC CSV) of cam0 poses in
the SLAM frame (up to scale) at the tracked frames (``FrameStats.tracked``: enough inliers;
a pose from a frame without them is a guess that would mislead the scale filters),
``frames.csv`` (per-frame statistics of every frame, with its ``tracked`` flag), ``map.csv``
(the Euclidean points). Every file is written atomically; if the run is interrupted, what was
tracked so far is written and ``frames.csv`` says ``interrupted``. Frames whose image is
missing or does not decode are skipped and counted. Tracking failure (no inliers among
visible features for ``lost_frames`` frames) re-initialises the map at the current pose.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from datasets.atomic import atomic_write_text
from datasets.errors import ImageError
from datasets.euroc import open_sequence
from datasets.trajectory import Trajectory
from datasets.trajio import write_euroc_csv, write_tum
from mono_slam.overlay import ImageSequenceWriter, VideoWriter, draw
from mono_slam.state import MonoSlamState
from mono_slam.tracker import STEPS, FrameStats, Tracker, TrackerConfig


@dataclass
class SlamResult:
    trajectory: Trajectory
    stats: list[FrameStats]
    skipped: list[str] = field(default_factory=list)  # "<file>: <why>"
    reinitialised: list[int] = field(default_factory=list)  # frame timestamps
    interrupted: bool = False
    runtime_s: float = 0.0
    read_s: float = 0.0  # time spent reading and decoding images

    def time_breakdown(self) -> dict[str, float]:
        """Mean milliseconds per frame of each tracker step, plus image reading."""
        if not self.stats:
            return {}
        out = {k: 1e3 * float(np.mean([s.times.get(k, 0.0) for s in self.stats])) for k in STEPS}
        out["read"] = 1e3 * self.read_s / len(self.stats)
        return out

    @property
    def tracked_fraction(self) -> float:
        """Frames with enough inliers (``FrameStats.tracked``); the first frame of a map, which
        defines the SLAM frame's origin, counts as tracked."""
        return sum(s.tracked for s in self.stats) / len(self.stats) if self.stats else 0.0


def run_slam(
    path: str | Path, out: str | Path, start_s: float | None = None, end_s: float | None = None, every: int = 1,
    cfg: TrackerConfig | None = None, lost_frames: int = 5,
    progress: Callable[[int, int, FrameStats], None] | None = None,
    video: Path | None = None, overlay_dir: Path | None = None,
) -> SlamResult:  # fmt: skip
    """Track ``path``'s cam0 frames (``start_s``..``end_s`` after the first, every N-th);
    ``video`` (MP4) and ``overlay_dir`` (PNG per frame) get pictures of the tracked features."""
    seq = open_sequence(path)
    if seq.cam0 is None:
        raise ImageError(seq.mav0, "no cam0 in this sequence")
    cam = seq.cam0
    t = (cam.timestamps - cam.timestamps[0]) * 1e-9
    sel = np.ones(cam.frames, bool)
    if start_s is not None:
        sel &= t >= start_s
    if end_s is not None:
        sel &= t <= end_s
    idx = np.flatnonzero(sel)[:: max(1, every)]
    tracker = Tracker(cam.sensor.model, cfg or TrackerConfig())
    result = SlamResult(Trajectory(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4))), [])
    ts, ps, qs = [], [], []
    lost = 0
    writers: list[ImageSequenceWriter | VideoWriter] = []
    if video is not None:
        writers.append(VideoWriter(video, cam.sensor.rate_hz / max(1, every), (cam.sensor.model.width,
                                                                             cam.sensor.model.height)))  # fmt: skip
    if overlay_dir is not None:
        writers.append(ImageSequenceWriter(overlay_dir))
    t0 = time.perf_counter()
    # The filter's matrices (a few hundred rows) are too small for BLAS threads to pay off:
    # OpenBLAS's default pool made the front end 2.4x slower on this 2-core machine.
    limits = threadpool_limits(limits=1, user_api="blas")
    try:
        for n, k in enumerate(idx, start=1):
            t_read = time.perf_counter()
            try:
                image = cam.image(int(k))
            except ImageError as e:
                result.skipped.append(str(e))
                continue
            finally:
                result.read_s += time.perf_counter() - t_read
            st = tracker.process(int(cam.timestamps[k]), image)
            lost = lost + 1 if st.visible >= 5 and st.inliers + st.rescued == 0 else 0
            if lost >= lost_frames:
                _reinitialise(tracker)
                result.reinitialised.append(st.t_ns)
                lost = 0
            result.stats.append(st)
            if st.tracked:  # the trajectory holds tracked frames only; frames.csv says which
                r, q = tracker.pose()
                ts.append(st.t_ns)
                ps.append(r)
                qs.append(q[[1, 2, 3, 0]])
            if writers and tracker.view is not None:
                frame = draw(image, tracker.view, f"{st.inliers}+{st.rescued} inliers of {st.visible} visible")
                for w in writers:
                    w.write(st.t_ns, frame)
            if progress:
                progress(n, idx.size, st)
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        limits.restore_original_limits()
        for w in writers:
            w.close()
    result.runtime_s = time.perf_counter() - t0
    if ts:
        result.trajectory = Trajectory(np.array(ts, np.int64), np.array(ps), np.array(qs), "slam", "cam0")
    _write(Path(out), result, tracker)
    return result


def _reinitialise(tracker: Tracker) -> None:
    """A new map at the current pose (at rest, no features): the trajectory continues."""
    r, q = tracker.pose()
    state = MonoSlamState.at_rest()
    state.x[0:3], state.x[3:7] = r, q
    tracker.state = state
    tracker.info.clear()


def _write(out: Path, result: SlamResult, tracker: Tracker) -> None:
    out.mkdir(parents=True, exist_ok=True)
    if len(result.trajectory):
        write_tum(out / "trajectory.tum", result.trajectory)
        write_euroc_csv(out / "trajectory.csv", result.trajectory)
    lines = [
        "# t_ns,tracked,visible,matched,inliers,rescued,features,state_size,new,"
        + ",".join(f"ms_{k}" for k in STEPS)
        + (" (interrupted)" if result.interrupted else "")
    ]
    lines += [
        f"{s.t_ns},{int(s.tracked)},{s.visible},{s.matched},{s.inliers},{s.rescued},{s.features},{s.state_size},{s.new},"
        + ",".join(f"{1e3 * s.times.get(k, 0.0):.3f}" for k in STEPS)
        for s in result.stats
    ]
    atomic_write_text(out / "frames.csv", "\n".join(lines) + "\n")
    pts = [tracker.state.x[f.offset : f.offset + 3] for f in tracker.state.features if f.kind == "xyz"]
    atomic_write_text(
        out / "map.csv", "# x,y,z (SLAM frame)\n" + "".join(f"{p[0]:.6f},{p[1]:.6f},{p[2]:.6f}\n" for p in pts)
    )
