"""``mono-slam run``: one command from a sequence folder to a report, as a recipe of named steps.

    load      open and validate the sequence (any format)          -> dataset_info.json
    frontend  the configured pose source (frontend.source)         -> frontend/trajectory.tum ...
    scale     the estimators on the up-to-scale poses + the IMU    -> scale/<filter>/..., metric_trajectory[_live].tum
    smoother  the GTSAM offline scale (unless --no-smoother)       -> smoother.json
    evaluate  against the ground truth, when the sequence has one  -> metrics.json
    report    summary table and figures                            -> report.md, figures/*.png

Each step's status and time go to ``steps.json``; a step that fails is recorded with its
one-line error, the steps that need its output are skipped, and the report is written
with what finished. Every file is written atomically; runs go to ``OUT/<timestamp>/``
with ``OUT/latest`` pointing at the newest.
"""

from __future__ import annotations

import logging
import os
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from mono_slam.app.config import Config, dump_yaml
from mono_slam.datasets import cancel
from mono_slam.datasets.atomic import atomic_write_text
from mono_slam.datasets.errors import DatasetError, InputError, MonoSlamError
from mono_slam.datasets.jsonio import write_json
from mono_slam.datasets.poses import PoseSourceResult
from mono_slam.datasets.sequence import ImuData, Sequence, open_sequence
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.datasets.trajio import write_formats, write_tum
from mono_slam.eval.frontend import frontend_accuracy
from mono_slam.eval.scale_results import ScaleReference, checks_summary, estimator_rows, reference_from_groundtruth
from mono_slam.frontend.sources import make_source, write_outputs
from mono_slam.scale.estimate import ScaleRun, estimate_scale
from mono_slam.scale.io import write_outputs as write_scale_outputs

logger = logging.getLogger("mono_slam.app.pipeline")

Log = Callable[[str], Any]


@dataclass
class StepRecord:
    name: str
    status: str = "pending"  # ok, failed, skipped, interrupted, not run (after an interrupt)
    seconds: float = 0.0
    message: str = ""


@dataclass
class RunResult:
    run_dir: Path
    steps: list[StepRecord] = field(default_factory=list)
    summary: list[dict[str, Any]] = field(default_factory=list)
    product: dict[str, Any] | None = None  # the metric trajectory handed out: its estimator, trusted, why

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


@dataclass
class RunState:
    """What the steps hand on to each other."""

    seq: Sequence | None = None
    frontend: PoseSourceResult | None = None
    scale: ScaleRun | None = None
    smoother: Any = None  # scale.smoother.SmootherResult
    reference: ScaleReference | None = None
    metrics: dict[str, Any] = field(default_factory=dict)

    @property
    def poses(self) -> Trajectory:
        assert self.frontend is not None
        return self.frontend.trajectory


def run_pipeline(
    path: Path, out: Path, cfg: Config | None = None, log: Log = print, progress: Progress | None = None,
    recorder: Any = None,
) -> RunResult:  # fmt: skip
    """Run the recipe on the sequence ``path`` into a new run directory under ``out``;
    ``progress`` hears how far the long steps (the front end) are. The pose source is
    ``cfg.frontend.source`` (``file`` with ``cfg.frontend.poses``: poses made elsewhere).
    ``recorder`` (an ``eval.recording.RerunRecorder``) sees every frame and the results."""
    cfg = cfg or Config()
    run_dir = new_run_dir(out)
    result = RunResult(run_dir, [StepRecord(n) for n in STEPS])
    st = RunState()
    log_lines: list[str] = []

    def write_log() -> None:
        atomic_write_text(run_dir / "run.log", "\n".join(log_lines) + "\n")

    def say(msg: str) -> None:
        log_lines.append(f"{datetime.now(UTC).isoformat(timespec='seconds')} {msg}")
        logger.info(msg)
        log(msg)

    poses = cfg.frontend.poses if cfg.frontend.source == "file" else None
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
                cancel.check()  # a safe point: between steps
                fn()
                rec.status = "ok"
            except MonoSlamError as e:  # input or data that cannot give this step's answer
                rec.status, rec.message = "failed", str(e).splitlines()[0]
            except KeyboardInterrupt:  # Ctrl-C or SIGTERM: this step is cut short, the rest never runs
                rec.status, rec.seconds = "interrupted", time.perf_counter() - t0
                for later in result.steps[result.steps.index(rec) + 1 :]:
                    later.status = "not run"
                _write_steps(result)
                say(f"{name}: interrupted [{rec.seconds:.1f} s]")
                raise
            except Exception as e:  # a bug of ours: said as one, its traceback in the log; the rest go on
                rec.status, rec.message = "failed", f"internal error: {type(e).__name__}: {e}"
                log_lines.append(traceback.format_exc())
                logger.debug("traceback of %s", name, exc_info=True)
            rec.seconds = time.perf_counter() - t0
        say(f"{name}: {rec.status}{' (' + rec.message + ')' if rec.message else ''} [{rec.seconds:.1f} s]")
        _write_steps(result)
        write_log()

    run("load", lambda: _load(path, run_dir, cfg, st))
    run("frontend", lambda: _frontend(run_dir, cfg, st, progress, recorder), needs=("load",))
    if st.frontend is not None and st.frontend.log:  # the source's own log (COLMAP's), kept with the run's
        log_lines.extend(f"{st.frontend.source}: {line}" for line in st.frontend.log)
        write_log()
    run("scale", lambda: _scale(run_dir, cfg, st), needs=("frontend",))
    if cfg.smoother.enabled:
        run("smoother", lambda: _smoother(run_dir, cfg, st), needs=("frontend",))
    else:
        result.step("smoother").status, result.step("smoother").message = "skipped", "smoother.enabled = false"
    run("evaluate", lambda: _evaluate(run_dir, cfg, st, result), needs=("frontend",))
    run("report", lambda: _report(run_dir, cfg, st, result))
    if recorder is not None and st.frontend is not None:
        recorder.results(st.poses, st.seq.groundtruth_cam0() if st.seq else None, cfg.evaluation, st.scale,
                         st.reference)  # fmt: skip
    return result


