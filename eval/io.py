"""Evaluation at the level of files: what ``mono-slam evaluate`` and ``colmap`` compute.

The numbers come from :mod:`eval.metrics` and :mod:`eval.frontend`; this module reads
the inputs, names the figures in a JSON-ready summary, and writes it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from mono_slam.datasets.errors import DatasetError, MonoSlamError
from mono_slam.datasets.poses import PoseSourceResult
from mono_slam.datasets.sequence import Sequence
from mono_slam.datasets.trajio import read_trajectory
from mono_slam.eval.frontend import frontend_accuracy
from mono_slam.eval.metrics import AlignMode, Evaluation, evaluate
from mono_slam.eval.scale_results import EvaluationConfig


def evaluate_files(
    est: Path, gt: Path, align: AlignMode = "sim3", n: int = -1, max_diff_s: float = 0.01, offset_s: float = 0.0,
    est_frame: Literal["cam0", "body"] = "cam0",
) -> Evaluation:  # fmt: skip
    """ATE and RPE of the trajectory file ``est`` against ``gt``: a trajectory file, or a
    sequence folder whose ground truth is taken as the poses of ``est_frame``."""
    estimate, reference = read_trajectory(est), read_trajectory(gt, est_frame)
    try:
        return evaluate(estimate, reference, align, n, max_diff_s, offset_s)
    except MonoSlamError as e:
        raise DatasetError(est, str(e)) from None


def evaluation_summary(ev: Evaluation) -> dict[str, Any]:
    return {
        "ate_rmse": ev.ate["rmse"], "ate_mean": ev.ate["mean"], "ate_median": ev.ate["median"],
        "ate_std": ev.ate["std"], "ate_max": ev.ate["max"], "scale": ev.scale, "matched": ev.matched,
        "alignment": ev.alignment, "rpe_rmse": ev.rpe["rmse"] if ev.rpe else None,
    }  # fmt: skip


def source_summary(
    result: PoseSourceResult, seq: Sequence, cfg: EvaluationConfig | None = None
) -> tuple[dict[str, Any], str | None]:
    """A pose source's figures (:meth:`PoseSourceResult.summary`) with, when the sequence
    has a ground truth, its accuracy (ATE after Sim(3), scale drift); and why there is no
    accuracy, if there is none."""
    out = result.summary()
    out.update(ate_sim3_rmse=None, ate_percent=None, scale_drift=None)
    gt = seq.groundtruth_cam0()
    if gt is None:
        return out, "no ground truth with orientation"
    try:
        acc = frontend_accuracy(result.trajectory, gt, result.tracked_fraction, cfg)
    except MonoSlamError as e:
        return out, str(e)
    out.update(ate_sim3_rmse=acc.ate_rmse_m, ate_percent=acc.ate_percent, scale_drift=acc.scale_drift)
    return out, None
