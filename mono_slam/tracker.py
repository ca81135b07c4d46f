"""The inverse-depth EKF MonoSLAM loop with 1-point RANSAC (Civera et al. 2008, 2010).

Per frame, as a recipe:

1. ``predict``: constant-velocity camera motion (``MonoSlamState.predict``);
2. ``search``: every feature predicted to be in view is looked for by NCC inside its
   95 % innovation ellipse (``mono_slam.matching.search``), with its first-view patch
   warped to the predicted view (``mono_slam.patches``);
3. ``one_point_ransac``: hypotheses from single matches (a state update with that match
   alone), the one with most matches within ``inlier_px`` of their predictions wins;
   its inliers make the "low-innovation" update;
4. ``rescue``: the other matches are predicted again from the updated state and kept if
   their Mahalanobis distance passes chi2(2, 0.99); they make a second update;
5. ``manage``: features that fail too often or fall behind the camera are deleted,
   well-estimated ones are converted to XYZ (linearity index < 0.1), and new corners are
   detected (Shi-Tomasi) in image regions without features until ``target`` are visible.

All features are projected together (``MonoSlamState.project_batch``) and the covariance
work uses the sparse measurement rows, so a frame costs O(n^2 m) for n state entries and
m matches; ``FrameStats.times`` says where each frame's time went.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import cv2
import numpy as np

from datasets.camera import PinholeRadtan
from mono_slam.geometry import linearity_index, project_many
from mono_slam.matching import search
from mono_slam.patches import Patch, predict_templates
from mono_slam.state import BatchProjection, MonoSlamState

CHI2_2_99 = 9.21
STEPS = ("predict", "project", "match", "ransac", "update", "manage")


@dataclass
class TrackerConfig:
    target_features: int = 40  # visible features kept in the map
    max_new_per_frame: int = 6
    patch: int = 11  # template size (odd)
    warp_patches: bool = True  # warp each template to the predicted view
    sigma_pixel: float = 1.0
    sigma_accel: float = 4.0  # m/s^2 in SLAM units, white linear acceleration
    sigma_alpha: float = 6.0  # rad/s^2, white angular acceleration
    min_ncc: float = 0.8
    inlier_px: float = 2.0
    hypotheses: int = 30
    max_failure_ratio: float = 0.5
    min_attempts: int = 10
    linearity_threshold: float = 0.1
    max_features: int = 80  # bounds the state: 13 + 6 * 80 entries at most
    max_unseen_frames: int = 20  # a feature out of view this long leaves the map
    min_corner_distance: int = 25  # px between a new corner and any predicted feature
    seed: int = 0


@dataclass
class FeatureInfo:
    patch: Patch
    attempts: int = 0
    matches: int = 0
    unseen: int = 0  # consecutive frames out of view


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
    cam: PinholeRadtan
    cfg: TrackerConfig = field(default_factory=TrackerConfig)
    state: MonoSlamState = field(default_factory=MonoSlamState.at_rest)
    info: dict[int, FeatureInfo] = field(default_factory=dict)
    t_last: int | None = None

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.cfg.seed)
        self._times: dict[str, float] = {}
        self._inliers: set[int] = set()
        self._rescued: set[int] = set()
        self._new: list[np.ndarray] = []
        self.view: FrameView | None = None

    @contextmanager
    def _timed(self, step: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._times[step] = self._times.get(step, 0.0) + time.perf_counter() - t0

    # ------------------------------------------------------------------------- the recipe
    def process(self, t_ns: int, image: np.ndarray) -> FrameStats:
        self._times = {}
        with self._timed("predict"):
            if self.t_last is not None:
                self.state.predict((t_ns - self.t_last) * 1e-9, self.cfg.sigma_accel, self.cfg.sigma_alpha)
            self.t_last = t_ns
        with self._timed("project"):
            visible = self.predict_visible()
        with self._timed("match"):
            matches = self.search_all(image, visible)
        with self._timed("ransac"):
            inliers, rescued = self.one_point_ransac(matches, visible)
        with self._timed("manage"):
            new = self.manage(image, visible)
        self.view = FrameView(visible.proj.uv[visible.rows], visible.S, visible.ids, matches,
                              self._inliers, self._rescued, self._new)  # fmt: skip
        self._times["ransac"] -= self._times.get("update", 0.0)  # updates are timed on their own
        return FrameStats(t_ns, len(visible), len(matches), inliers, rescued, len(self.state.features),
                          self.state.x.size, new, dict(self._times))  # fmt: skip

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

    def search_all(self, image: np.ndarray, visible: Visible) -> dict[int, np.ndarray]:
        img = image.astype(np.float32)
        ids = visible.ids
        patches = [self.info[fid].patch for fid in ids]
        if self.cfg.warp_patches and ids:
            pts = np.array([self.point(fid) for fid in ids])
            templates = predict_templates(patches, pts, self.state.r, self.state.q, self.cam)
        else:
            templates = [p.template for p in patches]
        out = {}
        for k, fid in enumerate(ids):
            self.info[fid].attempts += 1
            m = search(img, templates[k], visible.proj.uv[visible.rows[k]], visible.S[k], self.cfg.min_ncc)
            if m is not None:
                out[fid] = m.uv
        return out

    def point(self, fid: int) -> np.ndarray:
        """A feature's current point in W (inverse-depth ones at rho >= 1e-3)."""
        f = self.state.feature(fid)
        y = self.state.x[f.offset : f.offset + f.size]
        if f.kind == "xyz":
            return y.copy()
        c, theta, phi, rho = y[0:3], y[3], y[4], max(float(y[5]), 1e-3)
        return c + np.array([np.cos(phi) * np.sin(theta), -np.sin(phi), np.cos(phi) * np.cos(theta)]) / rho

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
        cols = visible.proj.cols[rows]
        _, _, inv = self.state.layout()
        m = len(ids)
        y_h = x_h[:, np.minimum(cols, x_h.shape[1] - 1)].reshape(n_hyp * m, 6)
        uv_h, _, _, _ = project_many(y_h, np.tile(inv[rows], n_hyp), np.repeat(x_h[:, 0:3], m, axis=0),
                                     np.repeat(x_h[:, 3:7], m, axis=0), self.cam, jacobians=False)  # fmt: skip
        inl_h = np.linalg.norm(uv_h.reshape(n_hyp, m, 2) - z, axis=2) < self.cfg.inlier_px
        best = inl_h[int(np.argmax(inl_h.sum(axis=1)))].copy()  # the first of the most supported
        R2 = np.eye(2) * self.cfg.sigma_pixel**2
        if best.any():
            self._update(visible.proj, rows[best], z[best], R2)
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

    def _update(self, proj: BatchProjection, rows: np.ndarray, z: np.ndarray, R2: np.ndarray) -> None:
        with self._timed("update"):
            R = np.kron(np.eye(rows.size), R2)
            self.state.update_features((z - proj.uv[rows]).ravel(), proj, rows, R)

    def manage(self, image: np.ndarray, visible: Visible) -> int:
        self._new = []
        in_view = set(visible.ids)
        # delete features that keep failing, or that have been out of view for long
        gone = []
        for f in self.state.features:
            info = self.info[f.id]
            info.unseen = 0 if f.id in in_view else info.unseen + 1
            failing = (
                info.attempts >= self.cfg.min_attempts
                and info.matches < (1 - self.cfg.max_failure_ratio) * info.attempts
            )
            if failing or info.unseen > self.cfg.max_unseen_frames:
                gone.append(f.id)
        self.state.remove_many(gone)
        for fid in gone:
            del self.info[fid]
        # convert well-estimated inverse-depth features
        for f in list(self.state.features):
            if f.kind == "inverse_depth":
                o = f.offset
                L = linearity_index(self.state.x[o : o + 6], self.state.P[o : o + 6, o : o + 6], self.state.r)
                if self.cfg.linearity_threshold > L:
                    self.state.to_xyz(f.id)
        # new features in empty regions
        n_visible = len([fid for fid in in_view if fid in self.info])
        want = min(
            self.cfg.target_features - n_visible,
            self.cfg.max_new_per_frame,
            self.cfg.max_features - len(self.state.features),
        )
        if want <= 0:
            return 0
        mask = np.full(image.shape, 255, np.uint8)
        half = self.cfg.patch // 2 + 2
        mask[:half], mask[-half:], mask[:, :half], mask[:, -half:] = 0, 0, 0, 0
        for uv in visible.proj.uv[visible.rows]:
            cv2.circle(mask, (int(uv[0]), int(uv[1])), self.cfg.min_corner_distance, 0, -1)
        corners = cv2.goodFeaturesToTrack(image, want, 0.01, self.cfg.min_corner_distance, mask=mask)
        if corners is None:
            return 0
        added = 0
        for c in corners.reshape(-1, 2):
            u, v = round(c[0]), round(c[1])
            patch = Patch.cut(image, u, v, self.cfg.patch // 2, self.cam, self.state.r, self.state.q)
            if patch is None or patch.template.std() < 1e-3:
                continue
            fid = self.state.add_feature(np.array([float(u), float(v)]), self.cam, self.cfg.sigma_pixel)
            self.info[fid] = FeatureInfo(patch)
            self._new.append(np.array([u, v], float))
            added += 1
        return added

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera position and quaternion (w, x, y, z) in the SLAM frame."""
        return self.state.r.copy(), self.state.q.copy()
