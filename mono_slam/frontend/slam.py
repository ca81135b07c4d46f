"""The ``mono`` pose source: the tracker (:mod:`mono_slam.frontend.tracker`) over a sequence.

Poses are those of the tracked frames (``FrameStats.tracked``: enough inliers; a pose
from a frame without them is a guess that would mislead the scale filters); the frame
table holds every frame, with its ``tracked`` flag and the milliseconds of each step. If
the run is interrupted (Ctrl-C), what was tracked so far is returned and marked. Frames
whose image is missing or does not decode are skipped and counted. Tracking failure (no
inliers among visible features for ``lost_frames`` frames) re-initialises the map at the
current pose: the trajectory continues in the same SLAM frame, but the new map's features
start from the inverse-depth prior, so its scale is its own. The frames from the next one on
are a new segment (``map_starts``; a ``segment`` column in ``frames.csv`` and
``trajectory.csv``), which the scale step treats as a new scale.
"""

from __future__ import annotations

import time
from collections.abc import Sequence as Sequence_
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from mono_slam.datasets import cancel
from mono_slam.datasets.errors import MonoSlamError
from mono_slam.datasets.poses import FrameEvent, FrameObserver, FrameTable, PoseSourceResult
from mono_slam.datasets.prefetch import Prefetcher
from mono_slam.datasets.sequence import Sequence, gap_threshold_ns
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.frontend.backend import BackendConfig
from mono_slam.frontend.backend_worker import start_backend
from mono_slam.frontend.geometry import quat_to_matrix
from mono_slam.frontend.gyro import GyroBridge
from mono_slam.frontend.health import GapWatch
from mono_slam.frontend.overlay import ImageSequenceWriter, VideoWriter, draw
from mono_slam.frontend.sources import FrontendConfig, PoseSource, Progress, run_source
from mono_slam.frontend.tracker import STEPS, FrameStats, Tracker, TrackerConfig

FRAME_COLUMNS = ("t_ns", "tracked", "visible", "matched", "inliers", "rescued", "features", "state_size", "new",
                 *(f"ms_{k}" for k in STEPS), "sigma_position", "known_inliers", "behind_inliers",
                 "backend_scale", "window_parallax")  # fmt: skip


@dataclass
class SlamResult(PoseSourceResult):
    """A :class:`PoseSourceResult` with the tracker's own statistics of every frame."""

    stats: list[FrameStats] = field(default_factory=list)
    read_s: float = 0.0  # time the tracker waited for images (all of their reading without the prefetcher)
    decode_s: float = 0.0  # time spent reading and decoding images, on the reader's thread
    trajectory_ekf: Trajectory | None = None  # the EKF's own poses, when a back end made ``trajectory``

    def time_breakdown(self) -> dict[str, float]:
        """Mean milliseconds per frame of each tracker step, plus image reading."""
        if not self.stats:
            return {}
        out = {k: 1e3 * float(np.mean([s.times.get(k, 0.0) for s in self.stats])) for k in STEPS}
        out["read"] = 1e3 * self.read_s / len(self.stats)  # what the tracker waited: the decoding it did not hide
        return out


@dataclass
class ScaleAnchor:
    """Does the map still hold its scale? The EKF's scale lives in the features whose depth it
    knows (:meth:`Tracker.depth_known`); a frame gap or a fast turn can lose all of them at
    once while the tracking goes on, on features whose depth is only the initialisation
    prior. The camera's velocity then carries the scale alone, and it does not hold it: on a
    render of a Vicon-room flight at twice its speed with bursts of 2-6 dropped frames, a
    0.25 s gap left 3-5 such inliers, then none for 1.7 s, and the map came back at a scale
    5 times off, with every frame "tracked". So: once the map has had ``anchored`` known
    inliers, ``lost_frames`` tracked frames in a row with fewer than ``min_known`` mean the
    scale is lost from the first of them on (:meth:`update` returns that time), and a new
    segment with its own scale begins there, as after a re-initialisation."""

    min_known: int
    lost_frames: int
    anchored: int = 10
    _held: bool = False
    _since: int | None = None
    _count: int = 0

    def update(self, st: FrameStats) -> int | None:
        """The time (ns) from which the scale was lost, when this frame shows it; else None."""
        if self.lost_frames <= 0 or not st.tracked:
            return None
        if st.known_inliers >= self.anchored:
            self._held = True
        if not self._held or st.known_inliers >= self.min_known:
            self._since, self._count = None, 0
            return None
        self._since = st.t_ns if self._since is None else self._since
        self._count += 1
        if self._count < self.lost_frames:
            return None
        lost = self._since
        self.reset()
        return lost

    def reset(self) -> None:
        """A new map (or a new segment): not held until it has known features again."""
        self._held, self._since, self._count = False, None, 0


