"""Feature appearance: the patch seen at initialisation, warped to the predicted view.

MonoSLAM matches a feature by the image patch around its first observation. When the
camera has rotated about its axis, moved towards the point or looked at it from the side,
that patch no longer looks like the feature. As in Davison et al. (2007) and Civera et al.
(2008), the patch is taken to lie on a small plane through the point, facing the first
camera; the plane's four corners are projected with the predicted camera pose, and the
homography from the first image to the predicted one re-samples the stored patch. The warp
is skipped while it changes the patch by less than ``min_warp_px`` (the usual case frame to
frame near the first view): then the template is the stored patch itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from mono_slam.datasets.camera import Pinhole
from mono_slam.frontend.geometry import quat_to_matrix

CORNERS = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


@dataclass
class Patch:
    """The first view of a feature: the image around it and the geometry of that view.

    ``big`` is ``(2 * margin + 1)^2`` pixels centred on the integer pixel ``centre``; the
    template is its central ``(2 * half + 1)^2``; ``rays_c`` are the camera-frame rays of the
    template's corners and centre (5, 3); ``wTc`` the first camera pose (r, R).
    """

    big: np.ndarray
    centre: np.ndarray  # integer pixel of the big patch's centre in the first image
    half: int
    margin: int
    rays_c: np.ndarray
    r0: np.ndarray
    R0: np.ndarray
    # what every warp of this patch reuses: the template's corners in the first image (the
    # homography's source) and the map from the first image into the big patch
    corners: np.ndarray = field(init=False, repr=False)
    to_big: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.corners = (self.centre + self.half * CORNERS).astype(np.float32)
        self.to_big = np.array([[1.0, 0.0, self.margin - self.centre[0]], [0.0, 1.0, self.margin - self.centre[1]],
                                [0.0, 0.0, 1.0]])  # fmt: skip

    @classmethod
    def cut(
        cls, image: np.ndarray, u: int, v: int, half: int, cam: Pinhole, r_wc: np.ndarray, q_wc: np.ndarray,
        margin: int | None = None,
    ) -> Patch | None:  # fmt: skip
        """The patch around pixel (u, v) of ``image``, or None if it leaves the image."""
        m = 2 * half + 2 if margin is None else margin
        if not (m <= u < image.shape[1] - m and m <= v < image.shape[0] - m):
            m = half  # near the border: no room to warp beyond the template itself
            if not (m <= u < image.shape[1] - m and m <= v < image.shape[0] - m):
                return None
        big = np.ascontiguousarray(image[v - m : v + m + 1, u - m : u + m + 1], dtype=np.float32)
        pts = np.vstack([np.array([u, v]) + half * CORNERS, [[u, v]]]).astype(float)
        return cls(big, np.array([u, v]), half, m, cam.unproject(pts), r_wc.copy(), quat_to_matrix(q_wc))

    @property
    def template(self) -> np.ndarray:
        m, h = self.margin, self.half
        return self.big[m - h : m + h + 1, m - h : m + h + 1]

    def predict(
        self, p_w: np.ndarray, r_wc: np.ndarray, q_wc: np.ndarray, cam: Pinhole, min_warp_px: float = 0.3
    ) -> np.ndarray:
        """The template as the camera at (r_wc, q_wc) would see it, for the point ``p_w``."""
        return predict_templates([self], p_w[None], r_wc, q_wc, cam, min_warp_px)[0]

    def warp(self, dst: np.ndarray) -> np.ndarray:
        """The template re-sampled so that its corners and centre land on ``dst`` (5, 2)."""
        H = cv2.getPerspectiveTransform(self.corners, dst[:4].astype(np.float32))
        size = 2 * self.half + 1
        # template pixel t -> predicted image pixel dst_centre + t - half -> first image -> big patch
        to_pred = np.array([[1.0, 0.0, dst[4, 0] - self.half], [0.0, 1.0, dst[4, 1] - self.half], [0.0, 0.0, 1.0]])
        M = self.to_big @ np.linalg.inv(H) @ to_pred
        return cv2.warpPerspective(
            self.big, M, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
        )


def predict_templates(
    patches: list[Patch], p_w: np.ndarray, r_wc: np.ndarray, q_wc: np.ndarray, cam: Pinhole,
    min_warp_px: float = 0.3,
) -> list[np.ndarray]:  # fmt: skip
    """Every patch's template as the camera at (r_wc, q_wc) would see it (points ``p_w`` (k, 3)).

    The geometry (plane intersection, projection) runs for all patches at once; only the
    patches whose corners move by ``min_warp_px`` or more relative to their centre are
    re-sampled. A patch whose plane is seen edge-on or from behind keeps its template.
    """
    k = len(patches)
    if k == 0:
        return []
    r0 = np.array([pt.r0 for pt in patches])  # (k, 3)
    d_w = np.einsum("kij,knj->kni", np.array([pt.R0 for pt in patches]), np.array([pt.rays_c for pt in patches]))
    n = p_w - r0
    depth = np.linalg.norm(n, axis=1)
    n = n / np.where(depth > 0, depth, 1.0)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = depth[:, None] / np.einsum("kni,ki->kn", d_w, n)  # where each ray meets the plane through p_w
    pts_w = r0[:, None, :] + lam[..., None] * d_w  # (k, 5, 3)
    h_c = (pts_w - r_wc) @ quat_to_matrix(q_wc)
    ok = np.isfinite(depth) & (depth > 0) & np.all(lam > 0, axis=1) & np.all(h_c[..., 2] > 1e-6, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        dst = cam.project(h_c.reshape(-1, 3)).reshape(k, 5, 2)
    rel = (dst[:, :4] - dst[:, 4:5]) - np.array([pt.half for pt in patches])[:, None, None] * CORNERS
    ok &= np.all(np.isfinite(rel), axis=(1, 2))
    moved = ok & (np.max(np.abs(np.where(np.isfinite(rel), rel, 0.0)), axis=(1, 2)) >= min_warp_px)
    return [pt.warp(dst[i]) if moved[i] else pt.template for i, pt in enumerate(patches)]
