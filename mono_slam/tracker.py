"""The inverse-depth EKF MonoSLAM loop with 1-point RANSAC (Civera et al. 2008, 2010).

Per frame, as a recipe:

1. ``predict``: constant-velocity camera motion (``MonoSlamState.predict``);
2. ``search``: every feature predicted to be in view is looked for by NCC inside its
   95 % innovation ellipse (``mono_slam.matching.search``);
3. ``one_point_ransac``: hypotheses from single matches (a state update with that match
   alone), the one with most matches within ``inlier_px`` of their predictions wins;
   its inliers make the "low-innovation" update;
4. ``rescue``: the other matches are predicted again from the updated state and kept if
   their Mahalanobis distance passes chi2(2, 0.99); they make a second update;
5. ``manage``: features that fail too often or fall behind the camera are deleted,
   well-estimated ones are converted to XYZ (linearity index < 0.1), and new corners are
   detected (Shi-Tomasi) in image regions without features until ``target`` are visible.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from datasets.camera import PinholeRadtan
from mono_slam.geometry import linearity_index
from mono_slam.matching import search
from mono_slam.state import MonoSlamState

CHI2_2_99 = 9.21


@dataclass
class TrackerConfig:
    target_features: int = 40  # visible features kept in the map
    max_new_per_frame: int = 6
    patch: int = 11  # template size (odd)
    sigma_pixel: float = 1.0
    sigma_accel: float = 4.0  # m/s^2 in SLAM units, white linear acceleration
    sigma_alpha: float = 6.0  # rad/s^2, white angular acceleration
    min_ncc: float = 0.8
    inlier_px: float = 2.0
    hypotheses: int = 30
    max_failure_ratio: float = 0.5
    min_attempts: int = 10
    linearity_threshold: float = 0.1
    max_features: int = 80
    max_unseen_frames: int = 20  # a feature out of view this long leaves the map
    seed: int = 0


@dataclass
class FeatureInfo:
    template: np.ndarray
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


@dataclass
class Tracker:
    cam: PinholeRadtan
    cfg: TrackerConfig = field(default_factory=TrackerConfig)
    state: MonoSlamState = field(default_factory=MonoSlamState.at_rest)
    info: dict[int, FeatureInfo] = field(default_factory=dict)
    t_last: int | None = None

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.cfg.seed)

    # ------------------------------------------------------------------------- the recipe
    def process(self, t_ns: int, image: np.ndarray) -> FrameStats:
        if self.t_last is not None:
            self.state.predict((t_ns - self.t_last) * 1e-9, self.cfg.sigma_accel, self.cfg.sigma_alpha)
        self.t_last = t_ns
        predictions = self.predict_visible()
        matches = self.search_all(image, predictions)
        inliers, rescued = self.one_point_ransac(matches, predictions)
        new = self.manage(image, predictions)
        return FrameStats(t_ns, len(predictions), len(matches), inliers, rescued, len(self.state.features),
                          self.state.x.size, new)  # fmt: skip

    # ------------------------------------------------------------------------- steps
    def predict_visible(self) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """uv, H, S for every feature in front of the camera and inside the image."""
        out = {}
        R = np.eye(2) * self.cfg.sigma_pixel**2
        half = self.cfg.patch // 2 + 1
        for f in self.state.features:
            uv, H, h_c = self.state.project(f.id, self.cam)
            if h_c[2] <= 1e-6 or not np.all(np.isfinite(uv)):
                continue
            if not (half <= uv[0] < self.cam.width - half and half <= uv[1] < self.cam.height - half):
                continue
            out[f.id] = (uv, H, H @ self.state.P @ H.T + R)
        return out

    def search_all(self, image: np.ndarray, predictions: dict) -> dict[int, np.ndarray]:  # type: ignore[type-arg]
        img = image.astype(np.float32)
        out = {}
        for fid, (uv, _, S) in predictions.items():
            info = self.info[fid]
            info.attempts += 1
            m = search(img, info.template, uv, S, self.cfg.min_ncc)
            if m is not None:
                out[fid] = m.uv
        return out

    def one_point_ransac(self, matches: dict[int, np.ndarray], predictions: dict) -> tuple[int, int]:  # type: ignore[type-arg]
        if not matches:
            return 0, 0
        ids = list(matches)
        R2 = np.eye(2) * self.cfg.sigma_pixel**2
        best: list[int] = []
        n_hyp = min(self.cfg.hypotheses, len(ids))
        for k in self.rng.choice(len(ids), n_hyp, replace=False):
            fid = ids[k]
            uv, H, S = predictions[fid]
            K = np.linalg.solve(S, H @ self.state.P).T
            x_h = self.state.x + K @ (matches[fid] - uv)
            inl = [j for j in ids if np.linalg.norm(self._pixel_at(x_h, j) - matches[j]) < self.cfg.inlier_px]
            if len(inl) > len(best):
                best = inl
        if best:
            self._update(best, matches, R2)
        # rescue the high-innovation inliers
        rest = [j for j in ids if j not in best]
        rescued = []
        for j in rest:
            uv, H = self.state.predict_pixel(j, self.cam)
            S = H @ self.state.P @ H.T + R2
            d = matches[j] - uv
            if d @ np.linalg.solve(S, d) < CHI2_2_99:
                rescued.append(j)
        if rescued:
            self._update(rescued, matches, R2)
        for j in best + rescued:
            self.info[j].matches += 1
        return len(best), len(rescued)

    def _pixel_at(self, x: np.ndarray, fid: int) -> np.ndarray:
        saved = self.state.x
        self.state.x = x
        try:
            return self.state.predict_pixel(fid, self.cam)[0]
        finally:
            self.state.x = saved

    def _update(self, ids: list[int], matches: dict[int, np.ndarray], R2: np.ndarray) -> None:
        res, Hs = [], []
        for j in ids:
            uv, H = self.state.predict_pixel(j, self.cam)
            res.append(matches[j] - uv)
            Hs.append(H)
        R = np.kron(np.eye(len(ids)), R2)
        self.state.update(np.concatenate(res), np.vstack(Hs), R)

    def manage(self, image: np.ndarray, predictions: dict) -> int:  # type: ignore[type-arg]
        # delete features that keep failing, or that have been out of view for long
        for f in list(self.state.features):
            info = self.info[f.id]
            info.unseen = 0 if f.id in predictions else info.unseen + 1
            failing = (
                info.attempts >= self.cfg.min_attempts
                and info.matches < (1 - self.cfg.max_failure_ratio) * info.attempts
            )
            if failing or info.unseen > self.cfg.max_unseen_frames:
                self.state.remove(f.id)
                del self.info[f.id]
        # convert well-estimated inverse-depth features
        for f in list(self.state.features):
            if f.kind == "inverse_depth":
                o = f.offset
                L = linearity_index(self.state.x[o : o + 6], self.state.P[o : o + 6, o : o + 6], self.state.r)
                if self.cfg.linearity_threshold > L:
                    self.state.to_xyz(f.id)
        # new features in empty regions
        visible = len([fid for fid in predictions if fid in self.info])
        want = min(
            self.cfg.target_features - visible,
            self.cfg.max_new_per_frame,
            self.cfg.max_features - len(self.state.features),
        )
        if want <= 0:
            return 0
        mask = np.full(image.shape, 255, np.uint8)
        half = self.cfg.patch // 2 + 2
        mask[:half], mask[-half:], mask[:, :half], mask[:, -half:] = 0, 0, 0, 0
        for uv, _, _ in predictions.values():
            cv2.circle(mask, (int(uv[0]), int(uv[1])), 25, 0, -1)
        corners = cv2.goodFeaturesToTrack(image, want, 0.01, 25, mask=mask)
        if corners is None:
            return 0
        r = self.cfg.patch // 2
        img = image.astype(np.float32)
        added = 0
        for c in corners.reshape(-1, 2):
            u, v = round(c[0]), round(c[1])
            template = img[v - r : v + r + 1, u - r : u + r + 1].copy()
            if template.shape != (self.cfg.patch, self.cfg.patch) or template.std() < 1e-3:
                continue
            fid = self.state.add_feature(np.array([float(u), float(v)]), self.cam, self.cfg.sigma_pixel)
            self.info[fid] = FeatureInfo(template)
            added += 1
        return added

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera position and quaternion (w, x, y, z) in the SLAM frame."""
        return self.state.r.copy(), self.state.q.copy()
