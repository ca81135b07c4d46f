"""`mono-slam batch`: local pool and a local Ray instance, idempotent tasks, retries, gathering."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mono_slam.app.batch import run_batch
from mono_slam.app.cli import app

pytestmark = pytest.mark.realdata


@pytest.fixture()
def sequences(euroc_root: Path, tmp_path: Path) -> Path:
    """MH_01 and MH_05 (real imu0 + ground truth) and one whose imu0 has a garbled row."""
    root = tmp_path / "euroc"
    root.mkdir()
    for name in ("MH_01_easy", "MH_05_difficult"):
        (root / name).symlink_to(euroc_root / name)
    bad = root / "MH_bad"
    shutil.copytree(euroc_root / "MH_01_easy", bad)
    for p in bad.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    f = bad / "mav0" / "imu0" / "data.csv"
    lines = f.read_text().splitlines(keepends=True)
    lines[100] = "garbage\n"
    f.write_text("".join(lines))
    return root


def check_outcome(out: Path, result, seeds: int) -> None:  # type: ignore[no-untyped-def]
    done = [o for o in result.outcomes if o.status in ("done", "cached")]
    assert len(done) == 2 * seeds and len(result.failed) == seeds
    for o in result.failed:
        assert "MH_bad" in o.task.id and "data.csv:101" in o.error and o.attempts == 2  # 1 retry
        assert (out / "tasks" / o.task.id / "error.txt").is_file()
        assert not (out / "tasks" / o.task.id / "result.json").exists()
    rows = {(r["sequence"], r["filter"]): r for r in result.table}
    filters = ("ekf", "svsf", "svsf-ekf", "asvsf", "fixed-lag")
    assert set(rows) == {(s, f) for s in ("MH_01_easy", "MH_05_difficult") for f in filters}
    for r in rows.values():
        assert r["runs"] == seeds and r["scale_rmse_mean"] < 0.1  # the real-IMU study: within 10 %
        # the same definition in both modes: the final scale over the reference (here the box's true 2.0)
        assert r["scale_ratio_mean"] == pytest.approx(1.0, abs=0.1) and r["scale_mean"] == pytest.approx(2.0, rel=0.1)
    summary = (out / "summary.md").read_text()
    assert "MH_bad" in summary and f"{2 * seeds} of {3 * seeds} tasks finished" in summary
    assert (out / "summary.csv").is_file() and (out / "summary.tex").is_file()
    assert len(json.loads((out / "batch.json").read_text())["tasks"]) == 3 * seeds


def test_local_batch_is_idempotent_and_survives_a_failing_task(sequences: Path, tmp_path: Path) -> None:
    out = tmp_path / "batch"
    first = run_batch([sequences], out, mode="imu", seeds=2, workers=2)
    check_outcome(out, first, 2)
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("tasks/*/result.json")}
    again = run_batch([sequences], out, mode="imu", seeds=2, workers=2)
    assert sorted(o.status for o in again.outcomes) == ["cached"] * 4 + ["failed"] * 2
    assert {p: p.stat().st_mtime_ns for p in out.glob("tasks/*/result.json")} == stamps  # not recomputed
    assert again.table == first.table


def test_a_changed_config_is_a_new_task(sequences: Path, tmp_path: Path) -> None:
    from mono_slam.app.config import Config

    out = tmp_path / "batch"
    a = run_batch([sequences / "MH_01_easy"], out, mode="imu", workers=1)
    cfg = Config()
    cfg.filters = ["ekf"]
    b = run_batch([sequences / "MH_01_easy"], out, mode="imu", cfg=cfg, workers=1)
    assert a.outcomes[0].task.id != b.outcomes[0].task.id and b.outcomes[0].status == "done"
    assert [r["filter"] for r in b.table] == ["ekf"]


def test_batch_on_a_local_ray_instance(sequences: Path, tmp_path: Path) -> None:
    try:
        import ray  # noqa: F401
    except ImportError:
        msg = "Ray is not installed (pip install 'mono-slam[cluster]')"
        if os.environ.get("MONO_SLAM_REQUIRE_DATA") == "1":
            pytest.fail(msg + "; CI installs it")
        pytest.skip(msg)
    out = tmp_path / "batch"
    result = run_batch([sequences], out, mode="imu", seeds=1, executor="ray", ray_address="local", workers=2)
    check_outcome(out, result, 1)


def test_batch_cli(sequences: Path, tmp_path: Path) -> None:
    out = tmp_path / "b"
    r = CliRunner().invoke(app, ["batch", str(sequences / "MH_01_easy"), str(sequences / "MH_bad"), "--out", str(out),
                                 "--mode", "imu", "--workers", "1", "--retries", "0"])  # fmt: skip
    assert r.exit_code == 1  # one task failed
    assert "failed:" in r.stderr and "data.csv:101" in r.stderr and "after 1 attempts" in r.stderr
    assert "MH_01_easy" in r.stdout
    r = CliRunner().invoke(app, ["batch", str(tmp_path / "nothing"), "--out", str(out), "--mode", "imu"])
    assert r.exit_code == 1 and "not a folder" in r.stderr


@pytest.mark.slow
def test_pipeline_mode_runs_the_whole_recipe_per_seed(flight8: Path, tmp_path: Path) -> None:
    out = tmp_path / "batch"
    result = run_batch([flight8], out, mode="pipeline", seeds=2, workers=2)
    assert [o.status for o in result.outcomes] == ["done", "done"], [o.error for o in result.outcomes]
    runs = {o.result["run_dir"] for o in result.outcomes}
    assert len(runs) == 2 and all((Path(r) / "report.md").is_file() for r in runs)
    rows = {r["filter"]: r for r in result.table}
    assert set(rows) >= {"ekf", "svsf", "svsf-ekf", "asvsf"} and all(r["runs"] == 2 for r in rows.values())
    assert rows["ekf"]["ate_se3_mean"] is not None
