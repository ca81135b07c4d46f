"""The ``mono-slam`` command line: a thin layer over library calls.

Every command has ``--help`` with an example. Known failures (bad input files, a
missing folder) print one line, ``error: <file>:<row>: <what>``, and exit with 1.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from datasets.errors import DatasetError
from datasets.trajectory import TrajectoryError

console = Console()
err_console = Console(stderr=True)

app = typer.Typer(
    help="Monocular SLAM with IMU-based metric scale recovery on EuRoC MAV sequences.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
dataset_app = typer.Typer(help="Inspect EuRoC folders; generate synthetic EuRoC sequences.", no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")
config_app = typer.Typer(help="The typed configuration of `run` and `batch`.", no_args_is_help=True)
app.add_typer(config_app, name="config")


@app.callback()
def main_options(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logs on stderr.")] = False,
) -> None:
    """Monocular SLAM with IMU-based metric scale recovery on EuRoC MAV sequences."""
    import logging

    from rich.logging import RichHandler

    level = logging.DEBUG if verbose else logging.WARNING
    handler = RichHandler(console=err_console, show_path=verbose, rich_tracebacks=False)
    logging.basicConfig(level=level, format="%(name)s: %(message)s", handlers=[handler], force=True)
    for noisy in ("matplotlib", "numba", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)

F = TypeVar("F", bound=Callable[..., Any])


def _fail(message: str, code: int = 1) -> typer.Exit:
    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    return typer.Exit(code)


def handle_errors(fn: F) -> F:
    """Turn the known failures into one line on stderr and exit status 1."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (DatasetError, TrajectoryError) as e:
            raise _fail(str(e)) from None
        except ValueError as e:  # a bad option value that got past typer (e.g. an unknown filter)
            raise _fail(str(e).splitlines()[0], 2) from None
        except FileExistsError as e:
            raise _fail(str(e)) from None
        except PermissionError as e:
            raise _fail(f"{e.filename}: permission denied") from None
        except OSError as e:
            raise _fail(f"{e.filename or ''}: {e.strerror or e}") from None
        except KeyboardInterrupt:
            raise _fail("interrupted; nothing half-written was left behind", 130) from None

    return wrapper  # type: ignore[return-value]


def frames_task(bar: Progress, description: str) -> Callable[..., None]:
    """A task on ``bar`` and its updater ``(done, total, extra="")`` showing frames/s since
    the task began (and ``extra`` after it)."""
    import time

    task = bar.add_task(description, total=None, rate="")
    t0 = time.perf_counter()

    def update(done: int, total: int, extra: str = "") -> None:
        fps = done / max(time.perf_counter() - t0, 1e-9)
        bar.update(task, completed=done, total=total, rate=f"{fps:.1f} frames/s" + (f", {extra}" if extra else ""))

    return update


def progress_bar() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeRemainingColumn(),
        console=err_console,
        transient=False,
    )


# ----------------------------------------------------------------------------- dataset info
def _fmt(x: Any, unit: str = "", digits: int = 2) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}f}{unit}"
    return f"{x}{unit}"


def info_table(info: dict[str, Any]) -> Table:
    """One row per sensor: rows, time span, measured rate, and what is unusual."""
    t = Table(title=escape(f"{info['name']}  ({info['mav0']})"), title_justify="left")
    for col in ("sensor", "rows", "span", "rate", "notes"):
        t.add_column(col, overflow="fold")

    def gaps(x: dict[str, Any]) -> str:
        return f", {x['gaps']} gaps (max {x['max_gap_s']:.3f} s)" if x.get("gaps") else ""

    if "cam0" in info:
        c = info["cam0"]
        notes = f"{c['resolution'][0]}x{c['resolution'][1]}, {c['frames_on_disk']} images on disk"
        if c["missing_images"]:
            notes += f", [yellow]{c['missing_images']} listed but missing[/]"
        t.add_row("cam0", str(c["frames"]), _fmt(c["duration_s"], " s"), _fmt(c["rate_hz"], " Hz", 1), notes + gaps(c))
    else:
        t.add_row("cam0", "-", "-", "-", "[yellow]absent[/]")
    if "imu0" in info:
        s = info["imu0"]
        t.add_row("imu0", str(s["samples"]), _fmt(s["duration_s"], " s"), _fmt(s["rate_hz"], " Hz", 1), gaps(s)[2:])
    else:
        t.add_row("imu0", "-", "-", "-", "[yellow]absent[/]")
    gts = [info["groundtruth"]] + [info[k] for k in ("vicon0", "leica0") if k in info]
    for g in gts:
        if not g.get("kind"):
            t.add_row("ground truth", "-", "-", "-", "[yellow]absent[/]")
            continue
        notes = f"{g['columns']} columns, {g['path_length_m']:.1f} m path"
        if g.get("starts_after_first_frame_s"):
            notes += f", starts {g['starts_after_first_frame_s']:.2f} s after the first frame"
        t.add_row(
            g["kind"], str(g["samples"]), _fmt(g["duration_s"], " s"), _fmt(g["rate_hz"], " Hz", 1), notes + gaps(g)
        )
    return t


