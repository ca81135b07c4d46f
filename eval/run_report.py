"""The report of one ``mono-slam run``: report.md with its tables and figures.

The rows come from :mod:`eval.scale_results` (one definition per figure); this module
only lays them out and draws the scale and top-view figures, on the time axis every
figure shares (seconds since the first pose).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mono_slam.datasets.atomic import atomic_write_text
from mono_slam.datasets.errors import MonoSlamError
from mono_slam.eval import plots
from mono_slam.eval.metrics import evaluate
from mono_slam.eval.scale_results import EvaluationConfig, ScaleReference, column_titles, table
from mono_slam.eval.tables import fmt_kind, markdown
from mono_slam.scale.estimate import ScaleRun
from mono_slam.scale.filters import labels

SCALE_COLUMNS = ("label", "scale", "sigma", "trusted", "converged_s", "scale_ratio", "final_scale_error", "scale_rmse",
                 "scale_rmse_local", "ate_se3", "ate_posyaw", "ate_se3_live", "realtime_factor")  # fmt: skip
NIS_COLUMNS = ("label", "nis_vision_median", "nis_vision_max", "nis_window_worst", "inconsistent_fraction",
               "disagreement_fraction", "disagreement_worst", "sigma_filter", "gated_vision", "resets",
               "saturated_fraction")  # fmt: skip


def frontend_line(f: dict[str, Any]) -> str:
    line = (f"Front end ({f['source']}): {f['frames']} frames, {100 * f['tracked_fraction']:.0f} % tracked, "
            f"{f['reinitialised']} re-initialisations, {fmt_kind(f['frames_per_s'], 'fps')} frames/s.")  # fmt: skip
    if f.get("scale_lost_s"):
        at = ", ".join(f"{t:.1f}" for t in f["scale_lost_s"][:5])
        line += f" The map lost its scale at {at} s (a new segment each)."
    h = f.get("health")
    if h is None:
        return line
    if h.get("maps_joined"):
        line += f" {h['maps_joined']} map(s) started anew joined the map before by its places (one segment)."
    if h["trusted"] is None:
        return f"{line} Its scale: {h['why']}."
    span = "" if h["ratio_span"] is None else f", its two estimates within a factor {h['ratio_span']:.2f}"
    verdict = "trusted" if h["trusted"] else f"**not to be trusted**: {h['why']}"
    return f"{line} Its scale ({h['solves']} bundle adjustments, {h['rejected']} rejected{span}): {verdict}."


def write_run_report(
    run_dir: Path, name: str, steps: Sequence[Any], m: dict[str, Any], run: ScaleRun | None,
    reference: ScaleReference | None, cfg: EvaluationConfig, tolerance: float,
) -> None:  # fmt: skip
    lines = [f"# mono-slam run: {name}", ""]
    step_rows = [[s.name, "this file" if s.name == "report" else s.status, f"{s.seconds:.1f}", s.message]
                 for s in steps]  # fmt: skip
    lines += ["## Steps", "", markdown(["step", "status", "seconds", "note"], step_rows)]
    if m.get("note"):
        lines += [f"Note: {m['note']}.", ""]
    if m.get("frontend"):
        f = m["frontend"]
        lines += [frontend_line(f), ""]
        if f.get("skipped"):
            lines += [f"Skipped {f['skipped']} frames:", ""] + [f"- {x}" for x in f.get("skipped_frames", [])] + [""]
    if reference is not None:
        lines += [f"Reference scale ({reference.source}): {reference.scale:.4f} m per SLAM unit; front-end ATE after "
                  f"Sim(3): {m['frontend_ate_sim3']:.3f} m.", ""]  # fmt: skip
        if reference.windowed is not None:
            s = reference.windowed[1]
            lines += [f"Front-end scale drift: the {reference.window_s:g} s windowed Sim(3) scale spans "
                      f"{s.min():.4f}-{s.max():.4f} ({100 * (reference.drift or 0):.0f} %); 'local' errors below are "
                      "against it.", ""]  # fmt: skip
    if m.get("product"):
        p = m["product"]
        verdict = "trusted" if p["trusted"] else f"**not to be trusted**: {p['why']}"
        label = labels().get(p["estimator"], p["estimator"])
        lines += [f"Metric trajectory (`{p['trajectory']}`, every pose with the last scale of its map; as placed "
                  f"while running: `{p.get('live_trajectory', '-')}`): {label}, {verdict}.", ""]  # fmt: skip
    checks = m.get("scale_checks") or {}
    if checks.get("notes"):
        lines += ["Scale input checks:", ""] + [f"- {n}" for n in checks["notes"]] + [""]
    rows = m.get("filters") or []
    if rows:
        titles = column_titles(cfg, tolerance)
        header, body = table(rows, SCALE_COLUMNS, titles)
        lines += ["## Scale", "", markdown(header, body, "Per estimator: final scale and sigma; errors against the "
                                           "reference scale, times in seconds since the first pose; ATE of the metric "
                                           "trajectory handed out (every pose with the last scale of its map) after "
                                           "SE(3) and position+yaw alignments (no scale correction), and of the "
                                           "live one, lambda(t) x(t), each pose as placed while running")]  # fmt: skip
        untrusted = [r for r in rows if r.get("trusted") is False]
        if untrusted:  # why each "no" of the table is one
            lines += ["", "Not to be trusted:", ""] + [f"- {r['label']}: {r.get('trust_note', '')}" for r in untrusted]
        nis = [r for r in rows if "gated_vision" in r]
        if nis:
            header, body = table(nis, NIS_COLUMNS, titles)
            lines += ["", markdown(header, body, "Vision innovations (NIS of a 6-dof pose before the update; "
                                   "consistent: about 6; the worst windowed mean over its dof and the time the "
                                   "consistency monitor called inconsistent, where the reported sigma is inflated "
                                   "from the estimator's own; the time and the worst size, in sigmas, of its scale's "
                                   "disagreement with the reference estimator's, where the sigma is inflated too); "
                                   "saturated: the fraction of measurement components "
                                   "outside the SVSF family's layer (the ASVSF: beyond its bound)", 3)]  # fmt: skip
    if run is not None and run.histories:
        lines += _figures(run_dir, run, reference, cfg)
    failed = [s for s in steps if s.status == "failed"]
    if failed:
        lines += ["## What did not finish", ""] + [f"- {s.name}: {s.message}" for s in failed]
    atomic_write_text(run_dir / "report.md", "\n".join(lines) + "\n")


def metric_top_view(run: ScaleRun, reference: ScaleReference | None, cfg: EvaluationConfig) -> dict[str, np.ndarray]:
    """Each filter's metric positions after the SE(3) alignment of its ATE, with the ground
    truth's (key "truth"): what the top view and a recording show."""
    top: dict[str, np.ndarray] = {}
    if reference is None or reference.groundtruth_cam0 is None:
        return top
    for n in run.histories:
        try:
            e = evaluate(run.metric(n), reference.groundtruth_cam0, "se3", max_diff_s=cfg.max_diff_s)
        except MonoSlamError:  # too few matched poses: this filter is left out
            continue
        top.setdefault("truth", e.ref[:, :3, 3])
        top[n] = e.est_aligned[:, :3, 3]
    return top


def _figures(run_dir: Path, run: ScaleRun, reference: ScaleReference | None, cfg: EvaluationConfig) -> list[str]:
    names = labels()
    fig, ax = plots.figure()
    curves = {n: (h.times_s, h.scale) for n, h in run.histories.items()}
    truth, label = None, "true scale"
    if reference is not None and reference.windowed is not None:
        truth, label = reference.windowed, f"Sim(3) scale, {reference.window_s:g} s windows"
    elif reference is not None:
        truth = (np.array([0.0, max(c[0][-1] for c in curves.values())]), np.full(2, reference.scale))
        label = "Sim(3) scale"
    plots.scale_vs_time(ax, curves, names, truth, label, zoom_after_s=5.0)
    plots.save(fig, run_dir / "figures" / "scale_vs_time.png")
    out = []
    top = metric_top_view(run, reference, cfg)
    if top:
        fig, ax = plots.figure(6, 6)
        plots.top_view(ax, top, {"truth": "ground truth", **names})
        plots.save(fig, run_dir / "figures" / "top_view.png")
        out += ["![top view](figures/top_view.png)", ""]
    return [*out, "![scale](figures/scale_vs_time.png)", ""]