def mirror_frame(st: FrameStats, min_behind: int) -> bool:
    """Whether a tracked frame shows a mirrored map: at least ``min_behind`` (0: never) of its
    inliers known to be behind the camera and more of them than known in front
    (:meth:`~mono_slam.frontend.tracker.Tracker.known_behind`). Flipping the sign of every inverse
    depth and of the camera's motion gives the same pixels to first order, and a map left with
    no feature of known depth (after a gap of frames in a fast flight) can settle there: on a
    long-gap render of V1_01 at 3x one did for 255 frames, tracked, its motion running backwards."""
    return min_behind > 0 and st.tracked and st.behind_inliers >= min_behind and st.behind_inliers > st.known_inliers


def frame_row(s: FrameStats, health: tuple[float, float] = (np.nan, np.nan)) -> tuple[Any, ...]:
    """A row of ``frames.csv``; ``health``: the back end's scale against the EKF's and its
    window's parallax after this frame (:meth:`~mono_slam.frontend.backend.KeyframeBackend.latest`,
    filled in when the back end reports at the end of the run; NaN without one)."""
    return (s.t_ns, s.tracked, s.visible, s.matched, s.inliers, s.rescued, s.features, s.state_size, s.new,
            *(1e3 * s.times.get(k, 0.0) for k in STEPS), s.sigma_position, s.known_inliers, s.behind_inliers,
            *health)  # fmt: skip


