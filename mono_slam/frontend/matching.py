"""Active search: find a feature's patch inside its 95 % innovation ellipse.

The predicted pixel ``uv`` and the innovation covariance ``S`` (2x2) bound where the
feature can be: ``d^T S^-1 d <= chi2_2(0.95) = 5.991``. The patch template is compared by
zero-mean normalised cross-correlation (``cv2.matchTemplate``, TM_CCOEFF_NORMED) at every
integer position of the ellipse's bounding box; positions outside the ellipse are
excluded; the best score is refined to sub-pixel by a parabola through its neighbours.
A match below ``min_score`` is reported as not found.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

CHI2_2_95 = 5.991


@dataclass(frozen=True)
class Match:
    uv: np.ndarray  # sub-pixel position of the patch centre
    score: float  # NCC in [-1, 1]


def ellipse_bounds(S: np.ndarray, chi2: float = CHI2_2_95) -> np.ndarray:
    """Half-widths (du, dv) of the axis-aligned box around the ellipse d^T S^-1 d <= chi2."""
    return np.sqrt(chi2 * np.diag(S))


def search(
    image: np.ndarray, template: np.ndarray, uv: np.ndarray, S: np.ndarray, min_score: float = 0.8,
    chi2: float = CHI2_2_95, max_half_width: int = 60,
) -> Match | None:  # fmt: skip
    """Best NCC match of ``template`` (odd size) centred inside the ellipse around ``uv``."""
    th, tw = template.shape
    if th % 2 == 0 or tw % 2 == 0:
        raise ValueError("the template must have odd width and height")
    hu, hv = np.minimum(ellipse_bounds(S, chi2), max_half_width)
    u0, v0 = int(np.floor(uv[0] - hu)), int(np.floor(uv[1] - hv))
    u1, v1 = int(np.ceil(uv[0] + hu)), int(np.ceil(uv[1] + hv))
    ry, rx = th // 2, tw // 2
    H, W = image.shape
    u0, v0 = max(u0, rx), max(v0, ry)
    u1, v1 = min(u1, W - 1 - rx), min(v1, H - 1 - ry)
    if u1 < u0 or v1 < v0:
        return None
    region = image[v0 - ry : v1 + ry + 1, u0 - rx : u1 + rx + 1]
    scores = cv2.matchTemplate(region, template, cv2.TM_CCOEFF_NORMED)  # (v1-v0+1, u1-u0+1)
    du_ = (np.arange(u0, u1 + 1) - uv[0])[None, :]
    dv_ = (np.arange(v0, v1 + 1) - uv[1])[:, None]
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]  # d^T S^-1 d with the 2x2 inverse written out
    inside = (S[1, 1] * du_**2 - (S[0, 1] + S[1, 0]) * du_ * dv_ + S[0, 0] * dv_**2) <= chi2 * det
    scores = np.where(inside, scores, -np.inf)
    j, i = np.unravel_index(int(np.argmax(scores)), scores.shape)
    best = float(scores[j, i])
    if not np.isfinite(best) or best < min_score:
        return None

    def offset(a: float, b: float, c: float) -> float:  # parabola vertex through (-1, a), (0, b), (1, c)
        den = a - 2 * b + c
        return 0.0 if not np.isfinite(den) or den >= 0 else float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))

    du = offset(scores[j, i - 1], best, scores[j, i + 1]) if 0 < i < scores.shape[1] - 1 else 0.0
    dv = offset(scores[j - 1, i], best, scores[j + 1, i]) if 0 < j < scores.shape[0] - 1 else 0.0
    return Match(np.array([u0 + i + du, v0 + j + dv]), best)


# ----------------------------------------------------------------------------- compiled
# The same search for every visible feature of a frame, with the per-feature Python of
# :func:`search` (the ellipse's mask, the masked argmax, the parabolas: numpy calls on small
# arrays, most of the matching's time) in one compiled function per feature. The scores are
# OpenCV's as before (its SIMD correlation beat a compiled loop of ours 1.6x here), and every
# operation on them is :func:`search`'s, in its order: the two give the same matches.


@njit(cache=True)
def _offset(a: np.float32, b: np.float32, c: np.float32) -> float:
    """:func:`search`'s parabola, in float32 as numpy computes it there on OpenCV's scores."""
    den = a - np.float32(2.0) * b + c
    if not np.isfinite(den) or den >= 0:
        return 0.0
    return float(min(np.float32(0.5), max(np.float32(-0.5), np.float32(0.5) * (a - c) / den)))


@njit(cache=True)
def _best_in_ellipse(scores: np.ndarray, u0: int, v0: int, u: float, v: float, S: np.ndarray, chi2: float,
                     min_score: float) -> tuple[float, float, float]:  # fmt: skip
    """The best score inside the ellipse and its sub-pixel position (NaN if below ``min_score``)."""
    nj, ni = scores.shape
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    masked = np.full((nj, ni), -np.inf, dtype=np.float32)
    bj, bi, best = -1, -1, -np.inf
    for j in range(nj):
        dv = (v0 + j) - v
        for i in range(ni):
            du = (u0 + i) - u
            if (S[1, 1] * du**2 - (S[0, 1] + S[1, 0]) * du * dv + S[0, 0] * dv**2) <= chi2 * det:
                masked[j, i] = scores[j, i]
                if scores[j, i] > best:  # the first of equal scores in row-major order, as np.argmax
                    bj, bi, best = j, i, float(scores[j, i])
    if bj < 0 or not np.isfinite(best) or best < min_score:
        return np.nan, np.nan, best
    b = masked[bj, bi]
    du_ = _offset(masked[bj, bi - 1], b, masked[bj, bi + 1]) if 0 < bi < ni - 1 else 0.0
    dv_ = _offset(masked[bj - 1, bi], b, masked[bj + 1, bi]) if 0 < bj < nj - 1 else 0.0
    return u0 + bi + du_, v0 + bj + dv_, best


def search_batch(image: np.ndarray, templates: list[np.ndarray], uv: np.ndarray, S: np.ndarray, min_score: float = 0.8,
                 chi2: float = CHI2_2_95, max_half_width: int = 60) -> np.ndarray:  # fmt: skip
    """:func:`search` for ``N`` features (``uv`` (N, 2), ``S`` (N, 2, 2)) on a float32
    ``image``: the matched sub-pixel positions (N, 2), NaN where there is no match."""
    H, W = image.shape
    out = np.full((len(templates), 2), np.nan)
    half = np.minimum(np.sqrt(chi2 * np.stack([S[:, 0, 0], S[:, 1, 1]], axis=1)), max_half_width)
    lo, hi = np.floor(uv - half).astype(int), np.ceil(uv + half).astype(int)
    for k, template in enumerate(templates):
        th, tw = template.shape
        ry, rx = th // 2, tw // 2
        u0, v0 = max(int(lo[k, 0]), rx), max(int(lo[k, 1]), ry)
        u1, v1 = min(int(hi[k, 0]), W - 1 - rx), min(int(hi[k, 1]), H - 1 - ry)
        if u1 < u0 or v1 < v0:
            continue
        scores = cv2.matchTemplate(image[v0 - ry : v1 + ry + 1, u0 - rx : u1 + rx + 1], template, cv2.TM_CCOEFF_NORMED)
        out[k, 0], out[k, 1], _ = _best_in_ellipse(scores, u0, v0, float(uv[k, 0]), float(uv[k, 1]), S[k], chi2,
                                                   min_score)  # fmt: skip
    return out
