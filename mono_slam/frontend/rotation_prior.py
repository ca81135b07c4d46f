"""A rotation prior from the image, for frames the constant-velocity model mispredicts.

The 2008 model predicts the camera with constant velocity and white angular acceleration
(``sigma_alpha``); a hand's jerk turns the camera faster than the search regions allow for,
most features fall outside their ellipses, and the frame is lost or mistracked
(``benchmarks/bench_fast_rotation.py``). A larger ``sigma_alpha`` widens every search region
of every frame, which costs accuracy where the motion is smooth (MH_05's orientation).

Instead, per frame: the features matched in the previous frame are followed into the new
one by pyramidal Lucas-Kanade (Bouguet 2001, OpenCV's ``calcOpticalFlowPyrLK``), kept if
they track back to where they started (forward-backward check). The camera orientation is
measured from them: the rotation ``wRc`` that turns their rays in the camera onto the
directions from the predicted camera position to their map points (Wahba's problem, solved
by the SVD (Markley 1988) inside a 2-point RANSAC). If it disagrees with the predicted
orientation (its NIS beyond the ``prior_gate`` quantile of chi2 with 3 dof), the prediction
was wrong, and the measurement enters the EKF as one of ``q``; the filter's correlations
carry it into the angular velocity. Where the prediction holds nothing happens, so smooth
sequences give the trajectory they gave without the prior (MH_01's replay and the built-in
sequence: not one frame corrected).

Why a rotation and not the followed pixels themselves: one 3-dof measurement from every
followed feature fixes what a 1-point RANSAC hypothesis cannot (a hypothesis from one match
fixes two degrees of freedom; a jerk's roll about the optical axis is left, and moves the
image corners by more than the inlier threshold), while the features' own, more precise
updates still come from the patch matching that follows.

Pure functions here; the tracker (``Tracker.rotation_prior``) decides when to call them.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

WINDOW = (15, 15)  # at half resolution: 30 px of the full image
LEVELS = 3  # and three more halvings: about 8 times the window's reach
STOP = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)


def shrink(image: np.ndarray) -> np.ndarray:
    """The image at half resolution (Gaussian pyramid step): LK runs there, a quarter of the
    pixels, for the precision a prior needs (0.1 px there is 0.2 px here)."""
    return cv2.pyrDown(image)


def follow(prev: np.ndarray, image: np.ndarray, uv: np.ndarray, fb_px: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``uv`` (full resolution) of the previous frame followed into the next, both given
    by :func:`shrink` (pyramidal LK); the mask keeps those whose backward track returns within
    ``fb_px`` (full-resolution pixels)."""
    p0 = np.ascontiguousarray(np.asarray(uv) / 2.0, np.float32).reshape(-1, 1, 2)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, image, p0, None, winSize=WINDOW, maxLevel=LEVELS, criteria=STOP)
    back, st_b, _ = cv2.calcOpticalFlowPyrLK(image, prev, p1, None, winSize=WINDOW, maxLevel=LEVELS, criteria=STOP)
    ok = (st.ravel() == 1) & (st_b.ravel() == 1)
    ok &= 2.0 * np.linalg.norm((back - p0).reshape(-1, 2), axis=1) < fb_px
    return 2.0 * p1.reshape(-1, 2).astype(float), ok


def chi2_3_quantile(p: float) -> float:
    """The ``p`` quantile of chi2 with 3 degrees of freedom, by bisection on its closed-form
    CDF, ``erf(sqrt(x / 2)) - sqrt(2 x / pi) exp(-x / 2)`` (scipy.stats would do it too, but it
    is a heavy import to make when the front end starts: a Ctrl-C landing inside a C
    extension's initialisation surfaces as an ImportError, not as the interruption it is)."""
    lo, hi = 0.0, 100.0
    for _ in range(100):
        x = 0.5 * (lo + hi)
        if math.erf(math.sqrt(x / 2)) - math.sqrt(2 * x / math.pi) * math.exp(-x / 2) < p:
            lo = x
        else:
            hi = x
    return 0.5 * (lo + hi)


def wahba(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation R minimising sum |a_i - R b_i|^2 for unit vectors (n, 3) (Markley 1988:
    B = sum a_i b_i^T = U S V^T, R = U diag(1, 1, det U det V) V^T). Batched: a, b (..., n, 3)
    give R (..., 3, 3)."""
    U, _, Vt = np.linalg.svd(np.swapaxes(a, -1, -2) @ b)
    D = np.broadcast_to(np.eye(3), U.shape).copy()
    D[..., 2, 2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    return U @ D @ Vt


def robust_rotation(
    a: np.ndarray, b: np.ndarray, tol_rad: float, rng: np.random.Generator, hypotheses: int = 30
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`wahba` inside a 2-point RANSAC: the hypothesis with most pairs within ``tol_rad``
    (the angle between a_i and R b_i), refined on its inliers. Returns R and the inlier mask.
    All hypotheses are solved and scored at once."""
    n = len(a)
    cos_tol = np.cos(tol_rad)
    h = min(hypotheses, n * (n - 1) // 2)
    first = rng.integers(0, n, h)
    pairs = np.column_stack([first, (first + rng.integers(1, n, h)) % n])  # two distinct of n
    R = wahba(a[pairs], b[pairs])  # (h, 3, 3)
    inl = np.einsum("nj,hnj->hn", a, b @ np.swapaxes(R, -1, -2)) > cos_tol
    best = inl[int(np.argmax(inl.sum(axis=1)))]
    if best.sum() < 2:
        return np.eye(3), best
    R1 = wahba(a[best], b[best])
    return R1, np.einsum("ij,ij->i", a, b @ R1.T) > cos_tol
