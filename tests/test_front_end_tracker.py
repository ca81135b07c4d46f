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
