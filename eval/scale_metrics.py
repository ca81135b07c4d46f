"""Scale metrics for up-to-scale trajectories and scale estimates.

- :func:`reference_scale`: the Sim(3) scale that maps the estimate onto the reference
  (metres per estimate unit: our lambda), over the whole run;
- :func:`windowed_scale`: the same over sliding time windows, which shows scale drift;
- :func:`scale_rmse`: the relative RMSE of a scale history against a reference, over
  the times from ``after_s`` on (seconds since the history's origin, the first pose);
- :func:`scale_error`: ``max(s / s_ref, s_ref / s) - 1``, symmetric in over- and under-estimation.
"""

from __future__ import annotations

import math

import numpy as np

from mono_slam.datasets.trajectory import Trajectory, associate, path_length
from mono_slam.eval.align import DegenerateAlignmentError, umeyama


def reference_scale(est: Trajectory, ref: Trajectory, max_diff_s: float = 0.01) -> float:
    i, j = associate(est, ref, max_diff_s)
    return umeyama(est.positions[i], ref.positions[j], with_scale=True)[2]


def windowed_scale(
    est: Trajectory, ref: Trajectory, window_s: float = 10.0, step_s: float = 1.0, max_diff_s: float = 0.01,
    min_poses: int = 10, min_path_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(window centre times in seconds since the estimate's start, Sim(3) scale per window).

    Windows with fewer than ``min_poses`` matches, a reference path shorter than
    ``min_path_m`` (a scale from millimetres of motion is noise) or degenerate (collinear)
    motion are skipped.
    """
    i, j = associate(est, ref, max_diff_s)
    t = (est.timestamps_ns[i] - est.timestamps_ns[0]) * 1e-9
    centres, scales = [], []
    for lo in np.arange(t[0], max(t[-1] - window_s, t[0]) + 1e-9, step_s):
        w = (t >= lo) & (t <= lo + window_s)
        if w.sum() < min_poses:
            continue
        if min_path_m > 0 and path_length(ref.positions[j[w]]) < min_path_m:
            continue
        try:
            scales.append(umeyama(est.positions[i[w]], ref.positions[j[w]], with_scale=True)[2])
        except DegenerateAlignmentError:
            continue
        centres.append(lo + window_s / 2)
    return np.asarray(centres), np.asarray(scales)


def scale_rmse(
    t_s: np.ndarray, scale: np.ndarray, reference: float | tuple[np.ndarray, np.ndarray], after_s: float = 0.0
) -> float | None:
    """``sqrt(mean((scale / reference - 1)^2))`` over ``t_s >= after_s``.

    ``reference``: a constant scale, or a curve ``(t_ref_s, scale_ref)`` on the same time
    axis, interpolated and used only inside its span. None when no sample qualifies.
    """
    keep = t_s >= after_s
    if isinstance(reference, tuple):
        t_ref, s_ref = reference
        keep &= (t_s >= t_ref[0]) & (t_s <= t_ref[-1])
        ref = np.interp(t_s[keep], t_ref, s_ref)
    else:
        ref = np.full(int(keep.sum()), float(reference))
    if not keep.any():
        return None
    return float(np.sqrt(np.mean((scale[keep] / ref - 1.0) ** 2)))


def tracking_lag(t_s: np.ndarray, scale: np.ndarray, truth: np.ndarray, max_lag_s: float = 10.0,
                 step_s: float = 0.05) -> float:  # fmt: skip
    """The delay (seconds, >= 0) by which ``scale(t)`` follows a varying ``truth(t)`` (both
    on ``t_s``): the shift of the truth that best correlates with the estimate."""
    x = scale - scale.mean()
    best, lag = -math.inf, 0.0
    for shift in np.arange(0.0, max_lag_s + 1e-9, step_s):
        y = np.interp(t_s - shift, t_s, truth)
        y = y - y.mean()
        c = float(x @ y) / float(np.linalg.norm(x) * np.linalg.norm(y) + 1e-300)
        if c > best:
            best, lag = c, float(shift)
    return lag


def scale_error(s: float | np.ndarray, s_ref: float | np.ndarray) -> float | np.ndarray:
    """``max(s / s_ref, s_ref / s) - 1``. A metric for library users; no table of ours uses it."""
    return np.maximum(np.asarray(s) / s_ref, s_ref / np.asarray(s)) - 1.0
