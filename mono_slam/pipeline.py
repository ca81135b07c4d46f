"""``mono-slam run``: one command from a EuRoC folder to a report, as a recipe of named steps.

    load      open and validate the sequence                      -> dataset_info.json
    frontend  the inverse-depth EKF MonoSLAM (or --poses TRAJ)     -> frontend/trajectory.tum ...
    scale     the four filters on the up-to-scale poses + the IMU  -> scale/<filter>/scale.csv ...
    smoother  the GTSAM offline scale (unless --no-smoother)       -> smoother.json
    evaluate  against the ground truth, when the folder has one    -> metrics.json
    report    summary table and figures                            -> report.md, figures/*.png

Each step's status and time go to ``steps.json``; a step that fails is recorded with its
one-line error, the steps that need its output are skipped, and the report is written
with what finished. Every file is written atomically; runs go to ``OUT/<timestamp>/``
with ``OUT/latest`` pointing at the newest.
"""

from __future__ import annotations

import json
import logging
import os
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from datasets.atomic import atomic_write_text
from datasets.errors import DatasetError
from datasets.trajectory import TrajectoryError
from mono_slam.config import Config, EvaluationConfig, FrontendConfig, SmootherConfig, dump_yaml

logger = logging.getLogger("mono_slam.pipeline")

Log = Callable[[str], Any]


@dataclass
class StepRecord:
    name: str
    status: str = "pending"  # ok, failed, skipped
    seconds: float = 0.0
    message: str = ""


@dataclass
class RunResult:
    run_dir: Path
    steps: list[StepRecord] = field(default_factory=list)
    summary: list[dict[str, Any]] = field(default_factory=list)

    def step(self, name: str) -> StepRecord:
        return next(s for s in self.steps if s.name == name)


STEPS = ("load", "frontend", "scale", "smoother", "evaluate", "report")


def new_run_dir(out: Path) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    run_dir = out / stamp
    k = 1
    while run_dir.exists():
        run_dir = out / f"{stamp}-{k}"
        k += 1
    run_dir.mkdir(parents=True)
    latest = out / "latest"
    tmp = out / f".latest.{os.getpid()}"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to(run_dir.name)
    os.replace(tmp, latest)
    return run_dir


Progress = Callable[[str, int, int], Any]  # (step, done, total)


def run_pipeline(
    path: Path, out: Path, cfg: Config | None = None, poses: str | Path | None = None, log: Log = print,
    progress: Progress | None = None,
) -> RunResult:  # fmt: skip
    """Run the recipe on the sequence ``path`` into a new run directory under ``out``.

    ``poses``: an up-to-scale trajectory (TUM or EuRoC CSV) to use instead of a front end;
    ``progress`` hears how far the long steps (the front end) are.
    """
    cfg = cfg or Config()
    run_dir = new_run_dir(out)
    result = RunResult(run_dir, [StepRecord(n) for n in STEPS])
    ctx: dict[str, Any] = {}
    log_lines: list[str] = []

    def say(msg: str) -> None:
        log_lines.append(f"{datetime.now(UTC).isoformat(timespec='seconds')} {msg}")
        logger.info(msg)
        log(msg)

    header = f"# mono-slam run on {path}" + (f" with poses from {poses}" if poses else "") + "\n"
    atomic_write_text(run_dir / "config.yaml", header + dump_yaml(cfg))

    def run(name: str, fn: Callable[[], None], needs: tuple[str, ...] = ()) -> None:
        rec = result.step(name)
        missing = [n for n in needs if result.step(n).status != "ok"]
        if missing:
            rec.status, rec.message = "skipped", f"needs {', '.join(missing)}"
        else:
            t0 = time.perf_counter()
            try:
                fn()
                rec.status = "ok"
            except (DatasetError, TrajectoryError, ValueError) as e:
                rec.status, rec.message = "failed", str(e).splitlines()[0]
            except KeyboardInterrupt:
                rec.status, rec.message = "failed", "interrupted"
                _write_steps(result)
                raise
            except Exception as e:  # a bug: keep the traceback in the log, go on with the rest
                rec.status, rec.message = "failed", f"{type(e).__name__}: {e}"
                log_lines.append(traceback.format_exc())
                logger.debug("traceback of %s", name, exc_info=True)
            rec.seconds = time.perf_counter() - t0
        say(f"{name}: {rec.status}{' (' + rec.message + ')' if rec.message else ''} [{rec.seconds:.1f} s]")
        _write_steps(result)
        atomic_write_text(run_dir / "run.log", "\n".join(log_lines) + "\n")

    run("load", lambda: _load(path, run_dir, ctx))
    run("frontend", lambda: _frontend(path, run_dir, cfg.frontend, poses, ctx, progress), needs=("load",))
    run("scale", lambda: _scale(run_dir, cfg, ctx), needs=("frontend",))
    if cfg.smoother.enabled:
        run("smoother", lambda: _smoother(run_dir, cfg.smoother, ctx), needs=("frontend",))
    else:
        result.step("smoother").status, result.step("smoother").message = "skipped", "smoother.enabled = false"
    run("evaluate", lambda: _evaluate(run_dir, cfg.evaluation, ctx, result), needs=("scale",))
    run("report", lambda: _report(run_dir, ctx, result))
    return result


