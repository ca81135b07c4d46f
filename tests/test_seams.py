"""The three seams of the layout, each shown by a toy registered here and run through
``mono-slam run``: a filter is one class, a pose source one class and a registry entry,
a sequence format one class.

The toys are registered for one test and removed after it, so the rest of the suite
sees only the built-in ones.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mono_slam.app.cli import app
from mono_slam.datasets.errors import MissingPathError
from mono_slam.datasets.formats.euroc import EUROC_CAM0
from mono_slam.datasets.poses import FrameTable, PoseSourceResult
from mono_slam.datasets.sequence import FORMATS, CameraSequence, CameraStream, Sequence, SequenceOptions, open_sequence
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.datasets.trajio import read_tum, write_tum
from mono_slam.frontend.sources import SOURCES, PoseSource, Progress
from mono_slam.scale.filters import FILTERS
from mono_slam.scale.filters.base import Estimator, Measurement, Prior

runner = CliRunner()


# ----------------------------------------------------------------------------- a filter
class KalmanUnderAnotherName(Estimator):
    """The EKF's correction, written again: declares no kernel, so the numpy loop runs it."""

    name = "toy-kalman"
    label = "Toy Kalman"
    uses_posterior_error = False

    def gain_step(self, P: np.ndarray, m: Measurement, prior: Prior):  # type: ignore[no-untyped-def]
        return prior.K_kf @ prior.e, prior.K_kf, None, np.zeros(prior.e.size, bool)


FILTERS.pop("toy-kalman")  # registered by the class statement; the fixture puts it back for its test


@pytest.fixture()
def toy_filter() -> Iterator[None]:
    FILTERS["toy-kalman"] = KalmanUnderAnotherName
    yield
    FILTERS.pop("toy-kalman")


def run_cli(seq: Path, out: Path, config: str, *extra: str, tmp: Path) -> tuple[int, str, Path]:
    cfg = tmp / "config.yaml"
    cfg.write_text(config)
    r = runner.invoke(app, ["run", str(seq), "--out", str(out), "--config", str(cfg), "--no-smoother", *extra])
    return r.exit_code, r.output, out / "latest"


def scale_column(path: Path) -> np.ndarray:
    return np.loadtxt(path, delimiter=",", comments="#")[:, 1]


def test_a_new_filter_is_one_class(toy_filter: None, flight8: Path, tmp_path: Path) -> None:
    assert KalmanUnderAnotherName.compiled_kernel() is None and FILTERS["ekf"].compiled_kernel() is not None
    code, output, latest = run_cli(flight8, tmp_path / "runs", "filters: [ekf, toy-kalman]\n", tmp=tmp_path)
    assert code == 0, output
    ekf, toy = (scale_column(latest / "scale" / n / "scale.csv") for n in ("ekf", "toy-kalman"))
    # the compiled EKF and the toy's numpy loop: the same filter, two implementations
    np.testing.assert_allclose(toy, ekf, rtol=1e-9, atol=0)
    rows = {r["filter"]: r for r in json.loads((latest / "metrics.json").read_text())["filters"]}
    assert rows["toy-kalman"]["label"] == "Toy Kalman"
    assert rows["toy-kalman"]["scale_ratio"] == pytest.approx(rows["ekf"]["scale_ratio"], rel=1e-9)
    assert "Toy Kalman" in (latest / "report.md").read_text()


def test_a_subclass_that_changes_the_correction_does_not_inherit_the_kernel() -> None:
    from mono_slam.scale.filters.ekf import EKF

    class Damped(EKF):
        name = "toy-damped"

        def gain_step(self, P, m, prior):  # type: ignore[no-untyped-def]
            return 0.5 * prior.K_kf @ prior.e, 0.5 * prior.K_kf, None, np.zeros(prior.e.size, bool)

    try:
        assert Damped.compiled_kernel() is None  # the compiled EKF would be the wrong filter
    finally:
        FILTERS.pop("toy-damped")


# ----------------------------------------------------------------------------- a pose source
class TumPoses(PoseSource):
    """Poses from the TUM file ``frontend.poses`` (the toy of the issue)."""

    name = "toy-tum"
    needs_images = False

    def run(self, seq: Sequence, progress: Progress | None = None) -> PoseSourceResult:
        assert self.cfg.poses is not None
        traj = read_tum(self.cfg.poses, "slam", "cam0")
        return PoseSourceResult(self.name, traj, FrameTable(("t_ns", "tracked"), [(int(t), True) for t in
                                                                                  traj.timestamps_ns]))  # fmt: skip


@pytest.fixture()
def toy_source() -> Iterator[None]:
    SOURCES["toy-tum"] = f"{__name__}:TumPoses"
    yield
    SOURCES.pop("toy-tum")


