"""The numerical core of the early map's join (:meth:`KeyframeBackend.join_early_map`): the
scale of the EKF's early motion against the refined map, from the frames' resections or from
the EKF's points. No state: arrays in, arrays out.

The EKF's early frames are smooth but in a scale of their own, which moves while its first
depths converge; a frame resected against the refined points is noisy but in the refined
map's scale. :func:`moving_scale` fits the one to the other around each frame.
"""

from __future__ import annotations

import numpy as np

from mono_slam.datasets.sim3 import DegenerateAlignmentError, apply, umeyama


def robust_similarity(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(R, t, s) with y ~ s R x + t (Umeyama), refitted without the points beyond 3 times the
    median residual (a point the EKF has wrong); None when not determined."""
    try:
        R, t, s = umeyama(x, y)
        r = np.linalg.norm(apply(R, t, s, x) - y, axis=1)
        keep = r <= 3.0 * np.median(r)
        if 3 <= keep.sum() < len(r):
            R, t, s = umeyama(x[keep], y[keep])
    except DegenerateAlignmentError:
        return None
    return (R, t, s) if np.isfinite(s) and s > 0 else None


def resected_centre(points: np.ndarray, pixels: np.ndarray, K: np.ndarray, wTc_guess: np.ndarray,
                    min_inliers: int, inlier_px: float) -> np.ndarray | None:  # fmt: skip
    """The camera centre (in the points' frame) that sees ``points`` (N x 3) at the undistorted
    ``pixels`` (N x 2) through ``K``: PnP with RANSAC from the pose ``wTc_guess`` (4 x 4),
    then Levenberg-Marquardt on the inliers (within ``inlier_px``); None with fewer than
    ``min_inliers`` of them."""
    import cv2

    rvec = cv2.Rodrigues(wTc_guess[:3, :3].T)[0]
    tvec = (-wTc_guess[:3, :3].T @ wTc_guess[:3, 3]).reshape(3, 1)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(points, pixels, K, None, rvec, tvec, True, 50, inlier_px, 0.99,
                                                 None, cv2.SOLVEPNP_ITERATIVE)  # fmt: skip
    if not ok or inliers is None or len(inliers) < min_inliers:
        return None
    inl = np.asarray(inliers[:, 0], np.intp)
    rvec, tvec = cv2.solvePnPRefineLM(points[inl], pixels[inl], K, None, rvec, tvec)
    centre: np.ndarray = -cv2.Rodrigues(rvec)[0].T @ tvec[:, 0]
    return centre


def moving_scale(t: np.ndarray, x: np.ndarray, y: np.ndarray, t_query: np.ndarray, sigma_t: float,
                 max_relative_sigma: float) -> np.ndarray:  # fmt: skip
    """The scale ``s`` that maps the steps of the smooth track ``x`` onto the noisy track ``y``
    (N x 3 each, at times ``t`` in s, increasing) around each of ``t_query``: a weighted least
    squares over the samples within 3 ``sigma_t`` (Gaussian weights in time), with a shift and
    a scale that moves linearly in time, ``s(t) = a + b t``. The steps of ``x`` scaled by it
    sum to ``a x + b U``, ``U`` the steps weighted by their (mid-)times, so the fit is linear
    in ``(a, b)``; its value at the query time is returned where its standard error (from the
    fit's residuals) is below ``max_relative_sigma`` of it, else NaN (no motion to fit)."""
    out = np.full(len(t_query), np.nan)
    if len(t) < 4:
        return out
    t0 = t[0]
    ta = t - t0
    steps = np.diff(x, axis=0)
    U = np.vstack([np.zeros(3), np.cumsum(0.5 * (ta[1:] + ta[:-1])[:, None] * steps, axis=0)])
    for n, tq in enumerate(t_query):
        tn = tq - t0
        lo, hi = np.searchsorted(ta, tn - 3 * sigma_t), np.searchsorted(ta, tn + 3 * sigma_t)
        if hi - lo < 4:
            continue
        w = np.exp(-0.5 * ((ta[lo:hi] - tn) / sigma_t) ** 2)
        dx, du, dy = (v[lo:hi] - w @ v[lo:hi] / w.sum() for v in (x, U, y))
        M = np.array([[w @ np.sum(dx * dx, 1), w @ np.sum(dx * du, 1)], [0.0, w @ np.sum(du * du, 1)]])
        M[1, 0] = M[0, 1]
        rhs = np.array([w @ np.sum(dx * dy, 1), w @ np.sum(du * dy, 1)])
        try:
            Minv = np.linalg.inv(M)
        except np.linalg.LinAlgError:
            continue
        a, b = Minv @ rhs
        r = dy - a * dx - b * du
        var = float(w @ np.sum(r * r, axis=1)) / (3.0 * max(w.sum() - 3.0, 1.0))  # per coordinate
        g = np.array([1.0, tn])
        scale = a + b * tn
        if scale > 0 and np.sqrt(max(var * g @ Minv @ g, 0.0)) < max_relative_sigma * scale:
            out[n] = scale
    return out


def glitches(t: np.ndarray, placed: np.ndarray, centres: np.ndarray, t_after: float, after: np.ndarray,
             factor: float, min_resected: int = 5) -> np.ndarray:  # fmt: skip
    """Which early frames the EKF placed off its own path: a frame whose position ``placed``
    (N x 3, at times ``t``, increasing) is farther from its resected centre (``centres``, a NaN
    row where it has none) than ``factor`` times the median such distance, and whose centre
    lies nearer than half that placement's distance to the line between its two neighbours'
    placements (the last frame's next neighbour is the position ``after``, at ``t_after``).
    The EKF's pose of one frame can be off while its motion across it is right (the first step
    after a map starts in motion: MonoSLAM's depths are a prior there); a resection that fails
    instead leaves its centre off the neighbours' line, and is not taken. The first frame has
    no neighbour before it and is never one. Boolean mask (N); all false with fewer than
    ``min_resected`` centres or ``factor`` 0."""
    n = len(t)
    out = np.zeros(n, bool)
    have = np.isfinite(centres).all(axis=1)
    if factor <= 0 or have.sum() < max(min_resected, 1):
        return out
    d = np.full(n, np.nan)
    d[have] = np.linalg.norm(placed[have] - centres[have], axis=1)
    bound = factor * float(np.median(d[have]))
    nxt = np.vstack([placed[1:], after[None, :]])
    t_nxt = np.append(t[1:], t_after)
    for k in np.flatnonzero(have & (np.nan_to_num(d) > bound)):
        if k == 0:
            continue
        w = (t[k] - t[k - 1]) / (t_nxt[k] - t[k - 1])
        line = (1.0 - w) * placed[k - 1] + w * nxt[k]
        out[k] = np.linalg.norm(centres[k] - line) < 0.5 * np.linalg.norm(placed[k] - line)
    return out
