"""The MonoSLAM loop on the real V1_01_easy frames, where the MAV stands still."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mono_slam.datasets.sequence import open_sequence
from mono_slam.frontend.tracker import Tracker

pytestmark = pytest.mark.realdata

REST_DRIFT_MAX = 0.1  # SLAM units; features start at depth 1 / rho0 = 10 units: 1 % of the scene depth


def test_resting_camera_stays_put_and_keeps_its_features(euroc_root: Path) -> None:
    seq = open_sequence(euroc_root / "V1_01_easy_micro")
    tr = Tracker(seq.cam0.sensor.model)
    positions, inlier_fraction = [], []
    for k in range(seq.cam0.frames):
        st = tr.process(int(seq.cam0.timestamps[k]), seq.cam0.image(k))
        positions.append(tr.pose()[0])
        if st.visible:
            inlier_fraction.append((st.inliers + st.rescued) / st.visible)
    p = np.array(positions)
    assert np.all(np.isfinite(tr.state.P)) and np.all(np.isfinite(p))
    assert np.abs(p - p[0]).max() < REST_DRIFT_MAX
    assert np.median(inlier_fraction) > 0.8
    assert len(tr.state.features) >= 30


REST_TURN_MAX_DEG = 0.5  # the orientation's largest change from the first frame (measured 0.23)


def test_the_real_gyroscope_s_rate_at_every_frame_keeps_the_resting_camera_put(euroc_root: Path,
                                                                              tmp_path: Path) -> None:  # fmt: skip
    """The pose source with the real IMU (its bias about 0.08 rad/s, found from the first 20 frame
    pairs): the rate is measured at every frame after them and the camera neither moves nor turns."""
    from scipy.spatial.transform import Rotation

    from mono_slam.frontend.backend import BackendConfig
    from mono_slam.frontend.sources import FrontendConfig, run_source

    cfg = FrontendConfig(backend=BackendConfig(kind="none"))
    res = run_source(euroc_root / "V1_01_easy_micro", tmp_path / "out", cfg)
    n = len(res.trajectory.timestamps_ns)
    assert n == 95 and any(f"measured the angular velocity at {n - 21} frames" in line for line in res.log)
    p, q = res.trajectory.positions, Rotation.from_quat(res.trajectory.quaternions)
    assert np.abs(p - p[0]).max() < REST_DRIFT_MAX
    assert np.degrees((q[0].inv() * q).magnitude()).max() < REST_TURN_MAX_DEG


def test_slam_command_writes_outputs_and_skips_bad_frames(euroc_root: Path, tmp_path: Path) -> None:
    import shutil

    from typer.testing import CliRunner

    from mono_slam.app.cli import app
    from mono_slam.datasets.trajio import read_tum

    seq = tmp_path / "v101"
    shutil.copytree(euroc_root / "V1_01_easy_micro", seq)
    for p in seq.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    images = sorted((seq / "mav0/cam0/data").iterdir())
    images[5].write_bytes(b"not a png")
    images[9].unlink()
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["slam", str(seq), "--out", str(out), "--end", "2.0"])
    assert r.exit_code == 0, r.output
    traj = read_tum(out / "trajectory.tum")
    assert len(traj) == 41 - 2  # 41 frames in the first 2 s, two bad ones skipped
    assert "skipped" in r.stderr and "does not decode" in r.stderr
    rows = (out / "frames.csv").read_text().splitlines()
    assert len(rows) == 1 + len(traj) and (out / "map.csv").is_file()


def test_slam_reads_the_front_end_from_a_config_and_its_options_override_it(euroc_root: Path, tmp_path: Path) -> None:
    """``slam --config``: the file's ``frontend`` section (here every second frame up to 1 s),
    the command line's ``--end`` over it; an unknown key is one line naming the file."""
    from typer.testing import CliRunner

    from mono_slam.app.cli import app
    from mono_slam.datasets.trajio import read_tum

    seq = euroc_root / "V1_01_easy_micro"
    cfg = tmp_path / "c.yaml"
    cfg.write_text("frontend:\n  end_s: 1.0\n  every: 2\n")
    r = CliRunner().invoke(app, ["slam", str(seq), "--out", str(tmp_path / "a"), "--config", str(cfg)])
    assert r.exit_code == 0, r.output
    assert len(read_tum(tmp_path / "a" / "trajectory.tum")) == 11  # every second frame of 20 Hz, 0-1 s
    r = CliRunner().invoke(app, ["slam", str(seq), "--out", str(tmp_path / "b"), "--config", str(cfg), "--end", "2.0"])
    assert r.exit_code == 0, r.output
    assert len(read_tum(tmp_path / "b" / "trajectory.tum")) == 21
    cfg.write_text("frontend:\n  tracker:\n    no_such_key: 1\n")
    r = CliRunner().invoke(app, ["slam", str(seq), "--out", str(tmp_path / "c"), "--config", str(cfg)])
    assert r.exit_code != 0 and "no_such_key" in r.output and str(cfg) in r.output and "Traceback" not in r.output


