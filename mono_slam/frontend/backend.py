"""A keyframe bundle adjustment behind the EKF (GTSAM), for the output trajectory.

The EKF stays the tracker (the paper's front end: real time, 1-point RANSAC). This back end
receives every tracked frame: the EKF's camera pose ``sTc``, the pixels of its inlier
features (by feature id) and the EKF's estimate of those features. It

1. keeps a keyframe when the camera has moved by ``parallax`` times the median depth of the
   points it sees since the last keyframe, or by half of that when fewer than ``min_shared``
   of the last keyframe's features are still matched (or after ``max_gap`` tracked frames,
   moved by half of it): a resting camera makes no keyframes, so the keyframes that hold
   the gauge are apart and hold the scale (two at one place cannot: the chain collapses);
   a frame held by fewer than ``min_observations`` inliers and rescued matches is not one
   (but a map's first): after a gap of frames its pose is the EKF's guess, and a keyframe
   there pulls the frames blended towards it (docs/frontend.md, "A keyframe on few
   observations");
2. after each new keyframe, solves a bundle adjustment over the last ``window`` keyframes and
   the points that at least two of them observe: projection factors on the undistorted
   pixels (``Cal3_S2``; the distortion is removed exactly by the camera model) with a Huber
   loss, each point started from its latest estimate (the EKF's at first);
3. holds the gauge, and with it the scale, by the oldest ``fixed`` keyframes of the window
   (priors of 1e-6 at their refined poses), so that the scale carries over from window to
   window instead of being re-decided by each;
4. keeps the points it has refined when the EKF retires their feature on leaving the view
   (:mod:`mono_slam.frontend.pointmap`), looks for them again in each new keyframe's image,
   and adds those it finds to the bundle adjustment with the first visit's keyframes that
   saw them, held (as ORB-SLAM's local mapping holds the keyframes outside its window that
   see its points): each such point is triangulated anew from both visits, and a revisited
   place is tied to its first visit. Holding the points themselves instead was tried and
   measured worse (a point triangulated from a short baseline holds its depth error: the
   windowed scale drift on the MH_01 replay rose from 2.7 % to 7.0 %);
5. when the run ends, solves one bundle adjustment over every solved keyframe of each map
   and the ones held at the EKF's take-off poses (:meth:`adjust_all`, the gauge in the middle
   of the map): what a revisit tied then also corrects the keyframes between the visits;
6. when a chain ends (a new map, the run's end, after 5), places its early frames (those
   before its first solved keyframe) at the refined map's scale, each from its resection
   against the refined points it saw (:meth:`join_early_map`).

The refined keyframes are not fed back into the EKF (its features and camera keep their own
estimates); they replace the EKF's keyframe poses in the output, and every frame between two
keyframes is placed by the EKF's motion from each, at the chain's scale over the EKF's around
them (:meth:`_local_ratios`), blended by time. A new map
(a re-initialised EKF: :meth:`new_map`) starts a new chain: its scale is its own. Since
nothing is read back before the run ends, the back end runs in a process of its own
(:mod:`mono_slam.frontend.backend_worker`).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from mono_slam.datasets.camera import Pinhole
from mono_slam.datasets.errors import InputError
from mono_slam.datasets.ranges import bounded
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.frontend import loop
from mono_slam.frontend.early_map import glitches, moving_scale, resected_centre, robust_similarity
from mono_slam.frontend.geometry import quat_to_matrix
from mono_slam.frontend.health import FrontendHealth, Solve, assess, jumped
from mono_slam.frontend.loop import Keypoints, LoopConfig, LoopDetector, MapPlaces, Sim3, View, bend_chain, verify
from mono_slam.frontend.pointmap import RedetectConfig, RetiredMap
from mono_slam.frontend.tracker import Retired

BackendKind = Literal["none", "window"]


@dataclass
class BackendConfig:
    """``kind``: ``none`` (the paper's front end alone) or ``window`` (this bundle adjustment)."""

    kind: BackendKind = "window"
    # keyframes in the bundle adjustment: 30 rather than 12 holds the scale over a longer path
    # (MH_05 replay: Sim(3) ATE 0.110 -> 0.046 m, windowed drift 8.1 -> 5.2 %; docs/frontend.md,
    # "The window's length")
    window: int = 30
    fixed: int = 3  # oldest keyframes held (gauge and scale)
    parallax: float = 0.1  # a new keyframe after moving this fraction of the median point depth
    min_shared: float = 0.6  # or half of it, when fewer of the last keyframe's features are still matched
    max_gap: int = 15  # or half of it, after this many tracked frames
    # and never (but a map's first) a frame the tracker held by fewer inliers and rescued
    # matches than this: its pose is the EKF's guess (after a gap of frames, say), and a keyframe
    # there, barely tied by its few observations, pulls the frames blended towards it
    min_observations: int = bounded(10, 0)
    pixel_sigma: float = 1.0  # px
    huber: float = 1.345  # the Huber loss's threshold, in sigmas
    iterations: int = 8
    # Levenberg-Marquardt stops once an iteration lowers the error by less than this fraction:
    # 2.9 iterations a solve instead of 4.7 on the built-in sequence, the error at most 0.7 % higher
    relative_tol: float = bounded(1e-3, 0.0)
    # the front end's health (mono_slam.frontend.health): a solve whose scale against the EKF's
    # moves by more than this factor from the last accepted one is rejected; the run's scale is
    # not to be trusted when the two move apart by more than max_disagreement within
    # disagreement_solves consecutive solves (a stretch of path: a solve follows each keyframe)
    max_scale_jump: float = bounded(1.5, low=1.0, low_open=True)
    max_disagreement: float = bounded(1.5, low=1.0, low_open=True)
    # a bundle adjustment (a window's, the final one) leaves out a point closer to a keyframe that
    # sees it than this fraction of the keyframe's median point depth, or behind it: a solve can
    # leave a point seen twice at a camera's centre, where its projection's derivative is
    # unbounded, and one such point makes the whole system indeterminate, so that every later
    # solve that holds it takes no step (0: keep every point)
    min_point_depth: float = bounded(0.05, 0.0, 1.0)
    disagreement_solves: int = bounded(24, 2)
    low_parallax: float = 0.05  # a window's baseline over its points' depth below this is reported
    # the early map (frames placed from keyframes held at the EKF's poses since the chain began)
    # joins the refined map once a solve's window parallax reaches this (0: never)
    early_map_parallax: float = bounded(0.3, 0.0)  # while the window still holds the chain's first solved keyframe
    early_map_min_points: int = bounded(8, 3)  # refined points a frame must see for its similarity
    early_map_smoothing_s: float = bounded(0.5, 0.0, low_open=True)  # the similarities' Gaussian smoothing in time
    # only points the window's keyframes saw from directions this far apart count in the join: driving
    # forward, points near the epipole leave a bundle adjustment at 1000 times their depth
    early_map_min_angle_deg: float = bounded(2.0, 0.0, 180.0)
    # each early frame's scale from its resection against those points (PnP) where that scale,
    # fitted to the EKF's motion around the frame, is determined to this relative sigma; else
    # (or with 0) from the similarity of the EKF's points it saw
    early_map_resection: float = bounded(0.05, 0.0)
    # an early frame whose EKF pose is off its own path (farther from its resection than this
    # many times the early frames' median, its resection on its neighbours' line: the first
    # step of a map started in motion) is placed at its resection instead (0: never)
    early_map_glitch: float = bounded(3.0, 0.0)
    # when the window has left the early map before it had the parallax to join it, the first
    # window that has it re-solves the chain from its start, the window held (0: never)
    chain_resolve_max: int = bounded(80, 0)  # at most this many keyframes in that bundle adjustment
    chain_resolve_min_shared: int = bounded(8, 3)  # points a keyframe shares with the solved part to join it
    # the frames between two keyframes: the EKF's motion at the chain's scale over the EKF's
    # across this many keyframe steps each side (0: the keyframe's window's, as before)
    local_ratio_keyframes: int = bounded(2, 0)
    # when the run ends, one bundle adjustment over every solved keyframe of each map and the
    # points they share (the first ``fixed`` held), at most this many iterations (0: none; 3
    # took 0.7 s on the built-in sequence's 218 keyframes, 10 gave its ATE to 0.1 mm in 2.6 s)
    final_iterations: int = bounded(3, 0)
    redetect: RedetectConfig = field(default_factory=RedetectConfig)  # retired points found again
    loop: LoopConfig = field(default_factory=LoopConfig)  # places found again by appearance (loop closure)
    # in a process of its own, on the second core (mono_slam.frontend.backend_worker); false: in
    # the tracker's thread. The result is the same to the bit either way
    process: bool = True

    def __post_init__(self) -> None:
        if not 2 <= self.fixed < self.window:  # two apart hold a scale; a window of held ones never solves
            raise InputError(f"'frontend.backend': fixed must be at least 2 and below window, got fixed {self.fixed} "
                             f"and window {self.window}")  # fmt: skip


@dataclass
class KeyframeRule:
    """Whether a tracked frame is kept as a keyframe (rule 1 of the module docstring), from
    what the tracker hands over: the EKF's camera position, its inliers, their points. The back
    end keeps its keyframes by it; a back end in a process of its own runs a twin on the
    tracker's side (:class:`~mono_slam.frontend.backend_worker.ProcessBackend`), so that only
    a keyframe's image, the one the back end looks at, crosses the pipe."""

    cfg: BackendConfig
    _last: tuple[np.ndarray, frozenset[int]] | None = None  # the last keyframe's EKF position, its features
    _since: int = 0  # frames since it

    def new_map(self) -> None:
        """A new map: its first frame starts a new chain, a keyframe whatever it shows."""
        self._last, self._since = None, 0

    def keep(self, r: np.ndarray, observations: dict[int, np.ndarray], points: dict[int, np.ndarray]) -> bool:
        self._since += 1
        if self._last is None:
            keep = True
        elif len(observations) < self.cfg.min_observations:
            keep = False
        else:
            last_r, tracked = self._last
            shared = len(tracked.intersection(observations)) / max(len(tracked), 1)
            seen = list(points.values())  # the EKF's points and pose: one frame, one scale
            depth = float(np.median(np.linalg.norm(np.array(seen) - r, axis=1))) if seen else np.inf
            moved = float(np.linalg.norm(r - last_r)) / depth
            soon = shared < self.cfg.min_shared or self._since >= self.cfg.max_gap
            keep = moved >= self.cfg.parallax or (soon and moved >= 0.5 * self.cfg.parallax)
        if keep:
            self._last, self._since = (np.array(r, float), frozenset(observations)), 0
        return keep


@dataclass
class _Keyframe:
    t_ns: int
    sTc_ekf: np.ndarray  # 4x4, the EKF's pose when it was kept
    sTc: np.ndarray  # 4x4, refined
    obs: dict[int, np.ndarray]  # feature id -> undistorted pixel
    map_id: int
    ratio: float = 1.0  # the chain's scale over the EKF's (refined steps / EKF steps) after its solve
    revisits: set[int] = field(default_factory=set)  # ids in ``obs`` that are retired points found again
    solved: bool = False  # a bundle adjustment has placed it (else it is where the EKF put it, held)
    # its projection factors by feature id, while it is in the window (built once, not at every
    # solve: 1.7 us each, a thousand a solve; KeyframeBackend._graph)
    factors: dict[int, Any] = field(default_factory=dict, repr=False)
    keypoints: Keypoints | None = None  # its own ORB keypoints, in a map after the first (to join the one before)

    def place(self, sTc_ekf: np.ndarray, ratio: float | None = None) -> np.ndarray:
        """A pose the EKF gives, in the refined chain: this keyframe's refined pose composed
        with the EKF's motion since it, the translation in the chain's scale (``ratio``; by
        default the keyframe's own)."""
        D = np.linalg.inv(self.sTc_ekf) @ sTc_ekf
        D[:3, 3] *= self.ratio if ratio is None else ratio
        return self.sTc @ D

    def place_point(self, p_ekf: np.ndarray) -> np.ndarray:
        """A point the EKF gives, in the refined chain (the same similarity as :meth:`place`)."""
        p_c = self.sTc_ekf[:3, :3].T @ (p_ekf - self.sTc_ekf[:3, 3])
        return self.sTc[:3, :3] @ (self.ratio * p_c) + self.sTc[:3, 3]


@dataclass
class _Joined:
    """An early frame's place once the early map joined the refined one (``_join_early_map``)."""

    anchor: int  # the frame it is placed from: the first one placed by solved keyframes
    offset: np.ndarray  # its position minus the anchor's: the EKF's steps between, scaled, in the EKF's frame


@dataclass
class _EndedMap:
    """What a map keeps when the tracker starts a new one: its points for the final bundle
    adjustment, its features' descriptors for a later map to join it."""

    points: dict[int, np.ndarray]
    refined: set[int]
    descriptors: dict[int, np.ndarray]


@dataclass
class _Frame:
    t_ns: int
    sTc_ekf: np.ndarray
    keyframe: int  # index of the last keyframe at or before it
    ekf_points: dict[int, np.ndarray] | None = None  # the EKF's points it saw, kept until the early map joins
    pixels: dict[int, np.ndarray] | None = None  # and their undistorted pixels, for its resection at the join
    joined: _Joined | None = None  # placed by the early map's join (else by its keyframes)


MAX_EARLY_FRAMES = 5000  # frames whose EKF points are kept while the early map waits to join (a bound on memory)


_X, _L = ord("x") << 56, ord("l") << 56  # GTSAM's Symbol characters "x" and "l" in a key's top 8 bits


def _pose_key(k: int) -> int:
    """GTSAM's key of keyframe ``k``'s pose: ``gtsam.symbol("x", k)``, its character in the top
    8 bits and its index below (written out: a bundle adjustment asks for half a million keys
    over a flight, and GTSAM's call cost 0.8 us each)."""
    return _X | k


def _point_key(fid: int) -> int:
    """GTSAM's key of feature ``fid``'s point: ``gtsam.symbol("l", fid)``."""
    return _L | fid


def _pose_matrix(r: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q_wxyz)
    T[:3, 3] = r
    return T


@dataclass
class KeyframeBackend:
    camera: Pinhole
    cfg: BackendConfig = field(default_factory=BackendConfig)

    def __post_init__(self) -> None:
        self.keyframes: list[_Keyframe] = []
        self.frames: list[_Frame] = []
        self.points: dict[int, np.ndarray] = {}  # feature id -> latest xyz (SLAM frame)
        self.refined: set[int] = set()  # points a bundle adjustment has estimated
        # the maps that ended, for the final bundle adjustment and the maps' joins: a new map's
        # feature ids start again at 0, so the current map's points are not theirs
        self.ended_maps: dict[int, _EndedMap] = {}
        # map -> the similarity from its frame to the frame of the first map of those it joined
        # (``join_maps``: one segment downstream); a map not in it is in its own frame
        self.map_similarity: dict[int, Sim3] = {}
        # maps joined whose join's scale is known to worse than ``loop.join_max_scale_sigma``:
        # (map, its start, the join's scale, its relative sigma)
        self.unverified_joins: list[tuple[int, int, float, float]] = []
        self.join_log: list[str] = []
        self.map_id = 0
        self.rule = KeyframeRule(self.cfg)
        self.solves = 0
        self.solve_s = 0.0
        self.near_points: set[tuple[int, int]] = set()  # (map, point) a window left out (min_point_depth)
        self.stalled = 0  # window solves and chain re-solves that took no step
        self.seen_once: set[tuple[int, int]] = set()  # (map, point) found again that a window saw once
        self.search_s = 0.0  # looking for retired points
        self.retired = RetiredMap(self.camera, self.cfg.redetect)
        self.seen_by: dict[int, list[int]] = {}  # feature id -> the current map's keyframes observing it
        self.history: list[Solve] = []  # every bundle adjustment: its scale against the EKF's, its parallax
        self._cached: set[int] = set()  # the keyframes that keep their projection factors: the last window's
        self.early_complete = False  # the current chain's early map is complete (joins at the chain's end), or given up
        self.missed_early = False  # the window left the early map before it could join it
        self.resolved_chains = 0  # chains whose start a later window re-solved
        self.resolved_keyframes = 0
        self.early_kept = 0  # the current chain's frames whose EKF points are kept for the join
        self.early_joined = 0  # frames placed by joining the early map, over all chains
        self.early_resected = 0  # of them, placed at their resection (the EKF's pose off its path)
        self.early_refused: list[tuple[int, float, float]] = []  # (t_ns, the join's scale, the chain's): joins refused
        self.loops = LoopDetector(self.cfg.loop)
        self.loop_s = 0.0  # describing keyframes, recognising places, verifying, bending the chain
        self.final_log: list[str] = []  # what the final bundle adjustment did, a line per map
        self._rng = np.random.default_rng(self.cfg.loop.seed)

    def new_map(self) -> None:
        """The EKF started a new map: the next frame starts a new keyframe chain (the last
        one's early map joins it first)."""
        self.join_early_map()
        self.ended_maps[self.map_id] = _EndedMap(self.points, self.refined, dict(self.loops.descriptors))
        self.map_id += 1
        self.points, self.refined = {}, set()
        self.retired.clear()
        self.seen_by.clear()
        self.loops.clear()
        self.rule.new_map()
        self.early_complete = False
        self.missed_early = False
        self.early_kept = 0
        for f in self.frames:  # the last map's early frames can no longer join theirs
            f.ekf_points = f.pixels = None

    def retire(self, retired: list[Retired]) -> None:
        """Features the EKF removed: those that left the view, that a bundle adjustment has
        refined, and whose keyframes saw them from directions ``min_parallax_deg`` apart (a
        point triangulated from a short baseline has an uncertain depth; held as an anchor it
        would hold that error) join the map of retired points."""
        if not (self.cfg.redetect.enabled or self.cfg.loop.enabled):  # the loop's guided search uses them too
            return
        for r in retired:
            if r.left_view and r.id in self.refined and self._parallax_deg(r.id) >= self.cfg.redetect.min_parallax_deg:
                self.retired.add(r.id, r.patch, r.p_w, len(self.keyframes))

    def _parallax_deg(self, fid: int) -> float:
        """The widest angle between the rays of the current map's keyframes to point ``fid``."""
        centres = [self.keyframes[k].sTc[:3, 3] for k in self.seen_by.get(fid, [])]
        return self._ray_angle_deg(self.points[fid], centres)

    def _well_triangulated(self, solved: dict[int, np.ndarray],
                           centres: dict[int, np.ndarray]) -> dict[int, np.ndarray]:  # fmt: skip
        """The solved points that the keyframes at ``centres`` (index -> camera centre) saw from
        directions at least ``early_map_min_angle_deg`` apart."""
        return {
            fid: p
            for fid, p in solved.items()
            if self._ray_angle_deg(p, [c for k, c in centres.items() if fid in self.keyframes[k].obs])
            >= self.cfg.early_map_min_angle_deg
        }

    @staticmethod
    def _ray_angle_deg(p: np.ndarray, centres: list[np.ndarray]) -> float:
        """The widest angle between the rays from ``centres`` to the point ``p`` (0 for fewer than two)."""
        if len(centres) < 2:
            return 0.0
        rays = p - np.array(centres)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return float(np.degrees(np.arccos(np.clip((rays @ rays.T).min(), -1.0, 1.0))))

    @property
    def revisits(self) -> int:
        """Observations of retired points found again, over all keyframes."""
        return sum(len(k.revisits) for k in self.keyframes)

    def _undistorted(self, uv: np.ndarray) -> np.ndarray:
        cam = self.camera
        return cam.normalized_to_pixels(cam.undistort(cam.pixels_to_normalized(uv)))

    def add_frame(self, t_ns: int, r: np.ndarray, q_wxyz: np.ndarray, observations: dict[int, np.ndarray],
                  points: dict[int, np.ndarray], image: np.ndarray | None = None) -> None:  # fmt: skip
        """A tracked frame: the EKF's pose, its inliers' pixels and its estimate of their points;
        its ``image`` for finding retired points again, should it become a keyframe."""
        T = _pose_matrix(r, q_wxyz)
        last = self.keyframes[-1] if self.keyframes else None
        new_chain = last is None or last.map_id != self.map_id
        for fid, p in points.items():  # the EKF's latest, until a bundle adjustment has refined the point
            if fid not in self.refined:
                self.points[fid] = last.place_point(p) if last is not None and not new_chain else p
        if self.rule.keep(r, observations, points):
            if last is None:
                refined, ratio = T, 1.0
            elif new_chain:  # the EKF continues its pose across a re-initialisation, so does the chain
                refined, ratio = last.place(T), 1.0  # the new map's scale is its own
            else:
                refined, ratio = last.place(T), last.ratio
            t0 = time.perf_counter()
            found = (self.retired.search(image, refined, T, self.points, len(self.keyframes), set(observations))
                     if image is not None and self.cfg.redetect.enabled else {})  # fmt: skip
            self.search_s += time.perf_counter() - t0
            pixels = {**observations, **found}
            if pixels:
                ids = list(pixels)
                uv = self._undistorted(np.array([pixels[i] for i in ids]))
                obs = {i: uv[k] for k, i in enumerate(ids)}
            else:
                obs = {}
            self.keyframes.append(_Keyframe(t_ns, T, refined, obs, self.map_id, ratio=ratio, revisits=set(found)))
            for fid in obs:
                self.seen_by.setdefault(fid, []).append(len(self.keyframes) - 1)
            if self.cfg.loop.enabled and image is not None:
                self._close_loop(image, observations)
                if self.cfg.loop.join_maps and self.map_id > 0:
                    uv, desc = self.loops.keypoints(image)
                    self.keyframes[-1].keypoints = Keypoints(self._undistorted(uv) if len(uv) else uv, desc)
            self._solve()
        keep_points = not self.early_complete and self.cfg.early_map_parallax > 0 and self.early_kept < MAX_EARLY_FRAMES
        self.early_kept += keep_points
        early_uv = None
        if keep_points and self.cfg.early_map_resection > 0 and observations:
            ids = list(observations)
            uv = self._undistorted(np.array([observations[i] for i in ids]))
            early_uv = {i: uv[k] for k, i in enumerate(ids)}
        self.frames.append(_Frame(t_ns, T, len(self.keyframes) - 1, dict(points) if keep_points else None, early_uv))

    def _solve(self) -> None:
        import gtsam

        chain = [k for k in range(len(self.keyframes)) if self.keyframes[k].map_id == self.map_id]
        kfs = chain[-self.cfg.window :]
        if len(kfs) <= self.cfg.fixed:
            return
        t0 = time.perf_counter()
        count = self._views(kfs)
        # retired points found again, with the keyframes of the first visit that saw them, held
        # (at most ``old_keyframes``, those seeing most of them): the point is triangulated anew
        # from both visits, and the held first visit pulls the window to itself
        window = set(kfs)
        anchors = {fid for k in kfs for fid in self.keyframes[k].revisits if fid in self.points}
        votes: dict[int, int] = {}
        for fid in anchors:
            for k in self.seen_by.get(fid, []):
                if k not in window:
                    votes[k] = votes.get(k, 0) + 1
        old = sorted(sorted(votes, key=lambda k: -votes[k])[: self.cfg.redetect.old_keyframes])
        # a point found again that no held first-visit keyframe sees (more of them than
        # ``old_keyframes`` voted) is seen once in the graph: its depth along that ray is free,
        # which makes the system singular (one such solve took no step); it waits for a second view
        old_views = self._views(old)
        once = {fid for fid in anchors if count.get(fid, 0) + old_views.get(fid, 0) < 2}
        anchors -= once
        self.seen_once.update((self.map_id, fid) for fid in once)
        pts = [fid for fid, c in count.items() if (c >= 2 or fid in anchors) and fid in self.points]
        near = self._near_points(kfs + old, set(pts), self.points)
        if near:
            pts = [fid for fid in pts if fid not in near]
            anchors -= near
            self.near_points.update((self.map_id, fid) for fid in near)
        if len(pts) - len(anchors) < 10:
            return
        X, L = _pose_key, _point_key
        for k in self._cached - window:  # the keyframes that left the window need their factors no more
            self.keyframes[k].factors.clear()
        self._cached = window
        graph, values = self._graph(kfs, set(kfs[: self.cfg.fixed]), set(pts), cache=True)
        self._graph(old, set(old), anchors, graph, values)  # the first visit: held, its views of the points found again
        for fid in pts:
            values.insert(L(fid), self.points[fid])
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.cfg.iterations)
        params.setRelativeErrorTol(self.cfg.relative_tol)
        try:
            optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
            result = optimizer.optimize()
        except RuntimeError:  # an indeterminate system (a point behind a camera, too few views)
            return
        # a solve that took no step (Levenberg-Marquardt could not lower the error at any lambda:
        # an ill-conditioned system) is no solve: the window stays as it came, its new keyframes
        # unsolved, and the health's history does not hear of it; counted in the log (on the
        # benchmark's flights every solve takes 2-8 iterations)
        if optimizer.iterations() == 0:
            self.stalled += 1
            self.solve_s += time.perf_counter() - t0
            return
        # the chain's scale over the EKF's, over the window's path, and the window's parallax:
        # a solve that re-decides the scale is rejected (mono_slam.frontend.health, rule 1)
        refined = {k: result.atPose3(X(k)).matrix() for k in kfs}
        solved = {fid: result.atPoint3(L(fid)) for fid in pts}
        refined_path = ekf_path = 0.0
        for a, b in itertools.pairwise(kfs):
            refined_path += float(np.linalg.norm(refined[b][:3, 3] - refined[a][:3, 3]))
            ekf_path += float(np.linalg.norm(self.keyframes[b].sTc_ekf[:3, 3] - self.keyframes[a].sTc_ekf[:3, 3]))
        newest = self.keyframes[kfs[-1]]
        ratio = refined_path / ekf_path if ekf_path > 0 else newest.ratio
        centre = refined[kfs[-1]][:3, 3]
        depth = float(np.median(np.linalg.norm(np.array(list(solved.values())) - centre, axis=1)))
        baseline = float(np.linalg.norm(centre - refined[kfs[0]][:3, 3]))
        parallax = baseline / depth if depth > 0 else 0.0
        last = next((s for s in reversed(self.history) if s.accepted and s.map_id == self.map_id), None)
        # the newest keyframe carries the last accepted solve's ratio (as a loop closure bent it)
        accepted = last is None or not jumped(ratio, newest.ratio, self.cfg.max_scale_jump)
        self.history.append(Solve(newest.t_ns, self.map_id, ratio, parallax, accepted))
        self.solves += 1
        self.solve_s += time.perf_counter() - t0
        if not accepted:  # the window keeps its poses and points: the EKF's motion at the last ratio
            return
        for k in kfs[self.cfg.fixed :]:
            self.keyframes[k].sTc = refined[k]
            self.keyframes[k].solved = True
        self.points.update(solved)
        self.refined.update(pts)
        newest.ratio = ratio
        # the window still reaches the early map while it holds the chain's first solved keyframe
        reaches_early_map = next(k for k in chain if self.keyframes[k].solved) in kfs
        if not self.early_complete and self.cfg.early_map_parallax > 0:
            if not reaches_early_map:  # it cannot join
                self._give_up_early_map()
                self.missed_early = True
            elif parallax >= self.cfg.early_map_parallax:
                self.early_complete = True  # it joins the refined map when the chain ends (join_early_map)
        elif (
            self.missed_early
            and self.cfg.chain_resolve_max > 0
            and parallax >= self.cfg.early_map_parallax
            and not reaches_early_map
        ):  # after a refused join the window may still reach it: later, then
            self.missed_early = False
            self._resolve_chain(kfs)

    def _views(self, kfs: list[int]) -> dict[int, int]:
        """How many of keyframes ``kfs`` observe each feature id."""
        count: dict[int, int] = {}
        for k in kfs:
            for fid in self.keyframes[k].obs:
                count[fid] = count.get(fid, 0) + 1
        return count

    def _graph(self, kfs: list[int], held: set[int], pts: set[int], graph=None, values=None,  # type: ignore[no-untyped-def]
               cache: bool = False):  # fmt: skip
        """A bundle adjustment's keyframes: each of ``kfs`` at its refined pose (held by a prior
        where in ``held``) with a projection factor for each of its observations of ``pts``,
        added to ``graph`` and ``values`` (new ones by default); the points' values are the
        caller's. Returns the graph and the values. With ``cache``, each keyframe keeps the
        factors it made (``_Keyframe.factors``; an observation never changes once made), so the
        next window's solve adds the same factors in the same order without building them."""
        import gtsam

        graph = gtsam.NonlinearFactorGraph() if graph is None else graph
        values = gtsam.Values() if values is None else values
        X, L = _pose_key, _point_key
        K, pixel, hold = self._noise_models()
        for k in kfs:
            kf = self.keyframes[k]
            pose = gtsam.Pose3(kf.sTc)
            values.insert(X(k), pose)
            if k in held:
                graph.add(gtsam.PriorFactorPose3(X(k), pose, hold))
            made = kf.factors if cache else {}
            for fid, uv in kf.obs.items():
                if fid in pts:
                    factor = made.get(fid)
                    if factor is None:
                        factor = made[fid] = gtsam.GenericProjectionFactorCal3_S2(uv, pixel, X(k), L(fid), K)
                    graph.add(factor)
        return graph, values

    def _noise_models(self):  # type: ignore[no-untyped-def]
        """The bundle adjustments' camera (undistorted pixels), their pixel noise with its Huber
        loss, and the prior that holds a keyframe."""
        import gtsam

        K = gtsam.Cal3_S2(self.camera.fx, self.camera.fy, 0.0, self.camera.cx, self.camera.cy)
        pixel = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(self.cfg.huber),
            gtsam.noiseModel.Isotropic.Sigma(2, self.cfg.pixel_sigma),
        )
        return K, pixel, gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)

    def _close_loop(self, image: np.ndarray, observations: dict[int, np.ndarray]) -> None:
        """The newest keyframe's place recognised among the chain's old keyframes, verified,
        and the chain from there bent to it (:mod:`mono_slam.frontend.loop`); the old points
        join the keyframe's observations as points found again, for the bundle adjustment."""
        t0 = time.perf_counter()
        k = len(self.keyframes) - 1
        kf = self.keyframes[k]
        query = self.loops.describe(image, observations)
        match = self.loops.candidate(query, self.seen_by, k)
        self.loops.remember(query)
        # a keyframe of the early map is where the EKF put it (its frames join the refined map, it does not)
        if match is not None:
            old = self.keyframes[match.keyframe]
            if old.map_id == self.map_id and old.solved:
                pairs = [(i, j) for i, j in match.pairs if i in kf.obs and i in self.points and j in self.points]
                self._verify_and_bend(k, match.keyframe, pairs, image)
        self.loop_s += time.perf_counter() - t0

    def _verify_and_bend(self, k: int, c: int, pairs: list[tuple[int, int]], image: np.ndarray) -> None:
        kf, old = self.keyframes[k], self.keyframes[c]
        x = np.array([self.points[i] for i, _ in pairs]).reshape(-1, 3)
        y = np.array([self.points[j] for _, j in pairs]).reshape(-1, 3)
        new_view = View(kf.sTc, np.array([kf.obs[i] for i, _ in pairs]).reshape(-1, 2))
        old_view = View(old.sTc, np.array([old.obs[j] for _, j in pairs]).reshape(-1, 2))
        verdict = verify(self.camera, x, y, new_view, old_view, self.cfg.loop, self._rng)
        when = f"keyframe {k} ({kf.t_ns * 1e-9:.2f} s) to keyframe {c} ({old.t_ns * 1e-9:.2f} s)"
        found: dict[int, np.ndarray] = {}
        if verdict.S is not None:  # the guided search: the old visit's points where S puts the camera
            recent = k - self.cfg.loop.min_gap_keyframes
            at = (verdict.S @ Sim3.from_pose(kf.sTc)).pose()
            seen = self.retired.search(image, at, kf.sTc_ekf, self.points, k, exclude=set(kf.obs))
            found = {j: uv for j, uv in seen.items() if self.seen_by.get(j) and self.seen_by[j][-1] <= recent}
        confirmed = int(verdict.inliers.sum()) + len(found)
        if verdict.S is None or confirmed < self.cfg.loop.min_confirmed:
            self.loops.rejected += 1
            why = verdict.why or (f"{confirmed} points confirm it (its {int(verdict.inliers.sum())} inliers and "
                                  f"{len(found)} found by projection; need {self.cfg.loop.min_confirmed})")  # fmt: skip
            if len(self.loops.log) < 20:
                self.loops.log.append(f"back end: loop candidate {when} rejected: {why}")
            return
        assert verdict.S is not None
        chain = list(range(c, k + 1))
        poses = [Sim3.from_pose(self.keyframes[n].sTc) for n in chain]
        corrections = bend_chain(poses, verdict.S)
        moved = float(np.linalg.norm(corrections[-1](kf.sTc[:3, 3]) - kf.sTc[:3, 3]))
        for n, G, P in zip(chain, corrections, poses, strict=True):
            bent = G @ P
            self.keyframes[n].sTc = bent.pose()
            self.keyframes[n].ratio *= bent.s
        by_keyframe = dict(zip(chain, corrections, strict=True))
        for fid, kfs in self.seen_by.items():  # each point with the last keyframe that saw it
            if fid in self.points and kfs[-1] in by_keyframe and kfs[-1] != c:
                self.points[fid] = by_keyframe[kfs[-1]](self.points[fid])
        # the two visits' points, tied: the old ones join the new keyframe as points found again
        tied = {j: kf.obs[i] for (i, j), ok in zip(pairs, verdict.inliers, strict=True) if ok}
        if found:
            ids = list(found)
            uv = self._undistorted(np.array([found[j] for j in ids]))
            tied.update({j: uv[n] for n, j in enumerate(ids)})
        for j, uv_j in tied.items():
            if j not in kf.obs:
                kf.obs[j] = uv_j
                kf.revisits.add(j)
                self.seen_by[j].append(k)
        self.loops.found += 1
        if len(self.loops.log) < 20:
            self.loops.log.append(f"back end: loop closed, {when}: {int(verdict.inliers.sum())} of {len(pairs)} "
                                  f"matches verified and {len(found)} old points found by projection, scale "
                                  f"{verdict.S.s:.3f}, the new keyframe moved {moved:.3f}")  # fmt: skip

    def _resolve_chain(self, window: list[int]) -> None:
        """The chain's keyframes before ``window`` re-solved with the window held.

        A window whose parallax is enough holds a scale the early keyframes did not have: they
        were solved from windows of little parallax, which carried the EKF's take-off scale on.
        Every keyframe of the chain from its start that shares ``chain_resolve_min_shared``
        points with the window or with a keyframe already joined (walking back in time) joins
        one bundle adjustment with the window's keyframes held at their refined poses; each is
        then placed where it solved, and its ratio (the chain's scale over the EKF's) is the
        refined path over the EKF's path around it.
        """
        import gtsam

        chain = [k for k in range(len(self.keyframes)) if self.keyframes[k].map_id == self.map_id]
        early = [k for k in chain if k < window[0]]
        if not early or len(chain[chain.index(early[0]) :]) > self.cfg.chain_resolve_max:
            return
        joined = list(window)
        seen = set().union(*(self.keyframes[k].obs.keys() for k in window))
        for k in reversed(early):  # walking back: connected to what is already joined
            obs = self.keyframes[k].obs.keys() & self.points.keys()
            if len(obs & seen) < self.cfg.chain_resolve_min_shared:
                break
            joined.insert(0, k)
            seen |= obs
        free = [k for k in joined if k not in window]
        if not free:
            return
        pts = [fid for fid, c in self._views(joined).items() if c >= 2 and fid in self.points]
        X, L = _pose_key, _point_key
        graph, values = self._graph(joined, set(window), set(pts))
        for fid in pts:
            values.insert(L(fid), self.points[fid])
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(4 * self.cfg.iterations)
        t0 = time.perf_counter()
        try:
            optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
            result = optimizer.optimize()
        except RuntimeError:
            return
        finally:
            self.solve_s += time.perf_counter() - t0
        if optimizer.iterations() == 0:  # no step (an ill-conditioned system): nothing re-solved, counted
            self.stalled += 1
            return
        refined = {k: result.atPose3(X(k)).matrix() for k in joined}
        for n, k in enumerate(free):
            near = joined[max(0, n - 2) : n + 3]
            ref = sum(np.linalg.norm(refined[b][:3, 3] - refined[a][:3, 3]) for a, b in itertools.pairwise(near))
            ekf = sum(np.linalg.norm(self.keyframes[b].sTc_ekf[:3, 3] - self.keyframes[a].sTc_ekf[:3, 3])
                      for a, b in itertools.pairwise(near))  # fmt: skip
            kf = self.keyframes[k]
            kf.sTc, kf.solved = refined[k], True
            if ekf > 0:
                kf.ratio = float(ref / ekf)
        self.points.update({fid: result.atPoint3(L(fid)) for fid in pts})
        self.resolved_chains += 1
        self.resolved_keyframes += len(free)

    def _give_up_early_map(self) -> None:
        self.early_complete = True
        for f in self.frames:
            f.ekf_points = f.pixels = None

    def _join_early_map(self, solved: dict[int, np.ndarray]) -> None:
        """The early map joins the refined one (``solved``: the refined points to join against).

        A chain's first keyframes are held where the EKF put them, and every frame placed from
        them (until the first keyframe a bundle adjustment placed) moves with the EKF's motion
        at the EKF's scale of its time. That scale moves while the map's first depths converge:
        on the MH_03 replay the take-off's frames were 11 % larger than the map after it
        (docs/frontend.md, "The early map"). Once a window that still holds the chain's first
        solved keyframe has ``early_map_parallax`` the early map is complete (a later window no
        longer sees it, and it then stays the EKF's: ``_give_up_early_map``), and it joins when
        the chain ends (:meth:`join_early_map`). Each such frame takes a scale: from its
        resection against the points it saw (:meth:`_resection_scales`), or, where no frame's
        resection determines one, from the similarity that maps the EKF's points it saw onto
        their refined estimates, smoothed in time (``early_map_smoothing_s``): the EKF's camera
        is right relative to its own map of the same instant where that map has converged. Only
        the scales are used: each early frame's position is the EKF's steps, scaled, summed
        back from the first frame that solved keyframes place (no step there); its orientation
        is the EKF's as its keyframe places it (unchanged). One exception: a frame whose own EKF
        position is off the path the EKF's steps make around it (MonoSLAM's first step after a
        map starts in motion, its depths still the prior: on the real KITTI clip 0.73 of the
        truth's 0.43) and whose resection lies on that path is placed at its resection
        (:func:`early_map.glitches`, ``early_map_glitch``; counted in the log). A frame that saw fewer than
        ``early_map_min_points`` of the points weighs nothing; when none saw enough, nothing
        joins; a join whose scales jump from the solved keyframes' after it beyond
        ``max_scale_jump`` is refused (logged).
        """
        early_at = [
            n
            for n, f in enumerate(self.frames)
            if f.ekf_points is not None
            and not self.keyframes[f.keyframe].solved
            and self.keyframes[f.keyframe].map_id == self.map_id
        ]
        early = [self.frames[n] for n in early_at]
        anchor = early_at[-1] + 1 if early_at else len(self.frames)
        if anchor >= len(self.frames) or not self.keyframes[self.frames[anchor].keyframe].solved:
            self._give_up_early_map()
            return  # no frame placed by solved keyframes right after the early ones to join at
        later = self.frames[anchor]
        placed = self.keyframes[later.keyframe].place(later.sTc_ekf)
        turn = placed[:3, :3] @ later.sTc_ekf[:3, :3].T  # the EKF's frame into the chain's, at the anchor
        resected, centres = (self._resection_scales(early, solved, turn) if self.cfg.early_map_resection > 0
                             else (None, np.full((len(early), 3), np.nan)))  # fmt: skip
        # each early frame's scale, once: from the resections where any determines one (a frame
        # they leave undetermined, in a hover, takes the nearest one's: it barely moves), else
        # from the points' similarities
        if resected is not None and np.isfinite(resected).any():
            have = np.flatnonzero(np.isfinite(resected))
            scale = [float(resected[have[np.argmin(np.abs(have - n))]]) for n in range(len(early))]
        else:
            fitted = self._similarity_scales(early, solved)
            if fitted is None:
                self._give_up_early_map()
                return
            have, scale = fitted
        self._give_up_early_map()  # done: the EKF's points are no longer needed
        # the join's scales must stay within the bound a solve's own scale may jump of the scale
        # of the solved keyframes that take over from them (else the early map's points and its
        # camera disagree, and the join has no evidence to move the frames by)
        chain_ratio = self.keyframes[later.keyframe].ratio
        worst = int(max(have, key=lambda n: abs(np.log(scale[n] / chain_ratio))))
        if jumped(scale[worst], chain_ratio, self.cfg.max_scale_jump):
            self.early_refused.append((early[worst].t_ns, scale[worst], chain_ratio))
            self.missed_early = True  # (the chain has ended: no later window re-solves it)
            return

        # the EKF's steps, scaled, summed back from the anchor: the first frame after them,
        # placed by solved keyframes (so the join has no step there)
        offsets = np.zeros((len(early), 3))
        offset = np.zeros(3)
        for n in reversed(range(len(early))):
            f = early[n]
            offset = offset - scale[n] * (later.sTc_ekf[:3, 3] - f.sTc_ekf[:3, 3])
            offsets[n] = offset
            later = f
        # a frame whose own EKF pose is off the path the EKF's steps make around it: at its resection
        at = placed[:3, 3]
        t_s = np.array([f.t_ns for f in early], np.float64) * 1e-9
        off_path = glitches(t_s, at + offsets @ turn.T, centres, self.frames[anchor].t_ns * 1e-9, at,
                            self.cfg.early_map_glitch)  # fmt: skip
        offsets[off_path] = (centres[off_path] - at) @ turn
        for f, offset in zip(early, offsets, strict=True):
            f.joined = _Joined(anchor, offset)
        self.early_joined += len(early)
        self.early_resected += int(off_path.sum())

    def _similarity_scales(self, early: list[_Frame], solved: dict[int, np.ndarray]
                           ) -> tuple[np.ndarray, list[float]] | None:  # fmt: skip
        """Each early frame's scale from the similarities that map the EKF's points it saw onto
        the ``solved`` ones (:func:`early_map.robust_similarity`, for the frames that saw
        ``early_map_min_points`` of them), Gaussian-smoothed in time (``early_map_smoothing_s``);
        with the indices of the frames that had a fit. None when none had one."""
        fit_at, log_scales = [], []
        for n, f in enumerate(early):
            assert f.ekf_points is not None
            ids = [i for i in f.ekf_points if i in solved]
            if len(ids) >= self.cfg.early_map_min_points:
                x, y = np.array([f.ekf_points[i] for i in ids]), np.array([solved[i] for i in ids])
                S = robust_similarity(x, y)
                if S is not None:
                    fit_at.append(n)
                    log_scales.append(np.log(S[2]))
        if not fit_at:
            return None
        at = np.array([early[n].t_ns for n in fit_at], np.float64) * 1e-9
        scale = []
        for f in early:
            logw = -0.5 * ((f.t_ns * 1e-9 - at) / self.cfg.early_map_smoothing_s) ** 2
            w = np.exp(logw - logw.max())
            scale.append(float(np.exp(w @ np.array(log_scales) / w.sum())))
        return np.array(fit_at), scale

    def _resection_scales(self, early: list[_Frame], solved: dict[int, np.ndarray], turn: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Each early frame's scale from resections, and its resected centre (N x 3, NaN rows
        where it has none): every early frame that saw
        ``early_map_min_points`` of the ``solved`` points is placed against them
        (:func:`early_map.resected_centre`, from the pose the EKF gives it), and the EKF's
        positions around each frame (turned into the chain's frame by ``turn``) are fitted to
        those camera centres (:func:`early_map.moving_scale`, over ``early_map_smoothing_s``).
        NaN where no fit determines the scale to ``early_map_resection`` (a hover)."""
        cam = self.camera
        K = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
        t, x, y = [], [], []
        centres = np.full((len(early), 3), np.nan)
        for n, f in enumerate(early):
            ids = [i for i in (f.pixels or {}) if i in solved]
            if len(ids) < self.cfg.early_map_min_points:
                continue
            assert f.pixels is not None
            centre = resected_centre(np.array([solved[i] for i in ids], np.float64),
                                     np.array([f.pixels[i] for i in ids], np.float64), K,
                                     self.keyframes[f.keyframe].place(f.sTc_ekf), self.cfg.early_map_min_points,
                                     3.0 * self.cfg.pixel_sigma)  # fmt: skip
            if centre is not None:
                centres[n] = centre
                t.append(f.t_ns * 1e-9)
                x.append(turn @ f.sTc_ekf[:3, 3])
                y.append(centre)
        queries = np.array([f.t_ns * 1e-9 for f in early])
        scales = moving_scale(np.array(t), np.array(x), np.array(y), queries, self.cfg.early_map_smoothing_s,
                              self.cfg.early_map_resection)  # fmt: skip
        return scales, centres

    def adjust_all(self) -> None:
        """The final bundle adjustment: for each map, every keyframe a window solved, those the
        windows held at the EKF's take-off that see ``early_map_min_points`` of the points, and
        every refined point two of them saw, in one Levenberg-Marquardt of at most
        ``final_iterations``, ``fixed`` keyframes in the middle held (the gauge and the scale);
        a map of at most ``fixed + 1`` such keyframes stays as the windows left it. The windows
        each saw 30 keyframes; this sees the whole map, so a revisit tied by
        points found again (re-detection) also corrects the keyframes between the two visits,
        as a bundle adjustment after ORB-SLAM's loop closure does. Rule 1 of the front end's
        health applies: a result whose path over the map's keyframes moved by more than
        ``max_scale_jump`` is not taken. A map that ended is adjusted with its own points
        (``ended_maps``: each map's feature ids start at 0, and until 2026-12-24 every map was
        adjusted against the last map's points). Run once, when the run ends (``InlineBackend.finish``)."""
        import gtsam

        if self.cfg.final_iterations == 0:
            return
        X, L = _pose_key, _point_key
        for m in sorted({kf.map_id for kf in self.keyframes}):
            t0 = time.perf_counter()
            kfs = [k for k, kf in enumerate(self.keyframes) if kf.map_id == m and kf.solved]
            if not kfs:
                continue
            points, refined = self._map_points(m)
            pts = {fid for fid, c in self._views(kfs).items() if c >= 2 and fid in refined and fid in points}
            # the keyframes the windows held at the EKF's poses join (their take-off scale is the
            # EKF's, still converging); the gauge is held in the middle of the map instead
            enough = self.cfg.early_map_min_points
            held_at_ekf = [k for k, kf in enumerate(self.keyframes)
                           if kf.map_id == m and not kf.solved and len(kf.obs.keys() & pts) >= enough]  # fmt: skip
            kfs = sorted(kfs + held_at_ekf)
            if len(kfs) <= self.cfg.fixed + 1:
                continue
            near = self._near_points(kfs, pts, points)
            pts -= near
            mid = (len(kfs) - self.cfg.fixed) // 2
            held = set(kfs[mid : mid + self.cfg.fixed])
            graph, values = self._graph(kfs, held, pts)
            for fid in pts:
                values.insert(L(fid), points[fid])
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(self.cfg.final_iterations)
            params.setRelativeErrorTol(self.cfg.relative_tol)
            try:
                optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
                result = optimizer.optimize()
            except RuntimeError:  # an indeterminate system: the windows' solution stands
                self.final_log.append(f"back end: the final bundle adjustment of map {m} failed: the windows' stand")
                continue
            before = np.array([self.keyframes[k].sTc[:3, 3] for k in kfs])
            after = np.array([result.atPose3(X(k)).translation() for k in kfs])
            path = float(np.linalg.norm(np.diff(after, axis=0), axis=1).sum())
            ratio = path / max(float(np.linalg.norm(np.diff(before, axis=0), axis=1).sum()), 1e-12)
            moved = float(np.sqrt(np.mean(np.sum((after - before) ** 2, axis=1))))
            line = (f"back end: final bundle adjustment of map {m}: {len(kfs)} keyframes, {len(pts)} points, "
                    f"error {graph.error(values):.0f} -> {graph.error(result):.0f}, keyframes moved {moved:.4f} "
                    f"RMS, path x{ratio:.3f}, {time.perf_counter() - t0:.1f} s")  # fmt: skip
            if near:
                line += f" ({len(near)} points left out at a keyframe centre or behind it)"
            if optimizer.iterations() == 0:
                line += ": took no step (Levenberg-Marquardt could not lower the error)"
            if jumped(ratio, 1.0, self.cfg.max_scale_jump):
                self.final_log.append(f"{line}: not taken (beyond {self.cfg.max_scale_jump:g}x)")
                continue
            for k in kfs:
                self.keyframes[k].sTc = result.atPose3(X(k)).matrix()
            points.update({fid: result.atPoint3(L(fid)) for fid in pts})
            self.final_log.append(line)

    def _near_points(self, kfs: list[int], pts: set[int], points: dict[int, np.ndarray]) -> set[int]:
        """The points of ``pts`` that a keyframe of ``kfs`` sees closer than ``min_point_depth``
        of its median point depth, or behind it (depth along its optical axis)."""
        near: set[int] = set()
        if self.cfg.min_point_depth <= 0:
            return near
        for k in kfs:
            kf = self.keyframes[k]
            ids = [fid for fid in kf.obs if fid in pts]
            if not ids:
                continue
            sRc, s_c = kf.sTc[:3, :3], kf.sTc[:3, 3]
            depth = (np.array([points[fid] for fid in ids]) - s_c) @ sRc[:, 2]
            bound = self.cfg.min_point_depth * float(np.median(depth))
            near.update(fid for fid, d in zip(ids, depth, strict=True) if d <= bound)
        return near

    def _map_points(self, m: int) -> tuple[dict[int, np.ndarray], set[int]]:
        """Map ``m``'s points and the ids a bundle adjustment refined."""
        if m == self.map_id:
            return self.points, self.refined
        return self.ended_maps[m].points, self.ended_maps[m].refined

    def _places(self, m: int) -> MapPlaces:
        """Map ``m`` as another map sees it (:class:`~mono_slam.frontend.loop.MapPlaces`), in its
        own frame: its refined points, their descriptors, the keyframes a bundle adjustment placed
        and their keypoints."""
        descriptors = self.loops.descriptors if m == self.map_id else self.ended_maps[m].descriptors
        points, refined = self._map_points(m)
        views = {k: (kf.sTc, kf.keypoints) for k, kf in enumerate(self.keyframes)
                 if kf.map_id == m and kf.solved and kf.keypoints is not None}  # fmt: skip
        return MapPlaces({i: points[i] for i in refined if i in points}, descriptors, views)

    def join_maps(self, origin_ns: int = 0) -> list[int]:
        """Each map joins the maps before it where its keyframes recognise their places
        (:func:`~mono_slam.frontend.loop.join_maps`; the maps before: the last one, with those it
        joined, in their first map's frame). Returns the maps that joined; their frames come out
        in the frame they joined (:meth:`trajectory`). Run once, when the run ends, after the
        final bundle adjustment (each map as its own adjustment left it)."""
        if not (self.cfg.loop.enabled and self.cfg.loop.join_maps):
            return []
        joined: list[int] = []
        group = [0]  # the maps of one frame, ending with the last map
        for m in range(1, self.map_id + 1):
            olds = [self._places(g).mapped(self.map_similarity.get(g, Sim3.identity())) for g in group]
            new = self._places(m)
            start = min((kf.t_ns for kf in self.keyframes if kf.map_id == m), default=None)
            if start is None or not new.views:
                group = [m]
                continue
            join = loop.join_maps(self.camera, new, olds, self.cfg.loop, self._rng)
            when = f"map {m} (from {(start - origin_ns) * 1e-9:.2f} s)"
            if join.S is None:
                self.join_log.append(f"back end: {when} did not join the map before ({join.why})")
                group = [m]
                continue
            self.map_similarity[m] = join.S
            group.append(m)
            joined.append(m)
            if not join.verified(self.cfg.loop):
                self.unverified_joins.append((m, start, join.S.s, join.scale_sigma))
            self.join_log.append(f"back end: {when} joined the map before: {len(join.keyframes)} of its keyframes "
                                 f"placed there by their keypoints agree ({join.resected} placed), seeing "
                                 f"{join.points} of its points; scale {join.S.s:.3f} +- {100 * join.scale_sigma:.1f} %"
                                 f"{'' if join.verified(self.cfg.loop) else ' (not verified)'}")  # fmt: skip
        return joined

    def join_early_map(self) -> None:
        """The current chain's early map joins its refined map (``_join_early_map``), against the
        points the chain's solved keyframes saw from directions ``early_map_min_angle_deg``
        apart. Called when the chain ends: at a new map, and when the run ends, after the final
        bundle adjustment (``InlineBackend.finish``), so that the join sees the map at its best."""
        if not self.early_complete:  # never had the parallax while the window held the early map
            return
        seen = set().union(*(f.pixels or f.ekf_points or {} for f in self.frames if f.ekf_points is not None))
        solved = {fid: self.points[fid] for fid in seen if fid in self.refined and fid in self.points}
        centres = {k: kf.sTc[:3, 3] for k, kf in enumerate(self.keyframes) if kf.map_id == self.map_id and kf.solved}
        self._join_early_map(self._well_triangulated(solved, centres))

    def health(self, origin_ns: int = 0) -> FrontendHealth:
        """The verdict on the scale this back end hands on (:func:`~mono_slam.frontend.health.assess`),
        and not to be trusted where a map joined the one before at a scale the join does not
        know to ``loop.join_max_scale_sigma`` (its frames carry that scale, unverified)."""
        verdict = assess(self.history, self.cfg.max_disagreement, self.cfg.disagreement_solves,
                         self.cfg.low_parallax, origin_ns)  # fmt: skip
        verdict = replace(verdict, loops_closed=self.loops.found, loop_candidates_rejected=self.loops.rejected,
                          maps_joined=len(self.map_similarity),
                          unverified_joins=len(self.unverified_joins))  # fmt: skip
        if not self.unverified_joins:
            return verdict
        at = ", ".join(f"map {m} from {(t - origin_ns) * 1e-9:.2f} s at {s:.3f} +- {100 * sigma:.1f} %"
                       for m, t, s, sigma in self.unverified_joins)  # fmt: skip
        why = (f"{len(self.unverified_joins)} map(s) joined the map before at a scale known to more than "
               f"{100 * self.cfg.loop.join_max_scale_sigma:g} % ({at}): not verified")  # fmt: skip
        return replace(verdict, trusted=False, why=f"{verdict.why}; {why}" if verdict.why else why)

    def log_lines(self, origin_ns: int = 0) -> list[str]:
        """The run's log: what was kept, solved, found and refused, and in how long."""
        # the degenerate points left out of the solves, and the solves that took no step
        left_out = f"{len(self.near_points)} points left out at a keyframe centre or behind it; " * bool(
            self.near_points
        )
        left_out += f"{len(self.seen_once)} points found again left out of a window that saw them once; " * bool(
            self.seen_once
        )
        left_out += f"{self.stalled} solves took no step; " * bool(self.stalled)
        head = (f"back end: {len(self.keyframes)} keyframes, {self.solves} bundle adjustments, {self.solve_s:.1f} s; "
                f"{self.revisits} observations of retired points found again ({len(self.retired)} retired), "
                f"{self.search_s:.1f} s; {self.rejected} rejected (scale jump beyond {self.cfg.max_scale_jump:g}x); "
                f"{left_out}{self.early_joined} early frames joined to the refined map"
                f"{f' ({self.early_resected} at their resection)' if self.early_resected else ''}"
                f"{f' ({len(self.early_refused)} joins refused)' if self.early_refused else ''}; "
                f"{self.resolved_keyframes} early keyframes "
                f"re-solved with a later window; {self.loops.found} loops closed, "
                f"{self.loops.rejected} candidates rejected, {self.loop_s:.1f} s")  # fmt: skip
        joins = [f"back end: the early map did not join: at {(t - origin_ns) * 1e-9:.2f} s the join gave a scale of "
                 f"{at:.3f} against the {chain:.3f} of the solved keyframes after it (beyond "
                 f"{self.cfg.max_scale_jump:g}x): its frames stay the EKF's"
                 for t, at, chain in self.early_refused]  # fmt: skip
        return [head, *joins, *self.final_log, *self.join_log, *self.loops.log, *self.refusals(origin_ns)]

    def refusals(self, origin_ns: int = 0, at_most: int = 20) -> list[str]:
        """A log line for each rejected solve (the first ``at_most``): when, and its jump."""
        lines: list[str] = []
        last: dict[int, float] = {}
        for s in self.history:
            if s.accepted:
                last[s.map_id] = s.ratio
            elif len(lines) < at_most:
                was = last.get(s.map_id, float("nan"))
                lines.append(f"back end: refused the bundle adjustment at {(s.t_ns - origin_ns) * 1e-9:.2f} s: its "
                             f"scale against the EKF's went {was:.3f} -> {s.ratio:.3f} (beyond "
                             f"{self.cfg.max_scale_jump:g}x)")  # fmt: skip
        return lines

    @property
    def rejected(self) -> int:
        return sum(not s.accepted for s in self.history)

    def latest(self) -> tuple[float, float]:
        """The current chain's scale against the EKF's and the last solve's parallax (NaN if none)."""
        if not self.keyframes or self.keyframes[-1].map_id != self.map_id:
            return float("nan"), float("nan")
        solve = next((s for s in reversed(self.history) if s.map_id == self.map_id), None)
        return self.keyframes[-1].ratio, solve.parallax if solve is not None else float("nan")

    def _local_ratios(self) -> list[float]:
        """For each keyframe, the chain's scale over the EKF's between it and the next: the
        refined path over the EKF's across ``local_ratio_keyframes`` keyframe steps each side
        within one map (0: the keyframe's own ratio, its window's). The EKF's scale moves
        within a window (by 15 % in the MH_05 replay's take-off, docs/frontend.md), and the
        frames between two keyframes are the EKF's motion at this scale."""
        n = self.cfg.local_ratio_keyframes
        ratios = [kf.ratio for kf in self.keyframes]
        if n == 0:
            return ratios
        steps_ref = np.zeros(len(self.keyframes))  # step k: keyframe k to k + 1 (0 across maps)
        steps_ekf = np.zeros(len(self.keyframes))
        for k, (a, b) in enumerate(itertools.pairwise(self.keyframes)):
            if a.map_id == b.map_id:
                steps_ref[k] = np.linalg.norm(b.sTc[:3, 3] - a.sTc[:3, 3])
                steps_ekf[k] = np.linalg.norm(b.sTc_ekf[:3, 3] - a.sTc_ekf[:3, 3])
        for k, kf in enumerate(self.keyframes[:-1]):
            if steps_ekf[k] == 0.0:
                continue
            near = [j for j in range(max(k - n, 0), min(k + n + 1, len(self.keyframes) - 1))
                    if self.keyframes[j].map_id == kf.map_id and steps_ekf[j] > 0]  # fmt: skip
            ekf = float(steps_ekf[near].sum())
            if ekf > 0:
                ratios[k] = float(steps_ref[near].sum()) / ekf
        return ratios

    def trajectory(self) -> Trajectory:
        """Every frame it was given: keyframes refined; a frame between two keyframes of one map
        placed by the EKF's motion from each (at the chain's scale) and blended by time, so that
        the output has no step where a keyframe's refinement starts (the filters downstream
        would take a step for motion)."""
        if not self.frames:
            return Trajectory.empty()
        n_frames = len(self.frames)
        positions = np.empty((n_frames, 3))
        R_a, R_b = np.empty((n_frames, 3, 3)), np.empty((n_frames, 3, 3))
        w = np.zeros(n_frames)  # 0: placed from its keyframe alone
        local = self._local_ratios()
        for n, f in enumerate(self.frames):
            a = self.keyframes[f.keyframe]
            b = self.keyframes[f.keyframe + 1] if f.keyframe + 1 < len(self.keyframes) else None
            if b is None or b.map_id != a.map_id or f.t_ns == a.t_ns:
                Pa = a.place(f.sTc_ekf)
                R_a[n] = R_b[n] = Pa[:3, :3]
                positions[n] = Pa[:3, 3]
                continue
            Pa, Pb = a.place(f.sTc_ekf, local[f.keyframe]), b.place(f.sTc_ekf, local[f.keyframe])
            R_a[n] = Pa[:3, :3]
            w[n] = (f.t_ns - a.t_ns) / (b.t_ns - a.t_ns)
            positions[n] = (1.0 - w[n]) * Pa[:3, 3] + w[n] * Pb[:3, 3]
            R_b[n] = Pb[:3, :3]
        # the orientations slerped from a to b by w, all at once (scipy's Slerp between two
        # rotations, as a product of rotations: a Rotation per frame cost 0.5 ms)
        rot_a = Rotation.from_matrix(R_a)
        blend = np.flatnonzero(w > 0)
        quats = rot_a.as_quat()
        if blend.size:
            ra, rb = rot_a[blend], Rotation.from_matrix(R_b[blend])
            quats[blend] = (ra * Rotation.from_rotvec((ra.inv() * rb).as_rotvec() * w[blend, None])).as_quat()
        joined = [(n, f.joined) for n, f in enumerate(self.frames) if f.joined is not None]
        if joined:  # its orientation as placed; its position from its anchor's
            placed = Rotation.from_quat(quats[[j.anchor for _, j in joined]]).as_matrix()
            for (n, j), wRa in zip(joined, placed, strict=True):
                turn = wRa @ self.frames[j.anchor].sTc_ekf[:3, :3].T
                positions[n] = positions[j.anchor] + turn @ j.offset
        if self.map_similarity:  # a map that joined another one comes out in that one's frame
            of_map = np.array([self.keyframes[f.keyframe].map_id for f in self.frames])
            for m, S in self.map_similarity.items():
                sel = of_map == m
                positions[sel] = S(positions[sel])
                quats[sel] = (Rotation.from_matrix(S.R) * Rotation.from_quat(quats[sel])).as_quat()
        return Trajectory(np.array([f.t_ns for f in self.frames], np.int64), positions, quats, "slam", "cam0")
