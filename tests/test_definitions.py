"""One definition of every figure, defaults that agree, and the bugs the layout review found.

Each test here failed (or could not be written) before the layout change.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mono_slam.app.cli import app
from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.eval.paper.slambox import constant_scale
from mono_slam.eval.scale_results import EvaluationConfig, ScaleReference, estimator_rows
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.estimate import estimate_scale

runner = CliRunner()


@pytest.fixture(scope="module")
def sim20():  # type: ignore[no-untyped-def]
    return simulate_run(20.0, seed=4, scale=constant_scale(0.5))


def test_every_time_counts_from_the_first_pose(sim20) -> None:  # type: ignore[no-untyped-def]
    run = estimate_scale(sim20.poses, sim20.imu, sim20.bTc, ["ekf"], ScaleConfig())
    h = run.histories["ekf"]
    assert h.origin_ns == sim20.poses.timestamps_ns[0]
    # the filter starts at motion onset (the flight rests for 3 s), yet t = 0 is the first pose
    assert 2.0 < h.times_s[0] < 3.0
    conv = h.converged_s()
    assert conv is not None and conv >= h.times_s[0]
    rows = estimator_rows(run, ScaleReference(0.5), EvaluationConfig(scale_error_after_s=h.times_s[0] + 5.0))
    late = h.times_s >= h.times_s[0] + 5.0
    assert rows[0]["scale_rmse"] == pytest.approx(np.sqrt(np.mean((h.scale[late] / 0.5 - 1) ** 2)), rel=1e-12)


def test_the_convergence_tolerance_is_the_configured_one(sim20) -> None:  # type: ignore[no-untyped-def]
    plain = ScaleConfig()
    plain.checks.enabled = False  # else both are the time the motion first shows the scale (observable_from_s)
    loose = ScaleConfig()
    loose.checks.enabled = False
    loose.convergence_tolerance = 0.2
    tight = estimator_rows(estimate_scale(sim20.poses, sim20.imu, sim20.bTc, ["ekf"], plain), None)
    wide = estimator_rows(estimate_scale(sim20.poses, sim20.imu, sim20.bTc, ["ekf"], loose), None)
    assert wide[0]["converged_s"] < tight[0]["converged_s"]


def test_the_smoother_has_a_final_error_and_no_rmse() -> None:
    from mono_slam.eval.scale_results import smoother_row
    from mono_slam.scale.smoother import SmootherResult

    row = smoother_row(SmootherResult(1.02, 0.01, 10, 5, 1.0, 0.1, 1.0), ScaleReference(1.0))
    assert row["final_scale_error"] == pytest.approx(0.02) and "scale_rmse" not in row


def test_steps_per_second_exclude_the_compiler(sim20, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    """The warm-up (compile or cache load) happens before the loop's clock starts: on a
    clock that only a pretend 1000 s compile moves, the loop's runtime is 0 (no wall time:
    a timed assertion fails on a loaded machine; benchmarks/bench_scale.py times the loop)."""
    from mono_slam.scale import fast, fusion

    clock = [0.0]
    monkeypatch.setattr(fusion.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(fast, "_warm", False)
    real = fast.warm_up

    def slow_warm_up() -> None:
        clock[0] += 1000.0  # a compile that the filter's timing must not see
        real()

    monkeypatch.setattr(fast, "warm_up", slow_warm_up)
    h = estimate_scale(sim20.poses, sim20.imu, sim20.bTc, ["ekf"], ScaleConfig()).histories["ekf"]
    assert clock[0] == 1000.0 and h.runtime_s == 0.0 and h.steps_per_second is None


def test_run_scenario_leaves_its_callers_config_alone() -> None:
    from mono_slam.eval.paper.experiments import run_scenario

    cfg = ScaleConfig()
    before = copy.deepcopy(cfg)
    run_scenario(1, duration_s=8.0, cfg=cfg)
    assert cfg == before  # it sets lambda_0 = 0.5 on its own copy


def test_simulate_report_gives_the_accuracy_study_all_its_trials(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--trials N meant N robustness trials but N // 2 accuracy trials."""
    from mono_slam.eval.paper import report
    from mono_slam.eval.paper.experiments import AccuracyResult, RobustnessResult

    asked: dict[str, int] = {}
    names = report.ESTIMATORS

    def fake_robustness(trials: int, seed: int, workers: int) -> RobustnessResult:
        asked["robustness"] = trials
        grid = np.array([0.0, 0.5, 1.0])
        return RobustnessResult(grid, {n: np.zeros(3) for n in names}, dict.fromkeys(names), 0.1, trials)

    def fake_accuracy(trials: int, seed: int, workers: int) -> AccuracyResult:
        asked["accuracy"] = trials
        fs = np.array([0.0, 1.0])
        return AccuracyResult(fs, {n: np.zeros(2) for n in names}, dict.fromkeys(names, 0.0), trials,
                              dict.fromkeys(names, 0.0))  # fmt: skip

    monkeypatch.setattr(report, "robustness", fake_robustness)
    monkeypatch.setattr(report, "accuracy", fake_accuracy)
    report.simulate_report(tmp_path, trials=6, duration_s=8.0, workers=1, log=lambda m: None)
    assert asked == {"robustness": 6, "accuracy": 6}
    assert "6 trials" in (tmp_path / "tables" / "table1.md").read_text()


