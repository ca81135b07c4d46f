"""The rotation prior (mono_slam.frontend.rotation_prior, Tracker.rotation_prior,
MonoSlamState.update_orientation): its solver, its tracker of pixels, its EKF update, and
the tracker under a hand's jerk with and without it."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mono_slam.datasets.sequence import open_sequence
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.eval.frontend import orientation_drift_deg
from mono_slam.frontend.backend import BackendConfig
from mono_slam.frontend.rotation_prior import chi2_3_quantile, follow, robust_rotation, shrink, wahba
from mono_slam.frontend.sources import FrontendConfig, run_source
from mono_slam.frontend.state import MonoSlamState
from mono_slam.frontend.tracker import TrackerConfig

NOISE = TrackerConfig()  # the noise and the inverse-depth prior the tracker gives the state

FOLLOW_TOL_PX = 0.2  # LK at half resolution on a texture shifted by whole pixels
ROBUST_TOL_RAD = 1e-3  # 0.5 mrad bearing noise, 30 % outliers
JERK_TRACKED = 0.99  # the jerk render: tracked fraction with the prior (without it: 0.6-0.8)
JERK_DRIFT_DEG = 3.0  # its orientation drift at the end with the prior (without it: about 100 deg)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 40))
def test_wahba_recovers_a_rotation_exactly(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    b = _unit(rng.normal(size=(n, 3)))
    assert np.allclose(wahba(b @ R.T, b), R, atol=1e-9)


@pytest.mark.parametrize("p", [0.01, 0.5, 0.9, 0.99, 0.9999])
def test_the_chi2_quantile_equals_scipys(p: float) -> None:
    from scipy.stats import chi2

    assert chi2_3_quantile(p) == pytest.approx(float(chi2.ppf(p, 3)), rel=1e-9)


def test_robust_rotation_ignores_outliers() -> None:
    rng = np.random.default_rng(1)
    R = Rotation.from_rotvec([0.05, -0.3, 0.1]).as_matrix()
    b = _unit(rng.normal(size=(40, 3)) + np.array([0.0, 0.0, 3.0]))
    a = _unit(b @ R.T + rng.normal(0, 5e-4, (40, 3)))
    bad = rng.choice(40, 12, replace=False)
    a[bad] = _unit(rng.normal(size=(12, 3)))
    R_hat, inl = robust_rotation(a, b, 3e-3, rng)
    assert not inl[bad].any() and inl.sum() >= 27
    assert Rotation.from_matrix(R_hat.T @ R).magnitude() < ROBUST_TOL_RAD
    # the plain solver is pulled away by the same outliers
    assert Rotation.from_matrix(wahba(a, b).T @ R).magnitude() > 10 * ROBUST_TOL_RAD


def test_follow_finds_a_shift_and_flags_what_it_cannot_follow() -> None:
    rng = np.random.default_rng(2)
    texture = cv2.GaussianBlur((rng.random((480, 640)) * 255).astype(np.uint8), (0, 0), 2.0)
    shifted = np.roll(texture, (-5, 17), axis=(0, 1))  # content moves 17 px right, 5 px up
    uv = np.column_stack([rng.uniform(100, 540, 30), rng.uniform(100, 380, 30)])
    uv_new, ok = follow(shrink(texture), shrink(shifted), uv)
    assert ok.mean() > 0.9
    assert np.abs(uv_new[ok] - uv[ok] - [17, -5]).max() < FOLLOW_TOL_PX
    _, ok_blank = follow(shrink(texture), shrink(np.zeros_like(texture)), uv)
    assert not ok_blank.any()


def _moving_state() -> MonoSlamState:
    s = MonoSlamState.at_rest()
    s.x[10:13] = [0.0, 0.5, 0.0]
    s.predict(0.05, NOISE.sigma_accel, NOISE.sigma_alpha)
    return s


def test_an_orientation_that_agrees_with_the_prediction_changes_nothing() -> None:
    s = _moving_state()
    x0, P0 = s.x.copy(), s.P.copy()
    nis = s.update_orientation(s.q.copy(), np.radians(0.2), min_nis=11.3)
    assert nis == pytest.approx(0.0, abs=1e-12)
    assert np.array_equal(s.x, x0) and np.array_equal(s.P, P0)


def test_an_orientation_that_disagrees_corrects_the_pose_and_the_angular_velocity() -> None:
    s = _moving_state()
    truth = Rotation.from_quat(s.q[[1, 2, 3, 0]]) * Rotation.from_rotvec([0.0, 0.06, 0.0])  # 3.4 deg more turn
    sigma_before = np.sqrt(s.P[11, 11])
    w_before = s.x[11]
    nis = s.update_orientation(truth.as_quat()[[3, 0, 1, 2]], np.radians(0.01), min_nis=11.3)
    assert nis > 11.3
    left = (Rotation.from_quat(s.q[[1, 2, 3, 0]]).inv() * truth).magnitude()
    assert left < 1e-3  # a precise measurement: the orientation moves to it
    assert s.x[11] > w_before + 0.3  # the extra turn is attributed to the angular velocity
    assert np.sqrt(s.P[11, 11]) < sigma_before
    assert np.all(np.linalg.eigvalsh(s.P) > -1e-12)


def _hand_turn(folder: Path, jerk_rad: float) -> Path:
    from mono_slam.datasets.synthetic.generate import render_motion
    from mono_slam.datasets.synthetic.motion import hand_turn

    return render_motion(folder, *hand_turn(2.4, 20.0, jerk_rad, duration_s=7.0), camera_rate_hz=20.0, workers=1)


def _orientation_drift_deg(seq_path: Path, traj: Trajectory) -> float:
    gt = open_sequence(seq_path).groundtruth_cam0()
    assert gt is not None
    return float(orientation_drift_deg(traj, gt)[-1])


@pytest.mark.slow
def test_a_hands_jerk_is_held_with_the_prior_and_lost_without_it(tmp_path: Path) -> None:
    seq = _hand_turn(tmp_path / "jerk", 0.2)
    out = {}
    for prior in (False, True):
        # without the prior, the 2008 tracker: the wider prediction of a missed frame holds this
        # jerk too (tracked 1.0, 0.6 deg; measured), so it is off in both runs here; and without
        # the gyroscope's rate, which holds it too (below): the prior is what a sequence without
        # an IMU has
        tracker = replace(TrackerConfig(), rotation_prior=prior, widen_below=0.0)
        cfg = FrontendConfig(tracker=tracker, backend=BackendConfig(kind="none"), gyro_frames=False)
        out[prior] = run_source(seq, tmp_path / f"out_{prior}", cfg)
    without, with_ = out[False], out[True]
    assert with_.tracked_fraction >= JERK_TRACKED
    assert _orientation_drift_deg(seq, with_.trajectory) < JERK_DRIFT_DEG
    assert any("corrected the prediction of" in ln and not ln.endswith(" 0 frames") for ln in with_.log)
    # the failure the prior fixes is there without it
    assert without.tracked_fraction < JERK_TRACKED or _orientation_drift_deg(seq, without.trajectory) > 10
    # the gyroscope's rate at every frame (the default with an IMU) holds the jerk without the prior
    tracker = replace(TrackerConfig(), rotation_prior=False, widen_below=0.0)
    gyro = run_source(seq, tmp_path / "out_gyro", FrontendConfig(tracker=tracker, backend=BackendConfig(kind="none")))
    assert gyro.tracked_fraction >= JERK_TRACKED
    assert _orientation_drift_deg(seq, gyro.trajectory) < JERK_DRIFT_DEG


def test_a_smooth_flight_is_tracked_as_without_the_prior(flight8: Path, tmp_path: Path) -> None:
    """Where the constant-velocity prediction holds the prior never fires, and the trajectory
    is the one the 2008 front end gives (its RANSAC draws from a stream of its own)."""
    runs = []
    for prior in (False, True):
        # without the prior, the 2008 tracker: the wider prediction of a missed frame holds this
        # jerk too (tracked 1.0, 0.6 deg; measured), so it is off in both runs here
        tracker = replace(TrackerConfig(), rotation_prior=prior, widen_below=0.0)
        cfg = FrontendConfig(tracker=tracker, backend=BackendConfig(kind="none"), gyro_frames=False)
        runs.append(run_source(flight8, tmp_path / f"out_{prior}", cfg))
    a, b = runs[0].trajectory, runs[1].trajectory
    assert "rotation prior: corrected the prediction of 0 frames" in runs[1].log
    assert np.array_equal(a.timestamps_ns, b.timestamps_ns)
    assert np.abs(a.positions - b.positions).max() < 1e-9


def test_with_the_gyroscope_s_rate_the_prior_runs_only_on_frames_without_it(
    flight8: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A frame whose angular velocity the gyroscope measured skips the prior (its prediction has
    the rotation already), unless ``prior_with_rate``: the prior measures the frames before the
    bias is known (the first 21) and no others."""
    from mono_slam.frontend.tracker import Tracker

    calls: list[int] = []
    measure = Tracker.measure_orientation

    def counted(self: Tracker, small: np.ndarray, visible: object) -> np.ndarray | None:
        calls.append(1)
        return measure(self, small, visible)  # type: ignore[arg-type]

    monkeypatch.setattr(Tracker, "measure_orientation", counted)
    counts = {}
    for with_rate in (False, True):
        calls.clear()
        tracker = replace(TrackerConfig(), widen_below=0.0, prior_with_rate=with_rate)
        res = run_source(
            flight8, tmp_path / f"out_{with_rate}", FrontendConfig(tracker=tracker, backend=BackendConfig(kind="none"))
        )
        counts[with_rate] = len(calls)
        n = len(res.trajectory.timestamps_ns)
    assert 0 < counts[False] <= 21 and counts[True] > n - 5, (counts, n)