def _write_steps(result: RunResult) -> None:
    atomic_write_text(result.run_dir / "steps.json", json.dumps([asdict(s) for s in result.steps], indent=2) + "\n")


# ----------------------------------------------------------------------------- steps
def _load(path: Path, run_dir: Path, ctx: dict[str, Any]) -> None:
    from datasets.euroc import open_sequence
    from datasets.info import sequence_info

    seq = open_sequence(path)
    ctx["seq"] = seq
    atomic_write_text(run_dir / "dataset_info.json", json.dumps(sequence_info(seq), indent=2) + "\n")
    if seq.imu0 is not None:
        from scale.estimate import ImuData

        ctx["imu"] = ImuData(seq.imu0.timestamps, seq.imu0.gyro, seq.imu0.accel)
    ctx["bTc"] = seq.cam0.sensor.bTc if seq.cam0 is not None else np.eye(4)
    logger.debug("loaded %s: cam0 %s, imu0 %s, ground truth %s", seq.name, seq.cam0 is not None,
                 seq.imu0 is not None, seq.groundtruth is not None)  # fmt: skip


def _frontend(
    path: Path, run_dir: Path, cfg: FrontendConfig, poses: str | Path | None, ctx: dict[str, Any],
    progress: Progress | None = None,
) -> None:  # fmt: skip
    if poses:
        from datasets.trajio import read_trajectory

        ctx["poses"] = read_trajectory(poses)
        logger.debug("poses from %s: %d", poses, len(ctx["poses"]))
        return
    if cfg.source == "colmap":
        from eval.colmap import run_colmap

        cres = run_colmap(path, run_dir / "frontend", cfg.every, cfg.start_s, cfg.end_s)
        ctx["poses"] = cres.trajectory
        ctx["frontend"] = {"source": "colmap", "frames": cres.frames, "tracked_fraction": cres.registered_fraction,
                           "reinitialised": cres.reconstructions - 1, "skipped": 0,
                           "frames_per_s": cres.frames / cres.runtime_s if cres.runtime_s else None}  # fmt: skip
        from datasets.trajio import write_tum

        write_tum(run_dir / "frontend" / "trajectory.tum", cres.trajectory)
        return
    from mono_slam.slam import run_slam

    def frames(done: int, total: int, _: Any) -> None:
        if progress:
            progress("frontend", done, total)

    res = run_slam(path, run_dir / "frontend", cfg.start_s, cfg.end_s, cfg.every, cfg.tracker, cfg.lost_frames,
                   progress=frames)  # fmt: skip
    if res.interrupted:  # its partial output is written and marked; stop the run here
        raise KeyboardInterrupt
    if len(res.trajectory) < 20:
        raise ValueError(f"the front end produced {len(res.trajectory)} poses")
    ctx["poses"] = res.trajectory
    ctx["frontend"] = {"source": "mono", "frames": len(res.stats), "tracked_fraction": res.tracked_fraction,
                       "reinitialised": len(res.reinitialised), "skipped": len(res.skipped),
                       "frames_per_s": len(res.stats) / res.runtime_s if res.runtime_s else None,
                       "ms_per_frame": res.time_breakdown()}  # fmt: skip
    for line in res.skipped[:10]:
        logger.warning("skipped: %s", line)
    if len(res.skipped) > 10:
        logger.warning("skipped %d more frames", len(res.skipped) - 10)
    ctx["frontend"]["skipped_frames"] = res.skipped[:50]
    logger.debug("front end: %s", ctx["frontend"])


