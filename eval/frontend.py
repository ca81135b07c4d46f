"""Accuracy of an up-to-scale front end against a sequence's ground truth.

The figures the front-end benchmark and the real-sequence tests report, in one place:
ATE RMSE after Sim(3) (metres, and percent of the ground-truth path length through the
matched frames), the fraction of frames tracked, and the scale drift, read off the
windowed Sim(3) scale (:func:`eval.scale_metrics.windowed_scale`) as the ratio of its
largest to its smallest value minus one.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from datasets.euroc import EurocSequence
from datasets.trajectory import Trajectory, associate, path_length
from eval.metrics import evaluate
from eval.scale_metrics import windowed_scale


@dataclass(frozen=True)
class FrontendAccuracy:
    frames: int
    tracked_fraction: float
    matched: int
    path_m: float  # ground-truth path length through the matched frames
    ate_rmse_m: float  # after Sim(3)
    ate_percent: float  # of path_m
    scale: float  # the Sim(3) scale (metres per SLAM unit)
    scale_drift: float | None  # max / min of the windowed scale - 1 (None: too short)
    window_s: float

    def as_dict(self) -> dict[str, float | int | None]:
        return asdict(self)


def cam0_reference(seq: EurocSequence) -> Trajectory:
    """The ground truth of cam0: the body trajectory moved through cam0's T_BS."""
    if seq.groundtruth is None or not seq.groundtruth.has_orientation:
        raise ValueError(f"{seq.mav0}: no ground truth with orientation")
    ref = seq.groundtruth.trajectory
    return ref.transformed(xTy=seq.cam0.sensor.bTc, child="cam0") if seq.cam0 is not None else ref


def frontend_accuracy(
    est: Trajectory, ref: Trajectory, tracked_fraction: float, window_s: float = 10.0, max_diff_s: float = 0.02
) -> FrontendAccuracy:
    e = evaluate(est, ref, "sim3", max_diff_s=max_diff_s)
    i, j = associate(est, ref, max_diff_s)
    path = path_length(ref.positions[j])  # at the frame times: motion-capture jitter at 100-200 Hz would add to it
    drift = None
    duration = (est.timestamps_ns[i[-1]] - est.timestamps_ns[i[0]]) * 1e-9
    if duration >= 2 * window_s:
        _, s = windowed_scale(est, ref, window_s, step_s=window_s / 4, max_diff_s=max_diff_s, min_path_m=1.0)
        drift = float(s.max() / s.min() - 1.0) if s.size >= 2 else None
    ate = float(e.ate["rmse"])
    return FrontendAccuracy(len(est), tracked_fraction, e.matched, path, ate, 100.0 * ate / path if path > 0 else
                            float("inf"), float(e.scale), drift, window_s)  # fmt: skip