# Named tolerances for the real moving sequences (issue 4 aims at every frame tracked and
# ATE < 3 % of the path). Measured 2026-12-24 over RANSAC seeds 0-5: TUM median 2.9 %
# (2.2-5.5 %, seed 0 the worst), KITTI median 0.39 % (0.27-1.20 %), every frame tracked.
REAL_TRACKED_MIN = 0.95
REAL_ATE_MAX_PERCENT = {"TUM_fr2_desk": 8.0, "KITTI_00_f100": 3.0}


@pytest.mark.parametrize("name", sorted(REAL_ATE_MAX_PERCENT))
def test_real_moving_sequences_are_tracked(realseq_root: Path, tmp_path: Path, name: str) -> None:
    from mono_slam.eval.frontend import frontend_accuracy
    from mono_slam.frontend.slam import run_slam

    path = realseq_root / name
    r = run_slam(path, tmp_path / "out")
    acc = frontend_accuracy(r.trajectory, open_sequence(path).groundtruth_cam0(), r.tracked_fraction)
    assert acc.matched == 20 and not r.reinitialised
    assert acc.tracked_fraction >= REAL_TRACKED_MIN
    assert acc.ate_percent <= REAL_ATE_MAX_PERCENT[name], acc


@pytest.mark.slow
def test_the_back_end_makes_no_seed_of_the_real_forward_driving_clip_worse(realseq_root: Path, tmp_path: Path) -> None:
    """Issue 20: real footage no worse with the back end than without. Measured 2026-12-24
    over RANSAC seeds 0-5 (``benchmarks/bench_frontend.py --real``): 0.020-0.089 m against the
    EKF alone's 0.047-0.104 (seed 1 was 0.141 against 0.104: the early map's first frame and
    a final bundle adjustment skipped on a map this short, docs/frontend.md)."""
    from dataclasses import replace

    from mono_slam.eval.frontend import frontend_accuracy
    from mono_slam.frontend.backend import BackendConfig
    from mono_slam.frontend.slam import run_slam
    from mono_slam.frontend.tracker import TrackerConfig

    path = realseq_root / "KITTI_00_f100"
    gt = open_sequence(path).groundtruth_cam0()
    for seed in range(6):
        ate = {}
        for kind in ("window", "none"):
            r = run_slam(path, tmp_path / f"{seed}-{kind}", cfg=replace(TrackerConfig(), seed=seed),
                         backend=replace(BackendConfig(), kind=kind))  # fmt: skip
            ate[kind] = frontend_accuracy(r.trajectory, gt, r.tracked_fraction).ate_rmse_m
        assert ate["window"] <= ate["none"], (seed, ate)


SHORT_TRACKED_MIN = 0.95
SHORT_ATE_MAX_PERCENT = 1.5  # measured 0.54 % (seed 3, 8 s, 8 m of path)


@pytest.mark.slow
def test_rendered_flight_matches_ground_truth_after_sim3(flight8: Path, tmp_path: Path) -> None:
    from mono_slam.eval.frontend import frontend_accuracy
    from mono_slam.frontend.slam import run_slam

    seq = flight8
    r = run_slam(seq, tmp_path / "out")
    acc = frontend_accuracy(r.trajectory, open_sequence(seq).groundtruth_cam0(), r.tracked_fraction)
    assert acc.tracked_fraction >= SHORT_TRACKED_MIN
    assert acc.ate_percent <= SHORT_ATE_MAX_PERCENT, acc


def test_overlay_images_and_video(euroc_root: Path, tmp_path: Path) -> None:
    import cv2

    from mono_slam.frontend.slam import run_slam

    r = run_slam(euroc_root / "V1_01_easy_micro", tmp_path / "out", end_s=0.5, video=tmp_path / "v.mp4",
                 overlay_dir=tmp_path / "ov")  # fmt: skip
    pngs = sorted((tmp_path / "ov").glob("*.png"))
    assert len(pngs) == len(r.stats) == 11
    img = cv2.imread(str(pngs[-1]))
    assert img.shape == (480, 752, 3) and (img[..., 1].astype(int) - img[..., 0]).max() > 100  # green marks
    cap = cv2.VideoCapture(str(tmp_path / "v.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 11
    assert not list(tmp_path.glob(".v.*"))  # no temporary left behind