def _need_imu(ctx: dict[str, Any]) -> None:
    if "imu" not in ctx:
        raise DatasetError(ctx["seq"].mav0, "no imu0: the metric scale cannot be estimated")


def _scale(run_dir: Path, cfg: Config, ctx: dict[str, Any]) -> None:
    from scale.estimate import estimate_scale
    from scale.io import write_outputs

    _need_imu(ctx)
    run = estimate_scale(ctx["poses"], ctx["imu"], ctx["bTc"], list(cfg.filters), cfg.scale)
    write_outputs(run_dir / "scale", run)
    ctx["scale_run"] = run
    for name, h in run.histories.items():
        logger.debug("scale %s: final %.4f, sigma %.4f, %d steps", name, h.scale[-1], h.sigma[-1], h.steps)


def _smoother(run_dir: Path, cfg: SmootherConfig, ctx: dict[str, Any]) -> None:
    from eval.smoother import smooth_scale

    _need_imu(ctx)
    sm = smooth_scale(ctx["poses"], ctx["imu"], ctx["bTc"], keyframe_every=cfg.keyframe_every,
                      sigma_position_m=cfg.sigma_position_m, sigma_rotation=cfg.sigma_rotation)  # fmt: skip
    ctx["smoother"] = sm
    atomic_write_text(run_dir / "smoother.json", json.dumps(asdict(sm), indent=2) + "\n")