@dataset_app.command("info")
@handle_errors
def dataset_info(
    path: Annotated[Path, typer.Argument(help="A EuRoC sequence folder, its mav0/, or a path inside it.")],
    json_out: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON instead of a table.")] = False,
) -> None:
    """Summarise a EuRoC ASL sequence: sensors, counts, time spans, rates, gaps, missing images.

    Example: mono-slam dataset info ../shared/data/euroc/MH_01_easy --json
    """
    from datasets.euroc import open_sequence
    from datasets.info import sequence_info

    info = sequence_info(open_sequence(path))
    if json_out:
        sys.stdout.write(json.dumps(info, indent=2) + "\n")
    else:
        console.print(info_table(info))


# ----------------------------------------------------------------------------- dataset synth
@dataset_app.command("synth")
@handle_errors
def dataset_synth(
    out: Annotated[Path, typer.Argument(help="Folder to create (the sequence root; mav0/ goes inside).")],
    trajectory: Annotated[
        Path | None,
        typer.Option(help="Ground truth to replay: a EuRoC folder or its state_groundtruth_estimate0/data.csv."),
    ] = None,
    imu: Annotated[
        str, typer.Option(help="'synthetic' (from the trajectory, ADIS16448 noise) or 'real' (copy the source's imu0).")
    ] = "synthetic",
    seed: Annotated[int, typer.Option(help="Seed of the world, the flight, and every noise.")] = 0,
    duration: Annotated[
        float | None, typer.Option(help="Seconds to generate (default 60 for generated flights, all for replay).")
    ] = None,
    start: Annotated[float, typer.Option(help="Replay: window start, seconds after the ground truth starts.")] = 0.0,
    end: Annotated[
        float | None, typer.Option(help="Replay: window end, seconds after the ground truth starts.")
    ] = None,
    rate: Annotated[float, typer.Option(help="Camera rate (Hz) when the source has no cam0 timestamps.")] = 20.0,
    exposure_changes: Annotated[bool, typer.Option(help="Vary the exposure slowly, like auto-exposure.")] = False,
    noise: Annotated[bool, typer.Option(help="Image and IMU noise (--no-noise for ideal data).")] = True,
    workers: Annotated[int, typer.Option(help="Rendering processes.")] = max(1, min(2, os.cpu_count() or 1)),
    png_compression: Annotated[
        int, typer.Option(min=0, max=9, help="0 stores PNGs (fastest, ~360 kB/frame); 1-9 deflate (~230 kB).")
    ] = 1,
    force: Annotated[bool, typer.Option(help="Replace OUT if it exists.")] = False,
) -> None:
    """Generate a synthetic EuRoC sequence: rendered cam0 images, imu0, 17-column ground truth.

    Example (a 60 s generated flight):  mono-slam dataset synth /tmp/synth --seed 1

    Example (the real MH_01 flight, its real IMU):
    mono-slam dataset synth /tmp/mh01 --trajectory ../shared/data/euroc/MH_01_easy --imu real
    """
    from datasets.atomic import check_output_folder
    from datasets.synthetic.generate import SynthConfig

    if imu not in ("synthetic", "real"):
        raise _fail(f"--imu must be 'synthetic' or 'real', not {imu!r}", 2)
    if imu == "real" and trajectory is None:
        raise _fail("--imu real needs --trajectory (a real sequence to take imu0 from)")
    cfg = SynthConfig(
        seed=seed,
        duration_s=duration if (duration is not None or trajectory is not None) else 60.0,
        start_s=start,
        end_s=end,
        camera_rate_hz=rate,
        trajectory=str(trajectory) if trajectory else None,
        imu=imu,  # type: ignore[arg-type]
        image_noise=noise,
        imu_noise=noise,
        exposure_changes=exposure_changes,
        workers=workers,
        png_compression=png_compression,
    )
    check_output_folder(out, force)
    result = _synth_with_progress(out, cfg, force)
    console.print(
        f"wrote {result.path}: {result.frames} frames, {result.imu_samples} IMU samples, "
        f"{result.groundtruth_samples} ground-truth rows, {result.duration_s:.1f} s, {result.path_length_m:.1f} m path"
    )