def test_a_new_pose_source_is_one_class_and_a_registry_entry(toy_source: None, flight8: Path, tmp_path: Path) -> None:
    poses = tmp_path / "poses.tum"
    gt = open_sequence(flight8).groundtruth_cam0()
    assert gt is not None
    write_tum(poses, Trajectory(gt.timestamps_ns[::10], gt.positions[::10] / 3.0, gt.quaternions[::10], "slam"))
    code, output, latest = run_cli(flight8, tmp_path / "runs", f"frontend:\n  poses: {poses}\nfilters: [ekf]\n",
                                   "--frontend", "toy-tum", tmp=tmp_path)  # fmt: skip
    assert code == 0, output
    m = json.loads((latest / "metrics.json").read_text())
    assert m["frontend"]["source"] == "toy-tum" and m["frontend"]["tracked_fraction"] == 1.0
    assert m["reference_scale_sim3"] == pytest.approx(3.0, rel=1e-6)  # the toy's poses are the truth / 3
    assert m["filters"][0]["scale_ratio"] == pytest.approx(1.0, abs=0.05)
    r = runner.invoke(app, ["run", str(flight8), "--out", str(tmp_path / "x"), "--frontend", "nope"])
    assert r.exit_code == 2 and "nope is not one of" in r.output


# ----------------------------------------------------------------------------- a sequence format
class PngFolder(CameraSequence):
    """A folder of PNGs named by their ns timestamps and a TUM ground truth of the camera."""

    format = "toy-png-tum"
    label = "PNG folder"
    expects = "images/*.png and groundtruth.tum"

    @classmethod
    def detect(cls, path: Path) -> bool:
        return (path / "images").is_dir() and (path / "groundtruth.tum").is_file()

    @classmethod
    def open(cls, path: Path, options: SequenceOptions) -> PngFolder:
        from mono_slam.datasets.camera import CameraSensor

        names = sorted(p.name for p in (path / "images").glob("*.png"))
        stamps = np.array([int(n[:-4]) for n in names], np.int64)
        sensor = CameraSensor(EUROC_CAM0, 20.0, np.eye(4))  # the toy's calibration
        camera = CameraStream(path, path / "images", sensor, stamps, names, np.ones(len(names), bool))
        return cls(path, camera, read_tum(path / "groundtruth.tum"))


FORMATS.pop("toy-png-tum")


@pytest.fixture()
def toy_format() -> Iterator[None]:
    FORMATS["toy-png-tum"] = PngFolder
    yield
    FORMATS.pop("toy-png-tum")


def test_a_new_sequence_format_is_one_class(toy_format: None, short_synth: Path, tmp_path: Path) -> None:
    euroc = open_sequence(short_synth)
    folder = tmp_path / "pngs"
    shutil.copytree(short_synth / "mav0" / "cam0" / "data", folder / "images")
    gt = euroc.groundtruth_cam0()
    assert gt is not None
    write_tum(folder / "groundtruth.tum", gt)
    seq = open_sequence(folder)
    assert isinstance(seq, PngFolder) and seq.describe()["missing"] == ["imu"]
    code, output, latest = run_cli(folder, tmp_path / "runs", "frontend:\n  every: 2\n", tmp=tmp_path)
    steps = {s["name"]: s for s in json.loads((latest / "steps.json").read_text())}
    assert code == 1 and "no IMU in this PNG folder sequence" in output  # the scale needs an IMU
    assert steps["frontend"]["status"] == "ok" and steps["evaluate"]["status"] == "ok"
    m = json.loads((latest / "metrics.json").read_text())
    assert m["frontend_ate_sim3"] < 0.05  # the front end, evaluated against the format's ground truth
    # the same images and calibration as the EuRoC original: the same trajectory (the original
    # has an IMU, whose gyroscope the front end would use: not here)
    no_gyro = tmp_path / "no_gyro.yaml"
    no_gyro.write_text("frontend:\n  gyro_frames: false\n  gyro_gaps: false\n")
    ref = runner.invoke(app, ["slam", str(short_synth), "--out", str(tmp_path / "ref"), "--every", "2", "--config",
                              str(no_gyro)])  # fmt: skip
    assert ref.exit_code == 0, ref.output
    a, b = read_tum(latest / "frontend" / "trajectory.tum"), read_tum(tmp_path / "ref" / "trajectory.tum")
    np.testing.assert_array_equal(a.timestamps_ns, b.timestamps_ns)
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-9)


def test_a_folder_no_format_recognises_names_what_each_expects(tmp_path: Path) -> None:
    with pytest.raises(MissingPathError, match=r"not a sequence folder of any known format \(EuRoC ASL: not a EuRoC"):
        open_sequence(tmp_path)
