"""Run the paper's experiments and write their tables (Markdown, CSV, LaTeX) and figures (PNG)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mono_slam.datasets.atomic import atomic_write_text
from mono_slam.datasets.jsonio import write_json
from mono_slam.datasets.poses import PoseSourceResult
from mono_slam.datasets.sequence import Sequence
from mono_slam.eval import plots
from mono_slam.eval.paper import reference as paper
from mono_slam.eval.paper.experiments import (
    ESTIMATORS,
    FILTER_NAMES,
    READINGS,
    accuracy,
    real_sequence,
    robustness,
    run_scenario,
)
from mono_slam.eval.tables import write_table
from mono_slam.scale.filters import labels

LABELS = {**labels(), **{r.key: r.label for r in READINGS}}

Log = Callable[[str], Any]
# runs a pose source on a sequence into a work folder: (sequence, folder, source name, every
# N-th frame) -> its result; the application passes the front end's (eval does not import it)
RunSource = Callable[[Sequence, Path, str, int], PoseSourceResult]


def _pct(x: float | None) -> str:
    return "none up to 100 %" if x is None else f"{100 * x:.0f} %"


def simulate_report(
    out: Path, trials: int = 10, seed: int = 0, duration_s: float = 60.0, workers: int = 2, log: Log = print
) -> str:
    tables, figures = out / "tables", out / "figures"
    md: list[str] = []
    results: dict[str, Any] = {}
    # Figs. 2-5 and the scenario table
    rows: list[list[Any]] = []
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
            rows.append([k, LABELS[n], "never" if conv is None else round(conv, 2), 100 * r.mean_error[n],
                         r.lag_s[n], r.saturated[n]])  # fmt: skip
            rates[n].append(r.steps_per_second[n])
        results[f"scenario{k}"] = {"converged_s": r.converged_s, "mean_error": r.mean_error, "lag_s": r.lag_s,
                                   "saturated_fraction": r.saturated}  # fmt: skip
    header = ["scenario", "filter", "converged to 1 % (s)", "mean error, t >= 10 s (%)", "lag (s)", "saturated"]
    md.append(write_table(tables, "scenarios", header, rows,
                          "Scenarios 1-4 (times since the first pose): when lambda stays within 1 % of the true scale "
                          "from then on; the mean relative error over the same fixed window for every filter; for "
                          "scenario 4 the delay with which lambda follows the sinusoid (paper, scenario 1: 8 s and "
                          "0.8 %); saturated: the fraction of measurement components outside the layer (the ASVSF: "
                          "beyond its bound)", 3))  # fmt: skip
    # Fig. 6
    log(f"robustness: {trials} trials x 21 contamination levels x {len(ESTIMATORS)} estimators")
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
        [f"{100 * c:.0f}"] + [float(rob.max_bias[n][i]) for n in ESTIMATORS] for i, c in enumerate(rob.contaminations)
    ]
    md.append(write_table(tables, "robustness", ["contamination (%)"] + [LABELS[n] for n in ESTIMATORS], rows,
                          f"Robustness (eq. 44): max |lambda_i - lambda_Ref| over {trials} trials; the four filters "
                          "(weighted H+), then the second readings (docs/scale.md 6 and 15)", 4))  # fmt: skip
    rows = [[LABELS[n], _pct(rob.break_point[n]), paper.FIG6_BREAK_POINT.get(n.split(":")[0])] for n in ESTIMATORS]
    md.append(write_table(tables, "break_points", ["filter", "break point (ours)", "break point (paper)"], rows,
                          f"Break points: smallest contamination whose max bias exceeds {rob.tolerance} (the paper's "
                          "value beside each reading is its filter's)"))  # fmt: skip
    results["robustness"] = {
        "break_point": rob.break_point,
        "max_bias": {n: v.tolist() for n, v in rob.max_bias.items()},
    }
    # Fig. 7, Table 1
    log(f"accuracy: {trials} trials x 11 outlier fractions x {len(ESTIMATORS)} estimators")
    acc = accuracy(trials, seed, workers=workers)
    fig, ax = plots.figure()
    plots.curves_vs_x(ax, 100 * acc.fractions, acc.rmse, LABELS, "points with scale 0.88 (%)", "RMSE of $\\lambda$")
    ax.set_title("Accuracy (paper Fig. 7)")
    plots.save(fig, figures / "fig7_accuracy.png")
    rows = [[LABELS[n], acc.mean_rmse[n], paper.TABLE1_MEAN_RMSE.get(n.split(":")[0]), acc.saturated[n]]
            for n in ESTIMATORS]  # fmt: skip
    md.append(write_table(tables, "table1", ["filter", "mean RMSE (ours)", "mean RMSE (paper)", "saturated"], rows,
                          "Table 1: mean over f = 0..100 % of the RMSE of lambda vs 1 (t >= 10 s since the first "
                          f"pose; {trials} trials); saturated: the mean fraction of measurement components outside the "
                          "layer (the ASVSF: beyond its bound); the paper's value beside each reading is its filter's",
                          4))  # fmt: skip
    results["table1"] = acc.mean_rmse
    results["table1_saturated_fraction"] = acc.saturated
    # Table 3
    rows = [[LABELS[n], f"{np.median(rates[n]):,.0f}", paper.TABLE3_RATE_HZ.get(n)] for n in FILTER_NAMES]
    header3 = ["filter", "steps/s (ours: compiled loop, one core)", "Hz (paper, Matlab)"]
    md.append(write_table(tables, "table3", header3, rows,
                          "Table 3: estimation rate (one step = one prediction + one correction; the compiled loop "
                          "timed warm, without the JIT compile; median over the four scenarios)", 0))  # fmt: skip
    results["table3_steps_per_second"] = {n: float(np.median(rates[n])) for n in FILTER_NAMES}
    write_json(out / "simulate.json", results)
    text = "\n".join(md)
    atomic_write_text(out / "simulate.md", text)
    return text


def real_report(out: Path, data: Path, seed: int = 0, log: Log = print) -> str:
    tables, figures = out / "tables", out / "figures"
    res = []
    for name in paper.REAL_SEQUENCES:
        log(f"{name}: real imu0, simulated SLAM box (lambda = 2, sigma_v = 0.01 m)")
        res.append(real_sequence(str(data / name), seed=seed, smoother=True, readings=READINGS))
    header = ["", *(r.sequence for r in res), *(f"paper {r.sequence[:5]}" for r in res)]
    rows: list[list[Any]] = [
        ["Length (m)", *(f"{r.length_m:.1f}" for r in res), *(f"{x:.1f}" for x in paper.TABLE2_LENGTH_M)],
        ["Duration (s)", *(f"{r.duration_s:.0f}" for r in res), *(str(x) for x in paper.TABLE2_DURATION_S)],
    ]
    for n in ESTIMATORS:
        rows.append([f"{LABELS[n]}: scale RMSE", *(r.row(n)["scale_rmse"] for r in res),
                     *paper.TABLE2_SCALE_RMSE.get(n, (None, None, None))])  # fmt: skip
    for n in ESTIMATORS:
        # the paper's metric trajectory is lambda(t) x(t), each pose as it was placed: the live one
        rows.append([f"{LABELS[n]}: ATE SE(3) (m)", *(r.row(n)["ate_se3_live"] for r in res), None, None, None])
    for n in ESTIMATORS:
        rows.append([f"{LABELS[n]}: final scale error", *(r.row(n)["final_scale_error"] for r in res), None, None,
                     None])  # fmt: skip
    for n in ESTIMATORS[1:]:  # the EKF has no layer
        rows.append([f"{LABELS[n]}: saturated", *(r.row(n)["saturated_fraction"] for r in res), None, None, None])
    rows.append(["smoother (offline): final scale error", *(r.row("smoother")["final_scale_error"] for r in res),
                 None, None, None])  # fmt: skip
    rows.append(["smoother (offline): its sigma (rel.)", *(r.row("smoother")["sigma"] / r.true_scale for r in res),
                 None, None, None])  # fmt: skip
    md = write_table(tables, "table2", header, rows,
                     "Table 2 layout, real IMU with the simulated SLAM box. Scale RMSE: relative, "
                     "RMS of lambda_hat(t)/lambda_ref - 1 over t >= 10 s since the first pose (lambda_ref = 2, exact). "
                     "ATE: RMSE (m) of the metric trajectory lambda_hat(t) x(t) after an SE(3) alignment "
                     "(no scale correction). The paper's metric is undefined (docs/scale.md). Final scale error: "
                     "lambda_hat(end) / lambda_ref - 1, the one figure an offline estimator has; the smoother is the "
                     "GTSAM batch estimate (scale.smoother), with its marginal sigma. Saturated: the fraction of "
                     "measurement components outside the layer (the ASVSF: beyond its bound). The four filters "
                     "first, then the second readings (docs/scale.md 6 and 15).", 4)  # fmt: skip
    mh01 = res[0]
    fig, ax = plots.figure(6, 6)
    assert mh01.truth_xy is not None
    four_xy = {n: mh01.metric_xy[n] for n in FILTER_NAMES}
    plots.top_view(ax, {"truth": mh01.truth_xy, **four_xy}, {"truth": "ground truth", **LABELS})
    ax.set_title("MH_01 top view, metric trajectories (paper Fig. 8/10)")
    plots.save(fig, figures / "fig8_mh01_top_view.png")
    fig, ax = plots.figure(7, 6, projection="3d")
    plots.trajectories_3d(ax, {"truth": mh01.truth_xy, **four_xy}, {"truth": "ground truth", **LABELS})
    ax.set_title("MH_01 3D trajectories (paper Fig. 10)")
    plots.save(fig, figures / "fig10_mh01_3d.png")
    fig, ax = plots.figure()
    truth = (np.array([0, mh01.duration_s]), np.array([2.0, 2.0]))
    plots.scale_vs_time(ax, {n: mh01.curves[n] for n in FILTER_NAMES}, LABELS, truth)
    ax.set_ylim(0, 4)
    ax.set_title("MH_01 scale estimation (paper Fig. 9)")
    plots.save(fig, figures / "fig9_mh01_scale.png")
    fig, ax = plots.figure()
    x = np.arange(len(FILTER_NAMES))
    ax.bar(x, [mh01.row(n)["ate_se3_live"] for n in FILTER_NAMES], color=[plots.COLORS.get(n) for n in FILTER_NAMES])
    ax.set_xticks(x, [LABELS[n] for n in FILTER_NAMES])
    ax.set_ylabel("ATE RMSE after SE(3) (m)")
    ax.set_title("MH_01 trajectory RMSE per estimator (paper Fig. 11)")
    plots.save(fig, figures / "fig11_mh01_rmse.png")
    summary = {r.sequence: {"length_m": r.length_m, "duration_s": r.duration_s, "rows": r.rows} for r in res}
    write_json(out / "real.json", summary)
    atomic_write_text(out / "real.md", md)
    return md


def tables_report(
    out: Path, data: Path, trials: int = 10, seed: int = 0, workers: int = 2, colmap: RunSource | None = None,
    log: Log = print,
) -> str:  # fmt: skip
    """All of the paper's tables and figures: the simulation study, the real-IMU study, and,
    given the application's runner of pose sources (``colmap``), the pycolmap comparison on
    a rendered window of MH_01."""
    parts = [
        simulate_report(out, trials=trials, seed=seed, workers=workers, log=log),
        real_report(out, data, seed=seed, log=log),
    ]
    if colmap is not None:
        parts.append(colmap_report(out, data, colmap, log=log))
    text = "\n".join(parts)
    atomic_write_text(out / "tables.md", text)
    return text


def colmap_report(out: Path, data: Path, run_source: RunSource, log: Log = print) -> str:
    """pycolmap vs our front end on the same frames: a rendered 4 s window of the real MH_01
    flight (every 2nd frame, the camera already moving), each run by ``run_source``."""
    import tempfile

    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.datasets.synthetic.generate import SynthConfig, generate_sequence
    from mono_slam.eval.frontend import frontend_accuracy

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mh01_window"
        log("pycolmap: rendering a 4 s window of MH_01 (from 100 s), every 2nd frame")
        generate_sequence(path, SynthConfig(trajectory=str(data / "MH_01_easy"), start_s=100.0, duration_s=4.0,
                                            image_noise=False, imu_noise=False))  # fmt: skip
        seq = open_sequence(path)
        ref = seq.groundtruth_cam0()
        assert ref is not None
        rows: list[list[Any]] = []
        for source, label in (("colmap", "pycolmap (SIFT, sequential, incremental)"),
                              ("mono", "our inverse-depth EKF front end (1-point RANSAC)")):  # fmt: skip
            log(f"{source} on the same frames")
            r = run_source(seq, Path(tmp) / source, source, 2)
            acc = frontend_accuracy(r.trajectory, ref, r.tracked_fraction)
            rows.append([label, len(r.frames), f"{100 * r.tracked_fraction:.0f} %", r.runtime_s, acc.ate_rmse_m])
    header = ["front end", "frames", "registered / tracked", "runtime (s)", "ATE Sim(3) (m)"]
    caption = (
        f"Front ends on the same frames: a rendered 4 s window of MH_01 ({ref.path_length():.1f} m path, every 2nd "
        "frame, no image noise); ATE after Sim(3) against the rendered ground truth"
    )
    return write_table(out / "tables", "frontends", header, rows, caption, 4)
