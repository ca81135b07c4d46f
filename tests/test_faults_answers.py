"""No confident wrong answers: the sixteen defect classes of the hostile-user review.

Each test reproduces one class (generated inputs only) and requires what a user expects:
one line naming the file (and row) and a non-zero exit, or a result that says what it
could not do; never a traceback, a NaN in a JSON file, or a confident wrong number.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from mono_slam.app.cli import app
from mono_slam.datasets.errors import ParseError
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.datasets.trajio import read_tum, write_tum
from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.eval.paper.slambox import constant_scale
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.estimate import UnobservableScaleError, estimate_scale
from mono_slam.scale.frames import ImuError

runner = CliRunner()


def one_error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def strict_json(path: Path) -> object:
    def refuse(token: str) -> None:
        raise AssertionError(f"{path}: {token} is not JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


@pytest.fixture(scope="module")
def sim():  # type: ignore[no-untyped-def]
    return simulate_run(20.0, seed=5, scale=constant_scale(0.5))


@pytest.fixture()
def seq(short_synth: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "seq"
    shutil.copytree(short_synth, dst)
    return dst


# ----------------------------------------------------------------------------- 1. batch task identity
def test_batch_tasks_are_keyed_by_the_resolved_sequence(short_synth: Path, tmp_path: Path) -> None:
    from mono_slam.app.batch import TaskOutcome, find_sequences, gather, make_tasks
    from mono_slam.app.config import Config

    a, b = tmp_path / "A" / "seq", tmp_path / "B" / "seq"
    for d in (a, b):
        shutil.copytree(short_synth, d)
    found = find_sequences([a / "mav0", b / "mav0", a])  # the README accepts .../mav0; a is given twice
    assert found == [a.resolve(), b.resolve()]
    tasks = make_tasks(found, "imu", 1, Config())
    assert len({t.id for t in tasks}) == 2
    outcomes = [TaskOutcome(t, "done", 1, result={"filters": {"ekf": {"scale": s}}})
                for t, s in zip(tasks, (1.0, 3.0), strict=True)]  # fmt: skip
    rows = gather(outcomes)
    assert len(rows) == 2 and {r["path"] for r in rows} == {str(a.resolve()), str(b.resolve())}
    assert len({r["sequence"] for r in rows}) == 2 and all(r["runs"] == 1 for r in rows)  # never averaged together


# ----------------------------------------------------------------------------- 2. the IMU header
def test_imu_columns_are_read_by_their_header(seq: Path) -> None:
    from mono_slam.datasets.formats.euroc import read_imu

    f = seq / "mav0" / "imu0" / "data.csv"
    before = read_imu(f.parent)
    lines = f.read_text().splitlines()
    head = lines[0].split(",")
    swap = [0, 4, 5, 6, 1, 2, 3]  # accelerometer first, as the header now says
    f.write_text("\n".join(",".join(row.split(",")[k] for k in swap) for row in [",".join(head), *lines[1:]]) + "\n")
    after = read_imu(f.parent)
    np.testing.assert_array_equal(after.gyro, before.gyro)
    np.testing.assert_array_equal(after.accel, before.accel)
    lines = f.read_text().splitlines()
    f.write_text("\n".join([lines[0].replace("[m s^-2]", "[g]"), *lines[1:]]) + "\n")  # a unit we do not read
    with pytest.raises(ParseError, match=r"data.csv:1: header has column 'a_rs_s_x \[g\]'"):
        read_imu(f.parent)


# ----------------------------------------------------------------------------- 3. IMU coverage
def test_an_imu_that_does_not_cover_the_poses_gives_no_scale(sim) -> None:  # type: ignore[no-untyped-def]
    from mono_slam.datasets.sequence import ImuData

    t, g, a = sim.imu.timestamps_ns, sim.imu.gyro, sim.imu.accel
    t0 = sim.poses.timestamps_ns[0]
    gap = (t < t0 + 8 * 10**9) | (t > t0 + 10 * 10**9)  # 2 s without IMU in flight
    with pytest.raises(ImuError, match=r"a 2.0\d s gap at 8.00 s after the first pose"):
        estimate_scale(sim.poses, ImuData(t[gap], g[gap], a[gap]), sim.bTc, ["ekf"], ScaleConfig())
    short = t < sim.poses.timestamps_ns[-1] - 3 * 10**9  # the IMU ends 3 s early: the poses after it are dropped
    run = estimate_scale(sim.poses, ImuData(t[short], g[short], a[short]), sim.bTc, ["ekf"], ScaleConfig())
    assert any("61 poses outside the IMU's time span were dropped (0 before it, 61 after it)" in n for n in run.notes)
    assert run.histories["ekf"].vision_t_ns[-1] <= t[short][-1]
    small = (t < t0 + 8 * 10**9) | (t > t0 + 8_300_000_000)  # a 0.3 s gap is within what the filters bridge
    run = estimate_scale(sim.poses, ImuData(t[small], g[small], a[small]), sim.bTc, ["ekf"], ScaleConfig())
    assert run.histories["ekf"].scale[-1] == pytest.approx(0.5, rel=0.05)


# ----------------------------------------------------------------------------- 4. frames without evidence
def test_a_blank_frame_is_not_tracked() -> None:
    from mono_slam.datasets.formats.euroc import EUROC_CAM0
    from mono_slam.frontend.tracker import Tracker, TrackerConfig

    tracker = Tracker(EUROC_CAM0, TrackerConfig())
    for value in (0, 255):
        stats = [tracker.process(k * 50_000_000, np.full((480, 752), value, np.uint8)) for k in range(5)]
        assert not any(s.tracked for s in stats), value


# ----------------------------------------------------------------------------- 5. observability
def test_motionless_poses_give_no_scale(sim, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    still = Trajectory(sim.poses.timestamps_ns, np.zeros_like(sim.poses.positions), sim.poses.quaternions, "slam")
    with pytest.raises(UnobservableScaleError, match="not observable"):
        estimate_scale(still, sim.imu, sim.bTc, ["ekf"], ScaleConfig())


# ----------------------------------------------------------------------------- 6. a failed step loses only its own
@pytest.mark.slow
def test_a_ground_truth_that_cannot_be_aligned_keeps_the_scale_results(flight8: Path, tmp_path: Path) -> None:
    from mono_slam.datasets.sequence import open_sequence

    seq = tmp_path / "seq"
    shutil.copytree(flight8, seq)
    gt = open_sequence(seq).groundtruth_cam0()
    assert gt is not None
    poses = tmp_path / "poses.tum"
    write_tum(poses, Trajectory(gt.timestamps_ns[::10], gt.positions[::10] / 2, gt.quaternions[::10], "slam"))
    f = seq / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    lines = f.read_text().splitlines()
    f.write_text("\n".join(lines[:3]) + "\n")  # two rows: nothing to align on
    r = runner.invoke(app, ["run", str(seq), "--out", str(tmp_path / "runs"), "--poses", str(poses), "--no-smoother"])
    latest = tmp_path / "runs" / "latest"
    m = strict_json(latest / "metrics.json")
    assert isinstance(m, dict) and "cannot be aligned" in m["note"]
    assert {row["filter"] for row in m["filters"]} >= {"ekf", "svsf"} and all(row["scale"] > 0 for row in m["filters"])
    assert r.exit_code == 0 and "## Scale" in (latest / "report.md").read_text()


# ----------------------------------------------------------------------------- 7. plausible inputs, no traceback
@pytest.mark.parametrize(
    ("first", "words"),
    [("1403636580838560000", "nanoseconds?"), ("1e400", "is not a number"), ("99999999999999", "not a plausible")],
    ids=["ns-in-tum", "inf", "huge"],
)
def test_tum_timestamps_that_are_not_seconds(tmp_path: Path, first: str, words: str) -> None:
    f = tmp_path / "t.tum"
    f.write_text(f"{first} 0 0 0 0 0 0 1\n")
    with pytest.raises(ParseError, match=words) as e:
        read_tum(f)
    assert str(e.value).startswith(f"{f}:1:")


def test_camera_lists_that_break_the_clock_or_are_empty(seq: Path) -> None:
    f = seq / "mav0" / "cam0" / "data.csv"
    lines = f.read_text().splitlines()
    f.write_text("\n".join([lines[0], "99999999999999999999," + lines[1].split(",")[1], *lines[2:]]) + "\n")
    r = runner.invoke(app, ["dataset", "info", str(seq)])
    assert r.exit_code == 1 and "data.csv:2: timestamp 99999999999999999999 does not fit int64" in one_error_line(
        r.stderr)  # fmt: skip
    f.write_text(lines[0] + "\n")  # the header alone
    r = runner.invoke(app, ["dataset", "info", str(seq), "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["cam0"]["frames"] == 0
    r = runner.invoke(app, ["slam", str(seq), "--out", str(seq.parent / "o")])
    assert r.exit_code == 1 and "no frames to track" in one_error_line(r.stderr)


# ----------------------------------------------------------------------------- 8. standard JSON, no partial folders
def test_json_outputs_hold_no_nan() -> None:
    from mono_slam.datasets.jsonio import json_text

    text = json_text({"a": math.nan, "b": [math.inf, np.float64(1.5)], "c": np.array([1.0, np.nan])})
    assert json.loads(text) == {"a": None, "b": [None, 1.5], "c": [1.0, None]}


@pytest.mark.slow
def test_batch_on_a_sequence_too_short_for_the_rmse_writes_standard_json(seq: Path, tmp_path: Path) -> None:
    from mono_slam.app.batch import run_batch

    result = run_batch([seq], tmp_path / "b", mode="imu", workers=1, retries=0)
    strict_json(tmp_path / "b" / "batch.json")
    for f in (tmp_path / "b" / "tasks").rglob("result.json"):
        strict_json(f)
    assert result.outcomes


def test_a_refused_scale_leaves_no_output_folder(sim, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "out"
    poses = tmp_path / "p.tum"
    write_tum(poses, sim.poses)
    r = runner.invoke(app, ["scale", "--poses", str(poses), "--imu", str(tmp_path), "--out", str(out), "--scale0",
                            "inf"])  # fmt: skip
    assert r.exit_code == 2 and not out.exists()


# ----------------------------------------------------------------------------- 9. SIGTERM is Ctrl-C
@pytest.mark.slow
def test_sigterm_stops_a_synth_like_ctrl_c(tmp_path: Path) -> None:
    out = tmp_path / "synth"
    p = subprocess.Popen([sys.executable, "-m", "mono_slam", "dataset", "synth", str(out), "--duration", "20",
                          "--workers", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    deadline = time.time() + 120
    while time.time() < deadline and not list(tmp_path.glob(".synth*partial")):
        time.sleep(0.05)
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130 and b"interrupted" in err
    assert not out.exists() and not list(tmp_path.glob(".*partial"))


# ----------------------------------------------------------------------------- 10. config ranges
# in tests/test_config.py::test_bad_values_name_the_file_and_the_key, beside the other config errors


# ----------------------------------------------------------------------------- 11. numeric options
@pytest.mark.parametrize(
    "args",
    [
        ["dataset", "synth", "OUT", "--duration", "0"],
        ["dataset", "synth", "OUT", "--duration", "inf"],
        ["dataset", "synth", "OUT", "--duration", "1e9"],
        ["dataset", "synth", "OUT", "--rate", "0"],
        ["scale", "--poses", "P", "--imu", "P", "--out", "OUT", "--scale0", "0"],
        ["scale", "--poses", "P", "--imu", "P", "--out", "OUT", "--scale0", "-1"],
        ["evaluate", "--est", "P", "--gt", "P", "--max-diff", "-1"],
        ["evaluate", "--est", "P", "--gt", "P", "--max-diff", "nan"],
        ["run", "P", "--out", "OUT", "--start", "-2"],
    ],
    ids=lambda a: " ".join(a[:1] + a[-2:]),
)
def test_numeric_options_are_checked(tmp_path: Path, args: list[str]) -> None:
    args = [str(tmp_path / "out") if a == "OUT" else str(tmp_path) if a == "P" else a for a in args]
    r = runner.invoke(app, args)
    assert r.exit_code == 2, r.output
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- 12. the umask
def test_outputs_follow_the_umask(tmp_path: Path) -> None:
    from mono_slam.datasets.atomic import atomic_directory, atomic_write_text

    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "f.txt", "x")
        with atomic_directory(tmp_path / "d") as d:
            (d / "inside").write_text("y")
        from mono_slam.eval import plots

        fig, _ = plots.figure()
        plots.save(fig, tmp_path / "p.png")
    finally:
        os.umask(old)
    assert (tmp_path / "f.txt").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "p.png").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755


# ----------------------------------------------------------------------------- 13. what we write loads
def test_every_yaml_we_write_loads_in_pyyaml_and_opencv(short_synth: Path, tmp_path: Path) -> None:
    from mono_slam.app.config import Config, dump_yaml

    (tmp_path / "config.yaml").write_text(dump_yaml(Config()))  # what `config dump` and every run write
    files = [*sorted(short_synth.rglob("*.yaml")), tmp_path / "config.yaml"]
    assert len(files) >= 6
    for f in files:
        text = f.read_text()
        assert isinstance(yaml.safe_load(text), dict), f
        fs = cv2.FileStorage(str(f), cv2.FILE_STORAGE_READ)
        assert fs.isOpened() and not fs.root().empty(), f
        fs.release()


# ----------------------------------------------------------------------------- 14. an empty selection
def test_an_empty_frame_selection_is_an_error(seq: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    r = runner.invoke(app, ["slam", str(seq), "--out", str(out), "--start", "2", "--end", "1"])
    assert r.exit_code == 1 and "must come after" in one_error_line(r.stderr) and not out.exists()
    r = runner.invoke(app, ["slam", str(seq), "--out", str(out), "--start", "100"])
    assert r.exit_code == 1 and "no frames to track" in one_error_line(r.stderr)
    assert not (out / "trajectory.tum").exists()


# ----------------------------------------------------------------------------- 15. outputs checked first
def test_an_unwritable_output_is_refused_before_the_work(seq: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    t0 = time.perf_counter()
    r = runner.invoke(app, ["slam", str(seq), "--out", str(tmp_path / "o"), "--video", str(blocker / "v.mp4")])
    line = one_error_line(r.stderr)
    assert r.exit_code == 1 and str(blocker) in line and ".tmp" not in line and ".mp4." not in line
    assert time.perf_counter() - t0 < 5 and not (tmp_path / "o").exists()  # nothing was tracked
    assert not list(tmp_path.rglob(".*"))  # no temporary left


# ----------------------------------------------------------------------------- 16. numerical failures, named
def test_numerical_failures_name_their_file_and_cause(seq: Path, tmp_path: Path) -> None:
    from mono_slam.datasets.sequence import open_sequence

    wTc = open_sequence(seq).groundtruth_cam0()
    assert wTc is not None
    poses = tmp_path / "p.tum"
    write_tum(poses, wTc)  # good poses on the sequence's clock: what fails below is the IMU's
    cam = seq / "mav0" / "cam0" / "sensor.yaml"
    text = cam.read_text()
    cam.write_text(text.replace("intrinsics: [458.654", "intrinsics: [1e12"))
    r = runner.invoke(app, ["dataset", "info", str(seq)])
    assert r.exit_code == 1 and f"{cam}: 'intrinsics' focal length" in one_error_line(r.stderr)
    cam.write_text(text)
    imu = seq / "mav0" / "imu0" / "data.csv"
    rows = imu.read_text().splitlines()
    zeros = [rows[0]] + [r.split(",")[0] + ",0,0,0,0,0,0" for r in rows[1:]]
    imu.write_text("\n".join(zeros) + "\n")
    r = runner.invoke(app, ["scale", "--poses", str(poses), "--imu", str(seq), "--out", str(tmp_path / "o")])
    line = one_error_line(r.stderr)
    assert r.exit_code == 1 and str(seq) in line and "accelerometer reads 0.00 m/s^2" in line
    imu.write_text("\n".join([rows[0], "99999999999999999999" + rows[1][rows[1].index(",") :], *rows[2:]]) + "\n")
    r = runner.invoke(app, ["dataset", "info", str(seq)])
    assert r.exit_code == 1 and f"{imu}:2:" in one_error_line(r.stderr) and "does not fit int64" in r.stderr


# ----------------------------------------------------------------------------- 17. outputs never clobber inputs
def test_an_output_that_is_an_input_or_another_output_is_refused_before_the_work(seq: Path, tmp_path: Path) -> None:
    gt_file = seq / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    before = gt_file.read_bytes()
    out = tmp_path / "o"
    cases = [
        (["slam", str(seq), "--out", str(out), "--rerun", str(out / "trajectory.tum")], "a file this command writes"),
        (["slam", str(seq), "--out", str(out), "--rerun", str(gt_file)], "is an input of this command"),
        (["slam", str(seq), "--out", str(seq / "mav0")], "is an input of this command"),
        (
            [
                "slam",
                str(seq),
                "--out",
                str(out),
                "--video",
                str(tmp_path / "v.mp4"),
                "--rerun",
                str(tmp_path / "v.mp4"),
            ],
            "is given for two outputs",
        ),
    ]
    for args, words in cases:
        r = runner.invoke(app, args)
        assert r.exit_code == 1 and words in one_error_line(r.stderr), (args, r.output)
    link = tmp_path / "link"
    link.symlink_to(seq, target_is_directory=True)  # the same folder under another name
    r = runner.invoke(app, ["slam", str(seq), "--out", str(out), "--rerun", str(link / "x.rrd")])
    assert r.exit_code == 1 and "is an input of this command" in one_error_line(r.stderr)
    assert gt_file.read_bytes() == before and not out.exists()
