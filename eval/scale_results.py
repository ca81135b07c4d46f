"""The results of a scale run, one definition per figure, used by every table.

``mono-slam run``, ``mono-slam scale``, ``mono-slam batch`` and the paper's real-IMU
table all build their rows here, so that a column means the same everywhere:

===================  ===========================================================================
key                  definition
===================  ===========================================================================
scale, sigma         the estimate lambda and its sigma at the last IMU step (metres per SLAM unit)
converged_s          the time from which lambda stays within ``tolerance`` of its own final value, and
                     not before the motion shows the scale (observable_from_s); None if it never does
scale_ratio          final scale / reference scale (1 is right)
final_scale_error    scale_ratio - 1, signed; the only error an offline estimator (the smoother) has
scale_rmse           relative RMSE of lambda(t) against the reference scale over t >= after_s
scale_rmse_local     the same against the windowed Sim(3) scale of the moment (a drifting front end)
ate_se3, ate_posyaw  ATE RMSE (m) of the metric trajectory lambda(t) x(t) after SE(3) / position+yaw
steps_per_s          filter steps (one prediction + one correction) per second, compiler excluded
realtime_factor      seconds of flight the estimator went through per second of its run
saturated_fraction   measurement components outside the SVSF family's boundary layer
trusted              consistent (scale.consistency: its NIS, and its scale against the reference
                     estimator's) and observable (scale.checks); trust_note says why not
sigma, sigma_filter  the reported sigma (inflated where inconsistent) and the estimator's own
disagreement_*       the fraction of the reference's estimates where this one's scale is beyond both
                     sigmas of it, and the worst |difference| in sigmas (the cross-check)
===================  ===========================================================================

Every time is in seconds since the first pose of the up-to-scale trajectory (the
history's ``origin_ns``), whenever the filter itself started: the scale RMSE's
``after_s``, ``converged_s`` and the figures' time axes share that origin.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from mono_slam.datasets.errors import MonoSlamError
from mono_slam.datasets.ranges import bounded
from mono_slam.datasets.trajectory import Trajectory, associate
from mono_slam.eval.metrics import evaluate
from mono_slam.eval.scale_metrics import reference_scale, scale_rmse, windowed_scale
from mono_slam.eval.tables import fmt_kind
from mono_slam.scale.estimate import ScaleRun
from mono_slam.scale.filters import labels
from mono_slam.scale.history import ScaleHistory

if TYPE_CHECKING:  # gtsam is imported only where the smoother runs
    from mono_slam.scale.smoother import SmootherResult


@dataclass
class EvaluationConfig:
    max_diff_s: float = 0.02  # association of estimate and ground-truth stamps
    scale_error_after_s: float = bounded(10.0, 0.0)  # scale RMSE over t >= this, t from the first pose
    window_s: float = 10.0  # windows of the local (windowed Sim(3)) reference scale


@dataclass
class ScaleReference:
    """What a scale estimate is held against: a global scale, optionally a windowed one
    (seconds since the first pose), and the camera's metric ground truth for the ATE."""

    scale: float
    groundtruth_cam0: Trajectory | None = None
    windowed: tuple[np.ndarray, np.ndarray] | None = None  # (t_s, scale)
    window_s: float | None = None
    source: str = ""  # how the reference was had, for captions

    @property
    def drift(self) -> float | None:
        """max / min of the windowed scale - 1: the scale drift of the pose source."""
        if self.windowed is None:
            return None
        return float(self.windowed[1].max() / self.windowed[1].min() - 1.0)


def reference_from_groundtruth(sTc: Trajectory, gt_cam0: Trajectory, cfg: EvaluationConfig) -> ScaleReference:
    """The Sim(3) scale of the up-to-scale trajectory on the ground truth, and the same
    over sliding windows: a drifting front end has a scale of the moment, which is what a
    filter with a scale state can follow."""
    lam = reference_scale(sTc, gt_cam0, max_diff_s=cfg.max_diff_s)
    windowed = None
    i, _ = associate(sTc, gt_cam0, cfg.max_diff_s)
    if (sTc.timestamps_ns[i[-1]] - sTc.timestamps_ns[i[0]]) * 1e-9 >= 2 * cfg.window_s:  # a drift needs two windows
        tc, sc = windowed_scale(sTc, gt_cam0, cfg.window_s, 1.0, cfg.max_diff_s, min_path_m=1.0)
        windowed = (tc, sc) if sc.size >= 2 else None
    return ScaleReference(lam, gt_cam0, windowed, cfg.window_s, "Sim(3) of the poses on the ground truth")


