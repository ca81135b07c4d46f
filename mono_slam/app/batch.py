"""``mono-slam batch``: many sequences x seeds, on a local process pool or a Ray cluster.

A *task* is one (mode, sequence, seed) with one configuration:

- ``pipeline``: the whole of ``mono-slam run`` (front end with RANSAC seed ``seed``, the
  filters of ``config.filters``, smoother, evaluation) on a sequence with images;
- ``imu``: the paper's real-IMU study (Table 2): the sequence's real imu0 and ground truth
  with the simulated SLAM box (noise seed ``seed``); needs no images.

The filters run inside a task (they share its up-to-scale trajectory); the gathered table
has one row per sequence x filter, averaged over the seeds.

Tasks are idempotent: a task's result lands in ``OUT/tasks/<id>/result.json`` (written
atomically, last), ``<id>`` names the mode, sequence, seed and a hash of the config, and a
task whose result exists is not run again, so a batch that was interrupted or had failures
is resumed by running the same command. A task that raises is retried ``retries`` times;
if it still fails, its one-line error goes to ``OUT/tasks/<id>/error.txt`` and the summary,
and the other tasks go on. ``OUT/summary.{md,csv,tex}`` and ``OUT/batch.json`` gather
everything at the end.

Executors: ``local`` (a process pool over the cores, spawn start method) or ``ray``
(``pip install mono-slam[cluster]``; an existing cluster's address, ``auto``, or ``local``
to start a private one).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import traceback
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mono_slam.app.config import Config, dump_yaml, from_dict, to_dict
from mono_slam.datasets import cancel
from mono_slam.datasets.atomic import atomic_write_text
from mono_slam.datasets.errors import InputError, MissingPathError
from mono_slam.datasets.jsonio import write_json
from mono_slam.datasets.sequence import locate_sequence

logger = logging.getLogger("mono_slam.app.batch")
Mode = Literal["pipeline", "imu"]


@dataclass(frozen=True)
class Task:
    mode: str
    sequence: str  # folder path
    seed: int
    config_hash: str

    @property
    def id(self) -> str:
        """Mode, the sequence's name and a hash of its resolved path (two sequences with one
        folder name are two tasks), seed, config."""
        where = hashlib.sha256(self.sequence.encode()).hexdigest()[:6]
        return f"{self.mode}-{Path(self.sequence).name}-{where}-seed{self.seed}-{self.config_hash}"


@dataclass
class TaskOutcome:
    task: Task
    status: str  # "done", "cached", "failed"
    attempts: int = 0
    error: str = ""
    result: dict[str, Any] = field(default_factory=dict)


def find_sequences(paths: Iterable[str | Path]) -> list[Path]:
    """Sequence folders, resolved and each once: each path is one (some format recognises
    it; ``X/mav0`` is the sequence ``X``) or holds several."""
    out: list[Path] = []
    for p in map(Path, paths):
        here = locate_sequence(p)
        if here is None and not p.is_dir():
            raise MissingPathError(p, "not a folder, nor a file of a known format (a ROS bag, a video)")
        found = [here] if here is not None else [q for q in map(locate_sequence, sorted(p.iterdir())) if q]
        if not found:
            raise MissingPathError(p, "no sequence here (no known format in it or in its sub-folders)")
        out.extend(q for q in found if q not in out)
    return out


def config_hash(cfg: Config) -> str:
    """The task key's config part: the config and the package version (a result made by
    another release is recomputed; within a development version it is reused)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("mono-slam")
    except PackageNotFoundError:
        v = "unknown"
    return hashlib.sha256(f"{v}\n{dump_yaml(cfg)}".encode()).hexdigest()[:10]


def make_tasks(sequences: list[Path], mode: Mode, seeds: int, cfg: Config) -> list[Task]:
    h = config_hash(cfg)
    return [Task(mode, str(s), k, h) for s in sequences for k in range(seeds)]


# ----------------------------------------------------------------------------- one task
def run_task(task: Task, out: str, config: dict[str, Any]) -> dict[str, Any]:
    """Run one task into ``out/tasks/<id>`` and return its result (also written there)."""
    import cv2

    cv2.setNumThreads(int(os.environ.get("OMP_NUM_THREADS", "0") or 0))  # 0: OpenCV's default
    cfg = from_dict(Config, config, "<batch config>")
    folder = Path(out) / "tasks" / task.id
    folder.mkdir(parents=True, exist_ok=True)
    if task.mode == "pipeline":
        result = _pipeline_task(task, folder, cfg)
    elif task.mode == "imu":
        result = _imu_task(task, cfg)
    else:
        raise InputError(f"unknown batch mode {task.mode!r}")
    result = {"task": asdict(task), "id": task.id, **result}
    write_json(folder / "result.json", result)
    return result


def _pipeline_task(task: Task, folder: Path, cfg: Config) -> dict[str, Any]:
    from mono_slam.app.pipeline import run_pipeline

    cfg.frontend.tracker.seed = task.seed
    res = run_pipeline(Path(task.sequence), folder / "runs", cfg, log=lambda m: None)
    failed = [s for s in res.steps if s.status == "failed"]
    if failed:
        raise RuntimeError(f"{failed[0].name} failed: {failed[0].message}")
    return {"filters": {r["filter"]: _kept(r) for r in res.summary}, "run_dir": str(res.run_dir)}