def _evaluate(run_dir: Path, cfg: EvaluationConfig, ctx: dict[str, Any], result: RunResult) -> None:
    from eval.metrics import evaluate
    from eval.scale_metrics import reference_scale, windowed_scale

    seq, run = ctx["seq"], ctx["scale_run"]
    rows = []
    top_view: dict[str, np.ndarray] = {}
    metrics: dict[str, Any] = {"frontend": ctx.get("frontend"), "scale_error_after_s": cfg.scale_error_after_s}
    ref = None
    if seq.groundtruth is None or not seq.groundtruth.has_orientation:
        metrics["note"] = "no ground truth with orientation: the scale and the trajectory are not evaluated"
        logger.info(metrics["note"])
    else:
        ref = seq.groundtruth.trajectory.transformed(xTy=ctx["bTc"], child="cam0")
        lam_ref = reference_scale(ctx["poses"], ref, max_diff_s=cfg.max_diff_s)
        metrics["reference_scale_sim3"] = lam_ref
        metrics["frontend_ate_sim3"] = evaluate(ctx["poses"], ref, "sim3", max_diff_s=cfg.max_diff_s).ate["rmse"]
        # the local reference: a drifting front end has a scale of the moment, which is what
        # a filter with a scale state can follow; Sim(3) over sliding windows measures it
        tc, sc = windowed_scale(ctx["poses"], ref, cfg.window_s, 1.0, cfg.max_diff_s, min_path_m=1.0)
        t0_poses = ctx["poses"].timestamps_ns[0]
        if sc.size >= 2:
            metrics["windowed_scale"] = {"t_s": tc.tolist(), "scale": sc.tolist(), "window_s": cfg.window_s}
            metrics["frontend_scale_drift"] = float(sc.max() / sc.min() - 1.0)
    for name, h in run.histories.items():
        row: dict[str, Any] = {"filter": name, "scale": float(h.scale[-1]), "sigma": float(h.sigma[-1]),
                               "converged_s": h.converged_s(None), "steps_per_s": h.steps_per_second}  # fmt: skip
        nis = h.nis_vision[np.isfinite(h.nis_vision)]
        if nis.size:  # the vision innovations' consistency (6 dof), and what the gate left out
            row["nis_vision_median"], row["nis_vision_max"] = float(np.median(nis)), float(nis.max())
        row["gated_vision"], row["resets"] = h.gated_vision, len(h.resets)
        if ref is not None:
            t = (h.t_ns - h.t_ns[0]) * 1e-9
            late = t >= cfg.scale_error_after_s
            row["scale_rmse_rel"] = (
                float(np.sqrt(np.mean((h.scale[late] / lam_ref - 1.0) ** 2))) if late.any() else None
            )
            if "windowed_scale" in metrics:
                th = (h.t_ns - t0_poses) * 1e-9
                inside = late & (th >= tc[0]) & (th <= tc[-1])
                local = np.interp(th[inside], tc, sc)
                row["scale_rmse_local"] = (
                    float(np.sqrt(np.mean((h.scale[inside] / local - 1.0) ** 2))) if inside.any() else None
                )
            metric = run.metric(name)
            for mode in ("se3", "posyaw"):
                e = evaluate(metric, ref, mode, max_diff_s=cfg.max_diff_s)  # type: ignore[arg-type]
                row[f"ate_{mode}"] = e.ate["rmse"]
                if mode == "se3":  # kept for the report's top view
                    top_view.setdefault("truth", e.ref[:, :3, 3])
                    top_view[name] = e.est_aligned[:, :3, 3]
        rows.append(row)
    if "smoother" in ctx:
        sm = ctx["smoother"]
        lam = metrics.get("reference_scale_sim3")
        err = abs(sm.scale / lam - 1.0) if lam else None
        rows.append({"filter": "smoother (offline)", "scale": sm.scale, "sigma": sm.sigma, "converged_s": None,
                     "steps_per_s": None, "scale_rmse_rel": err})  # fmt: skip
    metrics["filters"] = rows
    result.summary = rows
    ctx["metrics"], ctx["top_view"] = metrics, top_view
    atomic_write_text(run_dir / "metrics.json", json.dumps(metrics, indent=2, default=float) + "\n")


