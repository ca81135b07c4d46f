"""Run the paper's experiments and write their tables (Markdown, CSV, LaTeX) and figures (PNG)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from datasets.atomic import atomic_write_text
from eval import plots
from eval.tables import write_table
from scale.experiments import FILTER_NAMES, accuracy, real_sequence, robustness, run_scenario
from scale.filters import LABELS

# the paper's numbers, for comparison only (never used as outputs)
PAPER_TABLE1 = {"ekf": 0.084, "svsf": 0.086, "svsf-ekf": 0.085, "asvsf": 0.086}
PAPER_TABLE2 = {
    "ekf": (0.0857, 0.0987, 0.0997),
    "svsf": (0.0590, 0.0773, 0.0882),
    "svsf-ekf": (0.0319, 0.0468, 0.0643),
    "asvsf": (0.0425, 0.0564, 0.0725),
}
PAPER_LENGTH = (80.6, 130.9, 97.6)
PAPER_DURATION = (182, 132, 111)
PAPER_TABLE3_HZ = {"ekf": 93, "svsf": 105, "svsf-ekf": 88, "asvsf": 97}
PAPER_BREAK = {"ekf": "< 10 %", "svsf": "~10 %", "svsf-ekf": "~30 %", "asvsf": "~15 %"}
REAL_SEQUENCES = ("MH_01_easy", "MH_03_medium", "MH_05_difficult")

Log = Callable[[str], Any]


def _pct(x: float | None) -> str:
    return "none up to 100 %" if x is None else f"{100 * x:.0f} %"


def simulate_report(
    out: Path, trials: int = 10, seed: int = 0, duration_s: float = 60.0, workers: int = 2, log: Log = print
) -> str:
    tables, figures = out / "tables", out / "figures"
    md: list[str] = []
    results: dict[str, Any] = {}
    # Figs. 2-5 and the scenario table
    rows = []
    rates: dict[str, list[float]] = {n: [] for n in FILTER_NAMES}
    for k in (1, 2, 3, 4):
        log(f"scenario {k} ({duration_s:.0f} s, lambda0 = 0.5)")
        r = run_scenario(k, duration_s, seed)
        fig, ax = plots.figure()
        plots.scale_vs_time(ax, {n: (r.t, r.scale[n]) for n in FILTER_NAMES}, LABELS, (r.true_t, r.true_scale))
        ax.set_title(f"Scenario {k} (paper Fig. {k + 1})")
        ax.set_ylim(0.4, 1.3)
        plots.save(fig, figures / f"fig{k + 1}_scenario{k}.png")
        for n in FILTER_NAMES:
            conv = r.converged_s[n]
            rows.append([k, LABELS[n], "never" if conv is None else round(conv, 2), 100 * r.error_after[n]])
            rates[n].append(r.steps_per_second[n])
        results[f"scenario{k}"] = {"converged_s": r.converged_s, "error_after": r.error_after}
    header = ["scenario", "filter", "converged to 1 % (s)", "mean error after (%)"]
    md.append(write_table(tables, "scenarios", header, rows,
                          "Scenarios 1-4: time until lambda stays within 1 % of the true scale, and the mean relative "
                          "error from then on (paper, scenario 1: 8 s and 0.8 %)", 3))  # fmt: skip
    # Fig. 6
    log(f"robustness: {trials} trials x 21 contamination levels x 4 filters")
    rob = robustness(trials, seed, workers=workers)
    fig, ax = plots.figure()
    plots.curves_vs_x(
        ax,
        100 * rob.contaminations,
        rob.max_bias,
        LABELS,
        "scale contamination (%)",
        "max bias of $\\lambda$ (eq. 44)",
        rob.tolerance,
    )
    ax.set_title("Robustness (paper Fig. 6)")
    plots.save(fig, figures / "fig6_robustness.png")
    rows = [
        [f"{100 * c:.0f}"] + [float(rob.max_bias[n][i]) for n in FILTER_NAMES] for i, c in enumerate(rob.contaminations)
    ]
    md.append(write_table(tables, "robustness", ["contamination (%)"] + [LABELS[n] for n in FILTER_NAMES], rows,
                          f"Robustness (eq. 44): max |lambda_i - lambda_Ref| over {trials} trials", 4))  # fmt: skip
    rows = [[LABELS[n], _pct(rob.break_point[n]), PAPER_BREAK[n]] for n in FILTER_NAMES]
    md.append(write_table(tables, "break_points", ["filter", "break point (ours)", "break point (paper)"], rows,
                          f"Break points: smallest contamination whose max bias exceeds {rob.tolerance}"))  # fmt: skip
    results["robustness"] = {
        "break_point": rob.break_point,
        "max_bias": {n: v.tolist() for n, v in rob.max_bias.items()},
    }
    # Fig. 7, Table 1
    log(f"accuracy: {max(1, trials // 2)} trials x 11 outlier fractions x 4 filters")
    acc = accuracy(max(1, trials // 2), seed, workers=workers)
    fig, ax = plots.figure()
    plots.curves_vs_x(ax, 100 * acc.fractions, acc.rmse, LABELS, "points with scale 0.88 (%)", "RMSE of $\\lambda$")
    ax.set_title("Accuracy (paper Fig. 7)")
    plots.save(fig, figures / "fig7_accuracy.png")
    rows = [[LABELS[n], acc.mean_rmse[n], PAPER_TABLE1[n]] for n in FILTER_NAMES]
    md.append(write_table(tables, "table1", ["filter", "mean RMSE (ours)", "mean RMSE (paper)"], rows,
                          "Table 1: mean over f = 0..100 % of the RMSE of lambda vs 1 (from 10 s)", 4))  # fmt: skip
    results["table1"] = acc.mean_rmse
    # Table 3
    rows = [[LABELS[n], f"{np.median(rates[n]):,.0f}", PAPER_TABLE3_HZ[n]] for n in FILTER_NAMES]
    header3 = ["filter", "steps/s (ours: compiled loop, one core)", "Hz (paper, Matlab)"]
    md.append(write_table(tables, "table3", header3, rows,
                          "Table 3: estimation rate (one step = one prediction + one correction)", 0))  # fmt: skip
    results["table3_steps_per_second"] = {n: float(np.median(rates[n])) for n in FILTER_NAMES}
    atomic_write_text(out / "simulate.json", json.dumps(results, indent=2, default=_json) + "\n")
    text = "\n".join(md)
    atomic_write_text(out / "simulate.md", text)
    return text


def real_report(out: Path, data: Path, seed: int = 0, log: Log = print) -> str:
    tables, figures = out / "tables", out / "figures"
    res = []
    for name in REAL_SEQUENCES:
        log(f"{name}: real imu0, simulated SLAM box (lambda = 2, sigma_v = 0.01 m)")
        res.append(real_sequence(str(data / name), seed=seed, smoother=True))
    header = ["", *(r.sequence for r in res), *(f"paper {r.sequence[:5]}" for r in res)]
    rows: list[list[Any]] = [
        ["Length (m)", *(f"{r.length_m:.1f}" for r in res), *(f"{x:.1f}" for x in PAPER_LENGTH)],
        ["Duration (s)", *(f"{r.duration_s:.0f}" for r in res), *(str(x) for x in PAPER_DURATION)],
    ]
    for n in FILTER_NAMES:
        rows.append([f"{LABELS[n]}: scale RMSE", *(r.scale_rmse[n] for r in res), *PAPER_TABLE2[n]])
    for n in FILTER_NAMES:
        rows.append([f"{LABELS[n]}: ATE SE(3) (m)", *(r.ate_se3[n] for r in res), None, None, None])
    rows.append(["smoother (offline): scale error", *(r.smoother_error for r in res), None, None, None])
    rows.append(["smoother (offline): its sigma", *(r.smoother_sigma for r in res), None, None, None])
    md = write_table(tables, "table2", header, rows,
                     "Table 2 layout, real IMU with the simulated SLAM box. Scale RMSE: relative, "
                     "RMS of lambda_hat(t)/lambda_ref - 1 after the first 10 s (lambda_ref = 2, exact). "
                     "ATE: RMSE (m) of the metric trajectory lambda_hat(t) x(t) after an SE(3) alignment "
                     "(no scale correction). The paper's metric is undefined (NOTES.md). Smoother: the GTSAM batch "
                     "estimate (eval.smoother), lambda_hat / lambda_ref - 1 and its marginal sigma, "
                     "relative.", 4)  # fmt: skip
    mh01 = res[0]
    fig, ax = plots.figure(6, 6)
    assert mh01.truth_xy is not None
    plots.top_view(ax, {"truth": mh01.truth_xy, **mh01.metric_xy}, {"truth": "ground truth", **LABELS})
    ax.set_title("MH_01 top view, metric trajectories (paper Fig. 8/10)")
    plots.save(fig, figures / "fig8_mh01_top_view.png")
    fig, ax = plots.figure(7, 6, projection="3d")
    plots.trajectories_3d(ax, {"truth": mh01.truth_xy, **mh01.metric_xy}, {"truth": "ground truth", **LABELS})
    ax.set_title("MH_01 3D trajectories (paper Fig. 10)")
    plots.save(fig, figures / "fig10_mh01_3d.png")
    fig, ax = plots.figure()
    plots.scale_vs_time(ax, mh01.curves, LABELS, (np.array([0, mh01.duration_s]), np.array([2.0, 2.0])))
    ax.set_ylim(0, 4)
    ax.set_title("MH_01 scale estimation (paper Fig. 9)")
    plots.save(fig, figures / "fig9_mh01_scale.png")
    fig, ax = plots.figure()
    x = np.arange(len(FILTER_NAMES))
    ax.bar(x, [mh01.ate_se3[n] for n in FILTER_NAMES], color=[plots.COLORS[n] for n in FILTER_NAMES])
    ax.set_xticks(x, [LABELS[n] for n in FILTER_NAMES])
    ax.set_ylabel("ATE RMSE after SE(3) (m)")
    ax.set_title("MH_01 trajectory RMSE per estimator (paper Fig. 11)")
    plots.save(fig, figures / "fig11_mh01_rmse.png")
    summary = {
        r.sequence: {"length_m": r.length_m, "duration_s": r.duration_s, "scale_rmse": r.scale_rmse,
                     "ate_se3_m": r.ate_se3, "final_scale": r.final_scale, "converged_s": r.converged_s}
        for r in res
    }  # fmt: skip
    atomic_write_text(out / "real.json", json.dumps(summary, indent=2, default=_json) + "\n")
    atomic_write_text(out / "real.md", md)
    return md


def _json(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


def tables_report(
    out: Path, data: Path, trials: int = 10, seed: int = 0, workers: int = 2, colmap: bool = True, log: Log = print
) -> str:
    """All of the paper's tables and figures: the simulation study, the real-IMU study, and
    the pycolmap comparison on a rendered window of MH_01 (the front-end rows wait for issue 4)."""
    parts = [
        simulate_report(out, trials=trials, seed=seed, workers=workers, log=log),
        real_report(out, data, seed=seed, log=log),
    ]
    if colmap:
        parts.append(colmap_report(out, data, log=log))
    text = "\n".join(parts)
    atomic_write_text(out / "tables.md", text)
    return text


def colmap_report(out: Path, data: Path, log: Log = print) -> str:
    """pycolmap vs our front end on the same frames: a rendered 4 s window of the real MH_01
    flight (every 2nd frame, the camera already moving)."""
    import tempfile

    from datasets.synthetic.calibration import EUROC_bTc0
    from datasets.synthetic.generate import SynthConfig, generate_sequence
    from eval.colmap import run_colmap
    from eval.metrics import evaluate

    with tempfile.TemporaryDirectory() as tmp:
        seq = Path(tmp) / "mh01_window"
        log("pycolmap: rendering a 4 s window of MH_01 (from 100 s), every 2nd frame")
        generate_sequence(seq, SynthConfig(trajectory=str(data / "MH_01_easy"), start_s=100.0, duration_s=4.0,
                                           image_noise=False, imu_noise=False))  # fmt: skip
        from datasets.euroc import open_sequence

        gt = open_sequence(seq).groundtruth
        assert gt is not None
        ref = gt.trajectory.transformed(xTy=EUROC_bTc0, child="cam0")
        res = run_colmap(seq, Path(tmp) / "colmap", every=2)
        ate = evaluate(res.trajectory, ref, "sim3").ate["rmse"]
        from mono_slam.slam import run_slam

        log("our front end on the same frames")
        ours = run_slam(seq, Path(tmp) / "slam", every=2)
        ate_ours = evaluate(ours.trajectory, ref, "sim3").ate["rmse"]
    rows: list[list[Any]] = [
        ["pycolmap (SIFT, sequential, incremental)", res.frames, f"{100 * res.registered_fraction:.0f} %",
         res.runtime_s, ate],
        ["our inverse-depth EKF front end (1-point RANSAC)", len(ours.stats), f"{100 * ours.tracked_fraction:.0f} %",
         ours.runtime_s, ate_ours],
    ]  # fmt: skip
    header = ["front end", "frames", "registered / tracked", "runtime (s)", "ATE Sim(3) (m)"]
    caption = (
        f"Front ends on the same frames: a rendered 4 s window of MH_01 ({ref.path_length():.1f} m path, every 2nd "
        "frame, no image noise); ATE after Sim(3) against the rendered ground truth"
    )
    return write_table(out / "tables", "frontends", header, rows, caption, 4)
