"""The map of retired points: features the EKF let go of, found again by projection.

The EKF keeps 40-80 features and forgets one that has been out of view for
``max_unseen_frames``; when the camera comes back, the same place gets new features with new
inverse-depth priors, and nothing ties the second visit to the first. The back end keeps the
points it has refined when their feature leaves the view (the first-view patch, the EKF's
point for the patch's warp; the back end's point in its chain stays the back end's). At each new keyframe, every
retired point in front of the keyframe's refined pose, inside the image and seen from within
``max_angle_deg`` of its first view and within a factor ``max_scale`` of its first distance
(where its patch still looks like it), is searched for by NCC in a box of ``search_px``
around its projection, with the patch warped to the view (:mod:`mono_slam.frontend.patches`).
What is found becomes an observation of the old point in the keyframe; the bundle
adjustment adds the first visit's keyframes that saw it, held, so the keyframe is pulled to
the first visit's map (``mono_slam.frontend.backend``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mono_slam.datasets.camera import Pinhole
from mono_slam.datasets.ranges import bounded
from mono_slam.frontend.geometry import matrix_to_quat
from mono_slam.frontend.matching import CHI2_2_95, search_batch
from mono_slam.frontend.patches import Patch, predict_templates


@dataclass
class RedetectConfig:
    enabled: bool = True
    search_px: float = bounded(20.0, 0.0, low_open=True)  # half-size of the box around a retired point's projection
    min_ncc: float = bounded(0.85, 0.0, 1.0, low_open=True)  # stricter than tracking's 0.8: no RANSAC checks these
    max_angle_deg: float = bounded(30.0, 0.0, 180.0, low_open=True)  # between the first view's ray and the keyframe's
    max_scale: float = bounded(1.5, 1.0)  # distance now / distance at the first view, or its inverse
    min_parallax_deg: float = bounded(5.0, 0.0, 180.0)  # a point joins the map when its keyframes saw it this far apart
    max_age: int | None = bounded(None, 0)  # keyframes since it retired after which it is no longer looked for
    old_keyframes: int = bounded(10, 0)  # first-visit keyframes held in a bundle adjustment with the points found again


@dataclass
class RetiredPoint:
    patch: Patch  # first view, in the EKF's frame
    p_ekf: np.ndarray  # the EKF's point when it retired (for the warp, with the EKF's pose)
    keyframe: int  # the number of keyframes when it retired


@dataclass
class RetiredMap:
    camera: Pinhole
    cfg: RedetectConfig = field(default_factory=RedetectConfig)

    def __post_init__(self) -> None:
        self.points: dict[int, RetiredPoint] = {}

    def __len__(self) -> int:
        return len(self.points)

    def __contains__(self, fid: int) -> bool:
        return fid in self.points

    def clear(self) -> None:
        self.points.clear()

    def add(self, fid: int, patch: Patch, p_ekf: np.ndarray, keyframe: int) -> None:
        self.points[fid] = RetiredPoint(patch, np.asarray(p_ekf, float), keyframe)

    def search(self, image: np.ndarray, sTc: np.ndarray, sTc_ekf: np.ndarray, chain: dict[int, np.ndarray],
               keyframe: int, exclude: set[int] | frozenset[int] = frozenset()) -> dict[int, np.ndarray]:  # fmt: skip
        """Retired points found in ``image`` (distorted pixels by id): projected from their
        points in the refined ``chain`` with the refined pose ``sTc``, their patches warped
        with the EKF's pose ``sTc_ekf``; ``keyframe``: the number of keyframes now."""
        age = self.cfg.max_age
        ids = [i for i, x in self.points.items()
               if i not in exclude and i in chain and (age is None or keyframe - x.keyframe <= age)]  # fmt: skip
        if not ids:
            return {}
        rp = [self.points[i] for i in ids]
        p = np.array([chain[i] for i in ids])
        p_c = (p - sTc[:3, 3]) @ sTc[:3, :3]
        ok = p_c[:, 2] > 1e-6
        uv = np.full((len(ids), 2), np.nan)
        uv[ok] = self.camera.project(p_c[ok])
        half = rp[0].patch.half + 1
        ok &= np.isfinite(uv).all(axis=1)
        ok &= (uv[:, 0] >= half) & (uv[:, 0] < self.camera.width - half)
        ok &= (uv[:, 1] >= half) & (uv[:, 1] < self.camera.height - half)
        # where the first view's patch still describes the point (EKF frame: patch and pose)
        pe = np.array([x.p_ekf for x in rp])
        first = pe - np.array([x.patch.r0 for x in rp])
        now = pe - sTc_ekf[:3, 3]
        d0, d1 = np.linalg.norm(first, axis=1), np.linalg.norm(now, axis=1)
        cos = np.einsum("ij,ij->i", first, now) / np.maximum(d0 * d1, 1e-12)
        ok &= cos > np.cos(np.radians(self.cfg.max_angle_deg))
        ratio = d1 / np.maximum(d0, 1e-12)
        ok &= (ratio < self.cfg.max_scale) & (ratio > 1.0 / self.cfg.max_scale)
        sel = np.flatnonzero(ok)
        if not sel.size:
            return {}
        q = matrix_to_quat(sTc_ekf[:3, :3])
        templates = predict_templates([rp[k].patch for k in sel], pe[sel], sTc_ekf[:3, 3], q, self.camera)
        S = np.eye(2) * self.cfg.search_px**2 / CHI2_2_95  # the chi2 ellipse is the box's inscribed circle
        # the tracker's compiled active search: the reference search's matches to the bit
        found = search_batch(image.astype(np.float32), templates, uv[sel], np.broadcast_to(S, (sel.size, 2, 2)),
                             self.cfg.min_ncc)  # fmt: skip
        return {ids[k]: found[n] for n, k in enumerate(sel) if not np.isnan(found[n, 0])}
