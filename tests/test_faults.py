"""Fault injection on `mono-slam run`: each fault gets one clear line, the documented
behaviour, and no half-written file.

The base sequence is a copy of the 4 s generated one (``short_synth``); the real V1_01
excerpt covers the reader's quirks in tests/test_euroc_bad_input.py. Documented behaviour:
- a missing sensor: the run goes as far as the data allows, the report says what it skipped;
- a bad row in a CSV: the load step fails with ``file:row: what``, exit 1, nothing else runs;
- bad images: skipped and counted, the run goes on;
- an interrupted run: the steps that finished stay, steps.json says which did not.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mono_slam.app.cli import app

runner = CliRunner()
FAST = ["--no-smoother", "--every", "2"]


@pytest.fixture()
def seq(short_synth: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "seq"
    shutil.copytree(short_synth, dst)
    return dst


def run(seq: Path, out: Path, *extra: str) -> tuple[int, str, Path]:
    r = runner.invoke(app, ["run", str(seq), "--out", str(out), *FAST, *extra])
    return r.exit_code, r.stderr, out / "latest"


def steps(run_dir: Path) -> dict[str, str]:
    return {s["name"]: s["status"] for s in json.loads((run_dir / "steps.json").read_text())}


def assert_no_partial_files(root: Path) -> None:
    """Atomic writes leave no temporaries, and every JSON file that exists parses by the
    standard (no NaN or Infinity token)."""

    def refuse(token: str) -> None:
        raise AssertionError(f"{token} in a JSON file")

    for p in root.rglob("*"):
        assert not (p.name.startswith(".") and p.is_file()), f"temporary left behind: {p}"
        if p.suffix == ".json":
            json.loads(p.read_text(), parse_constant=refuse)


def error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("error:")]


@pytest.mark.slow
def test_missing_imu_runs_the_front_end_and_says_the_scale_was_skipped(seq: Path, tmp_path: Path) -> None:
    shutil.rmtree(seq / "mav0" / "imu0")
    code, err, latest = run(seq, tmp_path / "runs")
    assert code == 1 and len(error_lines(err)) == 1 and "no IMU" in err
    s = steps(latest)
    # the front end's evaluation needs no IMU: only what depends on the scale is lost
    assert s["load"] == "ok" and s["frontend"] == "ok" and s["scale"] == "failed" and s["evaluate"] == "ok"
    assert (latest / "frontend" / "trajectory.tum").is_file()
    assert "no IMU" in (latest / "report.md").read_text()
    assert json.loads((latest / "metrics.json").read_text())["frontend_ate_sim3"] > 0
    assert_no_partial_files(tmp_path / "runs")


@pytest.mark.slow
def test_missing_cam0_with_poses_from_elsewhere(seq: Path, tmp_path: Path) -> None:
    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.datasets.trajio import write_tum

    gt = open_sequence(seq).groundtruth
    assert gt is not None
    poses = tmp_path / "poses.tum"
    write_tum(poses, gt.trajectory)
    shutil.rmtree(seq / "mav0" / "cam0")
    code, err, latest = run(seq, tmp_path / "a")
    assert code == 1 and "no camera" in err and steps(latest)["frontend"] == "failed"
    code, err, latest = run(seq, tmp_path / "b", "--poses", str(poses))
    assert steps(latest)["frontend"] == "ok" and steps(latest)["scale"] in ("ok", "failed")
    assert_no_partial_files(tmp_path)


@pytest.mark.slow
def test_missing_ground_truth_is_not_an_error(seq: Path, tmp_path: Path) -> None:
    shutil.rmtree(seq / "mav0" / "state_groundtruth_estimate0")
    _code, _err, latest = run(seq, tmp_path / "runs")
    s = steps(latest)
    assert s["frontend"] == "ok" and s["report"] == "ok"
    if s["scale"] == "ok":  # 1 s of motion: the scale step may refuse it; if it ran, the report says why no metrics
        assert s["evaluate"] == "ok" and "no ground truth" in (latest / "report.md").read_text()
    assert_no_partial_files(tmp_path / "runs")


def _edit_imu(seq: Path, fn) -> Path:  # type: ignore[no-untyped-def]
    f = seq / "mav0" / "imu0" / "data.csv"
    lines = f.read_text().splitlines(keepends=True)
    f.write_text("".join(fn(lines)))
    return f


@pytest.mark.parametrize(
    ("fault", "needle"),
    [
        (lambda ls: [*ls[:40], ls[40][:25] + "\n", *ls[41:]], ":41: expected 7 columns"),
        (lambda ls: [*ls[:40], ls[40].replace(",", ",abc", 1), *ls[41:]], ":41:"),
        (lambda ls: [*ls[:40], ls[40].rsplit(",", 1)[0] + ",nan\n", *ls[41:]], ":41:"),
        (lambda ls: [*ls[:40], ls[40].rsplit(",", 1)[0] + ",inf\n", *ls[41:]], ":41:"),
        (lambda ls: [*ls[:40], ls[39], *ls[41:]], ":41:"),  # duplicate timestamp
        (lambda ls: [*ls[:39], ls[40], ls[39], *ls[41:]], ":41:"),  # backwards
        (lambda ls: [*ls[:-1], ls[-1][: len(ls[-1]) // 2]], "truncated"),
    ],
    ids=["short-row", "garbled", "nan", "inf", "duplicate", "backwards", "truncated-last-row"],
)
def test_bad_imu_rows_stop_the_run_with_one_line(seq: Path, tmp_path: Path, fault, needle: str) -> None:  # type: ignore[no-untyped-def]
    f = _edit_imu(seq, fault)
    code, err, latest = run(seq, tmp_path / "runs")
    assert code == 1
    lines = error_lines(err)
    assert len(lines) == 1 and str(f) in lines[0].replace("\n", ""), err
    if needle != "truncated":
        assert needle in lines[0]
    assert steps(latest)["load"] == "failed" and steps(latest)["frontend"] == "skipped"
    assert "Traceback" not in err
    assert_no_partial_files(tmp_path / "runs")


@pytest.mark.slow
def test_crlf_everywhere_gives_the_same_run(seq: Path, tmp_path: Path) -> None:
    code0, _, a = run(seq, tmp_path / "a")
    for f in seq.rglob("*"):
        if f.suffix in (".csv", ".yaml"):
            f.write_bytes(f.read_bytes().replace(b"\n", b"\r\n"))
    code1, _, b = run(seq, tmp_path / "b")
    assert code0 == code1
    assert (a / "frontend" / "trajectory.tum").read_text() == (b / "frontend" / "trajectory.tum").read_text()


@pytest.mark.slow
def test_corrupt_and_wrong_size_images_are_skipped_and_counted(seq: Path, tmp_path: Path) -> None:
    import cv2
    import numpy as np

    images = sorted((seq / "mav0" / "cam0" / "data").iterdir())
    images[10].write_bytes(images[10].read_bytes()[:100])  # truncated PNG
    cv2.imwrite(str(images[20]), np.zeros((240, 376), np.uint8))  # wrong size
    _code, err, latest = run(seq, tmp_path / "runs")
    assert steps(latest)["frontend"] == "ok"
    rows = (latest / "frontend" / "frames.csv").read_text().splitlines()[1:]
    assert len(rows) == 41 - 2  # every 2nd of 81 frames; frames 10 and 20 are among them
    assert "does not decode" in err and "752x480" in err


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda t: "%YAML:1.0\n---\n" + t, None),
        (lambda t: "\n".join(ln for ln in t.splitlines() if not ln.startswith("intrinsics")), "intrinsics"),
        (lambda t: t.replace("resolution: [752, 480]", "resolution: [752, -1]"), "resolution"),
    ],
    ids=["opencv-header", "missing-key", "bad-value"],
)
def test_sensor_yaml_quirks(seq: Path, tmp_path: Path, edit, needle: str | None) -> None:  # type: ignore[no-untyped-def]
    f = seq / "mav0" / "cam0" / "sensor.yaml"
    f.write_text(edit(f.read_text()))
    code, err, latest = run(seq, tmp_path / "runs", "--end", "0.5")
    if needle is None:
        assert steps(latest)["load"] == "ok"
    else:
        lines = error_lines(err)
        assert code == 1 and len(lines) == 1 and str(f) in lines[0] and needle in lines[0], err


def test_empty_folder_and_a_file_for_a_folder(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "afile").write_text("x")
    for target in (tmp_path / "empty", tmp_path / "afile", tmp_path / "absent"):
        code, err, _ = run(target, tmp_path / f"runs-{target.name}")
        lines = error_lines(err)
        assert code == 1 and len(lines) == 1 and str(target) in lines[0], err


def test_unwritable_output_folder(seq: Path, tmp_path: Path) -> None:
    if os.geteuid() == 0:
        target = tmp_path / "afile" / "runs"  # root writes anywhere: a file in the way instead
        (tmp_path / "afile").write_text("x")
    else:
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        target = locked / "runs"
    code, err, _ = run(seq, target)
    assert code == 1 and len(error_lines(err)) == 1, err


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL], ids=["ctrl-c", "term", "kill"])
def test_a_run_killed_midway_leaves_only_whole_files(seq: Path, tmp_path: Path, sig: int) -> None:
    out = tmp_path / "runs"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    p = subprocess.Popen([sys.executable, "-m", "mono_slam", "run", str(seq), "--out", str(out), "--no-smoother"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)  # fmt: skip
    deadline = time.time() + 120
    while time.time() < deadline and not list(out.glob("*/steps.json")):
        time.sleep(0.05)
    time.sleep(0.3)  # inside the front end
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert_no_partial_files(out)
    s = steps(out / "latest")
    assert s["load"] == "ok"
    if sig in (signal.SIGINT, signal.SIGTERM):  # SIGTERM is Ctrl-C: the frames tracked so far are kept
        assert p.returncode == 130 and b"interrupted" in err, err.decode()[-2500:]
        assert "report" not in s or s["report"] != "ok"
        assert s["frontend"] == "interrupted" and (out / "latest" / "frontend" / "frames.csv").is_file()
        assert all(s[k] == "not run" for k in ("scale", "evaluate", "report")), s


@pytest.mark.slow
def test_gapped_imu_is_reported_and_the_run_goes_on(seq: Path, tmp_path: Path) -> None:
    f = _edit_imu(seq, lambda ls: ls[:300] + ls[340:])  # 40 samples (0.2 s) missing
    _, _, latest = run(seq, tmp_path / "runs")
    assert steps(latest)["load"] == "ok" and steps(latest)["frontend"] == "ok"
    info = json.loads((latest / "dataset_info.json").read_text())
    assert info["imu0"]["gaps"] >= 1, info["imu0"]
    assert f.is_file()


@pytest.mark.slow
@pytest.mark.parametrize("delay_s", [0.3, 0.8, 1.5, 3.0])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "term"])
def test_an_interrupt_at_any_moment_is_one_line_and_exit_130(seq: Path, tmp_path: Path, sig: int,
                                                              delay_s: float) -> None:  # fmt: skip
    """From the interpreter's start on, through the imports, into the scale step: exit 130 with
    one 'interrupted' line and no traceback (or 0 if the run had finished), only whole files,
    and steps.json with 'interrupted' then 'not run'. benchmarks/interrupt_sweep.py sweeps
    more moments, both commands, five tries each."""
    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.datasets.trajectory import Trajectory
    from mono_slam.datasets.trajio import write_tum

    gt = open_sequence(seq).groundtruth_cam0()
    assert gt is not None
    poses = tmp_path / "poses.tum"
    write_tum(poses, Trajectory(gt.timestamps_ns, gt.positions / 2, gt.quaternions, "slam"))
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "mono_slam", "run", str(seq), "--out", str(out), "--poses", str(poses)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "MPLBACKEND": "Agg"})
    time.sleep(delay_s)
    p.send_signal(sig)
    _, err_b = p.communicate(timeout=120)
    err = err_b.decode(errors="replace")
    assert "Traceback" not in err, err[-2500:]
    assert p.returncode in (0, 130), err[-2500:]
    assert_no_partial_files(tmp_path)
    if p.returncode == 130:
        lines = error_lines(err)
        assert len(lines) == 1 and "interrupted" in lines[0], err[-2500:]
        if (out / "latest" / "steps.json").is_file():
            status = list(steps(out / "latest").values())
            assert "pending" not in status, status
            if "interrupted" in status:
                assert set(status[status.index("interrupted") + 1 :]) <= {"not run"}, status


def test_a_signal_after_the_work_is_over_cannot_kill_the_exit() -> None:
    """The interpreter puts SIG_DFL back at its very end for signals with a Python handler, so
    Ctrl-C in those last moments turned a finished run's exit 0 into -2 (test above, on a
    loaded machine). Once the command has ended, both signals are ignored: the finalisation
    leaves an ignored signal ignored."""
    probe = ("import atexit, signal\n"
             "atexit.register(lambda: print('ignored' if signal.getsignal(signal.SIGINT) is signal.SIG_IGN and "
             "signal.getsignal(signal.SIGTERM) is signal.SIG_IGN else 'handled'))\n"
             "from mono_slam.cli_entry import main\n"
             "main()\n")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", probe, "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "ignored", done.stdout[-500:]