def filter_row(
    h: ScaleHistory, run: ScaleRun, reference: ScaleReference | None, cfg: EvaluationConfig,
) -> dict[str, Any]:  # fmt: skip
    observable = run.checks.observable_from_s
    converged = h.converged_s(None, run.cfg.convergence_tolerance)
    if run.cfg.checks.enabled:  # never converged before the motion shows the scale
        converged = None if observable is None or converged is None else max(converged, observable)
    trusted, why = run.trusted(h.filter)
    span = (h.t_ns[-1] - h.t_ns[0]) * 1e-9 if h.t_ns.size > 1 else 0.0
    row: dict[str, Any] = {
        "filter": h.filter, "label": labels().get(h.filter, h.filter), "scale": float(h.scale[-1]),
        "sigma": float(h.sigma[-1]), "converged_s": converged, "observable_from_s": observable,
        "steps_per_s": h.steps_per_second, "realtime_factor": round(span / h.runtime_s) if h.runtime_s > 0 else None,
        "saturated_fraction": h.saturated_fraction, "gated_vision": h.gated_vision, "resets": len(h.resets),
        "trusted": trusted, "trust_note": why,
    }  # fmt: skip
    if h.sigma_filter is not None:
        row["sigma_filter"] = float(h.sigma_filter[-1])
    if h.consistency is not None:
        row["inconsistent_fraction"] = h.consistency.fraction
        row["nis_window_worst"] = h.consistency.worst()
    if h.agreement is not None:
        row["disagreement_fraction"] = h.agreement.fraction
        row["disagreement_worst"] = h.agreement.worst()
    nis = h.nis_vision[np.isfinite(h.nis_vision)]
    if nis.size:  # the vision innovations' consistency (6 dof)
        row["nis_vision_median"], row["nis_vision_max"] = float(np.median(nis)), float(nis.max())
    if reference is None:
        return row
    row["scale_ratio"] = row["scale"] / reference.scale
    row["final_scale_error"] = row["scale_ratio"] - 1.0
    row["scale_rmse"] = scale_rmse(h.times_s, h.scale, reference.scale, cfg.scale_error_after_s)
    if reference.windowed is not None:
        row["scale_rmse_local"] = scale_rmse(h.times_s, h.scale, reference.windowed, cfg.scale_error_after_s)
    if reference.groundtruth_cam0 is not None:
        # the trajectory handed out (each pose with its map's last scale) and the live one
        for suffix, live in (("", False), ("_live", True)):
            metric = run.metric(h.filter, live=live)
            for mode in ("se3", "posyaw"):
                try:
                    e = evaluate(metric, reference.groundtruth_cam0, mode, max_diff_s=cfg.max_diff_s)  # type: ignore[arg-type]
                except MonoSlamError:  # too few metric poses matched: no ATE, the rest of the row stands
                    row[f"ate_{mode}{suffix}"] = None
                else:
                    row[f"ate_{mode}{suffix}"] = e.ate["rmse"]
    return row


def checks_summary(run: ScaleRun) -> dict[str, Any]:
    """What the input checks found (scale.checks), for metrics.json and --json."""
    c = run.checks
    out: dict[str, Any] = {"notes": list(c.notes), "time_offset_applied_s": c.time_offset_applied_s,
                           "observable_from_s": c.observable_from_s}  # fmt: skip
    if c.rates is not None:
        r = c.rates
        out["gyroscope"] = {"time_offset_s": r.time_offset_s, "bias": r.gyro_bias.tolist(), "gain": r.gain,
                            "axes_deg": r.axes_deg, "explained": r.explained,
                            "rotation_rms": r.rotation_rms}  # fmt: skip
    if c.motion is not None:
        f = c.motion
        out["motion_fit"] = {"window_s": (f.t1_ns - f.t0_ns) * 1e-9, "scale": f.scale,
                             "relative_sigma": f.relative_sigma, "explained": f.explained,
                             "manoeuvre_m": f.manoeuvre_m, "residual_m": f.residual_m}  # fmt: skip
    if c.bridges:  # the gaps before the later maps: how far the IMU moved the body from the last velocity
        out["bridges"] = [{"at_s": b.at_s, "gap_s": b.gap_s, "miss_m": b.miss_m, "trusted": not b.bad}
                          for b in c.bridges]  # fmt: skip
    return out


