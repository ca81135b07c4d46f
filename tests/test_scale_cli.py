"""`mono-slam scale` and the paper commands, end to end on small inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mono_slam.app.cli import app
from mono_slam.datasets.formats.euroc import EUROC_CAM0
from mono_slam.datasets.synthetic.imu import ADIS16448
from mono_slam.datasets.synthetic.writer import camera_yaml, imu_yaml, write_imu_csv
from mono_slam.datasets.trajio import read_tum, write_tum
from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.eval.paper.slambox import constant_scale

runner = CliRunner()


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, object]:
    sim = simulate_run(25.0, seed=2, scale=constant_scale(0.25))  # SLAM units are 4 m: lambda = 0.25
    root = tmp_path_factory.mktemp("scale_cli")
    seq = root / "seq" / "mav0"
    (seq / "imu0").mkdir(parents=True)
    (seq / "cam0").mkdir()
    write_imu_csv(seq / "imu0" / "data.csv", sim.imu.timestamps_ns, sim.imu.gyro, sim.imu.accel)
    (seq / "imu0" / "sensor.yaml").write_text(imu_yaml(ADIS16448, 200, "test"))
    (seq / "cam0" / "sensor.yaml").write_text(camera_yaml(EUROC_CAM0, 20, sim.bTc, "test"))
    (seq / "cam0" / "data.csv").write_text("#timestamp [ns],filename\n" + "".join(
        f"{t},{t}.png\n" for t in sim.poses.timestamps_ns))  # fmt: skip
    poses = root / "poses.tum"
    write_tum(poses, sim.poses)
    return poses, root / "seq", sim


def test_scale_command_writes_outputs_and_json(inputs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    poses, seq, sim = inputs
    out = tmp_path / "out"
    r = runner.invoke(
        app, ["scale", "--poses", str(poses), "--imu", str(seq), "--out", str(out), "--json", "--scale0", "0.5"]
    )
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    summary = doc["filters"]
    assert set(summary) == {"ekf", "svsf", "svsf-ekf", "asvsf", "fixed-lag"}
    assert doc["product"]["estimator"] == "fixed-lag" and doc["product"]["trusted"] is True
    assert "gyroscope" in doc["checks"] and doc["checks"]["observable_from_s"] is not None
    for name, v in summary.items():
        assert set(v) >= {"scale", "sigma", "converged_s", "trusted"} and v["trusted"] is True
        assert (out / name / "scale.csv").is_file() and (out / name / "trajectory.tum").is_file()
        assert len(read_tum(out / name / "trajectory_live.tum")) == len(read_tum(out / name / "trajectory.tum"))
    assert summary["ekf"]["scale"] == pytest.approx(0.25, rel=0.02)
    metric = read_tum(out / "ekf" / "trajectory.tum")
    # the filter starts at motion onset (after ~3 s of rest) and runs to the end
    assert 0.8 * len(sim.poses) < len(metric) < len(sim.poses)
    assert metric.timestamps_ns[-1] == sim.poses.timestamps_ns[-1]
    rows = (out / "ekf" / "scale.csv").read_text().splitlines()
    after = np.sum(sim.imu.timestamps_ns > metric.timestamps_ns[0])
    assert rows[0].startswith("# t") and len(rows) - 1 == after  # lambda at every IMU step
    table = runner.invoke(app, ["scale", "--poses", str(poses), "--imu", str(seq / "mav0" / "imu0" / "data.csv"),
                                "--out", str(out), "--filters", "ekf,asvsf"])  # fmt: skip
    assert table.exit_code == 0 and "asvsf" in table.stdout and "svsf-ekf" not in table.stdout
    auto = runner.invoke(app, ["scale", "--poses", str(poses), "--imu", str(seq), "--out", str(out), "--json",
                               "--filters", "ekf"])  # fmt: skip  # lambda_0 fitted to the first seconds of motion
    assert json.loads(auto.stdout)["filters"]["ekf"]["scale"] == pytest.approx(0.25, rel=0.02)


def test_scale_command_bad_input_is_one_line(inputs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    poses, seq, sim = inputs
    (tmp_path / "imu0").mkdir()
    bad = tmp_path / "imu0" / "data.csv"
    lines = (seq / "mav0" / "imu0" / "data.csv").read_text().splitlines()
    lines[40] = lines[40].rsplit(",", 1)[0] + ",nan"
    bad.write_text("\n".join(lines))
    (tmp_path / "imu0" / "sensor.yaml").write_text((seq / "mav0" / "imu0" / "sensor.yaml").read_text())
    r = runner.invoke(app, ["scale", "--poses", str(poses), "--imu", str(bad), "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and "imu0/data.csv:41:" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    far = tmp_path / "far.tum"
    from mono_slam.datasets.trajectory import Trajectory

    write_tum(far, Trajectory(sim.poses.timestamps_ns + 10**13, sim.poses.positions, sim.poses.quaternions))
    r = runner.invoke(app, ["scale", "--poses", str(far), "--imu", str(seq), "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and "do not overlap" in r.stderr
    r = runner.invoke(
        app, ["scale", "--poses", str(poses), "--imu", str(seq), "--out", str(tmp_path / "o"), "--filters", "ukf"]
    )
    assert r.exit_code == 2 and "ukf is not one of ekf, svsf" in r.stderr.replace("\n", " ")


def test_monte_carlo_pieces_on_a_coarse_grid() -> None:
    from mono_slam.eval.paper.experiments import accuracy, robustness

    rob = robustness(trials=1, seed=0, step=0.5, workers=1)
    assert rob.contaminations.tolist() == [0.0, 0.5, 1.0]
    for name, mb in rob.max_bias.items():
        assert mb[0] == 0.0 and np.all(np.diff(mb) >= -1e-9), name  # more contamination, more bias
    acc = accuracy(trials=1, seed=0, step=0.5, workers=1)
    for name, v in acc.rmse.items():
        # the literal H = I16 reading pays for its noisy INS scale (docs/scale.md 15)
        clean = 0.10 if name.endswith(":literal") else 0.02
        assert v[0] < clean and v[-1] == pytest.approx(0.12, abs=0.03), name  # all outliers: lambda -> 0.88


@pytest.mark.realdata
def test_real_imu_table2_layout(euroc_root: Path) -> None:
    """MH_05 (the shortest): Length and Duration as the paper's; scale RMSE below the paper's."""
    from mono_slam.eval.paper.experiments import real_sequence
    from mono_slam.eval.paper.reference import TABLE2_SCALE_RMSE

    r = real_sequence(str(euroc_root / "MH_05_difficult"))
    assert round(r.length_m, 1) == 97.6 and round(r.duration_s) == 111
    for name, paper in TABLE2_SCALE_RMSE.items():
        row = r.row(name)
        assert row["scale_rmse"] < paper[2], (name, row["scale_rmse"])
        assert row["ate_se3"] < 1.0


def test_imu_calib_sets_the_noise_of_the_filters_and_the_fixed_lag_smoother(inputs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """--imu-calib (issue 22, item 2): a Kalibr imu.yaml's densities reach the estimators.
    EuRoC's sensor.yaml and Kalibr's imu.yaml of the same IMU read alike; an IMU 30 times
    noisier than the ADIS16448 (what the data show) makes every estimator's sigma larger,
    with its scale still right; a bad key is one line naming the file."""
    from mono_slam.datasets.formats.euroc import read_imu_noise

    poses, seq, _ = inputs
    kalibr = tmp_path / "imu.yaml"
    noisy = {k: 30 * v for k, v in vars(ADIS16448).items()}
    kalibr.write_text("imu0:\n" + "".join(f"  {k}: {v!r}\n" for k, v in noisy.items()) + "  update_rate: 200.0\n"
                      "  rostopic: /imu0\n")  # fmt: skip
    assert vars(read_imu_noise(seq / "mav0" / "imu0" / "sensor.yaml")) == pytest.approx(vars(ADIS16448))
    assert vars(read_imu_noise(kalibr)) == pytest.approx(noisy)
    docs = []
    for name, extra in (("own", []), ("noisy", ["--imu-calib", str(kalibr)])):
        r = runner.invoke(app, ["scale", "--poses", str(poses), "--imu", str(seq), "--out", str(tmp_path / name),
                                "--json", "--filters", "ekf,fixed-lag", *extra])  # fmt: skip
        assert r.exit_code == 0, r.output
        docs.append(json.loads(r.stdout)["filters"])
    for name in ("ekf", "fixed-lag"):
        assert docs[1][name]["sigma"] > 1.2 * docs[0][name]["sigma"], (name, docs)
        assert docs[1][name]["scale"] == pytest.approx(0.25, rel=0.05)
    kalibr.write_text("imu0:\n  gyroscope_noise_density: loud\n")
    r = runner.invoke(app, ["scale", "--poses", str(poses), "--imu", str(seq), "--out", str(tmp_path / "x"),
                            "--imu-calib", str(kalibr)])  # fmt: skip
    assert r.exit_code != 0 and "imu.yaml" in r.output and "gyroscope_noise_density" in r.output
