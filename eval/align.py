"""Alignment of an estimated trajectory with a reference before its errors: the modes, and
the ATE in its simplest form. The least-squares similarity itself (Umeyama 1991) is
:mod:`datasets.sim3`'s, re-exported here."""

from __future__ import annotations

from typing import Literal

import numpy as np

from mono_slam.datasets.sim3 import DegenerateAlignmentError, apply, umeyama

__all__ = ["AlignMode", "DegenerateAlignmentError", "apply", "ate_rmse", "umeyama"]

# what an estimate may be aligned with before its errors: a similarity, a rigid motion,
# position and yaw only (a gravity-aligned estimate), or nothing
AlignMode = Literal["sim3", "se3", "posyaw", "none"]


def ate_rmse(est: np.ndarray, ref: np.ndarray, with_scale: bool = False) -> tuple[float, float]:
    """RMSE of the aligned estimate's position errors, and the alignment's scale.

    For the tests: a second, minimal formulation of :func:`eval.metrics.evaluate`'s ATE."""
    R, t, s = umeyama(est, ref, with_scale)
    err = np.linalg.norm(apply(R, t, s, est) - ref, axis=1)
    return float(np.sqrt(np.mean(err**2))), s
