"""Accuracy of an up-to-scale front end against a sequence's ground truth.

The figures the front-end benchmark, the real-sequence tests and ``mono-slam run``
report, in one place: ATE RMSE after Sim(3) (metres, and percent of the ground-truth
path length through the matched frames), the fraction of frames tracked, and the scale
drift of :class:`eval.scale_results.ScaleReference` (the windowed Sim(3) scale's largest
over its smallest value, minus one), the orientation drift, and the end pose's error after
aligning the first seconds alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mono_slam.datasets.sim3 import apply, umeyama
from mono_slam.datasets.trajectory import Trajectory, associate, path_length
from mono_slam.eval.metrics import evaluate
from mono_slam.eval.scale_results import EvaluationConfig, ScaleReference, reference_from_groundtruth


@dataclass(frozen=True)
class FrontendAccuracy:
    frames: int
    tracked_fraction: float
    matched: int
    path_m: float  # ground-truth path length through the matched frames
    ate_rmse_m: float  # after Sim(3)
    ate_percent: float  # of path_m
    scale: float  # the Sim(3) scale (metres per SLAM unit)
    scale_drift: float | None  # max / min of the windowed scale - 1 (None: shorter than two windows)
    window_s: float


def frontend_accuracy(
    est: Trajectory, ref: Trajectory, tracked_fraction: float, cfg: EvaluationConfig | None = None,
    reference: ScaleReference | None = None,
) -> FrontendAccuracy:  # fmt: skip
    """``reference``: the scale reference of ``est`` on ``ref`` if it is already at hand."""
    cfg = cfg or EvaluationConfig()
    e = evaluate(est, ref, "sim3", max_diff_s=cfg.max_diff_s)
    _, j = associate(est, ref, cfg.max_diff_s)
    path = path_length(ref.positions[j])  # at the frame times: motion-capture jitter at 100-200 Hz would add to it
    reference = reference or reference_from_groundtruth(est, ref, cfg)
    ate = float(e.ate["rmse"])
    return FrontendAccuracy(len(est), tracked_fraction, e.matched, path, ate, 100.0 * ate / path if path > 0 else
                            float("inf"), float(e.scale), reference.drift, cfg.window_s)  # fmt: skip


def orientation_drift_deg(est: Trajectory, ref: Trajectory) -> np.ndarray:
    """At each pose of ``est``, the angle (degrees) between its rotation since its first pose
    and the ground truth's since the same time (``ref`` interpolated at ``est``'s times): the
    orientation drift, which no alignment removes but the first pose's."""
    Re, Rg = est.rotations, ref.interpolate(est.timestamps_ns).rotations
    return np.degrees((Rg.inv() * ((Rg[0] * Re[0].inv()) * Re)).magnitude())


def end_error_m(est: Trajectory, ref: Trajectory, align_s: tuple[float, float] = (2.0, 10.0)) -> float:
    """The last pose's distance from the ground truth (``ref`` interpolated at ``est``'s times)
    after a Sim(3) alignment on the seconds ``align_s`` after ``est``'s first pose only: the
    drift accumulated since then, which an alignment of the whole trajectory would spread
    over it (what a loop closure has to take out)."""
    g = ref.interpolate(est.timestamps_ns)
    t = (est.timestamps_ns - est.timestamps_ns[0]) * 1e-9
    first = (t >= align_s[0]) & (t <= align_s[1])
    R, tt, s = umeyama(est.positions[first], g.positions[first])
    return float(np.linalg.norm(apply(R, tt, s, est.positions[-1:]) - g.positions[-1:]))