def _write_steps(result: RunResult) -> None:
    write_json(result.run_dir / "steps.json", [asdict(s) for s in result.steps])


# ----------------------------------------------------------------------------- steps
def _load(path: Path, run_dir: Path, cfg: Config, st: RunState) -> None:
    st.seq = open_sequence(path, cfg.sequence)
    write_json(run_dir / "dataset_info.json", st.seq.describe())
    logger.debug("loaded %s (%s): missing %s", st.seq.name, st.seq.format, st.seq.missing_sensors() or "nothing")


def _frontend(run_dir: Path, cfg: Config, st: RunState, progress: Progress | None, recorder: Any) -> None:
    assert st.seq is not None

    def frames(done: int, total: int, _: str) -> None:
        if progress:
            progress("frontend", done, total)

    observers = [recorder] if recorder is not None else []
    res = make_source(cfg.frontend, run_dir / "frontend", observers=observers).run(st.seq, frames)
    write_outputs(run_dir / "frontend", res)
    write_formats(run_dir / "frontend" / "trajectory.tum", res.trajectory, [f for f in cfg.formats if f != "euroc"])
    if res.interrupted:  # its partial output is written and marked; stop the run here
        raise KeyboardInterrupt
    if len(res.trajectory) < 20:
        raise InputError(f"the front end ({res.source}) produced {len(res.trajectory)} poses")
    st.frontend = res
    for line in res.skipped[:10]:
        logger.warning("skipped: %s", line)
    if len(res.skipped) > 10:
        logger.warning("skipped %d more frames", len(res.skipped) - 10)
    logger.debug("front end: %s", res.summary())
    for line in res.warnings():
        logger.warning("%s", line)


def sequence_imu(seq: Sequence) -> ImuData:
    """The sequence's IMU, or one line saying why the metric scale cannot be estimated."""
    if seq.imu is None:
        raise DatasetError(seq.root, f"no IMU in this {seq.label} sequence ({seq.why_no_imu()}): the metric "
                           "scale cannot be estimated")  # fmt: skip
    return seq.imu


def _imu(st: RunState) -> ImuData:
    assert st.seq is not None
    return sequence_imu(st.seq)


def _scale(run_dir: Path, cfg: Config, st: RunState) -> None:
    assert st.seq is not None
    assert st.frontend is not None
    st.scale = estimate_scale(st.poses, _imu(st), st.seq.bTc, list(cfg.filters), cfg.scale,
                              st.frontend.scale_segments)  # fmt: skip
    write_scale_outputs(run_dir / "scale", st.scale, tuple(cfg.formats))
    for note in st.scale.notes:  # in the report too
        logger.info("scale: %s", note)
    for name, h in st.scale.histories.items():
        logger.debug("scale %s: final %.4f, sigma %.4f, %d steps", name, h.scale[-1], h.sigma[-1], h.steps)
    name, trusted, why = _product(st)
    for file, live in (("metric_trajectory.tum", False), ("metric_trajectory_live.tum", True)):
        metric = st.scale.metric(name, live=live)
        write_tum(run_dir / file, metric)
        write_formats(run_dir / file, metric, cfg.formats)
    if not trusted:
        logger.warning("the metric scale is not to be trusted: %s", why)


