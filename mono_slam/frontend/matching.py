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
