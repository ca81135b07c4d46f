"""The MonoSLAM loop on the real V1_01_easy frames, where the MAV stands still."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datasets.euroc import open_sequence
from mono_slam.tracker import Tracker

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


def test_slam_command_writes_outputs_and_skips_bad_frames(euroc_root: Path, tmp_path: Path) -> None:
    import shutil

    from typer.testing import CliRunner

    from datasets.trajio import read_tum
    from mono_slam.cli import app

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
