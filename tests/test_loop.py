"""Loop closure (mono_slam.frontend.loop): the similarity's verification, the Sim(3) pose graph,
the descriptors' place recognition."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from testkit import look_at

from mono_slam.datasets.camera import PinholeRadtan
from mono_slam.datasets.sequence import open_sequence
from mono_slam.frontend.loop import LoopConfig, LoopDetector, Sim3, View, bend_chain, verify

SIM3_TOL = 1e-9  # algebra: exact but for rounding
RECOVER_TOL = 1e-3  # a similarity from pairs with 0.3 px of noise: rotation (rad), relative scale, position (m)
BENT_END_TOL_M = 1e-3  # the pose graph puts the loop's new keyframe where the loop edge says
CAMERA = PinholeRadtan(458.0, 457.0, 367.0, 248.0, 752, 480)


def _sim3(rng: np.random.Generator, scale: float = 1.0) -> Sim3:
    return Sim3(Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 2, 3), scale)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.2, 5.0))
def test_sim3_composes_and_inverts(seed: int, s: float) -> None:
    rng = np.random.default_rng(seed)
    A, B = _sim3(rng, s), _sim3(rng, 1.0 / s)
    x = rng.normal(size=(5, 3))
    np.testing.assert_allclose((A @ B)(x), A(B(x)), atol=SIM3_TOL * 100)
    np.testing.assert_allclose(A.inverse()(A(x)), x, atol=SIM3_TOL * 100)


def _pixels(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    p_c = (p - T[:3, 3]) @ T[:3, :3]
    return np.column_stack(
        [CAMERA.fx * p_c[:, 0] / p_c[:, 2] + CAMERA.cx, CAMERA.fy * p_c[:, 1] / p_c[:, 2] + CAMERA.cy]
    )


def _two_visits(seed: int, n: int = 40):  # type: ignore[no-untyped-def]
    """Points in front of two cameras of one place; the second visit's chain drifted by a
    known similarity ``drift`` (its points and camera are ``drift`` of the true ones)."""
    rng = np.random.default_rng(seed)
    target = np.array([4.0, 0.0, 1.0])
    pts = target + rng.uniform(-1.5, 1.5, (n, 3))
    T_old = look_at(np.array([0.0, 0.0, 1.0]), target)
    T_new_true = look_at(np.array([0.2, 0.3, 1.1]), target)
    drift = Sim3(Rotation.from_rotvec([0.0, 0.0, 0.08]).as_matrix(), np.array([0.4, -0.3, 0.05]), 1.12)
    x_new = drift(pts) + rng.normal(0, 0.002, (n, 3))  # the new chain's estimate of the points
    T_new = (drift @ Sim3.from_pose(T_new_true)).pose()  # its camera, in its chain
    uv_new = _pixels(T_new_true, pts) + rng.normal(0, 0.3, (n, 2))
    uv_old = _pixels(T_old, pts) + rng.normal(0, 0.3, (n, 2))
    return pts, x_new, View(T_new, uv_new), View(T_old, uv_old), drift


def test_verify_recovers_the_similarity_with_outliers() -> None:
    pts, x_new, new, old, drift = _two_visits(0)
    rng = np.random.default_rng(1)
    y_old = pts.copy()
    bad = rng.choice(len(pts), 12, replace=False)  # 30 % wrong matches
    y_old[bad] = y_old[rng.permutation(bad)] + rng.normal(0, 0.5, (len(bad), 3))
    v = verify(CAMERA, x_new, y_old, new, old, LoopConfig(), np.random.default_rng(2))
    assert v.S is not None, v.why
    truth = drift.inverse()  # maps the new chain onto the old visit's
    assert np.linalg.norm(Rotation.from_matrix(v.S.R @ truth.R.T).as_rotvec()) < RECOVER_TOL
    assert abs(v.S.s / truth.s - 1.0) < RECOVER_TOL
    assert np.abs(v.S(x_new[~v.inliers].mean(axis=0)) - truth(x_new[~v.inliers].mean(axis=0))).max() < 10 * RECOVER_TOL
    assert not v.inliers[bad].any() and v.inliers.sum() >= len(pts) - len(bad) - 2


def test_verify_rejects_a_wrong_place() -> None:
    """The old visit's pixels and points are those of another place (a wrong candidate's
    features, matched by chance): no similarity explains them both ways."""
    pts, x_new, new, old, _ = _two_visits(3)
    rng = np.random.default_rng(4)
    order = rng.permutation(len(pts))
    wrong = View(old.sTc, old.uv[order])
    v = verify(CAMERA, x_new, pts[order], new, wrong, LoopConfig(), np.random.default_rng(5))
    assert v.S is None and ("explained" in v.why or "three" in v.why), v.why


def test_verify_rejects_too_few_matches() -> None:
    pts, x_new, new, old, _ = _two_visits(6, n=4)
    v = verify(CAMERA, x_new, pts, new, old, LoopConfig(min_inliers=5), np.random.default_rng(0))
    assert v.S is None and "fewer than 5" in v.why


def _drifted_chain(n: int, step_scale: float, seed: int = 0) -> tuple[list[Sim3], list[Sim3]]:
    """A chain of keyframe poses along three quarters of a circle (the truth) and its estimate
    whose every step is ``step_scale`` too long and turned by a little: drift that grows
    along it."""
    rng = np.random.default_rng(seed)
    truth = []
    for k in range(n):
        a = 1.5 * np.pi * k / (n - 1)
        T = look_at(np.array([2 * np.cos(a), 2 * np.sin(a), 1.0]), np.array([4 * np.cos(a), 4 * np.sin(a), 1.0]))
        truth.append(Sim3.from_pose(T))
    est = [truth[0]]
    for k in range(1, n):
        step = truth[k - 1].inverse() @ truth[k]
        turn = Rotation.from_rotvec(rng.normal(0, 0.004, 3)).as_matrix()
        est.append(est[-1] @ Sim3(turn @ step.R, step_scale * step.t, 1.0))
    return truth, est


def test_the_pose_graph_closes_a_drifted_loop() -> None:
    truth, est = _drifted_chain(30, 1.05)
    loop = truth[-1] @ est[-1].inverse()  # maps the drifted chain's last keyframe onto the truth's
    G = bend_chain(est, loop)
    bent = [g @ P for g, P in zip(G, est, strict=True)]
    assert np.allclose(G[0].R, np.eye(3)) and np.linalg.norm(G[0].t) < 1e-6
    assert np.linalg.norm(bent[-1].t - truth[-1].t) < BENT_END_TOL_M
    before = np.array([np.linalg.norm(P.t - T.t) for P, T in zip(est, truth, strict=True)])
    after = np.array([np.linalg.norm(P.t - T.t) for P, T in zip(bent, truth, strict=True)])
    assert after.mean() < 0.7 * before.mean() and after.max() < before.max()  # the whole chain moves towards the truth


def test_an_identity_loop_bends_nothing() -> None:
    _, est = _drifted_chain(12, 1.0, seed=2)
    for G in bend_chain(est, Sim3.identity()):
        assert np.allclose(G.R, np.eye(3), atol=1e-7) and np.linalg.norm(G.t) < 1e-6 and abs(G.s - 1) < 1e-7


def _texture(seed: int) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur((rng.random((480, 752)) * 255).astype(np.uint8), (0, 0), 2.0)


def test_a_place_is_recognised_and_a_new_one_is_not() -> None:
    """Features seen long ago are matched by their descriptors at a shifted view of the same
    image; on another image nothing gets the votes."""
    rng = np.random.default_rng(0)
    image = _texture(1)
    det = LoopDetector(LoopConfig(min_gap_keyframes=5))
    old_px = {i: rng.uniform([40, 40], [712, 440]) for i in range(60)}
    det.remember(det.describe(image, old_px))
    seen_by = {i: [0] for i in old_px}
    shift = np.array([3.0, -2.0])
    moved = np.roll(np.roll(image, -2, axis=0), 3, axis=1)  # the same place, 3 px right and 2 px up
    new_px = {100 + i: old_px[i] + shift for i in range(0, 60, 2)}
    m = det.candidate(det.describe(moved, new_px), seen_by, newest=10)
    assert m is not None and m.keyframe == 0
    right = sum(j == i - 100 for i, j in m.pairs)
    assert right >= 0.9 * len(new_px) and right == len(m.pairs)
    other = {200 + i: p for i, p in list(old_px.items())[:30]}
    assert det.candidate(det.describe(_texture(2), other), seen_by, newest=10) is None
    # too recent: the keyframe is inside the gap
    assert det.candidate(det.describe(moved, new_px), seen_by, newest=4) is None


@pytest.mark.parametrize("bad", ["min_gap_keyframes", "ratio", "min_confirmed"])
def test_the_loop_config_refuses_out_of_range_values(bad: str) -> None:
    from mono_slam.app.config import Config, with_overrides
    from mono_slam.datasets.errors import MonoSlamError

    value = {"min_gap_keyframes": 0, "ratio": 1.5, "min_confirmed": 0}[bad]
    with pytest.raises(MonoSlamError, match=bad):
        with_overrides(Config(), {f"frontend.backend.loop.{bad}": value})


# ----------------------------------------------------------------------------- on a rendered loop
LOOP_END_TOL_M = 0.03  # the loop's end, aligned on its 2-10 s (eval.frontend.end_error_m): 5.0 cm without it
LOOP_GAIN = 0.7  # and at most this fraction of the end error without it


def _circle_run(seq: Path, out: Path, loop: bool, end_s: float | None = None):  # type: ignore[no-untyped-def]
    """The default back end with its map of retired points not searched at each keyframe
    (with it, this render's revisit is tied by that search alone: 0.5 cm at the end), so that
    the loop closure is what ties the revisit."""
    from mono_slam.frontend.backend import BackendConfig
    from mono_slam.frontend.pointmap import RedetectConfig
    from mono_slam.frontend.sources import FrontendConfig, run_source

    backend = BackendConfig(redetect=RedetectConfig(enabled=False), loop=LoopConfig(enabled=loop))
    return run_source(seq, out, FrontendConfig(end_s=end_s, backend=backend))


@pytest.mark.slow
def test_a_flight_that_returns_to_its_start_closes_the_loop(circle: Path, tmp_path: Path) -> None:
    from mono_slam.eval.frontend import end_error_m, frontend_accuracy

    gt = open_sequence(circle).groundtruth_cam0()
    assert gt is not None
    before = _circle_run(circle, tmp_path / "open", loop=False)
    after = _circle_run(circle, tmp_path / "closed", loop=True)
    closed = [ln for ln in after.log if "loop closed" in ln]
    assert closed, after.log
    assert after.health is not None and after.health["loops_closed"] == len(closed)  # metrics.json says it too
    e_before, e_after = end_error_m(before.trajectory, gt), end_error_m(after.trajectory, gt)
    assert e_after < LOOP_END_TOL_M and e_after < LOOP_GAIN * e_before, (e_before, e_after)
    a = frontend_accuracy(before.trajectory, gt, before.tracked_fraction)
    b = frontend_accuracy(after.trajectory, gt, after.tracked_fraction)
    assert b.ate_rmse_m <= a.ate_rmse_m  # the whole trajectory no worse for the bend


@pytest.mark.slow
def test_a_flight_that_never_comes_back_accepts_no_loop(circle: Path, tmp_path: Path) -> None:
    """The same circle cut at 22 s (0.8 of a turn: every place seen once): place recognition
    runs at every keyframe past the gap, and no loop is accepted."""
    run = _circle_run(circle, tmp_path / "arc", loop=True, end_s=22.0)
    line = next(ln for ln in run.log if "loops closed" in ln)
    assert " 0 loops closed" in line, line
    assert run.health is not None and run.health["loops_closed"] == 0
    keyframes = int(line.split("back end: ")[1].split(" keyframes")[0])
    assert keyframes > LoopConfig().min_gap_keyframes + 10  # candidates were looked for
