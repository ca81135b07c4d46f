"""Bad input on a copy of the real V1_01_easy_micro: one clear line naming the file and row."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from mono_slam.app.cli import app
from mono_slam.datasets.errors import (
    ConfigError,
    ImageError,
    MissingPathError,
    NonFiniteError,
    ParseError,
    TimestampError,
)
from mono_slam.datasets.sequence import open_sequence

pytestmark = pytest.mark.realdata
runner = CliRunner()


def edit_line(path: Path, line_no: int, fn) -> None:  # type: ignore[no-untyped-def]
    lines = path.read_text().split("\n")
    lines[line_no - 1] = fn(lines[line_no - 1])
    path.write_text("\n".join(lines))


def cli_error(path: Path) -> str:
    result = runner.invoke(app, ["dataset", "info", str(path)])
    assert result.exit_code == 1
    lines = [ln for ln in result.stderr.strip().split("\n") if ln]
    assert len(lines) == 1, result.stderr
    return lines[0]


IMU = "mav0/imu0/data.csv"


@pytest.mark.parametrize(
    ("fn", "error", "needle"),
    [
        (lambda s: s.rsplit(",", 2)[0], ParseError, "expected 7 columns, found 5 (truncated row?)"),
        (lambda s: s.replace(",", ";", 2), ParseError, "expected 7 columns"),
        (lambda s: s[:25] + "#@!" + s[28:], ParseError, "is not a number"),
        (lambda s: s.rsplit(",", 1)[0] + ",nan", NonFiniteError, "a_RS_S_z [m s^-2] is nan"),
        (lambda s: s.rsplit(",", 1)[0] + ",-inf", NonFiniteError, "is -inf"),
    ],
    ids=["truncated", "garbled-separators", "garbled-number", "nan", "inf"],
)
def test_bad_imu_row(v101_copy: Path, fn, error: type, needle: str) -> None:  # type: ignore[no-untyped-def]
    edit_line(v101_copy / IMU, 1001, fn)
    with pytest.raises(error) as e:
        open_sequence(v101_copy)
    assert e.value.row == 1001 and needle in str(e.value)
    line = cli_error(v101_copy)
    assert f"{IMU}:1001:" in line and needle in line


def test_duplicate_and_backwards_timestamps(v101_copy: Path, euroc_root: Path) -> None:
    p = v101_copy / IMU
    lines = p.read_text().split("\n")
    lines[500] = lines[499]  # file line 501 repeats line 500
    p.write_text("\n".join(lines))
    with pytest.raises(TimestampError, match=r"imu0/data.csv:501: duplicate timestamp"):
        open_sequence(v101_copy)
    shutil.copy(euroc_root / "V1_01_easy_micro" / IMU, p)
    cam = v101_copy / "mav0/cam0/data.csv"
    lines = cam.read_text().split("\n")
    lines[10], lines[11] = lines[11], lines[10]  # file lines 11 and 12 swapped
    cam.write_text("\n".join(lines))
    with pytest.raises(TimestampError, match=r"cam0/data.csv:12: non-monotonic timestamp"):
        open_sequence(v101_copy)


def test_crlf_everywhere_reads_the_same(v101_copy: Path, euroc_root: Path) -> None:
    for p in v101_copy.rglob("*"):
        if p.suffix in (".csv", ".yaml"):
            p.write_bytes(p.read_bytes().replace(b"\r\n", b"\n").replace(b"\n", b"\r\n"))
    a, b = open_sequence(v101_copy), open_sequence(euroc_root / "V1_01_easy_micro")
    np.testing.assert_array_equal(a.imu0.accel, b.imu0.accel)
    np.testing.assert_array_equal(a.cam0.timestamps, b.cam0.timestamps)
    assert a.cam0.sensor.model == b.cam0.sensor.model


def test_gapped_timestamps_are_reported_not_refused(v101_copy: Path) -> None:
    p = v101_copy / IMU
    lines = p.read_text().split("\n")
    del lines[300:340]  # a 0.2 s hole
    p.write_text("\n".join(lines))

    info = open_sequence(v101_copy).describe()
    assert info["imu0"]["gaps"] == 1 and info["imu0"]["max_gap_s"] == pytest.approx(0.205, abs=1e-3)


def test_missing_and_corrupt_images(v101_copy: Path) -> None:
    data = v101_copy / "mav0/cam0/data"
    names = sorted(data.iterdir())
    names[3].unlink()
    names[5].write_bytes(names[5].read_bytes()[:200])  # truncated PNG
    cv2.imwrite(str(names[7]), np.zeros((100, 100), np.uint8))  # wrong size
    seq = open_sequence(v101_copy)
    assert seq.cam0.frames == 95 and seq.cam0.frames_on_disk == 94 and seq.cam0.missing == 1
    assert 3 not in seq.cam0.select(on_disk=True)
    with pytest.raises(ImageError, match="not on disk"):
        seq.cam0.image(3)
    with pytest.raises(ImageError, match=r"does not decode"):
        seq.cam0.image(5)
    with pytest.raises(ImageError, match=r"100x100, the calibration says 752x480"):
        seq.cam0.image(7)
    assert seq.cam0.image(8).shape == (480, 752)


def test_sensor_yaml_missing_key(v101_copy: Path) -> None:
    p = v101_copy / "mav0/cam0/sensor.yaml"
    p.write_text(
        p.read_text().replace("distortion_coefficients", "distortion_coefficient").replace("intrinsics", "intrinsic")
    )
    with pytest.raises(ConfigError, match="missing key 'intrinsics'"):
        open_sequence(v101_copy)
    assert "sensor.yaml: missing key 'intrinsics'" in cli_error(v101_copy)


def test_missing_sensors_and_files(v101_copy: Path, tmp_path: Path) -> None:
    shutil.rmtree(v101_copy / "mav0/state_groundtruth_estimate0")
    seq = open_sequence(v101_copy)
    assert seq.groundtruth is None
    shutil.rmtree(v101_copy / "mav0/cam0")
    seq = open_sequence(v101_copy)
    assert seq.cam0 is None and seq.imu0 is not None
    (v101_copy / IMU).unlink()
    with pytest.raises(MissingPathError, match=r"imu0/data.csv: file not found"):
        open_sequence(v101_copy)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "not a EuRoC sequence" in cli_error(empty)
    (empty / "mav0").mkdir()
    assert "no sensor folders" in cli_error(empty)
    assert "no such file or folder" in cli_error(tmp_path / "nowhere")


def test_vicon_ground_truth_is_used_when_there_is_no_state_estimate(v101_copy: Path) -> None:
    mav0 = v101_copy / "mav0"
    (mav0 / "vicon0").mkdir()
    rows = (mav0 / "state_groundtruth_estimate0/data.csv").read_text().splitlines()
    pose_only = [",".join(r.split(",")[:8]) for r in rows]
    (mav0 / "vicon0/data.csv").write_text("\n".join(pose_only) + "\n")
    shutil.rmtree(mav0 / "state_groundtruth_estimate0")
    seq = open_sequence(v101_copy)
    assert seq.groundtruth.kind == "vicon0" and seq.groundtruth.columns == 8 and seq.groundtruth.timestamps.size == 999