class MonoSlam(PoseSource):
    """The inverse-depth EKF MonoSLAM with 1-point RANSAC; ``video`` (MP4) and
    ``overlay_dir`` (PNG per frame) get pictures of the tracked features."""

    name = "mono"

    def __init__(
        self, cfg: FrontendConfig, work_dir: Path | None = None, observers: Sequence_[FrameObserver] = (),
        video: Path | None = None, overlay_dir: Path | None = None,
    ) -> None:  # fmt: skip
        super().__init__(cfg, work_dir, observers)
        self.video, self.overlay_dir = video, overlay_dir

    def run(self, seq: Sequence, progress: Progress | None = None) -> SlamResult:
        idx = self.frames(seq)
        cam = seq.camera
        assert cam is not None  # self.frames checked it
        tracker = Tracker(cam.sensor.model, self.cfg.tracker)
        result = SlamResult(self.name, Trajectory.empty(), FrameTable(FRAME_COLUMNS))
        ts, ps, qs = [], [], []
        lost = 0
        new_map = False  # the next frame is the first of a re-initialised map
        anchor = ScaleAnchor(self.cfg.anchor_min_known, self.cfg.anchor_lost_frames)
        gaps = GapWatch(self.cfg.gap_check_frames, self.cfg.gap_min_inliers)  # the frames after each gap
        since_gap: int | None = None  # frames since the last gap of frames (None: none yet)
        guesses = 0  # frames after a gap left out of the trajectory (gap_min_observations)
        mirrored, mirrors, behind_frames = 0, 0, 0  # frames in a row of a mirrored map; maps; frames left out
        writers: list[ImageSequenceWriter | VideoWriter] = []
        if self.video is not None:
            size = (cam.sensor.model.width, cam.sensor.model.height)
            writers.append(VideoWriter(self.video, cam.sensor.rate_hz / max(1, self.cfg.every), size))
        if self.overlay_dir is not None:
            writers.append(ImageSequenceWriter(self.overlay_dir))
        backend = start_backend(cam.sensor.model, self.cfg.backend) if self.cfg.backend.kind != "none" else None
        bridge = gyro_bridge(seq, result.log) if self.cfg.gyro_gaps or self.cfg.gyro_frames else None
        gap_ns = gap_threshold_ns(cam.timestamps[idx], self.cfg.gap_factor)
        last: tuple[int, np.ndarray] | None = None  # the last tracked frame's time and wRc, with no gap since
        t0 = time.perf_counter()
        # The filter's matrices (a few hundred rows) are too small for BLAS threads to pay off:
        # OpenBLAS's default pool made the front end 2.4x slower on this 2-core machine.
        limits = threadpool_limits(limits=1, user_api="blas")
        frames = Prefetcher(cam, idx, self.cfg.prefetch)  # read and decoded ahead, on the second core
        report = None
        try:
            try:
                for n, frame in enumerate(frames.start(), start=1):
                    k = frame.index
                    result.read_s = frames.wait_s
                    result.decode_s += frame.read_s
                    if frame.image is None:
                        assert frame.error is not None
                        result.skipped.append(str(frame.error))
                        continue
                    image = frame.image
                    t_ns, t_last = int(cam.timestamps[k]), tracker.t_last
                    gap = t_last is not None and t_ns - t_last > gap_ns
                    turn = rate = None  # the gyroscope's rotation over a gap, its rate between frames
                    if bridge is not None and t_last is not None and bridge.covers(t_last, t_ns):
                        if gap and self.cfg.gyro_gaps:
                            turn = bridge.camera_rotation(t_last, t_ns)
                        elif not gap and self.cfg.gyro_frames and bridge.bias_known:
                            # not before its bias is: a render's 0.014 rad/s, taken as a turn
                            # of the camera at rest, left V1_01 at 2x with a map of the wrong scale
                            rate = bridge.camera_rate(t_last, t_ns)
                    st = tracker.process(t_ns, image, turn, rate)
                    first_of_map = new_map
                    since_gap = 0 if gap else None if since_gap is None else since_gap + 1
                    if new_map:
                        result.map_starts.append(st.t_ns)
                        new_map = False
                    lost = lost + 1 if st.visible >= tracker.cfg.min_tracked_inliers and not st.tracked else 0
                    behind = mirror_frame(st, self.cfg.mirror_min_behind)
                    mirrored = mirrored + 1 if behind else 0
                    mirrors += mirrored >= self.cfg.lost_frames  # the mirrored solution: the map is lost too
                    if lost >= self.cfg.lost_frames or mirrored >= self.cfg.lost_frames:
                        tracker.new_map()
                        result.reinitialised.append(st.t_ns)
                        new_map = True
                        if backend is not None:
                            backend.new_map()
                        lost = mirrored = 0
                        anchor.reset()
                        gaps.new_map()
                    elif (since := anchor.update(st)) is not None:  # the map goes on, its scale did not
                        result.scale_lost.append(since)
                        result.map_starts.append(since)
                        gaps.new_map()
                        if backend is not None:
                            backend.new_map()
                    weak = gaps.frame(st.t_ns, gap, st.inliers)  # the map went on across a gap on few inliers
                    if weak is not None and backend is not None and self.cfg.gap_new_segment:
                        result.map_starts.append(weak)  # its scale from the gap on: its own, unless it joins
                        backend.new_map()
                    r, q = tracker.pose()  # the frame's pose, as the tracker has it once the map is decided
                    if st.tracked and bridge is not None:  # a pair of frames without a gap: the gyroscope's bias
                        wRc = quat_to_matrix(q)
                        if last is not None and last[0] == t_last and not gap:
                            bridge.observe(last[0], t_ns, last[1].T @ wRc)
                        last = (t_ns, wRc)
                    if behind:  # a pose of the mirrored map runs backwards: not one to hand on
                        st = replace(st, tracked=False)
                        behind_frames += 1
                    after_gap = since_gap is not None and since_gap < self.cfg.gap_check_frames
                    if (st.tracked and after_gap and not first_of_map
                            and st.inliers + st.rescued < self.cfg.gap_min_observations):  # fmt: skip
                        # the EKF's guess across the gap: not a pose to hand on (the tracker, and
                        # the gyroscope's bias above, see the frame as it tracked it)
                        st = replace(st, tracked=False)
                        guesses += 1
                    if self.observers and tracker.view is not None:
                        event = FrameEvent(st.t_ns, cam.image_path(int(k)), st.tracked, r, q[[1, 2, 3, 0]],
                                           tracker.view, tracker.state.points(), cam.sensor.model, image)  # fmt: skip
                        for o in self.observers:
                            o.on_frame(event)
                    result.stats.append(st)
                    if st.tracked:  # the trajectory holds tracked frames only; the frame table says which
                        ts.append(st.t_ns)
                        ps.append(r)
                        qs.append(q[[1, 2, 3, 0]])
                        if backend is not None and tracker.view is not None:
                            backend.add_frame(st.t_ns, r, q, *_observations(tracker), image=image)
                    result.frames.rows.append(frame_row(st))
                    if backend is not None:
                        backend.mark()  # its health columns of this row, as they stand now
                        backend.retire(tracker.retired)
                    if writers and tracker.view is not None:
                        frame = draw(image, tracker.view, f"{st.inliers}+{st.rescued} inliers of {st.visible} visible")
                        for w in writers:
                            w.write(st.t_ns, frame)
                    if progress:
                        progress(n, idx.size, f"{st.visible} visible, {st.inliers + st.rescued} inliers")
                    cancel.check()  # a safe point: between frames
            except KeyboardInterrupt:
                result.interrupted = True
            finally:
                frames.close()
                result.read_s = frames.wait_s
                limits.restore_original_limits()
                for w in writers:
                    w.close()
            if backend is not None:  # it may still be solving: wait for the frames it was given
                report = backend.finish(ts[0] if ts else 0, final=not result.interrupted)
                for n, mark in enumerate(report.marks):
                    result.frames.rows[n] = (*result.frames.rows[n][:-2], *mark)
        finally:
            if backend is not None:
                backend.close()
        result.runtime_s = time.perf_counter() - t0
        if ts:
            result.trajectory = Trajectory(np.array(ts, np.int64), np.array(ps), np.array(qs), "slam", "cam0")
        if report is not None and ts:
            result.trajectory_ekf = result.trajectory
            result.trajectory = report.trajectory
            result.log.extend(report.notes + report.log)
            result.health = report.health
            # a map that joined the one before it (by its places) continues its segment: one scale;
            # a weak gap it started at is verified if the join knew that scale
            for m in sorted(report.joined, reverse=True):
                if m - 1 < len(result.map_starts):
                    start = result.map_starts.pop(m - 1)
                    if m not in report.unverified:
                        gaps.rejoined(start)
        if ts:
            result.health = gaps.verdict(result.health, ts[0])
        if guesses:
            result.log.append(f"gaps of frames: {guesses} frames after them held by fewer than "
                              f"{self.cfg.gap_min_observations} inliers and rescued matches left out of the trajectory "
                              "(the EKF's guess across the gap; untracked in frames.csv)")  # fmt: skip
        if behind_frames:
            result.log.append(f"mirrored map: {behind_frames} frames with at least {self.cfg.mirror_min_behind} "
                              "inliers known behind the camera and more than in front left out of the trajectory "
                              f"(untracked in frames.csv); {mirrors} maps re-initialised for it")  # fmt: skip
        if tracker.cfg.rotation_prior:
            result.log.append(f"rotation prior: corrected the prediction of {tracker.prior_fired} frames")
        if bridge is not None:
            b = ", ".join(f"{v:+.4f}" for v in bridge.bias)
            rated = f"measured the angular velocity at {tracker.gyro_rated} frames, " if self.cfg.gyro_frames else ""
            result.log.append(f"gyroscope: {rated}bridged {tracker.gyro_bridged} gaps of frames (its bias [{b}] rad/s)")
        if tracker.cfg.widen_below > 0:
            result.log.append(f"wider prediction: {tracker.widened} frames tracked again, the wider try kept on "
                              f"{tracker.widened_kept}")  # fmt: skip
        if tracker.cfg.pnp_hypothesis:
            result.log.append(f"P3P hypothesis: gave the inliers of {tracker.pnp_used} frames")
        state = tracker.state
        result.map_points = np.array([state.x[f.offset : f.offset + 3] for f in state.features if f.kind == "xyz"])
        result.map_points = result.map_points.reshape(-1, 3)
        result.ms_per_frame = result.time_breakdown()
        return result


