"""The library's public names: from a sequence folder to a metric trajectory and its error
in a few calls, with the same defaults as ``mono-slam run`` (the README shows them in ten
lines, and ``tests/test_api.py`` runs exactly that code).

The recipe is ``run``'s (``mono_slam.app.pipeline``) without its report, plots and run
folder: open the sequence, track it (the configured pose source: by default our
inverse-depth EKF with its keyframe bundle adjustment), recover the metric scale from the
IMU with every configured estimator, take the estimate the product hands out, and compare
with the ground truth. These names are kept stable across changes of the command line;
``mono_slam`` re-exports them (``from mono_slam import track``).
"""

from __future__ import annotations

from pathlib import Path

import mono_slam
from mono_slam.app.config import Config as Config
from mono_slam.app.config import load_config as load_config
from mono_slam.datasets.poses import PoseSourceResult as PoseSourceResult
from mono_slam.datasets.sequence import Sequence as Sequence
from mono_slam.datasets.sequence import open_sequence as open_sequence
from mono_slam.datasets.trajectory import Trajectory as Trajectory
from mono_slam.eval.align import AlignMode
from mono_slam.eval.metrics import Evaluation as Evaluation
from mono_slam.eval.metrics import evaluate as evaluate
from mono_slam.scale.estimate import ScaleRun as ScaleRun
from mono_slam.scale.estimate import estimate_scale

# the public names, listed once in mono_slam/__init__.py (which re-exports them from here)
__all__ = list(mono_slam.__all__)


def track(seq: Sequence | str | Path, out: str | Path, cfg: Config | None = None) -> PoseSourceResult:
    """The up-to-scale camera trajectory of ``seq`` (``result.trajectory``: the camera in
    the SLAM frame, at the tracked frames), from the configured pose source; its files
    (trajectory.tum, frames.csv, ...) are written into ``out``."""
    from mono_slam.frontend.sources import run_source

    cfg = cfg or Config()
    return run_source(seq, out, cfg.frontend, sequence=cfg.sequence)


def recover_scale(seq: Sequence, poses: PoseSourceResult, cfg: Config | None = None) -> ScaleRun:
    """Every configured estimator's metric scale of ``poses`` from ``seq``'s IMU (a new map
    of the front end starts a new scale). ``run.product()`` names the estimate to use and
    whether it is to be trusted; ``run.metric(name)`` is its metric camera trajectory (every pose with
    the last scale of its map; ``live=True``: each pose as it was placed while running)."""
    from mono_slam.app.pipeline import sequence_imu

    cfg = cfg or Config()
    return estimate_scale(poses.trajectory, sequence_imu(seq), seq.bTc, list(cfg.filters), cfg.scale,
                          poses.scale_segments)  # fmt: skip


def ate(est: Trajectory, ref: Trajectory, mode: AlignMode = "se3") -> float:
    """The absolute trajectory error (RMSE, metres) of ``est`` against ``ref`` after aligning
    it by ``mode`` (``se3`` for a metric trajectory, ``sim3`` for an up-to-scale one), as evo
    computes it (:func:`eval.metrics.evaluate` has the rest: RPE, per-pose errors)."""
    return float(evaluate(est, ref, mode).ate["rmse"])
