"""Filter steps as plain functions (numpy only, no I/O), shared by the four estimators."""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

_EYE: dict[int, np.ndarray] = {}


def eye(n: int) -> np.ndarray:
    """A cached identity matrix (read-only)."""
    if n not in _EYE:
        m = np.eye(n)
        m.setflags(write=False)
        _EYE[n] = m
    return _EYE[n]


def solve_spd(S: np.ndarray, B: np.ndarray) -> np.ndarray:
    """S^-1 B for a symmetric positive-definite S (LAPACK dposv: 3x less overhead than
    ``np.linalg.solve`` at this size). A covariance that is not positive definite is a
    failure, not a system to solve otherwise: ``LinAlgError``, on which the fusion loop resets
    (the compiled loop does the same, :func:`scale.fast._solve_spd`)."""
    _, x, info = lapack.dposv(S, B)
    if info != 0:
        raise np.linalg.LinAlgError("not positive definite")
    return x


def joseph_update(P: np.ndarray, K: np.ndarray, H: np.ndarray, R: np.ndarray) -> np.ndarray:
    """P+ = (I - K H) P (I - K H)^T + K R K^T (eqs. 42-43 with the transpose restored).

    The Joseph form is used for every filter: it holds for any gain (the SVSF gain is not
    the optimal one, for which the short form (I - K H) P would be exact), and it keeps
    P symmetric positive semi-definite in floating point.
    """
    IKH = eye(P.shape[0]) - K @ H
    out = IKH @ P @ IKH.T + K @ R @ K.T
    return 0.5 * (out + out.T)


def weighted_pinv(P: np.ndarray, H: np.ndarray) -> np.ndarray:
    """H+ = P H^T (H P H^T)^-1: the covariance-weighted pseudo-inverse (docs/scale.md 5).

    The filters compute it from the prior they already hold
    (:func:`scale.filters.base.weighted_pinv_from`); this standalone form is for the tests.

    It equals H^-1 when H is square, and it corrects the unmeasured states (v, lambda)
    through their correlation with the measured ones.
    """
    HP = H @ P
    return solve_spd(HP @ H.T, HP).T


def sat(y: np.ndarray) -> np.ndarray:
    """The SVSF saturation function: clip to [-1, 1], elementwise."""
    return np.clip(y, -1.0, 1.0)
