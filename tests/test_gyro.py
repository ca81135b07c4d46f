"""The gyroscope's rotation across a gap of frames and its rate at every frame
(mono_slam.frontend.gyro), numerically, and what they do for the tracker and the pose source."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from test_front_end_patches_ransac import CAM, known_map

from mono_slam.datasets.errors import ParseError
from mono_slam.datasets.sequence import open_sequence
from mono_slam.frontend.geometry import matrix_to_quat, quat_to_matrix
from mono_slam.frontend.gyro import GyroBridge, so3_exp, so3_log
from mono_slam.frontend.sources import FrontendConfig, run_source
from mono_slam.frontend.state import MonoSlamState
from mono_slam.frontend.tracker import TrackerConfig

RATE_HZ = 200.0
INTEGRAL_TOL_RAD = 1e-5  # 200 Hz samples of a smooth rate, midpoint rule, against a fine integral
# the median of 200 frame pairs with 0.05 deg of rotation noise per axis each: 0.0175 rad/s a
# pair, 0.0016 rad/s for the median (1.25 sigma / sqrt(n)); three of those
BIAS_TOL_RAD_S = 5e-3


def samples(rate, seconds: float = 4.0, bias: np.ndarray | None = None) -> GyroBridge:
    t = np.arange(0.0, seconds, 1.0 / RATE_HZ)
    w = np.array([rate(x) for x in t]) + (0.0 if bias is None else bias)
    return GyroBridge((t * 1e9).astype(np.int64), w, np.eye(3))


def smooth_rate(t: float) -> np.ndarray:
    return np.array([np.sin(2.0 * t), 0.5 * np.cos(3.0 * t), 0.3 + 0.2 * t])


def fine_integral(rate, t0: float, t1: float, steps: int = 20000) -> np.ndarray:
    R, h = np.eye(3), (t1 - t0) / steps
    for k in range(steps):
        R = R @ so3_exp(rate(t0 + (k + 0.5) * h) * h)
    return R


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3), st.floats(0.0, 3.0))
def test_log_undoes_exp_and_exp_matches_scipy(axis: list[float], angle: float) -> None:
    u = np.asarray(axis)
    if np.linalg.norm(u) < 1e-3:
        return
    w = angle * u / np.linalg.norm(u)
    np.testing.assert_allclose(so3_exp(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(so3_log(so3_exp(w)), w, atol=1e-9)


def test_a_constant_rate_integrates_to_its_exponential_between_samples() -> None:
    w = np.array([0.4, -1.1, 0.7])
    g = samples(lambda t: w)
    t0, t1 = int(0.1234e9), int(0.4567e9)  # neither on a sample
    np.testing.assert_allclose(g.body_rotation(t0, t1), so3_exp(w * (t1 - t0) * 1e-9), atol=1e-12)


def test_a_varying_rate_integrates_to_the_fine_integral() -> None:
    g = samples(smooth_rate)
    R = g.body_rotation(int(1.0021e9), int(1.3517e9))
    ref = fine_integral(smooth_rate, 1.0021, 1.3517)
    assert np.linalg.norm(so3_log(ref.T @ R)) < INTEGRAL_TOL_RAD


def test_the_camera_s_rotation_is_the_body_s_seen_through_the_extrinsics() -> None:
    bRc = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    g = replace(samples(lambda t: np.array([0.0, 0.0, 1.0])), bRc=bRc)  # a turn about the body's z
    c0Rc1 = g.camera_rotation(0, int(0.5e9))
    np.testing.assert_allclose(so3_log(c0Rc1), 0.5 * bRc.T @ np.array([0.0, 0.0, 1.0]), atol=1e-12)


def test_the_bias_is_found_from_frame_pairs_and_taken_out_of_a_gap() -> None:
    bias = np.array([0.02, -0.035, 0.01])
    g = samples(smooth_rate, seconds=12.0, bias=bias)
    rng = np.random.default_rng(4)
    assert np.all(g.bias == 0.0)  # no pairs yet: no bias
    for k in range(200):  # 20 Hz frame pairs whose rotation the camera measured, with noise
        t0, t1 = 0.05 * k, 0.05 * (k + 1)
        noise = so3_exp(rng.normal(0.0, np.radians(0.05), 3))
        g.observe(int(t0 * 1e9), int(t1 * 1e9), fine_integral(smooth_rate, t0, t1, 200) @ noise)
    assert np.abs(g.bias - bias).max() < BIAS_TOL_RAD_S
    t0, t1 = 10.2, 10.55  # a gap of 0.35 s: the bias turns it by 0.015 rad
    gap = fine_integral(smooth_rate, t0, t1)
    raw = np.linalg.norm(so3_log(gap.T @ g.body_rotation(int(t0 * 1e9), int(t1 * 1e9))))
    corrected = np.linalg.norm(so3_log(gap.T @ g.camera_rotation(int(t0 * 1e9), int(t1 * 1e9))))
    assert raw > 0.9 * (t1 - t0) * np.linalg.norm(bias)
    assert corrected < (t1 - t0) * BIAS_TOL_RAD_S * np.sqrt(3)


def test_the_bias_is_the_median_of_the_last_window_pairs_however_often_it_is_asked() -> None:
    """The pairs' biases are worked out when the bias is asked for and kept in a ring: asked at
    every pair, once at the end, or at random, it is the median of the last ``window`` pairs'
    own biases (each worked out alone, in the order they came)."""
    rng = np.random.default_rng(7)
    pairs = []
    for k in range(40):
        t0, t1 = 0.05 * k, 0.05 * (k + 1)
        pairs.append((int(t0 * 1e9), int(t1 * 1e9), so3_exp(rng.normal(0.0, 0.01, 3))))
    alone = samples(smooth_rate)
    own = np.array([alone._pair_bias(*p) for p in pairs])
    for ask in ("every", "end", "random"):
        g = GyroBridge(alone.t_ns, alone.gyro, alone.bRc, window=7, min_pairs=3)
        for n, p in enumerate(pairs, start=1):
            g.observe(*p)
            if ask == "every" or (ask == "random" and rng.random() < 0.3):
                np.testing.assert_array_equal(g.bias, np.median(own[max(n - 7, 0) : n], axis=0) if n >= 3 else 0.0)
        np.testing.assert_array_equal(g.bias, np.median(own[-7:], axis=0))


# the gap's turn (12 deg about a tilted axis) and what is left of the prediction's error after it
TURN_DEG, BRIDGED_PX = 12.0, 2.0


def test_the_gyroscope_s_turn_brings_the_prediction_to_the_features() -> None:
    tracker, points, _ = known_map(1)
    tracker.state.P[3:7, 3:7] = np.eye(4) * 0.05**2  # a long prediction: an uncertain orientation
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    turn = Rotation.from_rotvec(np.radians(TURN_DEG) * axis).as_matrix()
    truth = np.array([CAM.project((p @ turn)[None])[0] for p in points])  # the camera turned about its centre

    def error_px() -> float:
        v = tracker.predict_visible()
        uv = v.proj.uv[v.rows]
        return float(np.median(np.linalg.norm(uv - truth[v.rows], axis=1)))

    before = error_px()
    tracker.bridge(matrix_to_quat(np.eye(3)), turn, 0.3)
    assert before > 30.0 and error_px() < BRIDGED_PX
    assert np.degrees(np.linalg.norm(so3_log(quat_to_matrix(tracker.state.q).T @ turn))) < 0.3
    assert tracker.gyro_bridged == 1


def drop_frames(src: Path, dst: Path, gaps: list[range]) -> Path:
    """``src`` with the frames of ``gaps`` (indices into cam0/data.csv's rows) left out."""
    shutil.copytree(src, dst, symlinks=True)
    csv = dst / "mav0" / "cam0" / "data.csv"
    lines = csv.read_text().splitlines()
    out = [lines[0]] + [row for k, row in enumerate(lines[1:]) if not any(k in g for g in gaps)]
    csv.write_text("\n".join(out) + "\n")
    return dst


def test_the_pose_source_bridges_gaps_and_leaves_frames_without_one_as_they_were(flight8: Path,
                                                                                 tmp_path: Path) -> None:  # fmt: skip
    # the gyroscope across gaps alone: its rate at every frame has a test of its own below
    base = replace(FrontendConfig(), gyro_frames=False, backend=replace(FrontendConfig().backend, kind="none"))
    on, off = base, replace(base, gyro_gaps=False)
    # no gap: the gyroscope is never asked, the trajectory is the one without it
    a = run_source(flight8, tmp_path / "a", on).trajectory
    b = run_source(flight8, tmp_path / "b", off).trajectory
    np.testing.assert_array_equal(a.positions, b.positions)
    gaps = [range(100, 105), range(130, 134)]  # in the motion, 0.25 and 0.2 s
    dropped = drop_frames(flight8, tmp_path / "dropped", gaps)
    res = run_source(dropped, tmp_path / "c", on)
    assert any("gyroscope: bridged 2 gaps" in line for line in res.log)
    plain = run_source(dropped, tmp_path / "d", off)
    assert not any("gyroscope" in line for line in plain.log)
    first_gap = int(res.trajectory.timestamps_ns[99])  # the tracks agree up to the first gap
    n = int(np.searchsorted(res.trajectory.timestamps_ns, first_gap, side="right"))
    np.testing.assert_array_equal(res.trajectory.positions[:n], plain.trajectory.positions[:n])
    assert not np.array_equal(res.trajectory.positions, plain.trajectory.positions)


def test_an_imu_that_does_not_read_leaves_the_front_end_running_and_says_so(
    flight8: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a format that reads its IMU when asked (a bag streams it): a bad row is found then
    seq = open_sequence(flight8)
    bad = ParseError(flight8 / "mav0" / "imu0" / "data.csv", "w_RS_S_x: 'nan' is not a number", row=51)

    def unreadable(self: object) -> None:
        raise bad

    monkeypatch.setattr(type(seq), "imu", property(unreadable))
    cfg = replace(FrontendConfig(), end_s=2.0, backend=replace(FrontendConfig().backend, kind="none"))
    res = run_source(seq, tmp_path / "out", cfg)
    assert len(res.trajectory.timestamps_ns) > 0
    note = [line for line in res.log if line.startswith("gyroscope: not used")]
    assert len(note) == 1 and "data.csv:51" in note[0]


# a measured rate of 0.62 rad/s over 0.05 s: the update's first-order rotation against the
# exponential differs by O((w dt)^2 / 2) of 0.03 rad, below this
RATE_ROTATION_TOL_RAD = 1e-4


def test_a_measured_rate_turns_the_orientation_as_the_motion_model_does() -> None:
    """After a prediction from a known orientation with an uncertain angular velocity, an exact
    rate ``z`` sets the state's ``w`` to it and, through their covariance, the orientation to
    ``q0 Exp(z dt)``: the model's own rotation over the interval (eq. 1-2)."""
    state = MonoSlamState.at_rest(sigma_w=1.0)
    dt, z = 0.05, np.array([0.3, -0.5, 0.2])
    state.predict(dt, 4.0, 6.0)
    S = state.P[10:13, 10:13] + np.eye(3) * 1e-6**2
    nis = state.update_angular_rate(z, 1e-6)
    assert nis == pytest.approx(float(z @ np.linalg.solve(S, z)), rel=1e-6)
    np.testing.assert_allclose(state.x[10:13], z, atol=1e-6)
    angle = np.linalg.norm(so3_log(quat_to_matrix(state.q).T @ so3_exp(z * dt)))
    assert angle < RATE_ROTATION_TOL_RAD
    assert np.all(np.sqrt(np.diag(state.P[10:13, 10:13])) < 2e-6)  # the rate now known to its sigma


def test_the_rate_s_short_covariance_update_equals_the_joseph_form() -> None:
    """``update_angular_rate`` updates P as ``P - K S K^T``; the general update's Joseph form
    (``_correct``) gives the same state and covariance on a map of features."""
    rng = np.random.default_rng(4)
    a, cfg = MonoSlamState.at_rest(sigma_w=0.3), TrackerConfig()
    for _ in range(20):
        a.add_feature(rng.uniform([60, 60], [580, 420]), CAM, cfg.sigma_pixel, cfg.rho0, cfg.sigma_rho)
    a.predict(0.05, cfg.sigma_accel, cfg.sigma_alpha)
    b = MonoSlamState(a.x.copy(), a.P.copy())
    z, sigma = np.array([0.4, -0.2, 0.9]), 0.02
    nis = a.update_angular_rate(z, sigma)
    R = np.eye(3) * sigma**2
    nis_b = b._correct(z - b.x[10:13], b.P[:, 10:13].copy(), b.P[10:13, 10:13] + R, R)
    assert nis == pytest.approx(nis_b, rel=1e-12)
    np.testing.assert_allclose(a.x, b.x, atol=1e-12)
    np.testing.assert_allclose(a.P, b.P, atol=1e-12)
    np.testing.assert_array_equal(a.P, a.P.T)


# the camera's position error after 15 frames of a sudden 2 rad/s turn about its centre, the
# median over ten seeded maps (measured 0.023 m with the rate, 0.197 m without; the features'
# depths 2-5 m, unknown to the EKF)
TURN_POSITION_WITH_RATE_M, TURN_POSITION_WITHOUT_M = 0.05, 0.1


def sudden_turn(seed: int, with_rate: bool, rate: float = 2.0, frames: int = 15) -> float:
    """A map of 30 features of prior depth, the camera at rest, then turning about its centre at
    ``rate`` rad/s from one frame to the next: the EKF's position error at the end."""
    rng = np.random.default_rng(seed)
    cfg = TrackerConfig()
    state = MonoSlamState.at_rest()
    points = []
    for _ in range(30):
        uv = rng.uniform([60, 60], [580, 420])
        state.add_feature(uv, CAM, cfg.sigma_pixel, cfg.rho0, cfg.sigma_rho)
        ray = CAM.unproject(uv[None])[0]
        points.append(ray / np.linalg.norm(ray) * rng.uniform(2.0, 5.0))
    axis = np.array([0.2, 1.0, 0.1]) / np.linalg.norm([0.2, 1.0, 0.1])
    dt = 0.05
    for k in range(1, frames + 1):
        state.predict(dt, cfg.sigma_accel, cfg.sigma_alpha)
        if with_rate:  # the gyroscope's rate with 2 mrad/s of noise
            state.update_angular_rate(rate * axis + rng.normal(0.0, 0.002, 3), np.radians(cfg.gyro_rate_sigma_deg_s))
        wRc = Rotation.from_rotvec(rate * dt * k * axis).as_matrix()
        seen = np.array([CAM.project((p @ wRc)[None])[0] for p in points]) + rng.normal(0.0, 0.3, (30, 2))
        rows = np.flatnonzero(np.all((seen > 10) & (seen < [CAM.width - 10, CAM.height - 10]), axis=1))
        proj = state.project_batch(CAM)
        R = np.eye(2 * rows.size) * cfg.sigma_pixel**2
        state.update_features((seen[rows] - proj.uv[rows]).ravel(), proj, rows, R)
    return float(np.linalg.norm(state.r))  # it never moved


def test_with_the_gyroscope_s_rate_a_sudden_turn_is_not_taken_for_translation() -> None:
    """The mechanism behind the fast turns that lost the map's scale (docs/frontend.md, "Fast
    turns"): from image motion alone the EKF explains a turn it did not predict partly by a
    translation, which the features of prior depth allow; the measured rate leaves it none."""
    with_rate = np.median([sudden_turn(seed, True) for seed in range(10)])
    without = np.median([sudden_turn(seed, False) for seed in range(10)])
    assert with_rate < TURN_POSITION_WITH_RATE_M < TURN_POSITION_WITHOUT_M < without


def test_the_pose_source_measures_the_rate_at_every_frame_once_the_bias_is_known(flight8: Path,
                                                                                tmp_path: Path) -> None:  # fmt: skip
    base = replace(FrontendConfig(), backend=replace(FrontendConfig().backend, kind="none"))
    assert base.gyro_frames  # the default
    res = run_source(flight8, tmp_path / "a", base)
    plain = run_source(flight8, tmp_path / "b", replace(base, gyro_frames=False)).trajectory
    n = len(res.trajectory.timestamps_ns)
    # no gap: every frame after the first 20 pairs (the bias's min_pairs) and the first frame
    line = [x for x in res.log if x.startswith("gyroscope:")]
    assert len(line) == 1 and f"measured the angular velocity at {n - 21} frames, bridged 0 gaps" in line[0]
    # before the bias is known the rate is not used: the frames so far are those without it
    np.testing.assert_array_equal(res.trajectory.positions[:21], plain.positions[:21])
    assert not np.array_equal(res.trajectory.positions, plain.positions)
