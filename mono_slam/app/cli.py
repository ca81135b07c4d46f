"""The ``mono-slam`` command line: parse, one library call, render.

Every command has ``--help`` with an example. Choices come from the library's types and
registries. Known failures (bad input files, a missing folder, a library error) print
one line, ``error: <file>:<row>: <what>``, and exit with 1; a bad option is a usage
error (exit 2, from typer); Ctrl-C exits with 130.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import typer
from rich.markup import escape

from mono_slam.app.console import console, err_console, frames_task, info_table, progress_bar, rows_table
from mono_slam.datasets.errors import DatasetError, InputError, MonoSlamError
from mono_slam.datasets.synthetic import ImuKind
from mono_slam.eval.align import AlignMode
from mono_slam.eval.tables import fmt_kind

app = typer.Typer(
    help="Monocular SLAM with IMU-based metric scale recovery on EuRoC MAV sequences.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
dataset_app = typer.Typer(help="Inspect sequence folders; generate synthetic EuRoC sequences.", no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")
config_app = typer.Typer(help="The typed configuration of `run`, `scale` and `batch`.", no_args_is_help=True)
app.add_typer(config_app, name="config")
paper_app = typer.Typer(help="Reproduce the paper's experiments (tables and figures).", no_args_is_help=True)
app.add_typer(paper_app, name="paper")

F = TypeVar("F", bound=Callable[..., Any])
WORKERS = max(1, min(2, os.cpu_count() or 1))
_verbose = {"on": False}  # set by --verbose: a bug's traceback is shown rather than summarised
# typer's own ends, not bugs: an exit status a command chose, a usage error (older typers
# reuse click's classes, newer ones vendor them: both are reached from typer's names)
TYPER_ENDS: tuple[type[BaseException], ...] = (
    typer.Exit, typer.Abort, *(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")
)  # fmt: skip


@app.callback()
def main_options(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logs on stderr.")] = False,
) -> None:
    """Monocular SLAM with IMU-based metric scale recovery on EuRoC MAV sequences."""
    import logging

    _verbose["on"] = verbose

    from rich.logging import RichHandler

    level = logging.DEBUG if verbose else logging.WARNING
    handler = RichHandler(console=err_console, show_path=verbose, rich_tracebacks=False)
    logging.basicConfig(level=level, format="%(name)s: %(message)s", handlers=[handler], force=True)
    for noisy in ("matplotlib", "numba", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def _fail(message: str, code: int = 1) -> typer.Exit:
    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    return typer.Exit(code)


def handle_errors(fn: F) -> F:
    """Turn the known failures (the project's :class:`MonoSlamError`, a file system's
    refusal) into one line on stderr and exit status 1 (130 on Ctrl-C). Any other
    exception is a bug of ours: its traceback under ``-v``, else one ``internal error``
    line, exit status 1. A bad option never gets here: typer reports it as a usage error
    (exit 2)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from mono_slam.datasets import cancel

        try:
            out = fn(*args, **kwargs)
            cancel.check()  # a signal that came after the last safe point still ends as an interrupt
            return out
        except (MonoSlamError, FileExistsError) as e:  # bad input, or data that cannot give the answer
            raise _fail(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
        except PermissionError as e:
            raise _fail(f"{e.filename}: permission denied") from None
        except OSError as e:
            raise _fail(f"{e.filename or ''}: {e.strerror or e}") from None
        except KeyboardInterrupt:
            raise _fail("interrupted; what finished is kept, nothing half-written was left behind", 130) from None
        except TYPER_ENDS:
            raise
        except Exception as e:  # a bug of ours: not the user's input, and not to be dressed up as it
            if _verbose["on"]:
                raise
            what = f"{type(e).__name__}: {(str(e).splitlines() or [''])[0]}"
            raise _fail(f"internal error: {what} (a bug: -v shows where; please report it)") from None

    return wrapper  # type: ignore[return-value]


def one_of(registry: Callable[[], Any]) -> Callable[[Any], Any]:
    """An option callback: the value must be a key of ``registry()`` (read when the option
    is parsed, so that a filter or pose source registered at run time is a choice too)."""

    def check(value: Any) -> Any:
        names = list(registry())
        items = value.split(",") if isinstance(value, str) and "," in value else [value]
        bad = [v.strip() for v in items if v is not None and v.strip() not in names]
        if bad:
            raise typer.BadParameter(f"{', '.join(bad)} is not one of {', '.join(names)}")
        return value

    return check


def within(low: float = 0.0, high: float = math.inf, low_open: bool = True) -> Callable[[Any], Any]:
    """An option callback: a finite number in the range (default: positive); None passes."""
    from mono_slam.datasets.ranges import range_error

    def check(value: Any) -> Any:
        why = None if value is None else range_error(value, low, high, low_open)
        if why:
            raise typer.BadParameter(why)
        return value

    return check


# options that several commands share, declared once
ImageSequence = Annotated[Path, typer.Argument(help="A sequence with camera images: a folder, a ROS bag, a video.")]
Start = Annotated[
    float | None, typer.Option(help="Front end: start, seconds after the first frame.", callback=within(low_open=False))
]
End = Annotated[float | None, typer.Option(help="Front end: end, seconds after the first frame.", callback=within())]
Every = Annotated[int, typer.Option(min=1, help="Front end: every N-th frame.")]
ConfigFile = Annotated[Path | None, typer.Option(help="YAML config over the defaults (see `config dump`).")]
Calib = Annotated[
    Path | None,
    typer.Option(
        help="A camera calibration over the folder's own: a Kalibr camchain(-imucam).yaml or a EuRoC sensor.yaml."
    ),
]
GroundTruth = Annotated[
    Path | None, typer.Option("--gt", help="A ground-truth file where the folder has none in its place (TUM, KITTI).")
]
ImuCalib = Annotated[Path | None, typer.Option(
    help="The IMU's noise densities and random walks for the filters and smoothers: a Kalibr imu.yaml or a EuRoC "
    "imu0/sensor.yaml.")]  # fmt: skip
Rate = Annotated[float | None, typer.Option(
    "--rate", help="Frames per second of a folder of images or a video (times from 0 s), where the file names or the "
    "container give none.", callback=within())]  # fmt: skip
ImageTopic = Annotated[str | None, typer.Option(help="A ROS bag's camera topic, where it holds several.")]
ImuTopic = Annotated[str | None, typer.Option(help="A ROS bag's IMU topic, where it holds several.")]
GtTopic = Annotated[str | None, typer.Option(help="A ROS bag's ground-truth topic, where it holds several.")]
JsonOut = Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")]
RerunFile = Annotated[
    Path | None, typer.Option("--rerun", help="Record the run for the Rerun viewer (.rrd; needs mono-slam[viz]).")
]
RerunServe = Annotated[bool, typer.Option("--rerun-serve", help="Serve the recording to a web viewer on localhost.")]
Formats = Annotated[str | None, typer.Option(
    "--format", help="Also write each trajectory as euroc (CSV) and/or kitti (3x4 poses and their times), "
    "comma-separated; TUM always.")]  # fmt: skip
RerunRaw = Annotated[bool, typer.Option("--rerun-raw", help="Record the frames as their files' bytes (PNG), not JPEG.")]


def _sources() -> Any:
    from mono_slam.frontend.sources import SOURCES

    return SOURCES


def _filters() -> Any:
    from mono_slam.scale.filters import FILTERS

    return FILTERS


def _batch_modes() -> Any:
    from typing import get_args

    from mono_slam.app.batch import Mode

    return get_args(Mode)


def _backends() -> Any:
    from typing import get_args

    from mono_slam.frontend.backend import BackendKind

    return get_args(BackendKind)


Backend = Annotated[
    str | None,
    typer.Option(help="Front end (mono): the back end behind the EKF: window (a keyframe bundle adjustment in "
                 "GTSAM) or none (the paper's EKF alone). Default: the config's.", callback=one_of(_backends)),
]  # fmt: skip


def check_outputs(*paths: tuple[Path | None, bool], inputs: tuple[Path | None, ...] = (),
                  writes: dict[Path, tuple[str, ...]] | None = None) -> None:  # fmt: skip
    """Before the work: each (path, is_folder) can be written, or one line says why; and no
    output is an input or inside one (``inputs``: files or folders the command reads), no two
    outputs are one path, and no output file is one of the files the command writes into an
    output folder (``writes``: folder -> names). Paths are compared resolved, symlinks followed."""
    from mono_slam.datasets.atomic import check_output_path

    for path, folder in paths:
        if path is not None:
            check_output_path(path, folder)
    outs = [(p.resolve(), p, folder) for p, folder in paths if p is not None]
    for inp in inputs:
        if inp is None or not inp.exists():
            continue
        r_in = inp.resolve()
        for r_out, shown, _ in outs:
            if r_out == r_in or (r_in.is_dir() and r_in in r_out.parents):
                raise DatasetError(shown, f"is an input of this command ({inp}), or inside one: outputs go elsewhere")
    for k, (r_a, a, _) in enumerate(outs):
        for r_b, _b, _ in outs[k + 1 :]:
            if r_a == r_b:
                raise DatasetError(a, "is given for two outputs")
    for out_dir, names in (writes or {}).items():
        taken = {(out_dir.resolve() / n) for n in names}
        for r_out, shown, is_folder in outs:
            if not is_folder and r_out in taken:
                raise DatasetError(shown, f"is a file this command writes into {out_dir}: another output's name")


def recorder_for(path: Path | None, serve: bool, raw: bool = False) -> Any:
    """A Rerun recorder when asked for one (``--rerun``, ``--rerun-serve``), else None."""
    if path is None and not serve:
        return None
    from mono_slam.eval.recording import RerunRecorder

    return RerunRecorder(path, serve, raw=raw)


def finish_recording(recorder: Any) -> None:
    if recorder is None:
        return
    try:
        recorder.close()
    except BaseException:
        recorder.discard()
        raise
    if recorder.path is not None:
        console.print(f"wrote {recorder.path} (open it with: rerun {recorder.path})")
    if recorder.url is not None:
        err_console.print(f"serving the recording to the web viewer at {recorder.viewer_url} (Ctrl-C to stop)")
        from mono_slam.datasets import cancel

        try:
            while not cancel.requested():
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        cancel.clear()  # that Ctrl-C was the way to stop serving, not an interrupt of the work


def _str(path: Path | None) -> str | None:
    return None if path is None else str(path)


def _imu_calib(path: Path | None) -> dict[str, Any]:
    """The config keys that ``--imu-calib FILE`` sets (``scale.imu``: four densities)."""
    if path is None:
        return {}
    from mono_slam.datasets.formats.euroc import read_imu_noise

    return {f"scale.imu.{k}": v for k, v in vars(read_imu_noise(path)).items()}


def _formats(value: str | None) -> tuple[str, ...]:
    """``--format``'s comma-separated formats (besides TUM), checked."""
    from mono_slam.datasets.trajio import EXTRA_FORMATS

    names = tuple(dict.fromkeys(v.strip() for v in (value or "").split(",") if v.strip() and v.strip() != "tum"))
    unknown = [n for n in names if n not in EXTRA_FORMATS]
    if unknown:
        raise InputError(f"--format: unknown {', '.join(unknown)}; choose from tum, {', '.join(EXTRA_FORMATS)}")
    return names


def _write_json(data: Any) -> None:
    from mono_slam.datasets.jsonio import json_text

    sys.stdout.write(json_text(data))


# ----------------------------------------------------------------------------- dataset
@dataset_app.command("info")
@handle_errors
def dataset_info(
    path: Annotated[
        Path,
        typer.Argument(help="A sequence: a folder (EuRoC: the root, its mav0/, or a path inside it) or a ROS bag."),
    ],
    json_out: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON instead of a table.")] = False,
    calib: Calib = None,
    gt: GroundTruth = None,
    image_topic: ImageTopic = None,
    imu_topic: ImuTopic = None,
    gt_topic: GtTopic = None,
    rate: Rate = None,
) -> None:
    """Summarise a sequence (EuRoC, TUM RGB-D or KITTI odometry, as downloaded): sensors,
    counts, time spans, rates, gaps, missing images, missing sensors.

    Example: mono-slam dataset info ~/euroc/MH_01_easy --json
    """
    from mono_slam.datasets.sequence import SequenceOptions, open_sequence

    options = SequenceOptions(_str(calib), _str(gt), image_topic, imu_topic, gt_topic, rate)
    info = open_sequence(path, options).describe()
    if json_out:
        _write_json(info)
    else:
        console.print(info_table(info))


@dataset_app.command("synth")
@handle_errors
def dataset_synth(
    out: Annotated[Path, typer.Argument(help="Folder to create (the sequence root; mav0/ goes inside).")],
    trajectory: Annotated[
        Path | None,
        typer.Option(help="Ground truth to replay: a EuRoC folder or its state_groundtruth_estimate0/data.csv."),
    ] = None,
    imu: Annotated[
        ImuKind, typer.Option(help="'synthetic' (from the trajectory, ADIS16448 noise) or 'real' (the source's imu0).")
    ] = "synthetic",
    seed: Annotated[int, typer.Option(help="Seed of the world, the flight, and every noise.")] = 0,
    duration: Annotated[
        float | None,
        typer.Option(
            help="Seconds to generate (default 60 for generated flights, all for replay).",
            callback=within(high=24 * 3600.0),
        ),
    ] = None,
    start: Annotated[
        float,
        typer.Option(
            help="Replay: window start, seconds after the ground truth starts.", callback=within(low_open=False)
        ),
    ] = 0.0,
    end: Annotated[
        float | None, typer.Option(help="Replay: window end, seconds after the ground truth starts.", callback=within())
    ] = None,
    rate: Annotated[
        float,
        typer.Option(help="Camera rate (Hz) when the source has no cam0 timestamps.", callback=within(high=1000.0)),
    ] = 20.0,
    speed: Annotated[
        float,
        typer.Option(
            help="Replay: fly the path this many times faster (0.5: half speed; synthetic IMU).",
            callback=within(high=10.0),
        ),
    ] = 1.0,
    exposure_changes: Annotated[bool, typer.Option(help="Vary the exposure slowly, like auto-exposure.")] = False,
    noise: Annotated[bool, typer.Option(help="Image and IMU noise (--no-noise for ideal data).")] = True,
    workers: Annotated[int, typer.Option(help="Rendering processes.")] = WORKERS,
    png_compression: Annotated[
        int, typer.Option(min=0, max=9, help="0 stores PNGs (fastest, ~360 kB/frame); 1-9 deflate (~230 kB).")
    ] = 1,
    force: Annotated[bool, typer.Option(help="Replace OUT if it exists.")] = False,
) -> None:
    """Generate a synthetic EuRoC sequence: rendered cam0 images, imu0, 17-column ground truth.

    Example (a 60 s generated flight):  mono-slam dataset synth /tmp/synth --seed 1

    Example (the real MH_01 flight, its real IMU):
    mono-slam dataset synth /tmp/mh01 --trajectory ~/euroc/MH_01_easy --imu real
    """
    from mono_slam.datasets.atomic import check_output_folder
    from mono_slam.datasets.synthetic.generate import SynthConfig, generate_sequence

    check_output_folder(out, force)  # before the progress bar: a bad OUT is one line, at once
    cfg = SynthConfig(
        seed=seed, duration_s=duration if (duration is not None or trajectory is not None) else 60.0,
        start_s=start, end_s=end, camera_rate_hz=rate, trajectory=str(trajectory) if trajectory else None, imu=imu,
        speed=speed,
        image_noise=noise, imu_noise=noise, exposure_changes=exposure_changes, workers=workers,
        png_compression=png_compression,
    )  # fmt: skip
    with progress_bar() as bar:
        result = generate_sequence(out, cfg, frames_task(bar, "rendering"), overwrite=force)
    console.print(
        f"wrote {result.path}: {result.frames} frames, {result.imu_samples} IMU samples, "
        f"{result.groundtruth_samples} ground-truth rows, {result.duration_s:.1f} s, {result.path_length_m:.1f} m path"
    )


# ----------------------------------------------------------------------------- scale
@app.command("scale")
@handle_errors
def scale_cmd(
    poses: Annotated[Path, typer.Option(help="Up-to-scale camera trajectory: TUM file or EuRoC CSV.")],
    imu: Annotated[Path, typer.Option(help="A sequence folder with an IMU, or a EuRoC imu0/ folder or its data.csv.")],
    out: Annotated[Path, typer.Option(help="Output folder: <filter>/scale.csv, <filter>/trajectory[_live].tum.")],
    filters: Annotated[
        str | None, typer.Option(help="Comma-separated (default: config's filters).", callback=one_of(_filters))
    ] = None,
    scale0: Annotated[
        float | None,
        typer.Option(
            help="Initial scale lambda_0 (metres per SLAM unit); default: fitted to the first motion.",
            callback=within(),
        ),
    ] = None,
    config: ConfigFile = None,
    imu_calib: ImuCalib = None,
    json_out: JsonOut = False,
    formats: Formats = None,
) -> None:
    """Recover the metric scale of an up-to-scale trajectory from the IMU, with each filter.

    The same scale settings as `mono-slam run` (the application config's `scale` and
    `filters`), unless --config says otherwise.

    Example: mono-slam scale --poses ORB_traj.txt --imu ~/euroc/MH_01_easy --out runs/scale --filters ekf,asvsf
    """
    from mono_slam.app.config import load_config, with_overrides
    from mono_slam.eval.scale_results import checks_summary, column_titles, estimator_rows, table
    from mono_slam.scale.filters import parse_filter_names
    from mono_slam.scale.io import run_scale

    cfg = with_overrides(load_config(config), _imu_calib(imu_calib))
    if scale0 is not None:
        cfg.scale.initial.scale, cfg.scale.initial.scale_from_motion = scale0, False
    names = parse_filter_names(filters) if filters else list(cfg.filters)
    check_outputs((out, True), inputs=(poses, imu, config, imu_calib))
    run, source = run_scale(poses, imu, out, names, cfg.scale, _formats(formats))
    rows = estimator_rows(run, None)
    product, trusted, why = run.product()
    if json_out:
        keys = ("scale", "sigma", "sigma_filter", "trusted", "trust_note", "converged_s", "observable_from_s",
                "inconsistent_fraction", "disagreement_fraction", "steps_per_s", "realtime_factor", "resets",
                "saturated_fraction")  # fmt: skip
        _write_json({"filters": {r["filter"]: {k: r.get(k) for k in keys} for r in rows},
                     "product": {"estimator": product, "trusted": trusted, "why": why},
                     "checks": checks_summary(run)})  # fmt: skip
        return
    for note in run.notes:
        err_console.print(f"[yellow]note:[/] {escape(note)}")
    tol = cfg.scale.convergence_tolerance
    header, body = table(rows, ("filter", "scale", "sigma", "trusted", "converged_s", "realtime_factor", "resets"),
                         column_titles(cfg.evaluation, tol))  # fmt: skip
    console.print(rows_table(f"scale (times since the first pose; converged: within {100 * tol:g} % of the final "
                             "value from then on)", header, body))  # fmt: skip
    _why_not_trusted(rows, product)
    if not trusted:
        err_console.print(f"[yellow]warning:[/] the metric scale is not to be trusted: {escape(why)}")
    console.print(f"wrote {out}/<filter>/scale.csv and trajectory[_live].tum (T_BS from {source.bTc_from}); the "
                  f"product's estimate: {product}")  # fmt: skip


def _why_not_trusted(rows: list[dict[str, Any]], product: str) -> None:
    """One note per estimator of the table that is not to be trusted (the product's own
    verdict is the warning line that follows)."""
    for r in rows:
        if r.get("trusted") is False and r.get("filter") != product:
            err_console.print(f"[yellow]note:[/] {escape(r['filter'])} is not to be trusted: "
                              f"{escape(str(r.get('trust_note', '')))}")  # fmt: skip


# ----------------------------------------------------------------------------- front ends
def _print_frontend(path: Path, result: Any, summary: dict[str, Any], why_no_ate: str | None) -> None:
    header = ["source", "frames", "tracked", "re-initialised", "skipped", "frames/s", "ATE Sim(3) (m)", "interrupted"]
    row = [summary["source"], summary["frames"], f"{100 * summary['tracked_fraction']:.0f} %",
           summary["reinitialised"], summary["skipped"], fmt_kind(summary["frames_per_s"], "fps"),
           fmt_kind(summary["ate_sim3_rmse"], "metres"), "yes" if summary["interrupted"] else "no"]  # fmt: skip
    console.print(rows_table(f"front end on {path}", header, [row]))
    if summary["ms_per_frame"]:
        times = summary["ms_per_frame"]
        console.print(rows_table("where the time goes (ms per frame)", [*times, "total"],
                                 [[*times.values(), sum(times.values())]], 1))  # fmt: skip
    for line in result.log:  # the back end's and the tracker's own lines (run writes them to run.log)
        console.print(f"[dim]{escape(line)}[/]")
    if why_no_ate:
        err_console.print(f"[yellow]no ATE:[/] {escape(why_no_ate)}")
    for line in result.skipped[:5]:
        err_console.print(f"[yellow]skipped:[/] {escape(line)}")


@app.command("slam")
@handle_errors
def slam_cmd(
    path: ImageSequence,
    out: Annotated[Path, typer.Option(help="Output folder: trajectory.tum/.csv, frames.csv, map.csv.")],
    config: ConfigFile = None,
    start: Start = None,
    end: End = None,
    every: Annotated[int | None, typer.Option(min=1, help="Front end: every N-th frame (default 1).")] = None,
    backend: Backend = None,
    video: Annotated[Path | None, typer.Option(help="Write an MP4 of the tracked features.")] = None,
    overlay_dir: Annotated[Path | None, typer.Option(help="Write a PNG of the tracked features per frame.")] = None,
    calib: Calib = None,
    gt: GroundTruth = None,
    image_topic: ImageTopic = None,
    imu_topic: ImuTopic = None,
    gt_topic: GtTopic = None,
    rate: Rate = None,
    rerun: RerunFile = None,
    rerun_serve: RerunServe = False,
    rerun_raw: RerunRaw = False,
    formats: Formats = None,
) -> None:
    """Track the camera with the inverse-depth EKF MonoSLAM and 1-point RANSAC.

    The front end's settings are the config's `frontend` section (`--config`, as `run` reads
    it; `sequence` likewise); the options here override it.

    Example: mono-slam slam ~/euroc/MH_01_easy --out runs/slam --start 0 --end 60
    """
    from mono_slam.app.config import load_config, with_overrides
    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.datasets.trajio import format_names, write_formats
    from mono_slam.eval.io import source_summary
    from mono_slam.frontend.sources import OUTPUT_FILES, run_source

    app_cfg = with_overrides(load_config(config), {
        "frontend.source": "mono", "frontend.start_s": start, "frontend.end_s": end, "frontend.every": every,
        "frontend.backend.kind": backend, "sequence.calib": _str(calib), "sequence.groundtruth": _str(gt),
        "sequence.image_topic": image_topic, "sequence.imu_topic": imu_topic, "sequence.gt_topic": gt_topic,
        "sequence.rate_hz": rate,
    })  # fmt: skip
    cfg, options = app_cfg.frontend, app_cfg.sequence
    extra = tuple(f for f in _formats(formats) if f != "euroc")  # trajectory.csv is EuRoC's already
    written = OUTPUT_FILES + format_names("trajectory", extra)
    check_outputs((out, True), (video, False), (overlay_dir, True), (rerun, False), inputs=(path, config, calib, gt),
                  writes={out: written})  # fmt: skip
    seq = open_sequence(path, options)
    recorder = recorder_for(rerun, rerun_serve, rerun_raw)  # after the input is known to open: no recording of nothing
    with recorder or contextlib.nullcontext(), progress_bar() as bar:
        result = run_source(seq, out, cfg, frames_task(bar, "tracking"), video=video, overlay_dir=overlay_dir,
                            observers=[recorder] if recorder else [])  # fmt: skip
    summary, why = source_summary(result, seq)
    if recorder is not None:
        from mono_slam.eval.scale_results import EvaluationConfig

        recorder.results(result.trajectory, seq.groundtruth_cam0(), EvaluationConfig())
    _print_frontend(path, result, summary, why)
    if result.interrupted:  # Ctrl-C or SIGTERM: what was tracked is written, and marked in frames.csv
        finish_recording(recorder)
        raise _fail("interrupted; the frames tracked so far are written", 130)
    if not len(result.trajectory):  # frames.csv says what each frame was; there is no trajectory to hand on
        first = f": {result.skipped[0]}" if result.skipped else ""
        raise _fail(f"no frame was tracked ({len(result.skipped)} of {len(result.frames) + len(result.skipped)} "
                    f"skipped{first}); {out}/frames.csv says what each frame was")  # fmt: skip
    write_formats(out / "trajectory.tum", result.trajectory, extra)
    console.print(f"wrote {out}/{', '.join(written)}")
    for line in result.warnings():
        err_console.print(f"[yellow]warning:[/] {escape(line)}", highlight=False, soft_wrap=True)
    finish_recording(recorder)


@app.command("colmap")
@handle_errors
def colmap_cmd(
    path: ImageSequence,
    out: Annotated[Path, typer.Option(help="Output folder: trajectory.tum, colmap.json, colmap/ (database, model).")],
    every: Every = 1,
    start: Start = None,
    end: End = None,
    vocab_tree: Annotated[str | None, typer.Option(help="A COLMAP vocabulary tree file: loop detection.")] = None,
    json_out: JsonOut = False,
) -> None:
    """Reconstruct the camera frames with pycolmap (SIFT, sequential matching, incremental mapping).

    Writes the largest reconstruction's camera trajectory as TUM (up to scale), ready for
    `mono-slam scale` and `mono-slam evaluate`, and its summary as colmap.json.

    Example: mono-slam colmap ~/euroc/MH_01_easy --out runs/colmap --every 5 --start 60 --end 120
    """
    from mono_slam.datasets.jsonio import write_json
    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.eval.io import source_summary
    from mono_slam.frontend.sources import ColmapConfig, FrontendConfig, run_source

    cfg = FrontendConfig(source="colmap", start_s=start, end_s=end, every=every,
                         colmap=ColmapConfig(vocab_tree=vocab_tree))  # fmt: skip
    check_outputs((out, True), inputs=(path, Path(vocab_tree) if vocab_tree else None))
    seq = open_sequence(path)
    with err_console.status("pycolmap: features, matching, mapping"):
        result = run_source(seq, out, cfg)
    summary, why = source_summary(result, seq)
    write_json(out / "colmap.json", summary)
    if json_out:
        _write_json(summary)
        return
    _print_frontend(path, result, summary, why)
    console.print(f"wrote {out / 'trajectory.tum'}")


# ----------------------------------------------------------------------------- evaluate
@app.command("evaluate")
@handle_errors
def evaluate_cmd(
    est: Annotated[Path, typer.Option(help="Estimated trajectory: TUM file or EuRoC CSV.")],
    gt: Annotated[
        Path, typer.Option(help="Reference: TUM file, EuRoC CSV, or a sequence folder or ROS bag (its ground truth).")
    ],
    align: Annotated[AlignMode, typer.Option(help="Alignment before the errors.")] = "sim3",
    n: Annotated[int, typer.Option(help="Align on the first N matched poses (-1: all).")] = -1,
    max_diff: Annotated[
        float, typer.Option(help="Max. time difference for association (s).", callback=within(low_open=False))
    ] = 0.01,
    offset: Annotated[
        float, typer.Option(help="Time offset added to the reference's stamps (s).", callback=within(-math.inf))
    ] = 0.0,
    est_frame: Annotated[
        Literal["cam0", "body"],
        typer.Option(help="Whose poses the estimate holds: a sequence folder's ground truth is taken in that frame."),
    ] = "cam0",
    plots: Annotated[Path | None, typer.Option(help="Folder for PNG figures (top view, error over time).")] = None,
    json_out: JsonOut = False,
) -> None:
    """ATE (and RPE over 1 frame) of a trajectory against a reference, computed as evo computes them.

    Example: mono-slam evaluate --est runs/scale/ekf/trajectory.tum --gt ~/euroc/MH_01_easy --align se3
    """
    from mono_slam.eval.io import evaluate_files, evaluation_summary
    from mono_slam.eval.plots import ate_figures

    check_outputs((plots, True), inputs=(est, gt))
    result = evaluate_files(est, gt, align, n, max_diff, offset, est_frame)
    summary = evaluation_summary(result)
    if plots is not None:
        ate_figures(result, plots)
    if json_out:
        _write_json(summary)
        return
    header = ["rmse (m)", "mean", "median", "std", "max", "scale", "RPE rmse (1 frame)"]
    row = [result.ate[k] for k in ("rmse", "mean", "median", "std", "max")] + [result.scale, summary["rpe_rmse"]]
    console.print(rows_table(f"ATE after {align} alignment ({result.matched} matched poses)", header, [row]))


# ----------------------------------------------------------------------------- paper
@paper_app.command("simulate")
@handle_errors
def paper_simulate(
    out: Annotated[Path, typer.Option(help="Output folder for tables/ and figures/.")],
    trials: Annotated[int, typer.Option(min=1, help="Monte-Carlo trials per robustness and accuracy point.")] = 10,
    seed: Annotated[int, typer.Option(help="Base seed.")] = 0,
    duration: Annotated[
        float, typer.Option(help="Seconds per scenario run (Figs. 2-5).", callback=within(5.0, 3600.0))
    ] = 60.0,
    workers: Annotated[int, typer.Option(min=1, help="Processes for the Monte-Carlo trials.")] = WORKERS,
) -> None:
    """The simulation study (Sect. 4): scenarios 1-4, robustness, accuracy, rates.

    Writes tables (Markdown, CSV, LaTeX) and PNG figures. Example: mono-slam paper simulate --out runs/paper --trials 10
    """
    from mono_slam.eval.paper.report import simulate_report

    with err_console.status("running the simulation study"):
        md = simulate_report(out, trials=trials, seed=seed, duration_s=duration, workers=workers, log=err_console.print)
    console.print(md)


DATA_HELP = "Folder holding MH_01_easy, MH_03_medium, MH_05_difficult (real EuRoC sequences; images not needed)."


@paper_app.command("real")
@handle_errors
def paper_real(
    out: Annotated[Path, typer.Option(help="Output folder for tables/ and figures/.")],
    data: Annotated[Path, typer.Option(help=DATA_HELP)],
    seed: Annotated[int, typer.Option(help="Seed of the simulated SLAM box.")] = 0,
) -> None:
    """Table 2's layout on the real ADIS16448 data of MH_01/03/05, with the simulated SLAM box.

    Example: mono-slam paper real --data ~/euroc --out runs/paper
    """
    from mono_slam.eval.paper.report import real_report

    with err_console.status("running the four filters on MH_01, MH_03, MH_05"):
        md = real_report(out, data, seed=seed, log=err_console.print)
    console.print(md)


@paper_app.command("tables")
@handle_errors
def paper_tables(
    out: Annotated[Path, typer.Option(help="Output folder for tables/ and figures/.")],
    data: Annotated[Path, typer.Option(help=DATA_HELP)],
    trials: Annotated[int, typer.Option(min=1, help="Monte-Carlo trials per robustness and accuracy point.")] = 10,
    seed: Annotated[int, typer.Option(help="Base seed.")] = 0,
    colmap: Annotated[bool, typer.Option(help="Also run the pycolmap comparison (about 40 s).")] = True,
) -> None:
    """All of the paper's tables (1, 2, 3, with the paper's values beside ours) and Figs. 2-11.

    Runs the simulation study, the real-IMU study and the pycolmap comparison.
    Example: mono-slam paper tables --data ~/euroc --out docs/paper --trials 20
    """
    from mono_slam.datasets.poses import PoseSourceResult
    from mono_slam.datasets.sequence import Sequence
    from mono_slam.eval.paper.report import tables_report
    from mono_slam.frontend.sources import FrontendConfig, run_source

    def run_pose_source(seq: Sequence, work: Path, source: str, every: int) -> PoseSourceResult:
        return run_source(seq, work, FrontendConfig(source=source, every=every))

    with err_console.status("running the experiments"):
        md = tables_report(out, data, trials=trials, seed=seed, colmap=run_pose_source if colmap else None,
                           log=err_console.print)  # fmt: skip
    console.print(md)


# ----------------------------------------------------------------------------- config
@config_app.command("dump")
@handle_errors
def config_dump(
    config: Annotated[Path | None, typer.Option(help="Show this YAML file merged over the defaults.")] = None,
) -> None:
    """Print the configuration of `run` as YAML: the defaults, or a file merged over them.

    Example: mono-slam config dump > my.yaml   (edit, then: mono-slam run --config my.yaml)
    """
    from mono_slam.app.config import dump_yaml, load_config

    sys.stdout.write(dump_yaml(load_config(config)))


# ----------------------------------------------------------------------------- run
def ensure_default_sequence() -> Path:
    """The built-in default sequence (datasets.synthetic.default), generated with a progress bar."""
    from mono_slam.datasets.synthetic.default import default_sequence_path
    from mono_slam.datasets.synthetic.default import ensure_default_sequence as ensure

    if (default_sequence_path() / "synthetic.yaml").is_file():
        return default_sequence_path()
    with progress_bar() as bar:
        task = bar.add_task("rendering the default sequence", total=None, rate="")
        return ensure(lambda done, total: bar.update(task, completed=done, total=total), err_console.print)


RUN_COLUMNS = ("filter", "scale", "sigma", "trusted", "scale_rmse", "scale_rmse_local", "final_scale_error",
               "ate_se3", "ate_posyaw", "ate_se3_live")  # fmt: skip


@app.command("run")
@handle_errors
def run(
    path: Annotated[
        Path | None, typer.Argument(help="A sequence folder or ROS bag (default: the built-in synthetic one).")
    ] = None,
    out: Annotated[
        Path, typer.Option(help="Runs folder: a timestamped run directory and a 'latest' link go here.")
    ] = Path("runs"),
    config: ConfigFile = None,
    poses: Annotated[
        Path | None, typer.Option(help="Take the up-to-scale trajectory from here (the 'file' pose source).")
    ] = None,
    frontend: Annotated[
        str | None, typer.Option(help="The pose source: mono (our MonoSLAM), colmap, file.", callback=one_of(_sources))
    ] = None,
    smoother: Annotated[
        bool | None, typer.Option(help="Run the GTSAM offline smoother (default: on; --no-smoother to skip).")
    ] = None,
    start: Start = None,
    end: End = None,
    every: Annotated[int | None, typer.Option(min=1, help="Front end: every N-th frame.")] = None,
    backend: Backend = None,
    calib: Calib = None,
    gt: GroundTruth = None,
    image_topic: ImageTopic = None,
    imu_topic: ImuTopic = None,
    gt_topic: GtTopic = None,
    rate: Rate = None,
    imu_calib: ImuCalib = None,
    rerun: RerunFile = None,
    rerun_serve: RerunServe = False,
    rerun_raw: RerunRaw = False,
    formats: Formats = None,
) -> None:
    """The whole pipeline: front end, scale with the filters (and the smoother), evaluation, report.

    Writes OUT/<timestamp>/ (report.md, metrics.json, steps.json, config.yaml, run.log,
    trajectories, scale histories, figures) and points OUT/latest at it. A step that fails is
    reported, the others go on; the exit status is 1 if any failed.

    Example: mono-slam run ~/euroc/MH_01_easy --out runs --config my.yaml
    """
    from mono_slam.app.config import load_config, with_overrides
    from mono_slam.app.pipeline import run_pipeline
    from mono_slam.eval.scale_results import column_titles, table
    from mono_slam.scale.filters import labels

    cfg = with_overrides(load_config(config), {
        "frontend.start_s": start, "frontend.end_s": end, "frontend.every": every, "smoother.enabled": smoother,
        "frontend.backend.kind": backend,
        "frontend.source": "file" if poses is not None else frontend,
        "frontend.poses": str(poses) if poses is not None else None,
        "sequence.calib": _str(calib), "sequence.groundtruth": _str(gt), "sequence.image_topic": image_topic,
        "sequence.imu_topic": imu_topic, "sequence.gt_topic": gt_topic, "sequence.rate_hz": rate,
        "formats": list(_formats(formats)) if formats is not None else None, **_imu_calib(imu_calib),
    })  # fmt: skip
    check_outputs((out, True), (rerun, False), inputs=(path, poses, config, calib, gt, imu_calib),
                  writes={out: ("latest",)})  # fmt: skip
    recorder = recorder_for(rerun, rerun_serve, rerun_raw)
    seq_path = path if path is not None else ensure_default_sequence()
    t0 = time.perf_counter()
    with recorder or contextlib.nullcontext(), progress_bar() as bar:
        ticks: dict[str, Callable[..., None]] = {}

        def advance(step: str, done: int, total: int) -> None:
            if step not in ticks:
                ticks[step] = frames_task(bar, step)
            ticks[step](done, total)

        result = run_pipeline(seq_path, out, cfg, log=lambda m: bar.console.print(escape(m)), progress=advance,
                              recorder=recorder)  # fmt: skip
    err_console.print(f"finished in {time.perf_counter() - t0:.1f} s")
    header, body = table(result.summary, RUN_COLUMNS, column_titles(cfg.evaluation, cfg.scale.convergence_tolerance))
    console.print(rows_table(f"mono-slam run: {result.run_dir}", header, body))
    if result.product is not None:
        p = result.product
        _why_not_trusted(result.summary, p["estimator"])
        label = labels().get(p["estimator"], p["estimator"])
        console.print(f"metric trajectory: {result.run_dir / p['trajectory']} ({label})")
        if not p["trusted"]:
            err_console.print(f"[yellow]warning:[/] the metric scale is not to be trusted: {escape(p['why'])}")
    console.print(f"report: {result.run_dir / 'report.md'}")
    finish_recording(recorder)
    failed = [s for s in result.steps if s.status == "failed"]
    if failed:
        raise _fail(f"{failed[0].name} failed: {failed[0].message}")


BATCH_COLUMNS = ("sequence", "filter", "runs", "scale_ratio_mean", "scale_rmse_mean", "final_scale_error_mean",
                 "ate_se3_mean")  # fmt: skip


@app.command("batch")
@handle_errors
def batch(
    paths: Annotated[list[Path], typer.Argument(help="Sequence folders, or folders holding several.")],
    out: Annotated[Path, typer.Option(help="Batch folder: tasks/<id>/, summary.md/.csv/.tex, batch.json.")],
    mode: Annotated[
        str,
        typer.Option(
            help="pipeline (the whole run, needs images) or imu (real IMU, SLAM box).", callback=one_of(_batch_modes)
        ),
    ] = "pipeline",
    seeds: Annotated[int, typer.Option(min=1, help="Seeds per sequence (RANSAC seed / SLAM-box noise).")] = 1,
    config: ConfigFile = None,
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
    from mono_slam.app.batch import run_batch, summary_titles
    from mono_slam.app.config import load_config

    cfg = load_config(config)
    check_outputs((out, True))
    with progress_bar() as bar:
        task = bar.add_task("tasks", total=None, rate="")

        def update(done: int, total: int, o: Any) -> None:
            bar.update(task, completed=done, total=total, rate=f"{o.task.id}: {o.status}")

        executor = "ray" if ray else "local"
        result = run_batch(paths, out, mode, seeds, cfg, executor, ray or "local", workers, retries,  # type: ignore[arg-type]
                           update)  # fmt: skip
    title = f"batch: {len(result.outcomes) - len(result.failed)} of {len(result.outcomes)} tasks finished"
    titles = summary_titles(cfg)
    console.print(rows_table(title, [titles[k] for k in BATCH_COLUMNS],
                             [[r.get(k) for k in BATCH_COLUMNS] for r in result.table]))  # fmt: skip
    for o in result.failed:
        err_console.print(f"[red]failed:[/] {escape(o.task.id)}: {escape(o.error)} (after {o.attempts} attempts)",
                          soft_wrap=True)  # fmt: skip
    console.print(f"wrote {out}/summary.md, summary.csv, summary.tex, batch.json")
    if result.failed:
        raise typer.Exit(1)


def main() -> None:
    from mono_slam.datasets import cancel

    cancel.install()  # Ctrl-C and SIGTERM (timeout, docker stop, SLURM) stop the work at its next safe point
    app()


if __name__ == "__main__":
    main()