def _product(st: RunState) -> tuple[str, bool, str]:
    """The metric trajectory handed out: its estimator, whether it is to be trusted, and why
    not. One scale for the whole trajectory is only as good as the front end's scale: a front
    end that says its own is not to be trusted makes the product untrusted too."""
    assert st.scale is not None
    name, trusted, why = st.scale.product()
    health = st.frontend.health if st.frontend is not None else None
    if health is not None and health["trusted"] is False:
        why = "; ".join(w for w in ("the front end's scale is not to be trusted", why) if w)
        trusted = False
    return name, trusted, why


def _smoother(run_dir: Path, cfg: Config, st: RunState) -> None:
    from mono_slam.scale.smoother import smooth_scale

    assert st.seq is not None
    s = cfg.smoother
    poses = st.poses
    if st.frontend is not None and st.frontend.map_starts:  # one scale: the first map's
        poses = poses.subset(st.frontend.segments == 0)
        logger.warning("the front end made %d maps: the smoother estimates the first one's scale only",
                       len(st.frontend.map_starts) + 1)  # fmt: skip
    imu, alignment = _imu(st), None
    if st.scale is not None and st.scale.imu is not None:  # the IMU on the poses' clock, the frames as the filters'
        imu, alignment = st.scale.imu, st.scale.alignment
    st.smoother = smooth_scale(poses, imu, st.seq.bTc, keyframe_every=s.keyframe_every,
                               sigma_position_m=s.sigma_position_m, sigma_rotation=s.sigma_rotation,
                               alignment=alignment, imu_noise=cfg.scale.imu)  # fmt: skip
    write_json(run_dir / "smoother.json", st.smoother)


def _evaluate(run_dir: Path, cfg: Config, st: RunState, result: RunResult) -> None:
    """The front end against the ground truth (when there is one), then every estimator
    that finished (eval.scale_results: one definition per figure)."""
    assert st.seq is not None and st.frontend is not None
    ev = cfg.evaluation
    m: dict[str, Any] = {"frontend": st.frontend.summary(), "scale_error_after_s": ev.scale_error_after_s,
                         "time_origin": "seconds since the first pose of the up-to-scale trajectory"}  # fmt: skip
    gt = st.seq.groundtruth_cam0()
    if gt is None:
        m["note"] = "no ground truth with orientation: the scale and the trajectory are not evaluated"
        logger.info(m["note"])
    else:
        try:
            st.reference = reference_from_groundtruth(st.poses, gt, ev)
            acc = frontend_accuracy(st.poses, gt, st.frontend.tracked_fraction, ev, st.reference)
        except MonoSlamError as e:  # too little overlap with the ground truth: the rest still stands
            st.reference = None
            m["note"] = f"the poses cannot be aligned with the ground truth ({e}): nothing is compared with it"
            logger.warning(m["note"])
        else:
            m["reference_scale_sim3"] = st.reference.scale
            m["frontend_ate_sim3"] = acc.ate_rmse_m
            if st.reference.windowed is not None:
                t, s = st.reference.windowed
                m["windowed_scale"] = {"t_s": t.tolist(), "scale": s.tolist(), "window_s": ev.window_s}
                m["frontend_scale_drift"] = st.reference.drift
    if st.scale is not None:
        m["scale_checks"] = checks_summary(st.scale)
        name, trusted, why = _product(st)
        m["product"] = {"estimator": name, "trusted": trusted, "why": why, "trajectory": "metric_trajectory.tum",
                        "live_trajectory": "metric_trajectory_live.tum"}  # fmt: skip
    if st.scale is not None or st.smoother is not None:
        m["filters"] = estimator_rows(st.scale, st.reference, ev, st.smoother)
    result.summary = m.get("filters", [])
    result.product = m.get("product")
    st.metrics = m
    write_json(run_dir / "metrics.json", m)


def _report(run_dir: Path, cfg: Config, st: RunState, result: RunResult) -> None:
    from mono_slam.eval.run_report import write_run_report

    write_run_report(run_dir, st.seq.name if st.seq else "?", result.steps, st.metrics, st.scale, st.reference,
                     cfg.evaluation, cfg.scale.convergence_tolerance)  # fmt: skip