def _imu_task(task: Task, cfg: Config) -> dict[str, Any]:
    from mono_slam.eval.paper.experiments import real_sequence

    r = real_sequence(task.sequence, seed=task.seed, cfg=cfg.scale, evaluation=cfg.evaluation, filters=cfg.filters)
    return {"filters": {row["filter"]: _kept(row) for row in r.rows}, "length_m": r.length_m,
            "duration_s": r.duration_s}  # fmt: skip


# the figures of eval.scale_results that a task keeps, and what the summary averages
KEPT = ("label", "scale", "sigma", "scale_ratio", "final_scale_error", "scale_rmse", "scale_rmse_local", "ate_se3",
        "ate_posyaw", "ate_se3_live", "converged_s")  # fmt: skip
AVERAGED = ("scale", "scale_ratio", "final_scale_error", "scale_rmse", "scale_rmse_local", "ate_se3", "ate_se3_live")


def _kept(row: dict[str, Any]) -> dict[str, Any]:
    return {k: row.get(k) for k in KEPT}


def attempt(task: Task, out: str, config: dict[str, Any], retries: int) -> TaskOutcome:
    """``run_task`` with retries; never raises (the error is the outcome)."""
    err = ""
    for k in range(1, retries + 2):
        try:
            return TaskOutcome(task, "done", k, result=run_task(task, out, config))
        except Exception as e:  # a task's failure must not take the batch down
            err = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
            logger.debug("task %s attempt %d failed\n%s", task.id, k, traceback.format_exc())
    folder = Path(out) / "tasks" / task.id
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "error.txt", err + "\n")
    return TaskOutcome(task, "failed", retries + 1, err)


# ----------------------------------------------------------------------------- executors
def cached(task: Task, out: Path) -> TaskOutcome | None:
    f = out / "tasks" / task.id / "result.json"
    if not f.is_file():
        return None
    try:
        return TaskOutcome(task, "cached", 0, result=json.loads(f.read_text()))
    except json.JSONDecodeError:
        return None  # cannot happen with atomic writes; recompute rather than trust it


def run_local(todo: list[Task], out: Path, config: dict[str, Any], retries: int, workers: int,
              done: Callable[[TaskOutcome], None]) -> list[TaskOutcome]:  # fmt: skip
    outcomes = []
    if workers <= 1:
        for t in todo:
            cancel.check()
            outcomes.append(attempt(t, str(out), config, retries))
            done(outcomes[-1])
        return outcomes
    saved = {k: os.environ.get(k) for k in THREAD_VARS}
    os.environ.update(thread_env(workers))  # spawned workers inherit it before numpy starts
    try:
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=die_with_parent) as pool:
            pending = {pool.submit(attempt, t, str(out), config, retries) for t in todo}
            while pending:  # waits short enough for an interrupt to be answered within a second
                finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                for fut in finished:
                    outcomes.append(fut.result())
                    done(outcomes[-1])
                if cancel.requested():
                    for fut in pending:
                        fut.cancel()
                    cancel.check()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return outcomes


def die_with_parent() -> None:
    """Linux: a pool worker gets SIGTERM when the batch process dies, instead of running its
    task on as an orphan (a killed batch is resumed by running it again: tasks are idempotent)."""
    import ctypes
    import signal
    import sys

    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError):
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG


THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def thread_env(workers: int) -> dict[str, str]:
    """Thread counts for each of ``workers`` processes so that together they fill the cores
    and no more: BLAS's and OpenCV's own thread pools in every worker would otherwise
    oversubscribe the machine (measured: a front end 6x slower with 2 workers on 2 cores)."""
    n = str(max(1, (os.cpu_count() or 1) // max(1, workers)))
    return dict.fromkeys(THREAD_VARS, n)


def run_ray(todo: list[Task], out: Path, config: dict[str, Any], retries: int, address: str, workers: int,
            done: Callable[[TaskOutcome], None]) -> list[TaskOutcome]:  # fmt: skip
    try:
        import ray
    except ImportError:
        raise InputError("--ray needs Ray: pip install 'mono-slam[cluster]'") from None
    started = not ray.is_initialized()
    if started:
        # each task is a single-threaded process: one CPU per task, BLAS kept to one thread
        env = {"env_vars": thread_env(os.cpu_count() or 1)}
        if address == "local":
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, runtime_env=env)
        else:
            ray.init(address=address, log_to_driver=False, runtime_env=env)
    try:
        # retries happen inside `attempt` (application errors); Ray's own max_retries
        # re-runs a task whose worker process died (a crash, a lost node)
        remote = ray.remote(max_retries=retries)(attempt)
        pending = {remote.remote(t, str(out), config, retries): t for t in todo}
        outcomes = []
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            if not ready:
                if cancel.requested():
                    for ref in pending:
                        ray.cancel(ref, force=True)
                    cancel.check()
                continue
            ref = ready[0]
            task = pending.pop(ref)
            try:
                outcome = ray.get(ref)
            except Exception as e:  # the worker died more often than max_retries allows
                outcome = TaskOutcome(task, "failed", retries + 1, f"{type(e).__name__}: worker lost")
            outcomes.append(outcome)
            done(outcome)
        return outcomes
    finally:
        if started:
            ray.shutdown()


# ----------------------------------------------------------------------------- the batch
@dataclass
class BatchResult:
    out: Path
    outcomes: list[TaskOutcome]
    table: list[dict[str, Any]]

    @property
    def failed(self) -> list[TaskOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]


def run_batch(
    paths: Iterable[str | Path], out: str | Path, mode: Mode = "pipeline", seeds: int = 1, cfg: Config | None = None,
    executor: Literal["local", "ray"] = "local", ray_address: str = "local", workers: int | None = None,
    retries: int = 1, progress: Callable[[int, int, TaskOutcome], None] | None = None,
) -> BatchResult:  # fmt: skip
    cfg = cfg or Config()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = make_tasks(find_sequences(paths), mode, seeds, cfg)
    workers = workers or min(len(tasks), os.cpu_count() or 1)
    config = to_dict(cfg)
    atomic_write_text(out / "config.yaml", dump_yaml(cfg))
    outcomes: list[TaskOutcome] = []

    def done(o: TaskOutcome) -> None:
        outcomes.append(o)
        if progress:
            progress(len(outcomes), len(tasks), o)

    todo = []
    for t in tasks:
        c = cached(t, out)
        if c is not None:
            done(c)
        else:
            todo.append(t)
    if todo:
        if executor == "ray":
            run_ray(todo, out, config, retries, ray_address, workers, done)
        else:
            run_local(todo, out, config, retries, workers, done)
    order = {t.id: k for k, t in enumerate(tasks)}
    outcomes.sort(key=lambda o: order[o.task.id])
    table = gather(outcomes)
    _write_summary(out, outcomes, table, cfg)
    return BatchResult(out, outcomes, table)


def gather(outcomes: list[TaskOutcome]) -> list[dict[str, Any]]:
    """One row per sequence x filter: mean and std over the seeds that finished."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for o in outcomes:
        if o.status == "failed":
            continue
        for name, row in o.result.get("filters", {}).items():
            groups.setdefault((o.task.sequence, name), []).append(row)
    names = [Path(p).name for p in dict.fromkeys(p for p, _ in groups)]
    table = []
    for (path, name), rows in groups.items():
        # the folder's name, or its last two parts where two sequences share a name
        shown = Path(path).name if names.count(Path(path).name) == 1 else str(Path(*Path(path).parts[-2:]))
        entry: dict[str, Any] = {"sequence": shown, "path": path, "filter": name, "label": rows[0].get("label", name),
                                 "runs": len(rows)}  # fmt: skip
        for key in AVERAGED:
            vals = np.array([r[key] for r in rows if r.get(key) is not None], float)
            entry[f"{key}_mean"] = float(vals.mean()) if vals.size else None
            entry[f"{key}_std"] = float(vals.std()) if vals.size > 1 else None
        table.append(entry)
    return table


def summary_titles(cfg: Config) -> dict[str, str]:
    """Column titles of the gathered table: eval.scale_results' titles with (mean) or (std)."""
    from mono_slam.eval.scale_results import column_titles

    titles = column_titles(cfg.evaluation, cfg.scale.convergence_tolerance)
    out = {"sequence": "sequence", "path": "path", "filter": "filter", "label": "estimator", "runs": "runs"}
    for k in AVERAGED:
        out[f"{k}_mean"], out[f"{k}_std"] = f"{titles[k]} (mean)", f"{titles[k]} (std)"
    return out


SUMMARY_COLUMNS = ("sequence", "label", "runs", "scale_ratio_mean", "scale_rmse_mean", "scale_rmse_std",
                   "scale_rmse_local_mean", "final_scale_error_mean", "ate_se3_mean", "path")  # fmt: skip


def _write_summary(out: Path, outcomes: list[TaskOutcome], table: list[dict[str, Any]], cfg: Config) -> None:
    from mono_slam.eval.tables import write_table

    titles = summary_titles(cfg)
    header = [titles[k] for k in SUMMARY_COLUMNS]
    rows = [[r.get(k) for k in SUMMARY_COLUMNS] for r in table]
    failed = [o for o in outcomes if o.status == "failed"]
    caption = (f"{len(outcomes) - len(failed)} of {len(outcomes)} tasks finished. Scale / reference: the reference "
               "is the Sim(3) scale of the poses on the ground truth (pipeline) or the SLAM box's true scale (imu); "
               "times since the first pose")  # fmt: skip
    if failed:
        caption += "; failed: " + "; ".join(f"{o.task.id} ({o.error})" for o in failed)
    write_table(out, "summary", header, rows, caption)
    write_json(out / "batch.json", {
        "tasks": [{"id": o.task.id, "sequence": o.task.sequence, "status": o.status, "attempts": o.attempts,
                   "error": o.error} for o in outcomes],
        "table": table,
    })  # fmt: skip