def gyro_bridge(seq: Sequence, log: list[str]) -> GyroBridge | None:
    """The sequence's gyroscope on the camera's clock, turned by the camera's extrinsics; None
    without an IMU, or with one that does not read (said in ``log``: the front end needs no
    IMU, and the scale step reports what is wrong with it)."""
    try:
        imu, cam = seq.imu, seq.camera
    except MonoSlamError as e:
        log.append(f"gyroscope: not used across gaps of frames ({e})")
        return None
    if imu is None or cam is None or imu.timestamps_ns.size < 2:
        return None
    t_cam = imu.timestamps_ns - round(cam.sensor.time_shift_s * 1e9)  # t_imu = t_cam + shift
    return GyroBridge(t_cam, imu.gyro, seq.bTc[:3, :3])


def _observations(tracker: Tracker) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """The last frame's inlier pixels by feature id, and the EKF's estimate of their points."""
    view = tracker.view
    assert view is not None
    used = view.inliers | view.rescued
    obs = {i: np.asarray(view.matches[i], float) for i in used if i in view.matches}
    # a feature's point joins the back end once the EKF knows its depth: before that its depth
    # is the initialisation prior, and a bundle adjustment started from priors inherits their scale
    points = {f.id: tracker.state.point(f) for f in tracker.state.features
              if f.id in obs and tracker.depth_known(f)}  # fmt: skip
    return obs, points


def run_slam(
    path: str | Path, out: str | Path, start_s: float | None = None, end_s: float | None = None, every: int = 1,
    cfg: TrackerConfig | None = None, lost_frames: int = 5, progress: Progress | None = None,
    video: Path | None = None, overlay_dir: Path | None = None, observers: Sequence_[FrameObserver] = (),
    backend: BackendConfig | None = None,
) -> SlamResult:  # fmt: skip
    """Open ``path``, track its frames (``start_s``..``end_s`` after the first, every N-th)
    and write the outputs (:func:`~mono_slam.frontend.sources.write_outputs`) into ``out``."""
    fe = replace(FrontendConfig(), start_s=start_s, end_s=end_s, every=every, lost_frames=lost_frames,
                 tracker=cfg or TrackerConfig(), backend=backend or BackendConfig())  # fmt: skip
    result = run_source(path, out, fe, progress, video=video, overlay_dir=overlay_dir, observers=observers)
    assert isinstance(result, SlamResult)
    return result
