"""The command line: help texts, JSON output, one-line errors, synth and run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mono_slam.app.cli import app

runner = CliRunner()


def test_help_lists_commands_and_every_command_has_an_example() -> None:
    top = runner.invoke(app, ["--help"])
    assert top.exit_code == 0
    for name in ("run", "dataset", "scale", "paper", "evaluate"):
        assert name in top.stdout
    commands = (["dataset", "info"], ["dataset", "synth"], ["run"], ["slam"], ["scale"], ["evaluate"], ["colmap"],
                ["paper", "tables"], ["paper", "simulate"], ["paper", "real"])  # fmt: skip
    for cmd in commands:
        result = runner.invoke(app, [*cmd, "--help"])
        assert result.exit_code == 0 and "Example" in result.stdout, cmd


def test_synth_then_info_json(tmp_path: Path) -> None:
    out = tmp_path / "seq"
    result = runner.invoke(app, ["dataset", "synth", str(out), "--duration", "0.5", "--seed", "4", "--workers", "1"])
    assert result.exit_code == 0, result.output
    assert "11 frames" in result.stdout
    info = json.loads(runner.invoke(app, ["dataset", "info", str(out), "--json"]).stdout)
    assert info["cam0"]["frames"] == 11 and info["cam0"]["frames_on_disk"] == 11
    assert info["imu0"]["samples"] == 101
    assert info["groundtruth"]["samples"] == 101 and info["groundtruth"]["columns"] == 17
    again = runner.invoke(app, ["dataset", "synth", str(out), "--duration", "0.5"])
    assert again.exit_code == 1 and "already exists" in again.stderr


def test_bad_options_are_one_line_errors(tmp_path: Path) -> None:
    r = runner.invoke(app, ["dataset", "synth", str(tmp_path / "x"), "--imu", "real"])
    assert r.exit_code == 1 and "--imu real needs --trajectory" in r.stderr
    r = runner.invoke(app, ["dataset", "synth", str(tmp_path / "y"), "--imu", "fake"])
    assert r.exit_code == 2
    r = runner.invoke(app, ["dataset", "synth", str(tmp_path / "z"), "--trajectory", str(tmp_path / "none.csv")])
    assert r.exit_code == 1 and "trajectory to replay not found" in r.stderr


def test_unwritable_output_folder(tmp_path: Path) -> None:
    import os

    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    targets = [a_file / "seq"]  # a file where a folder should be: refused even for root
    if os.geteuid() != 0:  # permissions do not stop root
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        targets.append(locked / "seq")
    for target in targets:
        r = runner.invoke(app, ["dataset", "synth", str(target), "--duration", "0.2", "--workers", "1"])
        assert r.exit_code == 1
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and ("is a file" in lines[0] or "not writable" in lines[0]), lines


def test_run_writes_a_report_and_a_latest_link(short_synth: Path, tmp_path: Path) -> None:
    r = runner.invoke(app, ["run", str(short_synth), "--out", str(tmp_path / "runs"), "--no-smoother"])
    latest = tmp_path / "runs" / "latest"
    assert latest.is_symlink() and (latest / "report.md").is_file(), r.output
    steps = {s["name"]: s["status"] for s in json.loads((latest / "steps.json").read_text())}
    assert steps["load"] == "ok" and steps["frontend"] == "ok" and steps["smoother"] == "skipped"
    assert json.loads((latest / "dataset_info.json").read_text())["cam0"]["frames"] == 81
    assert (latest / "frontend" / "trajectory.tum").is_file()
    # 4 s with 1 s of motion: whatever the scale step made of it, the report says so
    assert "## Steps" in (latest / "report.md").read_text()
    assert r.exit_code in (0, 1)


def test_the_report_says_why_an_estimator_is_not_trusted(tmp_path: Path) -> None:
    """Each "no" of the report's scale table has its reason under it; a trusted row has none."""
    from mono_slam.eval.run_report import write_run_report
    from mono_slam.eval.scale_results import EvaluationConfig

    why = "its scale disagrees with the fixed-lag smoother (online)'s beyond both sigmas (at the end; up to 9 sigma)"
    rows = [{"filter": "ekf", "label": "EKF", "scale": 0.12, "trusted": False, "trust_note": why},
            {"filter": "svsf", "label": "SVSF", "scale": 0.09, "trusted": True, "trust_note": "ok"}]  # fmt: skip
    write_run_report(tmp_path, "x", [], {"filters": rows}, None, None, EvaluationConfig(), 0.01)
    report = (tmp_path / "report.md").read_text()
    assert f"Not to be trusted:\n\n- EKF: {why}" in report
    assert "- SVSF:" not in report


@pytest.mark.realdata
def test_replay_synth_from_the_cli(euroc_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "mh05"
    r = runner.invoke(app, ["dataset", "synth", str(out), "--trajectory", str(euroc_root / "MH_05_difficult"),
                            "--imu", "real", "--start", "20", "--duration", "1", "--workers", "2"])  # fmt: skip
    assert r.exit_code == 0, r.output
    info = json.loads(runner.invoke(app, ["dataset", "info", str(out), "--json"]).stdout)
    assert info["cam0"]["frames"] == info["cam0"]["frames_on_disk"] == 20
    assert info["groundtruth"]["columns"] == 17


def test_the_console_notes_each_untrusted_estimator_but_the_product(monkeypatch: pytest.MonkeyPatch) -> None:
    """`scale` and `run` print one note per untrusted estimator of their table; the product's
    own verdict is their warning line, so it gets no note."""
    import io

    from rich.console import Console

    from mono_slam.app import cli

    buf = io.StringIO()
    monkeypatch.setattr(cli, "err_console", Console(file=buf, width=300))
    rows = [{"filter": "ekf", "trusted": False, "trust_note": "its scale disagrees (pretend)"},
            {"filter": "fixed-lag", "trusted": False, "trust_note": "the product's own"},
            {"filter": "svsf", "trusted": True, "trust_note": "consistent"}, {"filter": "smoother"}]  # fmt: skip
    cli._why_not_trusted(rows, "fixed-lag")
    lines = buf.getvalue().splitlines()
    assert lines == ["note: ekf is not to be trusted: its scale disagrees (pretend)"], lines