def smoother_row(sm: SmootherResult, reference: ScaleReference | None) -> dict[str, Any]:
    row: dict[str, Any] = {"filter": "smoother", "label": "GTSAM smoother (offline)", "scale": sm.scale,
                           "sigma": sm.sigma}  # fmt: skip
    if reference is not None:
        row["scale_ratio"] = sm.scale / reference.scale
        row["final_scale_error"] = row["scale_ratio"] - 1.0
    return row


def estimator_rows(
    run: ScaleRun | None, reference: ScaleReference | None, cfg: EvaluationConfig | None = None,
    smoother: SmootherResult | None = None,
) -> list[dict[str, Any]]:  # fmt: skip
    """One row per filter of ``run`` (and the smoother's, if given)."""
    cfg = cfg or EvaluationConfig()
    rows = [filter_row(h, run, reference, cfg) for h in run.histories.values()] if run is not None else []
    if smoother is not None:
        rows.append(smoother_row(smoother, reference))
    return rows


def column_titles(cfg: EvaluationConfig | None = None, tolerance: float = 0.01) -> dict[str, str]:
    """The header of each column, with the definition's parameters in it."""
    cfg = cfg or EvaluationConfig()
    after = f"{cfg.scale_error_after_s:g}"
    return {
        "filter": "filter", "label": "estimator", "scale": "final scale", "sigma": "sigma",
        "converged_s": f"converged to {100 * tolerance:g} % (s)", "scale_ratio": "scale / reference",
        "final_scale_error": "final scale error (rel.)", "scale_rmse": f"scale RMSE rel. (t >= {after} s)",
        "scale_rmse_local": f"local scale RMSE rel. (t >= {after} s)", "ate_se3": "ATE SE(3) (m)",
        "ate_posyaw": "ATE pos+yaw (m)", "ate_se3_live": "live: ATE SE(3) (m)",
        "ate_posyaw_live": "live: ATE pos+yaw (m)", "steps_per_s": "steps/s", "saturated_fraction": "saturated",
        "nis_vision_median": "vision NIS median", "nis_vision_max": "vision NIS max", "gated_vision": "poses gated",
        "resets": "resets", "trusted": "trusted", "sigma_filter": "its own sigma",
        "inconsistent_fraction": "time inconsistent", "nis_window_worst": "worst windowed NIS / dof",
        "disagreement_fraction": "time disagreeing", "disagreement_worst": "worst disagreement (sigma)",
        "observable_from_s": "observable from (s)", "realtime_factor": "x real time",
    }  # fmt: skip


# the kind of each column's figure (eval.tables.KIND_FORMATS); the others are scales and ratios
COLUMN_KINDS = {"steps_per_s": "rate", "realtime_factor": "rate", "converged_s": "seconds",
                "observable_from_s": "seconds", "ate_se3": "metres", "ate_posyaw": "metres", "ate_se3_live": "metres",
                "ate_posyaw_live": "metres"}  # fmt: skip


def table(rows: list[dict[str, Any]], keys: tuple[str, ...], titles: dict[str, str]) -> tuple[list[str], list[list]]:
    """(header, rows) of the ``keys`` columns, ready for :mod:`eval.tables`: the figures of a
    known kind formatted as every table writes that kind (rates with thousands separators,
    seconds and metres with fixed decimals)."""
    return [titles[k] for k in keys], [[fmt_kind(r.get(k), COLUMN_KINDS.get(k)) if k in COLUMN_KINDS else r.get(k)
                                        for k in keys] for r in rows]  # fmt: skip
