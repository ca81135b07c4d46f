"""One error root (issue 21): the project's errors derive from ``MonoSlamError`` and the
handlers catch that root only, so that a bug of ours shows as a bug: one ``internal
error`` line (a traceback under ``-v``) and a non-zero exit, never a one-line ``error:``
dressed as bad input, and never a silent ``ate_se3: None`` in a results row.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

import mono_slam
import mono_slam.datasets as datasets
import mono_slam.eval as eval_pkg
import mono_slam.scale as scale
from mono_slam.app.cli import app
from mono_slam.datasets.errors import InputError, MonoSlamError
from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.eval.paper.slambox import constant_scale
from mono_slam.eval.scale_results import EvaluationConfig, ScaleReference, estimator_rows
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.estimate import estimate_scale

runner = CliRunner()
BROADCAST = "operands could not be broadcast together with shapes (3,) (4,)"  # numpy's words for a bug


def _project_errors() -> list[type[BaseException]]:
    found: dict[str, type[BaseException]] = {}
    for pkg in (datasets, scale, eval_pkg, mono_slam):
        for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            if info.name.endswith("__main__"):  # running it is the command line itself
                continue
            module = importlib.import_module(info.name)
            for _, obj in inspect.getmembers(module, inspect.isclass):
                if issubclass(obj, BaseException) and obj.__module__.split(".")[0] == "mono_slam":  # fmt: skip
                    found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return list(found.values())


def test_every_error_of_the_project_has_the_one_root_and_none_is_a_value_error() -> None:
    errors = _project_errors()
    names = {e.__name__ for e in errors}
    assert {
        "DatasetError",
        "TrajectoryError",
        "AlignmentError",
        "ImuError",
        "InconsistentInputsError",
        "UnobservableScaleError",
        "EstimatorFailedError",
        "DegenerateAlignmentError",
        "InputError",
    } <= names
    strays = [e.__name__ for e in errors if not issubclass(e, MonoSlamError)]
    assert not strays, f"errors outside the root: {strays}"
    values = [e.__name__ for e in errors if issubclass(e, ValueError)]
    assert not values, f"a handler of ValueError would catch these and numpy's bugs alike: {values}"


@pytest.fixture()
def two_trajectories(tmp_path: Path) -> tuple[Path, Path]:
    rows = "\n".join(f"{k * 0.1:.1f} {k * 0.1:.3f} {0.02 * k * k:.4f} 0 0 0 0 1" for k in range(40))
    est, gt = tmp_path / "est.tum", tmp_path / "gt.tum"
    est.write_text(rows + "\n")
    gt.write_text(rows + "\n")
    return est, gt


def test_a_bug_in_a_command_is_an_internal_error_line_not_an_input_error(
    two_trajectories: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    est, gt = two_trajectories
    ok = runner.invoke(app, ["evaluate", "--est", str(est), "--gt", str(gt)])
    assert ok.exit_code == 0, ok.output

    def broken(*args: object, **kwargs: object) -> None:
        raise ValueError(BROADCAST)

    monkeypatch.setattr("mono_slam.eval.io.evaluate", broken)
    r = runner.invoke(app, ["evaluate", "--est", str(est), "--gt", str(gt)])
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1 and "Traceback" not in r.stderr, r.stderr
    assert len(lines) == 1 and lines[0].startswith("error: internal error: ValueError: operands"), lines
    assert "-v" in lines[0]
    # under -v the bug is not summarised: it leaves the command as itself, with its traceback
    v = runner.invoke(app, ["-v", "evaluate", "--est", str(est), "--gt", str(gt)])
    assert v.exit_code == 1 and isinstance(v.exception, ValueError) and BROADCAST in str(v.exception)


def test_a_known_failure_is_still_one_plain_error_line(two_trajectories: tuple[Path, Path], tmp_path: Path) -> None:
    est, _ = two_trajectories
    far = tmp_path / "far.tum"
    far.write_text("".join(f"{100 + k:.1f} {k:.1f} 0 0 0 0 0 1\n" for k in range(10)))
    r = runner.invoke(app, ["evaluate", "--est", str(est), "--gt", str(far)])
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1 and len(lines) == 1 and "internal error" not in lines[0], r.stderr
    assert str(est) in lines[0]


@pytest.fixture(scope="module")
def run_and_reference():  # type: ignore[no-untyped-def]
    sim = simulate_run(12.0, seed=4, scale=constant_scale(0.5))
    run = estimate_scale(sim.poses, sim.imu, sim.bTc, ["ekf"], ScaleConfig())
    return run, ScaleReference(0.5, sim.groundtruth)


def test_a_results_row_leaves_out_an_ate_only_for_a_known_reason(  # type: ignore[no-untyped-def]
    run_and_reference, monkeypatch: pytest.MonkeyPatch
) -> None:
    run, reference = run_and_reference

    def too_few(*args: object, **kwargs: object) -> None:
        raise InputError("no pose pairs 1 m apart")

    monkeypatch.setattr("mono_slam.eval.scale_results.evaluate", too_few)
    row = estimator_rows(run, reference, EvaluationConfig())[0]
    assert row["ate_se3"] is None and row["scale"] > 0  # the rest of the row stands

    def broken(*args: object, **kwargs: object) -> None:
        raise ValueError(BROADCAST)

    monkeypatch.setattr("mono_slam.eval.scale_results.evaluate", broken)
    with pytest.raises(ValueError, match="broadcast"):  # not a silent None
        estimator_rows(run, reference, EvaluationConfig())


def test_a_bug_in_a_step_of_run_is_said_to_be_one(short_synth: Path, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    def broken(*args: object, **kwargs: object) -> None:
        raise ValueError(BROADCAST)

    monkeypatch.setattr("mono_slam.app.pipeline._evaluate", broken)
    out = tmp_path / "runs"
    r = runner.invoke(app, ["run", str(short_synth), "--out", str(out), "--no-smoother"])
    assert r.exit_code == 1, r.output
    assert "evaluate failed: internal error: ValueError: operands" in r.stderr, r.stderr
    steps = next(out.rglob("steps.json")).read_text()
    assert "internal error: ValueError" in steps and '"report"' in steps
