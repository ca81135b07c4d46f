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

from dataclasses import dataclass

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


def homographies(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The homographies (k, 3, 3), ``h33 = 1``, that map each set of four points ``src[i]``
    (k, 4, 2) onto ``dst[i]``: the 8 x 8 linear system of the four correspondences
    (Hartley and Zisserman, eq. 4.1 with h33 fixed, as OpenCV's getPerspectiveTransform),
    solved for every set at once."""
    k = src.shape[0]
    x, y = src[..., 0], src[..., 1]
    u, v = dst[..., 0], dst[..., 1]
    A = np.zeros((k, 8, 8))
    one, zero = np.ones_like(x), np.zeros_like(x)
    A[:, 0::2] = np.stack([x, y, one, zero, zero, zero, -u * x, -u * y], axis=2)
    A[:, 1::2] = np.stack([zero, zero, zero, x, y, one, -v * x, -v * y], axis=2)
    b = np.empty((k, 8))
    b[:, 0::2], b[:, 1::2] = u, v
    h = np.linalg.solve(A, b[..., None])[..., 0]
    return np.concatenate([h, np.ones((k, 1))], axis=1).reshape(k, 3, 3)


def warp_many(patches: list[Patch], dst: np.ndarray) -> list[np.ndarray]:
    """Each patch's template re-sampled so that its corners and centre land on ``dst[i]``
    (k, 5, 2): the homographies back to the first image for all of them at once, then one
    re-sampling each. Both views' corners are taken about their centres (the template's own
    about its centre pixel, the predicted ones about the predicted centre), which keeps the
    8 x 8 systems well conditioned (in image coordinates of a few hundred pixels their
    entries span ten orders of magnitude); a template pixel ``t`` is then ``t - half`` about
    the predicted centre, and ``margin`` plus its image about the first one in the stored
    big patch."""
    if not patches:
        return []
    half = np.array([pt.half for pt in patches], np.float64)
    back = homographies(dst[:, :4] - dst[:, 4:5], half[:, None, None] * CORNERS)  # predicted -> first view
    to_pred = np.tile(np.eye(3), (len(patches), 1, 1))
    to_pred[:, 0:2, 2] = -half[:, None]
    to_big = np.tile(np.eye(3), (len(patches), 1, 1))
    to_big[:, 0:2, 2] = np.array([pt.margin for pt in patches], np.float64)[:, None]
    M = to_big @ back @ to_pred
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    return [cv2.warpPerspective(pt.big, M[i], (2 * pt.half + 1,) * 2, flags=flags, borderMode=cv2.BORDER_REPLICATE)
            for i, pt in enumerate(patches)]  # fmt: skip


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
    out = [pt.template for pt in patches]
    at = np.flatnonzero(moved)
    for i, t in zip(at, warp_many([patches[i] for i in at], dst[at]), strict=True):
        out[i] = t
    return out
