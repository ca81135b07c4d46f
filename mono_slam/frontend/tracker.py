"""The inverse-depth EKF MonoSLAM loop with 1-point RANSAC (Civera et al. 2008, 2010).

Per frame, as a recipe:

1. ``predict``: constant-velocity camera motion (``MonoSlamState.predict``); where the
   orientation measured from the last frame's inliers, followed into this one, disagrees
   with it (a hand's jerk), the prediction is corrected by it (``prior``:
   :mod:`mono_slam.frontend.rotation_prior`); across a gap of frames, by the gyroscope's
   rotation when the pose source has one (:meth:`Tracker.bridge`), and between frames without
   one by its mean rate, a measurement of the angular velocity
   (``MonoSlamState.update_angular_rate``);
2. ``search``: every feature predicted to be in view is looked for by NCC inside its
   95 % innovation ellipse (``mono_slam.frontend.matching.search``), with its first-view patch
   warped to the predicted view (``mono_slam.frontend.patches``);
3. ``one_point_ransac``: hypotheses from single matches (a state update with that match
   alone); the one whose predictions fit the matches best wins (MSAC: most matches
   within ``inlier_px``, and among those the smallest errors); its inliers make the
   "low-innovation" update; when they explain fewer than half of the matches (after a gap
   of frames), a pose from the matches of known depth (P3P) is one more hypothesis, its
   update re-linearised from its pose (``MonoSlamState.update_features_iterated``);
4. ``rescue``: the other matches are predicted again from the updated state and kept if
   their Mahalanobis distance passes chi2(2, 0.99); they make a second update;
   If the inliers are fewer than ``widen_below`` of the visible features, steps 1-4 run again
   from the last frame's state with the motion noise times ``widen`` and without the
   gyroscope's rate (a fast flight's accelerations leave the default prediction's search
   regions), and the better try stands;
5. ``manage``: features that fail too often or fall behind the camera are deleted,
   well-estimated ones are converted to XYZ (linearity index < 0.1), and new corners are
   detected (Shi-Tomasi) in image regions without features until ``target`` are visible.

All features are projected together (``MonoSlamState.project_batch``) and the covariance
work uses the sparse measurement rows, so a frame costs O(n^2 m) for n state entries and
m matches; ``FrameStats.times`` says where each frame's time went.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np

from mono_slam.datasets.camera import Pinhole
from mono_slam.datasets.errors import InputError
from mono_slam.datasets.ranges import bounded
from mono_slam.frontend.geometry import (
    linearity_index,
    matrix_to_quat,
    project_many,
    quat_to_matrix,
)
from mono_slam.frontend.matching import search, search_batch
from mono_slam.frontend.patches import Patch, predict_templates
from mono_slam.frontend.rotation_prior import chi2_3_quantile, follow, robust_rotation, shrink
from mono_slam.frontend.state import BatchProjection, Feature, MonoSlamState

CHI2_2_99 = 9.21
STEPS = ("predict", "prior", "project", "match", "ransac", "update", "manage")
MAX_PATCH = 63  # px: a template beyond this is no feature of a 752x480 image (and costs its square per match)


# A feature's depth is known once the EKF has its inverse depth to this fraction of itself.
MAX_RELATIVE_DEPTH_SIGMA = 0.25


@dataclass
class TrackerConfig:
    target_features: int = 40  # visible features kept in the map
    max_new_per_frame: int = 6
    patch: int = 11  # template size (odd)
    warp_patches: bool = True  # warp each template to the predicted view
    # the active search: "compiled" (matching.search_batch, all features in one call) or
    # "reference" (matching.search, one OpenCV matchTemplate per feature): equal to ~1e-6 in score
    matching: Literal["compiled", "reference"] = "compiled"
    sigma_pixel: float = 1.0
    # a new feature's inverse-depth prior (Civera et al. 2008: rho0 = 0.1, sigma_rho = 0.5,
    # which covers depths from 1/(0.1 + 2 * 0.5) = 0.9 to infinity at 95 %)
    rho0: float = bounded(0.1, 0.0, low_open=True)
    sigma_rho: float = bounded(0.5, 0.0, low_open=True)
    sigma_accel: float = 4.0  # m/s^2 in SLAM units, white linear acceleration
    sigma_alpha: float = 6.0  # rad/s^2, white angular acceleration
    # the rotation prior (mono_slam.frontend.rotation_prior): the orientation measured from the
    # last frame's inliers followed by LK corrects the prediction when their disagreement
    # (NIS, 3 dof) is beyond this quantile; the measurement's sigma per axis
    rotation_prior: bool = True
    prior_gate: float = bounded(0.9, 0.0, 0.9999, low_open=True)
    prior_sigma_deg: float = bounded(0.2, 0.0, low_open=True)
    # the prior also on a frame whose angular velocity the gyroscope measured (rate): it corrected
    # none of the 3617 such frames of the MH_01 replay, and costs 2.5-3.5 ms a frame
    prior_with_rate: bool = False
    # a frame whose inliers (low-innovation + rescued) are fewer than widen_below of the visible
    # features is tracked again from the last frame's state with the motion noise (sigma_accel,
    # sigma_alpha) times widen; the try with more inliers stands (0: never). A fast flight's
    # accelerations leave the default prediction's search regions (docs/frontend.md, "Fast")
    widen_below: float = bounded(0.5, 0.0, 1.0)
    widen: float = bounded(2.0, 1.0, low_open=True)
    # a gap of frames bridged by the gyroscope (mono_slam.frontend.gyro): its rotation over the
    # gap is a measurement of the orientation, with this sigma per axis per second of the gap
    # (a residual bias of 0.026 rad/s allowed for; the estimate came within 0.001 rad/s of a
    # render's bias in bench_frontend_health.py)
    gyro_sigma_deg_s: float = bounded(1.5, 0.0, low_open=True)
    # the gyroscope's mean rate between two frames without a gap (frontend.gyro_frames): a
    # measurement of the angular velocity with this sigma per axis
    gyro_rate_sigma_deg_s: float = bounded(1.5, 0.0, low_open=True)
    min_ncc: float = bounded(0.8, 0.0, 1.0, low_open=True)
    inlier_px: float = 3.0  # px: a low-innovation inlier of a 1-point hypothesis (MSAC threshold)
    hypotheses: int = 30
    max_failure_ratio: float = bounded(0.5, 0.0, 1.0, low_open=True)
    min_attempts: int = 10
    linearity_threshold: float = 0.1
    # when the best 1-point hypothesis explains fewer than pnp_below of the matches, a camera
    # pose from the matches of known depth (P3P RANSAC, at least pnp_min_points) is one more;
    # it wins if it explains more of them and at least pnp_below (docs/frontend.md, "Gaps")
    pnp_hypothesis: bool = True
    pnp_below: float = bounded(0.5, 0.0, 1.0)
    pnp_min_points: int = bounded(6, 4)
    max_features: int = 80  # bounds the state: 13 + 6 * 80 entries at most
    max_unseen_frames: int = 20  # a feature out of view this long leaves the map
    min_corner_distance: int = 25  # px between a new corner and any predicted feature
    # Shi-Tomasi quality level, relative to the cell's best
    min_corner_quality: float = bounded(0.01, 0.0, 1.0, low_open=True)
    grid: tuple[int, int] = (8, 6)  # cells (columns, rows) for new corners: one per empty cell
    # a frame is tracked when its inliers (low-innovation + rescued) number at least
    # min_tracked_inliers and min_tracked_fraction of the visible features
    min_tracked_inliers: int = 5
    min_tracked_fraction: float = bounded(0.2, 0.0, 1.0)
    seed: int = bounded(0, 0)

    def __post_init__(self) -> None:
        if self.patch < 3 or self.patch % 2 == 0 or self.patch > MAX_PATCH:
            raise InputError(f"'frontend.tracker.patch': an odd number of pixels from 3 to {MAX_PATCH}, got "
                             f"{self.patch}")  # fmt: skip


@dataclass
class FeatureInfo:
    patch: Patch
    attempts: int = 0
    matches: int = 0
    unseen: int = 0  # consecutive frames out of view


@dataclass(frozen=True)
class Kept:
    """What :meth:`Tracker._keep` keeps of the tracker before a try at a frame."""

    x: np.ndarray
    P: np.ndarray
    counts: dict[int, tuple[int, int]]  # feature id: (attempts, matches)
    counters: tuple[int, int, int, int]  # prior_fired, pnp_used, gyro_bridged, gyro_rated
    streams: tuple[Mapping[str, Any], Mapping[str, Any]]  # the states of rng and prior_rng


@dataclass
class Retired:
    """A feature the tracker removed: its first-view patch and its last point in W (the
    back end's map of retired points looks for it again: mono_slam.frontend.backend)."""

    id: int
    patch: Patch
    p_w: np.ndarray
    left_view: bool  # it left the view (or made room); False: it kept failing to match


@dataclass
class FrameStats:
    t_ns: int
    visible: int
    matched: int
    inliers: int
    rescued: int
    features: int
    state_size: int
    new: int
    times: dict[str, float] = field(default_factory=dict)  # seconds per step (STEPS)
    tracked: bool = True  # enough inliers (TrackerConfig.min_tracked_*), or the first frame of a map
    sigma_position: float = float("nan")  # the EKF's camera position sigma (RMS over axes, SLAM units)
    known_inliers: int = 0  # inliers whose depth the EKF knows (Tracker.depth_known): what holds the scale
    behind_inliers: int = 0  # inliers the EKF knows to be behind the camera (Tracker.known_behind): a mirrored map


@dataclass
class Visible:
    """The features predicted in view: their rows of the batch projection, pixels, S."""

    proj: BatchProjection
    rows: np.ndarray  # row of each visible feature in ``proj``
    S: np.ndarray  # (k, 2, 2) innovation covariances

    @property
    def ids(self) -> list[int]:
        return [int(i) for i in self.proj.ids[self.rows]]

    def __len__(self) -> int:
        return int(self.rows.size)


@dataclass
class FrameView:
    """What the last frame saw, for drawing: predictions, matches and their verdicts."""

    uv: np.ndarray  # (k, 2) predicted pixels of the visible features
    S: np.ndarray  # (k, 2, 2)
    ids: list[int]
    matches: dict[int, np.ndarray]
    inliers: set[int]
    rescued: set[int]
    new: list[np.ndarray]


@dataclass
class Tracker:
    cam: Pinhole
    cfg: TrackerConfig = field(default_factory=TrackerConfig)
    state: MonoSlamState = field(default_factory=MonoSlamState.at_rest)
    info: dict[int, FeatureInfo] = field(default_factory=dict)
    t_last: int | None = None

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.cfg.seed)
        # the prior's RANSAC draws from its own stream: the tracker's own draws stay those of a
        # run without the prior, so frames it leaves alone are tracked as they were
        self.prior_rng = np.random.default_rng([self.cfg.seed, 1])
        self.prior_nis = chi2_3_quantile(self.cfg.prior_gate)  # the NIS beyond which the prior corrects
        self._times: dict[str, float] = {}
        self._inliers: set[int] = set()
        self._rescued: set[int] = set()
        self._new: list[np.ndarray] = []
        self.view: FrameView | None = None
        # the last frame's half-resolution image and its inliers' pixels, for the rotation prior
        self.last_frame: tuple[np.ndarray, dict[int, np.ndarray]] | None = None
        self.prior_fired = 0  # frames whose prediction the rotation prior corrected
        self.pnp_used = 0  # frames whose inliers came from the P3P hypothesis
        self.gyro_bridged = 0  # frames whose orientation the gyroscope's rotation over a gap corrected
        self.gyro_rated = 0  # frames whose angular velocity the gyroscope's mean rate since the last frame corrected
        self.widened = 0  # frames tracked again with a wider prediction (widen_below)
        self.widened_kept = 0  # of which the wider try had more inliers and stands
        self.retired: list[Retired] = []  # the features the last frame removed from the map
        # where _keep copies the covariance: two buffers reused frame after frame (the first try
        # and, while it is kept, the wider one). A fresh array each frame cost 1.3-2 ms here,
        # writing memory the process had not touched yet; the copy itself takes 0.05
        self._kept_buffers = [np.empty(0), np.empty(0)]

    @contextmanager
    def _timed(self, step: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._times[step] = self._times.get(step, 0.0) + time.perf_counter() - t0

    # ------------------------------------------------------------------------- the recipe
    def process(self, t_ns: int, image: np.ndarray, turn: np.ndarray | None = None,
                rate: np.ndarray | None = None) -> FrameStats:  # fmt: skip
        """Track one frame. ``turn``: the camera's rotation since the last frame (``c0Rc1``)
        measured by other means (the gyroscope, over a gap of frames: :mod:`~mono_slam.frontend.gyro`);
        ``rate``: the camera's mean angular velocity since the last frame (rad/s, camera frame;
        the gyroscope, between frames without a gap)."""
        self._times = {}
        first = self.t_last is None or not self.state.features  # a new map: its pose is the origin
        dt = (t_ns - self.t_last) * 1e-9 if self.t_last is not None else None
        last = self._keep(0) if dt is not None and not first and self.cfg.widen_below > 0 else None
        small = np.empty(0)
        if self.cfg.rotation_prior:
            with self._timed("prior"):
                small = shrink(image)
        visible, matches, inliers, rescued = self._track(image, small, dt, turn, rate, first, 1.0)
        if last is not None and inliers + rescued < self.cfg.widen_below * len(visible):
            # the prediction missed: the same frame again from the last state, predicted wider
            self.widened += 1
            tried = self._keep(1), (visible, matches, inliers, rescued, self._inliers, self._rescued)
            self._restore(last)
            # without the gyroscope's rate: it pins the rotation, and what a fast flight's
            # prediction misses is then its translation, which only the rotation's slack of the
            # search regions covered (V1_01 at 4x: 2 of 3 RANSAC seeds lost the take-off's
            # features with the rate in this try too, none without)
            wide = self._track(image, small, dt, turn, None, first, self.cfg.widen)
            if wide[2] + wide[3] > inliers + rescued:
                visible, matches, inliers, rescued = wide
                self.widened_kept += 1
            else:  # no better: the first try stands
                self._restore(tried[0])
                visible, matches, inliers, rescued, self._inliers, self._rescued = tried[1]
        self.t_last = t_ns
        with self._timed("manage"):
            new = self.manage(image, visible)
        self.view = FrameView(visible.proj.uv[visible.rows], visible.S, visible.ids, matches,
                              self._inliers, self._rescued, self._new)  # fmt: skip
        self._times["ransac"] -= self._times.get("update", 0.0)  # updates are timed on their own
        if self.cfg.rotation_prior:
            used = self._inliers | self._rescued
            self.last_frame = (small, {i: matches[i] for i in used})
        n_in = inliers + rescued
        # evidence: a new map's first frame must start one (enough corners), any other frame
        # must match enough of what it sees; a blank image is never tracked
        tracked = (len(visible) == 0 and first and new >= self.cfg.min_tracked_inliers) or (
            n_in >= self.cfg.min_tracked_inliers and n_in >= self.cfg.min_tracked_fraction * len(visible)
        )
        sigma = float(np.sqrt(max(np.trace(self.state.P[:3, :3]) / 3.0, 0.0)))
        used = self._inliers | self._rescued
        signs = [self.depth_sign(f) for f in self.state.features if f.id in used]
        known, behind = signs.count(1), signs.count(-1)
        return FrameStats(t_ns, len(visible), len(matches), inliers, rescued, len(self.state.features),
                          self.state.x.size, new, dict(self._times), tracked, sigma, known, behind)  # fmt: skip

    def _track(self, image: np.ndarray, small: np.ndarray, dt: float | None, turn: np.ndarray | None,
               rate: np.ndarray | None, first: bool,
               widen: float) -> tuple[Visible, dict[int, np.ndarray], int, int]:  # fmt: skip
        """Predict (the motion noise times ``widen``), correct the prediction (the gyroscope's
        ``turn`` or ``rate``, the rotation prior), search and update: the frame up to its feature
        management."""
        with self._timed("predict"):
            if dt is not None:
                q_last = self.state.q.copy()
                self.state.predict(dt, widen * self.cfg.sigma_accel, widen * self.cfg.sigma_alpha)
                if turn is not None and not first:
                    self.bridge(q_last, turn, dt)
                elif rate is not None and not first:
                    self.state.update_angular_rate(rate, np.radians(self.cfg.gyro_rate_sigma_deg_s))
                    self.gyro_rated += 1
        with self._timed("project"):
            visible = self.predict_visible()
        # the prior measures from the images the rotation a constant-velocity prediction misses;
        # with the gyroscope's rate the prediction has it measured already (prior_with_rate)
        if self.cfg.rotation_prior and (rate is None or self.cfg.prior_with_rate):
            with self._timed("prior"):
                if self.last_frame is not None and len(visible) and self.rotation_prior(small, visible):
                    visible = self.predict_visible()
        with self._timed("match"):
            matches = self.search_all(image, visible)
        with self._timed("ransac"):
            inliers, rescued = self.one_point_ransac(matches, visible)
        return visible, matches, inliers, rescued

    def _keep(self, slot: int) -> Kept:
        """What tracking a frame changes before its feature management: the state's mean and
        covariance (into the ``slot``-th of the tracker's buffers: the Kept is good until the
        next keep in that slot), the features' counts of attempts and matches, the tracker's
        counters and its random streams (a try that does not stand leaves the next frames'
        draws alone)."""
        counts = {fid: (i.attempts, i.matches) for fid, i in self.info.items()}
        P = self.state.P
        if self._kept_buffers[slot].size < P.size:
            self._kept_buffers[slot] = np.empty(2 * P.size)  # room for the state to grow
        P_kept = self._kept_buffers[slot][: P.size].reshape(P.shape)
        np.copyto(P_kept, P)
        return Kept(self.state.x.copy(), P_kept, counts,
                    (self.prior_fired, self.pnp_used, self.gyro_bridged, self.gyro_rated),
                    (self.rng.bit_generator.state, self.prior_rng.bit_generator.state))  # fmt: skip

    def _restore(self, kept: Kept) -> None:
        """Back to what :meth:`_keep` kept."""
        self.state.x, self.state.P = kept.x.copy(), kept.P.copy()
        self.prior_fired, self.pnp_used, self.gyro_bridged, self.gyro_rated = kept.counters
        self.rng.bit_generator.state, self.prior_rng.bit_generator.state = kept.streams
        for fid, (attempts, matches) in kept.counts.items():
            info = self.info[fid]
            info.attempts, info.matches = attempts, matches

    def depth_sign(self, f: Feature) -> int:
        """What the EKF knows of feature ``f``'s depth: 1 in front of the camera (an xyz feature,
        or an inverse depth whose sigma is below MAX_RELATIVE_DEPTH_SIGMA of itself), -1 behind it
        (the same rule for an inverse depth below zero), 0 nothing yet (its depth is still the
        initialisation prior's, and so is the scale of anything built on it).

        Behind: the ray still projects in front (the measurement sees ``rho (r0 - r) + m``), but
        flipping the sign of every rho and of the motion gives the same pixels to first order: a
        map of such features is the mirrored solution, and the camera's motion in it runs
        backwards. An xyz point behind the camera is not visible (predict_visible), never an inlier."""
        if f.kind == "xyz":
            return 1
        rho = float(self.state.x[f.offset + 5])
        if not np.sqrt(self.state.P[f.offset + 5, f.offset + 5]) < MAX_RELATIVE_DEPTH_SIGMA * abs(rho):
            return 0
        return 1 if rho > 0 else -1

    def depth_known(self, f: Feature) -> bool:
        """Whether the EKF knows feature ``f``'s depth in front of the camera (:meth:`depth_sign`)."""
        return self.depth_sign(f) > 0

    def known_behind(self, f: Feature) -> bool:
        """Whether the EKF knows feature ``f`` to be behind the camera (:meth:`depth_sign`)."""
        return self.depth_sign(f) < 0

    # ------------------------------------------------------------------------- steps
    def predict_visible(self) -> Visible:
        """Features in front of the camera whose patch lies inside the image, with S."""
        proj = self.state.project_batch(self.cam)
        half = self.cfg.patch // 2 + 1
        uv = proj.uv
        ok = (proj.h_c[:, 2] > 1e-6) & np.all(np.isfinite(uv), axis=1) if len(proj.ids) else np.zeros(0, bool)
        ok &= (uv[:, 0] >= half) & (uv[:, 0] < self.cam.width - half)
        ok &= (uv[:, 1] >= half) & (uv[:, 1] < self.cam.height - half)
        rows = np.flatnonzero(ok)
        R = np.eye(2) * self.cfg.sigma_pixel**2
        S = self.state.innovation_covariances(proj, rows, R) if rows.size else np.zeros((0, 2, 2))
        return Visible(proj, rows, S)

    def bridge(self, q_last: np.ndarray, turn: np.ndarray, dt: float) -> None:
        """The predicted orientation corrected by ``turn`` (``c0Rc1``) from the last frame's
        (``q_last``, wRc): an EKF update of ``q`` (:meth:`MonoSlamState.update_orientation`)
        with ``gyro_sigma_deg_s * dt`` per axis; the filter's correlations carry it into the
        angular velocity, and the features' search regions shrink with it."""
        q = matrix_to_quat(quat_to_matrix(q_last) @ turn)
        self.state.update_orientation(q, np.radians(self.cfg.gyro_sigma_deg_s * dt))
        self.gyro_bridged += 1

    def rotation_prior(self, small: np.ndarray, visible: Visible) -> bool:
        """Correct the prediction's orientation if the one measured from the last frame's
        inliers, followed into this frame (``small``: its half-resolution image), disagrees
        with it. Returns whether it did."""
        q = self.measure_orientation(small, visible)
        if q is None:
            return False
        if self.state.update_orientation(q, np.radians(self.cfg.prior_sigma_deg), self.prior_nis) <= self.prior_nis:
            return False  # the measured orientation agrees with the prediction: left alone
        self.prior_fired += 1
        return True

    def measure_orientation(self, small: np.ndarray, visible: Visible) -> np.ndarray | None:
        """The camera's orientation ``q`` (w, x, y, z) measured from the last frame's inliers
        followed into this frame (``small``, :func:`~mono_slam.frontend.rotation_prior.shrink`),
        or None when too few of them follow or agree."""
        assert self.last_frame is not None
        last, uv_last = self.last_frame
        k_of = {fid: k for k, fid in enumerate(visible.ids) if fid in uv_last}
        if len(k_of) < self.cfg.min_tracked_inliers:
            return None
        ids = list(k_of)
        uv, ok = follow(last, small, np.array([uv_last[i] for i in ids]))
        if ok.sum() < self.cfg.min_tracked_inliers:
            return None
        rays = self.cam.unproject(uv[ok])
        b = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        # directions from the predicted camera to the points, in W: the batch projection's
        # camera-frame rays (inverse-depth ones included) turned by the predicted orientation
        h_c = visible.proj.h_c[visible.rows[[k_of[i] for i in ids]]][ok]
        a = h_c @ quat_to_matrix(self.state.q).T
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        wRc, inl = robust_rotation(a, b, 3.0 * self.cfg.inlier_px / self.cam.fx, self.prior_rng)
        if inl.sum() < self.cfg.min_tracked_inliers:
            return None
        return matrix_to_quat(wRc)

    def search_all(self, image: np.ndarray, visible: Visible) -> dict[int, np.ndarray]:
        ids = visible.ids
        patches = [self.info[fid].patch for fid in ids]
        if self.cfg.warp_patches and ids:
            pts = np.array([self.point(fid) for fid in ids])
            templates = predict_templates(patches, pts, self.state.r, self.state.q, self.cam)
        else:
            templates = [p.template for p in patches]
        for fid in ids:
            self.info[fid].attempts += 1
        img = image.astype(np.float32)
        if self.cfg.matching == "compiled" and ids:
            found = search_batch(img, templates, visible.proj.uv[visible.rows], visible.S, self.cfg.min_ncc)
            return {fid: found[k] for k, fid in enumerate(ids) if not np.isnan(found[k, 0])}
        out = {}
        for k, fid in enumerate(ids):
            m = search(img, templates[k], visible.proj.uv[visible.rows[k]], visible.S[k], self.cfg.min_ncc)
            if m is not None:
                out[fid] = m.uv
        return out

    def point(self, fid: int) -> np.ndarray:
        """A feature's current point in W (:meth:`MonoSlamState.point`)."""
        return self.state.point(self.state.feature(fid))

    def one_point_ransac(self, matches: dict[int, np.ndarray], visible: Visible) -> tuple[int, int]:
        self._inliers, self._rescued = set(), set()
        if not matches:
            return 0, 0
        row_of = dict(zip(visible.ids, visible.rows, strict=True))
        k_of = {fid: k for k, fid in enumerate(visible.ids)}
        ids = list(matches)
        rows = np.array([row_of[j] for j in ids])
        z = np.array([matches[j] for j in ids])
        d = z - visible.proj.uv[rows]
        S = visible.S[[k_of[j] for j in ids]]
        PHt = self.state.gain_columns(visible.proj, rows)  # (m, n, 2)
        n_hyp = min(self.cfg.hypotheses, len(ids))
        # every hypothesis at once: the state after an update with match h alone, x_h (n_hyp, n),
        # then every match predicted from every x_h
        hyp = self.rng.choice(len(ids), n_hyp, replace=False)
        x_h = self.state.x + np.einsum("hnj,hj->hn", PHt[hyp], np.linalg.solve(S[hyp], d[hyp][..., None])[..., 0])
        err2 = self._errors(x_h, visible.proj, rows, z)
        t2 = self.cfg.inlier_px**2
        # MSAC score (Torr & Zisserman 2000): inliers count by their squared error, outliers
        # by the threshold; among hypotheses with as many inliers it prefers the better fit,
        # where a plain count would take whichever came first
        score = np.minimum(err2, t2).sum(axis=1)
        best = err2[int(np.argmin(score))] < t2
        x_p = None
        if self.cfg.pnp_hypothesis and best.sum() < self.cfg.pnp_below * len(ids):
            # a 1-point hypothesis corrects two of the pose's six degrees of freedom: after a
            # gap of frames or a jerk the other four leave most matches beyond inlier_px, and
            # the few inliers it keeps would re-decide the map's scale. A pose from the
            # matches of known depth (P3P) is then tried as one more hypothesis.
            x_p = self._pnp_hypothesis(ids, z)
            if x_p is not None:
                err_p = self._errors(x_p[None], visible.proj, rows, z)[0]
                if (err_p < t2).sum() >= max(best.sum() + 1, self.cfg.pnp_below * len(ids)):
                    best = err_p < t2
                else:
                    x_p = None
        R2 = np.eye(2) * self.cfg.sigma_pixel**2
        if x_p is not None:
            self.pnp_used += 1
        if best.any():
            self._update(visible.proj, rows[best], z[best], R2, start=x_p)
        # rescue the high-innovation inliers: predicted again from the updated state
        rescued = np.zeros(len(ids), bool)
        rest = np.flatnonzero(~best)
        if rest.size:
            proj = self.state.project_batch(self.cam)
            S_r = self.state.innovation_covariances(proj, rows[rest], R2)
            d_r = z[rest] - proj.uv[rows[rest]]
            nis = np.einsum("ki,ki->k", d_r, np.linalg.solve(S_r, d_r[..., None])[..., 0])
            rescued[rest[nis < CHI2_2_99]] = True
            if rescued.any():
                self._update(proj, rows[rescued], z[rescued], R2)
        for j in np.flatnonzero(best | rescued):
            self.info[ids[j]].matches += 1
        self._inliers = {ids[j] for j in np.flatnonzero(best)}
        self._rescued = {ids[j] for j in np.flatnonzero(rescued)}
        return int(best.sum()), int(rescued.sum())

    def _errors(self, x_h: np.ndarray, proj: BatchProjection, rows: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Squared pixel errors (h, m) of the matches ``z`` (m, 2) of features at ``rows``
        predicted from each of the states ``x_h`` (h, n)."""
        n_hyp, m = x_h.shape[0], rows.size
        cols = proj.cols[rows]
        _, _, inv = self.state.layout()
        y_h = x_h[:, np.minimum(cols, x_h.shape[1] - 1)].reshape(n_hyp * m, 6)
        uv_h, _, _, _ = project_many(y_h, np.tile(inv[rows], n_hyp), np.repeat(x_h[:, 0:3], m, axis=0),
                                     np.repeat(x_h[:, 3:7], m, axis=0), self.cam, jacobians=False)  # fmt: skip
        return np.sum((uv_h.reshape(n_hyp, m, 2) - z) ** 2, axis=2)

    def _pnp_hypothesis(self, ids: list[int], z: np.ndarray) -> np.ndarray | None:
        """The state with the camera's pose from the matches of features of known depth
        (P3P inside OpenCV's RANSAC, on undistorted normalised rays), or None with too few."""
        known = [j for j, fid in enumerate(ids) if self.depth_known(self.state.feature(fid))]
        if len(known) < self.cfg.pnp_min_points:
            return None
        X = np.array([self.point(ids[j]) for j in known])
        xy = self.cam.unproject(z[known])[:, :2]  # undistorted normalised coordinates (z = 1)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(X, xy, np.eye(3), None, iterationsCount=100,
                                                 reprojectionError=self.cfg.inlier_px / self.cam.fx,
                                                 flags=cv2.SOLVEPNP_AP3P)  # fmt: skip
        if not ok or inl is None or len(inl) < self.cfg.pnp_min_points:
            return None
        cRw = cv2.Rodrigues(rvec)[0]
        x = self.state.x.copy()
        x[0:3] = -cRw.T @ tvec.ravel()
        q = matrix_to_quat(cRw.T)
        x[3:7] = q if q @ self.state.q >= 0 else -q  # the prediction's sign: they are subtracted
        return x

    def _update(self, proj: BatchProjection, rows: np.ndarray, z: np.ndarray, R2: np.ndarray,
                start: np.ndarray | None = None) -> None:  # fmt: skip
        """The EKF update with the matches ``z`` of the features at ``rows``; re-linearised from
        the state ``start`` when one is given (the P3P hypothesis: the prediction is far off)."""
        with self._timed("update"):
            R = np.kron(np.eye(rows.size), R2)
            if start is None:
                self.state.update_features((z - proj.uv[rows]).ravel(), proj, rows, R)
            else:
                self.state.update_features_iterated(z, self.cam, rows, R, start)

    def manage(self, image: np.ndarray, visible: Visible) -> int:
        self._new = []
        self.retired = []
        in_view = set(visible.ids)
        # delete features that keep failing, or that have been out of view for long
        failed, left = [], []
        for f in self.state.features:
            info = self.info[f.id]
            info.unseen = 0 if f.id in in_view else info.unseen + 1
            failing = (
                info.attempts >= self.cfg.min_attempts
                and info.matches < (1 - self.cfg.max_failure_ratio) * info.attempts
            )
            if failing:
                failed.append(f.id)
            elif info.unseen > self.cfg.max_unseen_frames:
                left.append(f.id)
        self._retire(failed + left, set(left))
        # convert well-estimated inverse-depth features
        for f in list(self.state.features):
            if f.kind == "inverse_depth":
                o = f.offset
                L = linearity_index(self.state.x[o : o + 6], self.state.P[o : o + 6, o : o + 6], self.state.r)
                if self.cfg.linearity_threshold > L:
                    self.state.to_xyz(f.id)
        # new features in empty regions
        n_visible = len([fid for fid in in_view if fid in self.info])
        want = self.cfg.target_features - n_visible
        if n_visible >= self.cfg.target_features // 2:  # a healthy map grows a few at a time;
            want = min(want, self.cfg.max_new_per_frame)  # a new or weak one at once
        if want <= 0:
            return 0
        # a full map makes room: features out of view go first, the longest unseen first
        over = len(self.state.features) + want - self.cfg.max_features
        if over > 0:
            out_of_view = [f.id for f in self.state.features if f.id not in in_view]
            out_of_view.sort(key=lambda fid: (-self.info[fid].unseen, self.info[fid].matches))
            evict = out_of_view[:over]
            self._retire(evict, set(evict))  # all out of view
            want = min(want, self.cfg.max_features - len(self.state.features))
            if want <= 0:
                return 0
        corners = self.detect(image, visible.proj.uv[visible.rows], want)
        if corners is None:
            return 0
        added = 0
        for c in corners.reshape(-1, 2):
            u, v = round(c[0]), round(c[1])
            patch = Patch.cut(image, u, v, self.cfg.patch // 2, self.cam, self.state.r, self.state.q)
            if patch is None or patch.template.std() < 1e-3:
                continue
            fid = self.state.add_feature(np.array([float(u), float(v)]), self.cam, self.cfg.sigma_pixel, self.cfg.rho0,
                                         self.cfg.sigma_rho)  # fmt: skip
            self.info[fid] = FeatureInfo(patch)
            self._new.append(np.array([u, v], float))
            added += 1
        return added

    def _retire(self, fids: list[int], left_view: set[int]) -> None:
        """Remove features from the map (one copy of the covariance); each leaves its patch and
        last point in ``retired``, marked with whether it is in ``left_view``."""
        self.retired += [Retired(fid, self.info[fid].patch, self.point(fid), fid in left_view) for fid in fids]
        self.state.remove_many(fids)
        for fid in fids:
            del self.info[fid]

    def detect(self, image: np.ndarray, taken: np.ndarray, want: int) -> np.ndarray | None:
        """Up to ``want`` Shi-Tomasi corners, one per empty cell of a grid over the image.

        The image is cut into ``grid`` cells; the cells holding the fewest predicted
        features are searched first (ties in random order), each for its single best corner
        at least ``min_corner_distance`` from every predicted feature. Searching small
        regions instead of the whole frame is what keeps detection cheap, and one corner
        per cell spreads the map over the image (better conditioned pose and scale).
        """
        cols, rows = self.cfg.grid
        H, W = image.shape
        edges_u = np.linspace(0, W, cols + 1).astype(int)
        edges_v = np.linspace(0, H, rows + 1).astype(int)
        count = np.zeros((rows, cols), int)
        if len(taken):
            iu = np.clip(np.searchsorted(edges_u, taken[:, 0], side="right") - 1, 0, cols - 1)
            iv = np.clip(np.searchsorted(edges_v, taken[:, 1], side="right") - 1, 0, rows - 1)
            np.add.at(count, (iv, iu), 1)
        cells = [(count[j, i], self.rng.random(), j, i) for j in range(rows) for i in range(cols)]
        cells.sort()
        border = self.cfg.patch // 2 + 2
        d = self.cfg.min_corner_distance
        found: list[np.ndarray] = []
        for n, _, j, i in cells:
            if len(found) >= want or n > 0:
                break  # only cells with no feature in them
            u0, u1 = max(edges_u[i], border), min(edges_u[i + 1], W - border)
            v0, v1 = max(edges_v[j], border), min(edges_v[j + 1], H - border)
            if u1 - u0 < 3 or v1 - v0 < 3:
                continue
            mask = np.full((v1 - v0, u1 - u0), 255, np.uint8)
            near = taken[(taken[:, 0] > u0 - d) & (taken[:, 0] < u1 + d) & (taken[:, 1] > v0 - d)
                         & (taken[:, 1] < v1 + d)] if len(taken) else taken  # fmt: skip
            for uv in list(near) + found:
                cv2.circle(mask, (int(uv[0]) - u0, int(uv[1]) - v0), d, 0, -1)
            c = cv2.goodFeaturesToTrack(image[v0:v1, u0:u1], 1, self.cfg.min_corner_quality, d, mask=mask)
            if c is not None:
                found.append(c.reshape(2) + np.array([u0, v0]))
        return np.array(found) if found else None

    def new_map(self) -> None:
        """Start a new map at the current pose (at rest, no features): the trajectory continues.
        What referred to the old map's feature ids (the rotation prior's last inliers, the
        features just retired) goes with it."""
        r, q = self.pose()
        self.state = MonoSlamState.at_rest()
        self.state.x[0:3], self.state.x[3:7] = r, q
        self.info.clear()
        self.last_frame = None
        self.retired = []

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera position and quaternion (w, x, y, z) in the SLAM frame."""
        return self.state.r.copy(), self.state.q.copy()
