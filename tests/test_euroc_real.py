"""`dataset info` on the real EuRoC excerpts in ../shared/data/euroc (and realseq)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mono_slam.app.cli import app
from mono_slam.datasets.sequence import open_sequence

pytestmark = pytest.mark.realdata
runner = CliRunner()


def info_json(path: Path) -> dict:
    result = runner.invoke(app, ["dataset", "info", str(path), "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_v1_01_micro_has_95_real_images(euroc_root: Path) -> None:
    info = info_json(euroc_root / "V1_01_easy_micro")
    assert info["cam0"]["frames"] == 95 and info["cam0"]["frames_on_disk"] == 95
    assert info["cam0"]["missing_images"] == 0
    assert info["imu0"]["samples"] == 29120
    assert info["groundtruth"]["columns"] == 17 and info["groundtruth"]["samples"] == 999
    # ground truth starts 1.04 s after the first image: frames 0-20 have none
    assert info["groundtruth"]["starts_after_first_frame_s"] == pytest.approx(1.04, abs=0.005)
    assert info["groundtruth"]["frames_before_groundtruth"] == 21
    seq = open_sequence(euroc_root / "V1_01_easy_micro")
    img = seq.cam0.image(0)  # the sensor.yaml starts with %YAML:1.0
    assert img.shape == (480, 752) and img.dtype == np.uint8 and img.std() > 10


@pytest.mark.parametrize(
    ("name", "frames", "imu", "gt", "cols", "length", "duration"),
    [
        ("MH_01_easy", 3682, 36820, 36382, 8, 80.6, 182),
        ("MH_03_medium", 2700, 27008, 26302, 8, 130.9, 132),
        ("MH_05_difficult", 2273, 22721, 22212, 17, 97.6, 111),
    ],
)
def test_machine_hall_sequences(
    euroc_root: Path, name: str, frames: int, imu: int, gt: int, cols: int, length: float, duration: float
) -> None:
    info = info_json(euroc_root / name)
    assert info["cam0"]["frames"] == frames and info["cam0"]["frames_on_disk"] == 0
    assert info["cam0"]["missing_images"] == frames
    assert info["imu0"]["samples"] == imu  # MH_03 and MH_05 imu0 have CRLF line endings
    assert info["groundtruth"]["kind"] == "state_groundtruth_estimate0"
    assert info["groundtruth"]["samples"] == gt and info["groundtruth"]["columns"] == cols
    # the paper's Table 2 length and duration rows, from the ground truth
    assert round(info["groundtruth"]["path_length_m"], 1) == length
    assert round(info["groundtruth"]["duration_s"]) == duration
    assert info["groundtruth"]["starts_after_first_frame_s"] > 1.0


def test_leica_positions_are_read(euroc_root: Path) -> None:
    info = info_json(euroc_root / "MH_01_easy")
    assert info["leica0"]["kind"] == "leica0" and info["leica0"]["columns"] == 4
    assert info["leica0"]["samples"] == 3099 and not info["leica0"]["has_orientation"]


@pytest.mark.parametrize("sub", ["", "mav0", "mav0/imu0", "mav0/imu0/data.csv"])
def test_any_path_inside_a_sequence(euroc_root: Path, sub: str) -> None:
    seq = open_sequence(euroc_root / "MH_05_difficult" / sub)
    assert seq.name == "MH_05_difficult" and seq.imu0 is not None


def test_seventeen_column_fields(euroc_root: Path) -> None:
    gt = open_sequence(euroc_root / "MH_05_difficult").groundtruth
    assert gt.velocities.shape == (22212, 3) and gt.accel_bias.shape == (22212, 3)
    np.testing.assert_allclose(gt.velocities[0], [0.006246, -0.001431, -0.004391])
    # EuRoC stores q as w x y z; ours is scipy's x y z w
    np.testing.assert_allclose(
        gt.quaternions[0],
        np.array([-0.757610, -0.348629, -0.497711, 0.238261])
        / np.linalg.norm([0.238261, -0.757610, -0.348629, -0.497711]),
    )


@pytest.mark.parametrize(("name", "size", "dist"), [("TUM_fr2_desk", (640, 480), 5), ("KITTI_00_f100", (1241, 376), 4)])
def test_real_moving_sequences(realseq_root: Path, name: str, size: tuple[int, int], dist: int) -> None:
    seq = open_sequence(realseq_root / name)
    info = seq.describe()
    assert info["cam0"]["frames_on_disk"] == 20 and info["cam0"]["resolution"] == list(size)
    assert seq.imu0 is None and "imu0" not in info
    img = seq.cam0.image(19)
    assert (img.shape[1], img.shape[0]) == size
