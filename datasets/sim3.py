"""The least-squares similarity between two point sets (Umeyama 1991, "Least-squares estimation of
transformation parameters between two point patterns", IEEE TPAMI 13(4)).

Given points x_i (estimate) and y_i (reference), find R, t, s minimising
sum ||y_i - (s R x_i + t)||^2:

    mu_x, mu_y        means                                   (eqs. 34-35)
    Sigma_xy = 1/n sum (y_i - mu_y)(x_i - mu_x)^T              (eq. 38)
    U D V^T = svd(Sigma_xy);  S = diag(1, 1, det(U V^T))        (eqs. 39, 43)
    R = U S V^T                                                (eq. 40)
    s = trace(D S) / sigma_x^2                                 (eq. 42)
    t = mu_y - s R mu_x                                        (eq. 41)

Pure math, in the bottom layer because both the evaluation (``eval.align``: ATE alignment)
and the front end (``mono_slam.frontend.backend``: joining the early map to the refined one)
fit it.
"""

from __future__ import annotations

import numpy as np

from mono_slam.datasets.errors import MonoSlamError


class DegenerateAlignmentError(MonoSlamError):
    """Too few or collinear points: the alignment is not determined."""


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) with y ~ s R x + t; ``with_scale=False`` fixes s = 1 (SE(3))."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise DegenerateAlignmentError(f"need two (N, 3) point sets of equal shape, got {x.shape} and {y.shape}")
    n = x.shape[0]
    if n < 3:
        raise DegenerateAlignmentError(f"alignment needs at least 3 poses, got {n}")
    mu_x, mu_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mu_x, y - mu_y
    sigma_x2 = float((xc**2).sum() / n)
    cov = yc.T @ xc / n
    U, D, Vt = np.linalg.svd(cov)
    if D[1] < 1e-12 * max(D[0], 1e-300):
        raise DegenerateAlignmentError("the points are collinear (or coincide): rotation not determined")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / sigma_x2) if with_scale else 1.0
    t = mu_y - s * R @ mu_x
    return R, t, s


def apply(R: np.ndarray, t: np.ndarray, s: float, x: np.ndarray) -> np.ndarray:
    return s * np.asarray(x) @ R.T + t