def _report(run_dir: Path, ctx: dict[str, Any], result: RunResult) -> None:
    from eval import plots
    from eval.tables import markdown
    from scale.filters import LABELS

    lines = [f"# mono-slam run: {ctx['seq'].name if 'seq' in ctx else '?'}", ""]
    step_rows = [[s.name, "this file" if s.name == "report" else s.status, f"{s.seconds:.1f}", s.message]
                 for s in result.steps]  # fmt: skip
    lines += ["## Steps", "", markdown(["step", "status", "seconds", "note"], step_rows)]
    m = ctx.get("metrics")
    if m and m.get("note"):
        lines += [f"Note: {m['note']}.", ""]
    if m:
        if m.get("frontend"):
            f = m["frontend"]
            lines += [f"Front end: {f['frames']} frames, {100 * f['tracked_fraction']:.0f} % tracked, "
                      f"{f['reinitialised']} re-initialisations, {f['frames_per_s']:.1f} frames/s."]  # fmt: skip
            if f.get("skipped"):
                lines += ["", f"Skipped {f['skipped']} frames:", ""] + [f"- {x}" for x in f.get("skipped_frames", [])]
        if "reference_scale_sim3" in m:
            lines += [f"Reference scale (Sim(3) of the up-to-scale trajectory on the ground truth): "
                      f"{m['reference_scale_sim3']:.4f} m per SLAM unit; front-end ATE after Sim(3): "
                      f"{m['frontend_ate_sim3']:.3f} m.", ""]  # fmt: skip
        if "frontend_scale_drift" in m:
            w = m["windowed_scale"]
            lines += [f"Front-end scale drift: the {w['window_s']:g} s windowed Sim(3) scale spans "
                      f"{min(w['scale']):.4f}-{max(w['scale']):.4f} ({100 * m['frontend_scale_drift']:.0f} %); "
                      "'local' errors below are against it.", ""]  # fmt: skip
        nis_rows = [[r["filter"], r.get("nis_vision_median"), r.get("nis_vision_max"), r.get("gated_vision"),
                     r.get("resets")] for r in m["filters"] if "gated_vision" in r]  # fmt: skip
        after = f"scale RMSE rel. (after {m['scale_error_after_s']:g} s)"
        header = ["filter", "final scale", "sigma", "converged (s)", after, "local scale RMSE rel.", "ATE SE(3) (m)",
                  "ATE pos+yaw (m)", "steps/s"]  # fmt: skip
        rows = [[r["filter"], r["scale"], r["sigma"], r.get("converged_s"), r.get("scale_rmse_rel"),
                 r.get("scale_rmse_local"), r.get("ate_se3"), r.get("ate_posyaw"),
                 None if r.get("steps_per_s") is None else f"{r['steps_per_s']:,.0f}"]
                for r in m["filters"]]  # fmt: skip
        lines += ["## Scale", "", markdown(header, rows, "Per filter: final scale and sigma; scale RMSE against the "
                                           "reference scale; ATE of the metric trajectory lambda(t) x(t) after SE(3) "
                                           "and position+yaw alignments (no scale correction)")]  # fmt: skip
        if nis_rows:
            lines += ["", markdown(["filter", "vision NIS median", "vision NIS max", "poses gated", "resets"], nis_rows,
                                   "Vision innovations (NIS of a 6-dof pose before the update; consistent: about 6)",
                                   1)]  # fmt: skip
        run = ctx["scale_run"]
        fig, ax = plots.figure()
        t0 = min(h.t_ns[0] for h in run.histories.values())
        curves = {n: ((h.t_ns - t0) * 1e-9, h.scale) for n, h in run.histories.items()}
        truth, label = None, "true scale"
        if "windowed_scale" in m:  # on the filters' time axis
            w = m["windowed_scale"]
            shift = (ctx["poses"].timestamps_ns[0] - t0) * 1e-9
            truth = (np.array(w["t_s"]) + shift, np.array(w["scale"]))
            label = f"Sim(3) scale, {w['window_s']:g} s windows"
        elif "reference_scale_sim3" in m:
            truth = (np.array([0.0, max(c[0][-1] for c in curves.values())]), np.full(2, m["reference_scale_sim3"]))
            label = "Sim(3) scale"
        plots.scale_vs_time(ax, curves, LABELS, truth, label, zoom_after_s=5.0)
        plots.save(fig, run_dir / "figures" / "scale_vs_time.png")
        if ctx.get("top_view"):
            fig, ax = plots.figure(6, 6)
            plots.top_view(ax, ctx["top_view"], {"truth": "ground truth", **LABELS})
            plots.save(fig, run_dir / "figures" / "top_view.png")
            lines += ["![top view](figures/top_view.png)", ""]
        lines += ["![scale](figures/scale_vs_time.png)", ""]
    failed = [s for s in result.steps if s.status == "failed"]
    if failed:
        lines += ["## What did not finish", ""] + [f"- {s.name}: {s.message}" for s in failed]
    atomic_write_text(run_dir / "report.md", "\n".join(lines) + "\n")
