"""The gyroscope's rotation across a gap of frames (mono_slam.frontend.gyro), numerically,
and what it does for the tracker and the pose source."""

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
    base = replace(FrontendConfig(), backend=replace(FrontendConfig().backend, kind="none"))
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