@pytest.mark.slow
def test_scale_and_run_agree_on_the_same_poses(flight8: Path, tmp_path: Path) -> None:
    """On poses with a tracking glitch (a 10-pose jump, which the application's vision gate
    leaves out), `scale` and `run --poses` give the same scale to the last digit."""
    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.datasets.trajectory import Trajectory
    from mono_slam.datasets.trajio import write_tum

    seq = open_sequence(flight8)
    gt, cam = seq.groundtruth_cam0(), seq.camera
    assert gt is not None and cam is not None
    inside = (cam.timestamps > gt.timestamps_ns[0]) & (cam.timestamps < gt.timestamps_ns[-1])
    wTc = gt.interpolate(cam.timestamps[inside])
    p = wTc.positions / 2.0
    p[100:110] += 0.3  # 5 s in: the front end's pose jumps for half a second
    poses = tmp_path / "glitch.tum"
    write_tum(poses, Trajectory(wTc.timestamps_ns, p, wTc.quaternions, "slam", "cam0"))
    r = runner.invoke(app, ["run", str(flight8), "--out", str(tmp_path / "runs"), "--no-smoother", "--poses",
                            str(poses)])  # fmt: skip
    assert r.exit_code == 0, r.output
    latest = tmp_path / "runs" / "latest"
    s = runner.invoke(app, ["scale", "--poses", str(poses), "--imu", str(flight8), "--out", str(tmp_path / "s"),
                            "--json"])  # fmt: skip
    assert s.exit_code == 0, s.output
    by_scale = json.loads(s.stdout)["filters"]
    by_run = {row["filter"]: row for row in json.loads((latest / "metrics.json").read_text())["filters"]}
    assert set(by_scale) == set(by_run)
    # the filters' gate acted, in both (the fixed-lag smoother has its Huber loss instead)
    assert all(row["gated_vision"] >= 10 for name, row in by_run.items() if name != "fixed-lag")
    for name, v in by_scale.items():
        assert v["scale"] == pytest.approx(by_run[name]["scale"], rel=1e-12), name
        a = np.loadtxt(latest / "scale" / name / "scale.csv", delimiter=",", comments="#")
        b = np.loadtxt(tmp_path / "s" / name / "scale.csv", delimiter=",", comments="#")
        np.testing.assert_array_equal(a, b)


def test_a_library_error_is_not_a_usage_error(tmp_path: Path) -> None:
    """ValueError from the library: exit 1 with its message; a bad option value: exit 2."""
    from mono_slam.datasets.trajectory import Trajectory
    from mono_slam.datasets.trajio import write_tum

    q = np.tile([0.0, 0.0, 0.0, 1.0], (5, 1))
    a = tmp_path / "a.tum"
    b = tmp_path / "b.tum"
    write_tum(a, Trajectory(np.arange(5, dtype=np.int64) * 10**9, np.random.default_rng(0).normal(size=(5, 3)), q))
    write_tum(b, Trajectory(np.arange(5, dtype=np.int64) * 10**9 + 10**12, np.zeros((5, 3)), q))
    r = runner.invoke(app, ["evaluate", "--est", str(a), "--gt", str(b)])
    assert r.exit_code == 1 and r.stderr.startswith("error:") and "bad option" not in r.stderr
    r = runner.invoke(app, ["evaluate", "--est", str(a), "--gt", str(b), "--align", "affine"])
    assert r.exit_code == 2


def test_the_paper_commands_need_the_data_folder_named(tmp_path: Path) -> None:
    r = runner.invoke(app, ["paper", "real", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--data" in r.output


def test_where_the_camera_calibration_of_an_imu_comes_from(short_synth: Path, tmp_path: Path) -> None:
    from mono_slam.datasets.formats.euroc import EUROC_bTc0
    from mono_slam.scale.io import read_imu_source

    seq = tmp_path / "seq"
    shutil.copytree(short_synth, seq)
    own = read_imu_source(seq)
    assert own.bTc_from.endswith("cam0/sensor.yaml")
    lone = tmp_path / "imu0"
    shutil.copytree(seq / "mav0" / "imu0", lone)
    alone = read_imu_source(lone / "data.csv")
    assert "published" in alone.bTc_from and np.array_equal(alone.bTc, EUROC_bTc0)
    shutil.rmtree(seq / "mav0" / "cam0")
    no_cam = read_imu_source(seq)
    assert "published" in no_cam.bTc_from and np.array_equal(no_cam.bTc, EUROC_bTc0)


def test_one_number_format_per_kind_of_figure() -> None:
    """Rates with thousands separators and no decimals, seconds and metres with fixed decimals,
    in every table built from the rows (the run's table mixed 110,294 with 95962.6206)."""
    from mono_slam.eval.scale_results import column_titles, table

    rows = [
        {"steps_per_s": 95962.6206, "realtime_factor": 46, "converged_s": 12.6499, "ate_se3": 0.026512, "scale": 1.7}
    ]
    _, body = table(rows, ("steps_per_s", "realtime_factor", "converged_s", "ate_se3", "scale"), column_titles())
    assert body == [["95,963", "46", "12.65", "0.027", 1.7]]  # a scale stays a number for eval.tables.fmt