def _synth_with_progress(out: Path, cfg: Any, force: bool) -> Any:
    from datasets.synthetic.generate import generate_sequence

    with progress_bar() as bar:
        return generate_sequence(out, cfg, frames_task(bar, "rendering"), overwrite=force)


# ----------------------------------------------------------------------------- scale
@app.command("scale")
@handle_errors
def scale_cmd(
    poses: Annotated[Path, typer.Option(help="Up-to-scale camera trajectory: TUM file or EuRoC CSV.")],
    imu: Annotated[Path, typer.Option(help="imu0/data.csv, an imu0/ folder, or a EuRoC sequence folder.")],
    out: Annotated[Path, typer.Option(help="Output folder: <filter>/scale.csv and <filter>/trajectory.tum.")],
    filters: Annotated[str, typer.Option(help="Comma-separated: ekf,svsf,svsf-ekf,asvsf.")] = "ekf,svsf,svsf-ekf,asvsf",
    scale0: Annotated[
        float | None,
        typer.Option(
            help="Initial scale lambda_0 (metres per SLAM unit); default: fitted to the first seconds of motion."
        ),
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Recover the metric scale of an up-to-scale trajectory from the IMU, with each filter.

    Example: mono-slam scale --poses ORB_traj.txt --imu ~/euroc/MH_01_easy --out runs/scale --filters ekf,asvsf
    """
    from datasets.trajio import read_trajectory
    from scale.config import ScaleConfig
    from scale.estimate import estimate_scale
    from scale.filters import FILTERS
    from scale.frames import AlignmentError
    from scale.io import read_imu_source, write_outputs

    names = [f.strip() for f in filters.split(",") if f.strip()]
    unknown = [n for n in names if n not in FILTERS]
    if unknown or not names:
        raise _fail(f"unknown filter(s) {', '.join(unknown) or '(none)'}; choose from {', '.join(FILTERS)}", 2)
    traj = read_trajectory(poses)
    source = read_imu_source(imu)
    cfg = ScaleConfig()
    if scale0 is None:
        cfg.initial.scale_from_motion = True
    else:
        cfg.initial.scale = scale0
    try:
        run = estimate_scale(traj, source.imu, source.bTc, names, cfg)
    except (AlignmentError, ValueError) as e:
        raise _fail(f"{poses}: {e}") from None
    write_outputs(out, run)
    summary: dict[str, dict[str, Any]] = {}
    for name, h in run.histories.items():
        summary[name] = {
            "scale": float(h.scale[-1]),
            "sigma": float(h.sigma[-1]),
            "converged_s": h.converged_s(None, cfg.convergence_tolerance),
            "steps_per_second": round(h.steps_per_second),
            "resets": [vars(r) for r in h.resets],
        }
    if json_out:
        sys.stdout.write(json.dumps(summary, indent=2) + "\n")
        return
    if not run.alignment.rest_is_static:
        err_console.print(
            "[yellow]warning:[/] the IMU does not look static at the start; the frame alignment may be off"
        )
    t = Table(title="scale (converged: within 1 % of the final value from then on)")
    for col in ("filter", "final scale", "sigma", "converged (s)", "steps/s", "resets"):
        t.add_column(col, justify="right" if col != "filter" else "left")
    for name, v in summary.items():
        conv = "never" if v["converged_s"] is None else f"{v['converged_s']:.1f}"
        t.add_row(
            name, f"{v['scale']:.4f}", f"{v['sigma']:.4f}", conv, f"{v['steps_per_second']:,}", str(len(v["resets"]))
        )
    console.print(t)
    console.print(f"wrote {out}/<filter>/scale.csv and trajectory.tum (T_BS from {source.bTc_from})")


# ----------------------------------------------------------------------------- slam
@app.command("slam")
@handle_errors
def slam_cmd(
    path: Annotated[Path, typer.Argument(help="A EuRoC sequence folder with cam0 images.")],
    out: Annotated[Path, typer.Option(help="Output folder: trajectory.tum/.csv, frames.csv, map.csv.")],
    start: Annotated[float | None, typer.Option(help="Start, seconds after the first frame.")] = None,
    end: Annotated[float | None, typer.Option(help="End, seconds after the first frame.")] = None,
    every: Annotated[int, typer.Option(min=1, help="Use every N-th frame.")] = 1,
    video: Annotated[Path | None, typer.Option(help="Write an MP4 of the tracked features.")] = None,
    overlay_dir: Annotated[Path | None, typer.Option(help="Write a PNG of the tracked features per frame.")] = None,
) -> None:
    """Track cam0 with the inverse-depth EKF MonoSLAM and 1-point RANSAC.

    Example: mono-slam slam ~/euroc/MH_01_easy --out runs/slam --start 0 --end 60
    """
    from mono_slam.slam import run_slam

    with progress_bar() as bar:
        tick = frames_task(bar, "tracking")

        def update(done: int, total: int, st: Any) -> None:
            tick(done, total, f"{st.visible} visible, {st.inliers + st.rescued} inliers")

        result = run_slam(path, out, start, end, every, progress=update, video=video, overlay_dir=overlay_dir)
    t = Table(title=f"front end on {path}")
    for col in ("frames", "tracked", "re-initialised", "skipped", "frames/s", "interrupted"):
        t.add_column(col, justify="right")
    fps = len(result.stats) / result.runtime_s if result.runtime_s else 0.0
    t.add_row(str(len(result.stats)), f"{100 * result.tracked_fraction:.0f} %", str(len(result.reinitialised)),
              str(len(result.skipped)), f"{fps:.1f}", "yes" if result.interrupted else "no")  # fmt: skip
    console.print(t)
    times = result.time_breakdown()
    if times:
        tt = Table(title="where the time goes (ms per frame)")
        for k in times:
            tt.add_column(k, justify="right")
        tt.add_column("total", justify="right")
        tt.add_row(*(f"{v:.1f}" for v in times.values()), f"{sum(times.values()):.1f}")
        console.print(tt)
    for line in result.skipped[:5]:
        err_console.print(f"[yellow]skipped:[/] {escape(line)}")
    console.print(f"wrote {out}/trajectory.tum, trajectory.csv, frames.csv, map.csv")


# ----------------------------------------------------------------------------- evaluate
@app.command("evaluate")
@handle_errors
def evaluate_cmd(
    est: Annotated[Path, typer.Option(help="Estimated trajectory: TUM file or EuRoC CSV.")],
    gt: Annotated[Path, typer.Option(help="Reference: TUM file, EuRoC CSV, or a EuRoC folder (its ground truth).")],
    align: Annotated[str, typer.Option(help="sim3 | se3 | posyaw | none.")] = "sim3",
    n: Annotated[int, typer.Option(help="Align on the first N matched poses (-1: all).")] = -1,
    max_diff: Annotated[float, typer.Option(help="Max. time difference for association (s).")] = 0.01,
    offset: Annotated[float, typer.Option(help="Time offset added to the reference's stamps (s).")] = 0.0,
    est_frame: Annotated[
        str,
        typer.Option(help="cam0: the estimate holds camera poses; a EuRoC reference (body) is moved to cam0 via T_BS."),
    ] = "cam0",
    plots: Annotated[Path | None, typer.Option(help="Folder for PNG figures (top view, error over time).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """ATE (and RPE over 1 frame) of a trajectory against a reference, computed as evo computes them.

    Example: mono-slam evaluate --est runs/scale/ekf/trajectory.tum --gt ~/euroc/MH_01_easy --align se3
    """
    from datasets.trajio import read_trajectory
    from eval.metrics import evaluate

    if align not in ("sim3", "se3", "posyaw", "none"):
        raise _fail(f"--align must be sim3, se3, posyaw or none, not {align!r}", 2)
    if est_frame not in ("cam0", "body"):
        raise _fail(f"--est-frame must be cam0 or body, not {est_frame!r}", 2)
    est_traj = read_trajectory(est)
    ref = read_trajectory(gt)
    if gt.is_dir() and est_frame == "cam0":
        from datasets.euroc import open_sequence

        seq = open_sequence(gt)
        if seq.cam0 is not None:
            ref = ref.transformed(xTy=seq.cam0.sensor.bTc, child="cam0")
    try:
        result = evaluate(est_traj, ref, align, n, max_diff, offset)  # type: ignore[arg-type]
    except ValueError as e:
        raise _fail(f"{est}: {e}") from None
    summary = {
        "ate_rmse": result.ate["rmse"], "ate_mean": result.ate["mean"], "ate_median": result.ate["median"],
        "ate_std": result.ate["std"], "ate_max": result.ate["max"], "scale": result.scale, "matched": result.matched,
        "alignment": align, "rpe_rmse": result.rpe["rmse"] if result.rpe else None,
    }  # fmt: skip
    if plots is not None:
        from eval import plots as figs

        fig, ax = figs.figure(6, 6)
        figs.top_view(ax, {"truth": result.ref[:, :3, 3], "est": result.est_aligned[:, :3, 3]},
                   {"truth": "reference", "est": f"estimate ({align})"})  # fmt: skip
        figs.save(fig, plots / "top_view.png")
        fig, ax = figs.figure()
        ax.plot((result.t_ns - result.t_ns[0]) * 1e-9, result.errors, lw=1)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"position error after {align} (m)")
        ax.grid(alpha=0.3)
        figs.save(fig, plots / "error_over_time.png")
    if json_out:
        sys.stdout.write(json.dumps(summary, indent=2) + "\n")
        return
    t = Table(title=f"ATE after {align} alignment ({result.matched} matched poses)")
    for col in ("rmse (m)", "mean", "median", "std", "max", "scale", "RPE rmse (1 frame)"):
        t.add_column(col, justify="right")
    rp = f"{result.rpe['rmse']:.4f}" if result.rpe else "-"
    t.add_row(*(f"{result.ate[k]:.4f}" for k in ("rmse", "mean", "median", "std", "max")), f"{result.scale:.4f}", rp)
    console.print(t)


# ----------------------------------------------------------------------------- colmap
@app.command("colmap")
@handle_errors
def colmap_cmd(
    path: Annotated[Path, typer.Argument(help="A EuRoC sequence folder with cam0 images.")],
    out: Annotated[Path, typer.Option(help="Output folder: trajectory.tum, colmap/ (database, sparse model).")],
    every: Annotated[int, typer.Option(min=1, help="Use every N-th frame.")] = 1,
    start: Annotated[float | None, typer.Option(help="Window start, seconds after the first frame.")] = None,
    end: Annotated[float | None, typer.Option(help="Window end, seconds after the first frame.")] = None,
    vocab_tree: Annotated[
        str | None, typer.Option(help="A COLMAP vocabulary tree file, to enable loop detection.")
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Reconstruct the cam0 frames with pycolmap (SIFT, sequential matching, incremental mapping).

    Writes the largest reconstruction's camera trajectory as TUM (up to scale), ready for
    `mono-slam scale` and `mono-slam evaluate`.

    Example: mono-slam colmap ~/euroc/MH_01_easy --out runs/colmap --every 5 --start 60 --end 120
    """
    from datasets.atomic import atomic_write_text
    from datasets.euroc import open_sequence
    from datasets.trajio import write_tum
    from eval.colmap import run_colmap
    from eval.metrics import evaluate

    with err_console.status("pycolmap: features, matching, mapping"):
        result = run_colmap(path, out, every, start, end, vocab_tree=vocab_tree)
    write_tum(out / "trajectory.tum", result.trajectory)
    summary: dict[str, Any] = {
        "frames": result.frames, "registered": result.registered,
        "registered_fraction": result.registered_fraction, "runtime_s": result.runtime_s,
        "reconstructions": result.reconstructions, "ate_sim3_rmse": None,
    }  # fmt: skip
    seq = open_sequence(path)
    if seq.groundtruth is not None and seq.cam0 is not None:
        ref = seq.groundtruth.trajectory.transformed(xTy=seq.cam0.sensor.bTc, child="cam0")
        try:
            summary["ate_sim3_rmse"] = evaluate(result.trajectory, ref, "sim3").ate["rmse"]
        except ValueError as e:
            err_console.print(f"[yellow]no ATE:[/] {escape(str(e))}")
    atomic_write_text(out / "colmap.json", json.dumps(summary, indent=2) + "\n")
    if json_out:
        sys.stdout.write(json.dumps(summary, indent=2) + "\n")
        return
    t = Table(title=f"pycolmap on {path}")
    for col in ("frames", "registered", "runtime (s)", "ATE after Sim(3) (m)"):
        t.add_column(col, justify="right")
    ate = "-" if summary["ate_sim3_rmse"] is None else f"{summary['ate_sim3_rmse']:.4f}"
    t.add_row(
        str(result.frames),
        f"{result.registered} ({100 * result.registered_fraction:.0f} %)",
        f"{result.runtime_s:.1f}",
        ate,
    )
    console.print(t)
    console.print(f"wrote {out / 'trajectory.tum'}")


# ----------------------------------------------------------------------------- paper
paper_app = typer.Typer(help="Reproduce the paper's experiments (tables and figures).", no_args_is_help=True)
app.add_typer(paper_app, name="paper")


@paper_app.command("simulate")
@handle_errors
def paper_simulate(
    out: Annotated[Path, typer.Option(help="Output folder for tables/ and figures/.")],
    trials: Annotated[int, typer.Option(min=1, help="Monte-Carlo trials per robustness / accuracy point.")] = 10,
    seed: Annotated[int, typer.Option(help="Base seed.")] = 0,
    duration: Annotated[float, typer.Option(help="Seconds per scenario run (Figs. 2-5).")] = 60.0,
    workers: Annotated[int, typer.Option(min=1, help="Processes for the Monte-Carlo trials.")] = max(
        1, min(2, os.cpu_count() or 1)
    ),
) -> None:
    """The simulation study (Sect. 4): scenarios 1-4, robustness, accuracy, rates.

    Writes tables (Markdown, CSV, LaTeX) and PNG figures. Example: mono-slam paper simulate --out runs/paper --trials 10
    """
    from scale.report import simulate_report

    with err_console.status("running the simulation study"):
        md = simulate_report(out, trials=trials, seed=seed, duration_s=duration, workers=workers, log=err_console.print)
    console.print(md)


@paper_app.command("real")
@handle_errors
def paper_real(
    out: Annotated[Path, typer.Option(help="Output folder for tables/ and figures/.")],
    data: Annotated[Path, typer.Option(help="Folder holding MH_01_easy, MH_03_medium, MH_05_difficult.")] = Path(
        "../shared/data/euroc"
    ),
    seed: Annotated[int, typer.Option(help="Seed of the simulated SLAM box.")] = 0,
) -> None:
    """Table 2's layout on the real ADIS16448 data of MH_01/03/05, with the simulated SLAM box.

    Example: mono-slam paper real --data ../shared/data/euroc --out runs/paper
    """
    from scale.report import real_report

    with err_console.status("running the four filters on MH_01, MH_03, MH_05"):
        md = real_report(out, data, seed=seed, log=err_console.print)
    console.print(md)


@paper_app.command("tables")
@handle_errors
def paper_tables(
    out: Annotated[Path, typer.Option(help="Output folder for tables/ and figures/.")],
    data: Annotated[Path, typer.Option(help="Folder holding MH_01_easy, MH_03_medium, MH_05_difficult.")] = Path(
        "../shared/data/euroc"
    ),
    trials: Annotated[int, typer.Option(min=1, help="Monte-Carlo trials per robustness / accuracy point.")] = 10,
    seed: Annotated[int, typer.Option(help="Base seed.")] = 0,
    colmap: Annotated[bool, typer.Option(help="Also run the pycolmap comparison (about 40 s).")] = True,
) -> None:
    """All of the paper's tables (1, 2, 3, with the paper's values beside ours) and Figs. 2-11.

    Runs the simulation study, the real-IMU study and the pycolmap comparison.
    Example: mono-slam paper tables --out docs/paper --trials 20
    """
    from scale.report import tables_report

    with err_console.status("running the experiments"):
        md = tables_report(out, data, trials=trials, seed=seed, colmap=colmap, log=err_console.print)
    console.print(md)


# ----------------------------------------------------------------------------- run
def ensure_default_sequence() -> Path:
    """The built-in default sequence (datasets.synthetic.default), generated with a progress bar."""
    from datasets.synthetic.default import default_sequence_path
    from datasets.synthetic.default import ensure_default_sequence as ensure

    if (default_sequence_path() / "synthetic.yaml").is_file():
        return default_sequence_path()
    with progress_bar() as bar:
        task = bar.add_task("rendering the default sequence", total=None, rate="")
        return ensure(lambda done, total: bar.update(task, completed=done, total=total), err_console.print)


@config_app.command("dump")
@handle_errors
def config_dump(
    config: Annotated[Path | None, typer.Option(help="Show this YAML file merged over the defaults.")] = None,
) -> None:
    """Print the configuration of `run` as YAML: the defaults, or a file merged over them.

    Example: mono-slam config dump > my.yaml   (edit, then: mono-slam run --config my.yaml)
    """
    from mono_slam.config import dump_yaml, load_config

    sys.stdout.write(dump_yaml(load_config(config)))


def _run_config(config: Path | None, start: float | None, end: float | None, every: int | None,
                smoother: bool | None, frontend: str | None) -> Any:  # fmt: skip
    """The YAML file over the defaults, then the command-line options over both."""
    from mono_slam.config import load_config

    cfg = load_config(config)
    if start is not None:
        cfg.frontend.start_s = start
    if end is not None:
        cfg.frontend.end_s = end
    if every is not None:
        cfg.frontend.every = every
    if smoother is not None:
        cfg.smoother.enabled = smoother
    if frontend is not None:
        if frontend not in ("mono", "colmap"):
            raise _fail(f"--frontend must be mono or colmap, not {frontend!r}", 2)
        cfg.frontend.source = frontend  # type: ignore[assignment]  # checked just above
    return cfg


@app.command("run")
@handle_errors
def run(
    path: Annotated[
        Path | None, typer.Argument(help="A EuRoC sequence folder (default: the built-in synthetic one).")
    ] = None,
    out: Annotated[
        Path, typer.Option(help="Runs folder: a timestamped run directory and a 'latest' link go here.")
    ] = Path("runs"),
    config: Annotated[Path | None, typer.Option(help="YAML config over the defaults (see `config dump`).")] = None,
    poses: Annotated[
        Path | None, typer.Option(help="Take the up-to-scale trajectory from here instead of a front end.")
    ] = None,
    frontend: Annotated[str | None, typer.Option(help="mono (our MonoSLAM) or colmap (pycolmap SfM).")] = None,
    smoother: Annotated[
        bool | None, typer.Option(help="Run the GTSAM offline smoother (default: on; --no-smoother to skip).")
    ] = None,
    start: Annotated[float | None, typer.Option(help="Front end: start, seconds after the first frame.")] = None,
    end: Annotated[float | None, typer.Option(help="Front end: end, seconds after the first frame.")] = None,
    every: Annotated[int | None, typer.Option(min=1, help="Front end: every N-th frame.")] = None,
) -> None:
    """The whole pipeline: front end, scale with the four filters (and the smoother), evaluation, report.

    Writes OUT/<timestamp>/ (report.md, metrics.json, steps.json, config.yaml, run.log,
    trajectories, scale histories, figures) and points OUT/latest at it. A step that fails is
    reported, the others go on; the exit status is 1 if any failed.

    Example: mono-slam run ~/euroc/MH_01_easy --out runs --config my.yaml
    """
    from mono_slam.pipeline import run_pipeline

    cfg = _run_config(config, start, end, every, smoother, frontend)
    seq_path = path if path is not None else ensure_default_sequence()
    import time

    with progress_bar() as bar:
        ticks: dict[str, Callable[..., None]] = {}
        t0 = time.perf_counter()

        def advance(step: str, done: int, total: int) -> None:
            if step not in ticks:
                ticks[step] = frames_task(bar, step)
            ticks[step](done, total)

        result = run_pipeline(seq_path, out, cfg, poses, log=lambda m: bar.console.print(escape(m)),
                              progress=advance)  # fmt: skip
    err_console.print(f"finished in {time.perf_counter() - t0:.1f} s")
    t = Table(title=f"mono-slam run: {result.run_dir}")
    for col in ("filter", "final scale", "sigma", "scale RMSE (rel.)", "local (rel.)", "ATE SE(3) (m)",
                "ATE pos+yaw (m)"):  # fmt: skip
        t.add_column(col, justify="right" if col != "filter" else "left")

    def f(x: Any, d: int = 4) -> str:
        return "-" if x is None else f"{x:.{d}f}"

    for r in result.summary:
        t.add_row(r["filter"], f(r["scale"]), f(r["sigma"]), f(r.get("scale_rmse_rel")), f(r.get("scale_rmse_local")),
                  f(r.get("ate_se3"), 3), f(r.get("ate_posyaw"), 3))  # fmt: skip
    console.print(t)
    console.print(f"report: {result.run_dir / 'report.md'}")
    failed = [s for s in result.steps if s.status == "failed"]
    if failed:
        raise _fail(f"{failed[0].name} failed: {failed[0].message}")


@app.command("batch")
@handle_errors
def batch(
    paths: Annotated[list[Path], typer.Argument(help="Sequence folders, or folders holding several.")],
    out: Annotated[Path, typer.Option(help="Batch folder: tasks/<id>/, summary.md/.csv/.tex, batch.json.")],
    mode: Annotated[str, typer.Option(help="pipeline (the whole run, needs images) or imu (real IMU, SLAM box).")] = (
        "pipeline"
    ),
    seeds: Annotated[int, typer.Option(min=1, help="Seeds per sequence (RANSAC seed / SLAM-box noise).")] = 1,
    config: Annotated[Path | None, typer.Option(help="YAML config over the defaults (see `config dump`).")] = None,
    workers: Annotated[int | None, typer.Option(min=1, help="Parallel tasks (default: the cores).")] = None,
    retries: Annotated[int, typer.Option(min=0, help="Retries of a failing task.")] = 1,
    ray: Annotated[
        str | None, typer.Option(help="Run on Ray: a cluster address, 'auto', or 'local' (start one here).")
    ] = None,
) -> None:
    """Many sequences x seeds, locally (a process pool) or on a Ray cluster; results gathered in one table.

    Finished tasks are not recomputed: run the same command again to resume or to retry the failures.

    Example: mono-slam batch ~/euroc --out runs/batch --mode imu --seeds 5 --ray auto
    """
    from mono_slam.batch import run_batch
    from mono_slam.config import load_config

    if mode not in ("pipeline", "imu"):
        raise _fail(f"--mode must be pipeline or imu, not {mode!r}", 2)
    cfg = load_config(config)
    with progress_bar() as bar:
        task = bar.add_task("tasks", total=None, rate="")

        def update(done: int, total: int, o: Any) -> None:
            bar.update(task, completed=done, total=total, rate=f"{o.task.id}: {o.status}")

        result = run_batch(paths, out, mode, seeds, cfg, "ray" if ray else "local", ray or "local",  # type: ignore[arg-type]
                           workers, retries, update)  # fmt: skip
    t = Table(title=f"batch: {len(result.outcomes) - len(result.failed)} of {len(result.outcomes)} tasks finished")
    for col in ("sequence", "filter", "runs", "scale", "scale RMSE (rel.)", "ATE SE(3) (m)"):
        t.add_column(col, justify="left" if col in ("sequence", "filter") else "right")
    for r in result.table:
        t.add_row(r["sequence"], r["filter"], str(r["runs"]), _fmt(r["scale_mean"], digits=4),
                  _fmt(r["scale_rmse_rel_mean"], digits=4), _fmt(r["ate_se3_mean"], digits=3))  # fmt: skip
    console.print(t)
    for o in result.failed:
        err_console.print(f"[red]failed:[/] {escape(o.task.id)}: {escape(o.error)} (after {o.attempts} attempts)",
                          soft_wrap=True)
    console.print(f"wrote {out}/summary.md, summary.csv, summary.tex, batch.json")
    if result.failed:
        raise typer.Exit(1)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
