"""The keyframe bundle adjustment behind the EKF (mono_slam.frontend.backend)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mono_slam.datasets.formats.euroc import EUROC_CAM0
from mono_slam.frontend.backend import BackendConfig, KeyframeBackend
from mono_slam.frontend.patches import Patch
from mono_slam.frontend.tracker import Retired

POSE_TOL_M = 0.01  # keyframe positions after the bundle adjustment (0.5 px at 2 m: about 2-5 mm; input 3 cm)
OUTLIER_MOVE_M = 1e-3  # how far one 40 px outlier observation may move any keyframe


def _scene(seed: int = 0, n_frames: int = 12):  # type: ignore[no-untyped-def]
    """A camera sliding sideways 5 cm a frame past 150 points about 2 m ahead."""
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-1.5, 1.5, 150), rng.uniform(-1.0, 1.0, 150), rng.uniform(1.5, 3.0, 150)])
    poses = []
    for k in range(n_frames):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("y", 0.01 * k).as_matrix()
        T[:3, 3] = [0.05 * k, 0.01 * np.sin(k), 0.0]
        poses.append(T)
    return rng, pts, poses


def _observe(T: np.ndarray, pts: np.ndarray, rng: np.random.Generator, noise_px: float) -> dict[int, np.ndarray]:
    pc = (pts - T[:3, 3]) @ T[:3, :3]  # camera frame
    uv = EUROC_CAM0.project(pc) + rng.normal(0, noise_px, (len(pts), 2))
    ok = (pc[:, 2] > 0.1) & EUROC_CAM0.in_image(uv, 5)
    return {int(i): uv[i] for i in np.flatnonzero(ok)}


def _perturbed(T: np.ndarray, rng: np.random.Generator, m: float, rad: float) -> tuple[np.ndarray, np.ndarray]:
    r = T[:3, 3] + rng.normal(0, m, 3)
    q = (Rotation.from_matrix(T[:3, :3]) * Rotation.from_rotvec(rng.normal(0, rad, 3))).as_quat()
    return r, q[[3, 0, 1, 2]]


def _run(outlier: bool = False, seed: int = 0) -> tuple[KeyframeBackend, list[np.ndarray], list[np.ndarray]]:
    rng, pts, poses = _scene(seed)
    be = KeyframeBackend(EUROC_CAM0, BackendConfig(kind="window", window=12, fixed=2, parallax=0.0))
    given = []
    for k, T in enumerate(poses):
        obs = _observe(T, pts, rng, 0.5)
        if outlier and k == 6:
            first = next(iter(obs))
            obs[first] = obs[first] + 40.0
        # the first two poses exact (they hold the gauge); the rest perturbed by 3 cm / 1 deg
        r, q = (T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat()[[3, 0, 1, 2]]) if k < 2 else \
            _perturbed(T, rng, 0.03, np.radians(1.0))  # fmt: skip
        given.append(r)
        guesses = {i: pts[i] + rng.normal(0, 0.05, 3) for i in obs}
        be.add_frame(k * 50_000_000, r, q, obs, guesses)
    return be, poses, given


def test_the_keys_are_gtsam_s_symbols() -> None:
    import gtsam

    from mono_slam.frontend.backend import _point_key, _pose_key

    for i in (0, 1, 37, 123_456, 2**40 + 5):
        assert _pose_key(i) == gtsam.symbol("x", i) and _point_key(i) == gtsam.symbol("l", i)


def test_bundle_adjustment_recovers_perturbed_keyframes() -> None:
    be, truth, given = _run()
    assert len(be.keyframes) == len(truth) and be.solves > 0
    refined = np.array([kf.sTc[:3, 3] for kf in be.keyframes])
    true_r = np.array([T[:3, 3] for T in truth])
    err_after = np.linalg.norm(refined - true_r, axis=1)
    err_before = np.linalg.norm(np.array(given) - true_r, axis=1)
    assert err_after.max() < POSE_TOL_M
    assert np.mean(err_after[2:]) < 0.2 * np.mean(err_before[2:])  # much better than the perturbed input


def test_the_oldest_keyframes_hold_the_gauge() -> None:
    be, truth, _ = _run()
    for kf, T in zip(be.keyframes[:2], truth[:2], strict=True):
        np.testing.assert_allclose(kf.sTc, T, atol=1e-6)


def test_an_outlier_observation_does_not_move_the_solution() -> None:
    clean, _, _ = _run(outlier=False)
    dirty, _, _ = _run(outlier=True)
    a = np.array([kf.sTc[:3, 3] for kf in clean.keyframes])
    b = np.array([kf.sTc[:3, 3] for kf in dirty.keyframes])
    assert np.abs(a - b).max() < OUTLIER_MOVE_M


def test_the_window_s_kept_factors_give_the_same_solves_and_only_the_window_keeps_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Each keyframe keeps its projection factors while it is in the window, so that the next
    solve adds them without building them: the solves must be those of factors built anew each
    time, to the bit, and the keyframes that left the window must hold none."""

    def run() -> KeyframeBackend:
        rng, pts, poses = _scene(3, n_frames=20)
        be = KeyframeBackend(EUROC_CAM0, BackendConfig(kind="window", window=8, fixed=2, parallax=0.0))
        for k, T in enumerate(poses):
            obs = _observe(T, pts, rng, 0.5)
            r, q = _perturbed(T, rng, 0.03 if k >= 2 else 0.0, np.radians(1.0) if k >= 2 else 0.0)
            be.add_frame(k * 50_000_000, r, q, obs, {i: pts[i] + rng.normal(0, 0.05, 3) for i in obs})
        return be

    kept = run()
    assert kept.solves > 10 and len(kept.keyframes) == 20
    holding = [k for k, kf in enumerate(kept.keyframes) if kf.factors]
    assert holding == list(range(12, 20))  # the last window's 8
    graph = KeyframeBackend._graph
    monkeypatch.setattr(KeyframeBackend, "_graph", lambda self, *a, cache=False, **kw: graph(self, *a, **kw))
    built = run()
    assert not any(kf.factors for kf in built.keyframes)
    for a, b in zip(kept.keyframes, built.keyframes, strict=True):
        np.testing.assert_array_equal(a.sTc, b.sTc)


@pytest.mark.slow
def test_the_ekf_alone_is_unchanged_by_the_back_end_and_the_back_end_is_better(flight8: Path, tmp_path: Path) -> None:
    """--backend none gives the EKF's trajectory; with the back end on, the EKF's own poses are
    the same to 1e-9 (nothing is fed back) and the output's ATE after Sim(3) is lower."""
    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.eval.frontend import frontend_accuracy
    from mono_slam.frontend.sources import FrontendConfig, run_source

    seq = open_sequence(flight8)
    gt = seq.groundtruth_cam0()
    alone = run_source(seq, tmp_path / "none", FrontendConfig(backend=BackendConfig(kind="none")))
    both = run_source(seq, tmp_path / "window", FrontendConfig(backend=BackendConfig(kind="window")))
    assert both.trajectory_ekf is not None  # type: ignore[attr-defined]
    np.testing.assert_allclose(both.trajectory_ekf.positions, alone.trajectory.positions, atol=1e-9, rtol=0)  # type: ignore[attr-defined]
    np.testing.assert_array_equal(both.trajectory.timestamps_ns, alone.trajectory.timestamps_ns)
    a = frontend_accuracy(alone.trajectory, gt, alone.tracked_fraction)
    b = frontend_accuracy(both.trajectory, gt, both.tracked_fraction)
    assert b.ate_rmse_m <= a.ate_rmse_m


# ----------------------------------------------------------------------------- retired points
REVISIT_TOL_M = 0.01  # a revisiting keyframe tied to the first visit's points (its EKF pose 8 cm off)


def _dummy_patch() -> Patch:
    return Patch(np.zeros((15, 15), np.float32), np.array([7, 7]), 5, 7, np.tile([0.0, 0.0, 1.0], (5, 1)),
                 np.zeros(3), np.eye(3))  # fmt: skip


def _revisit(anchors: bool) -> tuple[KeyframeBackend, np.ndarray]:
    """Twelve keyframes past the points, the first four's points retired, then two frames back
    at the start whose EKF poses have drifted 8 cm, seeing the same points as new features
    (new ids) and, with ``anchors``, the retired points found again (their true pixels)."""
    rng, pts, poses = _scene(0)
    be = KeyframeBackend(EUROC_CAM0, BackendConfig(kind="window", window=12, fixed=3, parallax=0.0))
    first_seen: set[int] = set()
    for k, T in enumerate(poses):
        obs = _observe(T, pts, rng, 0.5)
        if k < 4:
            first_seen |= set(obs)
        r, q = T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat()[[3, 0, 1, 2]]
        be.add_frame(k * 50_000_000, r, q, obs, {i: pts[i] + rng.normal(0, 0.02, 3) for i in obs})
    be.retire([Retired(i, _dummy_patch(), pts[i], True) for i in first_seen])
    assert len(be.retired) > 10
    drift = np.array([0.08, 0.0, 0.0])
    true_back = []
    for j, x in enumerate((0.02, 0.06)):
        T = poses[0].copy()
        T[:3, 3] = [x, 0.0, 0.0]
        true_back.append(T[:3, 3].copy())
        obs = _observe(T, pts, rng, 0.5)
        found = {i: uv for i, uv in obs.items() if i in be.retired}
        new = {10_000 + i: uv for i, uv in obs.items()}  # the EKF's new features at the same points
        guesses = {10_000 + i: pts[i] + drift for i in obs}  # in the EKF's drifted frame
        be.retired.search = (lambda *a, f=found, **k: dict(f)) if anchors else (lambda *a, **k: {})  # type: ignore[method-assign]
        q = Rotation.from_matrix(T[:3, :3]).as_quat()[[3, 0, 1, 2]]
        be.add_frame((20 + j) * 50_000_000, T[:3, 3] + drift, q, new, guesses, image=np.zeros((480, 752), np.uint8))
    return be, np.array(true_back)


def test_retired_points_found_again_tie_a_revisit_to_the_first_visit() -> None:
    tied, truth = _revisit(anchors=True)
    loose, _ = _revisit(anchors=False)
    assert tied.revisits > 20 and loose.revisits == 0
    err_tied = np.linalg.norm(np.array([kf.sTc[:3, 3] for kf in tied.keyframes[-2:]]) - truth, axis=1)
    err_loose = np.linalg.norm(np.array([kf.sTc[:3, 3] for kf in loose.keyframes[-2:]]) - truth, axis=1)
    assert err_tied.max() < REVISIT_TOL_M
    assert err_loose.min() > 0.05  # without them the drift stays


# ----------------------------------------------------------------------------- the early map
EARLY_SCALE_TOL = 0.01  # the joined early frames' scale against the refined map's (the EKF's was 15 % off)
EARLY_POSITION_TOL_M = 0.0015  # each joined early frame from its anchor against the truth's (EKF's: up to 5 mm)


def _early_map(parallax: float, points_off: float = 1.0, resection: float = 0.05, glitch_m: float = 0.0,
               glitch: float = 3.0) -> tuple[KeyframeBackend, np.ndarray, np.ndarray]:  # fmt: skip
    """A camera bobbing 3 cm up and down for 40 frames (no keyframe: far below the parallax),
    then sliding sideways 5 cm a frame. The EKF's map has a scale of its own early on (1.15
    of the truth's at the start, 1.0 from frame 40: its first depths converging), its camera
    always right relative to it (``points_off``: its early points that many times farther than
    its camera's scale says); its poses from frame 40 on are the truth's, so the chain's
    keyframes, held at the EKF's poses, give the refined map the truth's scale and frame.
    ``resection``: the back end's ``early_map_resection`` (0: the EKF's points' similarities
    alone). ``glitch_m``: the EKF's pose of frame 20 alone that far off sideways (its points
    and its steps around it right); ``glitch``: the back end's ``early_map_glitch``. Returns the
    back end, the true positions and the output's."""
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-1.5, 2.5, 200), rng.uniform(-1.0, 1.0, 200), rng.uniform(1.5, 3.0, 200)])
    cfg = BackendConfig(kind="window", window=12, early_map_parallax=parallax, early_map_resection=resection,
                        early_map_glitch=glitch)  # fmt: skip
    be = KeyframeBackend(EUROC_CAM0, cfg)
    truth = []
    for k in range(70):
        r = np.array([0.0, 0.03 * np.sin(0.3 * k), 0.0]) if k < 40 else np.array([0.05 * (k - 40), 0.0, 0.0])
        T = np.eye(4)
        T[:3, 3] = r
        s_ekf = 1.15 - 0.15 * min(k, 40) / 40  # the EKF's scale: it scales the camera and its points alike
        obs = _observe(T, pts, rng, 0.3)
        s_points = s_ekf * (points_off if k < 40 else 1.0)
        r_ekf = s_ekf * r + (np.array([0.0, 0.0, glitch_m]) if k == 20 else 0.0)
        be.add_frame(k * 50_000_000, r_ekf, np.array([1.0, 0, 0, 0]), obs, {i: s_points * pts[i] for i in obs})
        truth.append(r)
    be.join_early_map()  # the chain's end
    return be, np.array(truth), be.trajectory().positions


@pytest.mark.parametrize("resection", [0.05, 0.0])  # the frames' resections; the EKF's points' similarities
def test_the_early_map_joins_the_refined_map_s_scale(resection: float) -> None:
    be, truth, out = _early_map(parallax=0.3, resection=resection)
    assert be.early_complete and be.early_joined >= 40
    early = slice(0, 40)
    scale = np.linalg.norm(out[early] - out[early].mean(0)) / np.linalg.norm(truth[early] - truth[early].mean(0))
    assert abs(scale - 1.0) < EARLY_SCALE_TOL
    # placed from the first frame that solved keyframes place (frame 40): no step there
    assert np.abs((out[early] - out[40]) - (truth[early] - truth[40])).max() < EARLY_POSITION_TOL_M
    # without joining, the early frames are the EKF's: 15 % too large at the start
    _, _, alone = _early_map(parallax=0.0)
    scale_alone = np.linalg.norm(alone[:20] - alone[:20].mean(0)) / np.linalg.norm(truth[:20] - truth[:20].mean(0))
    assert scale_alone > 1.1


GLITCH_TOL_M = 0.004  # an early frame at its resection against the refined map (its EKF pose 2 cm off; 1.9 mm here)


def test_an_early_frame_whose_ekf_pose_is_off_its_path_joins_at_its_resection() -> None:
    """The real KITTI clip's first step after the map started in motion was 0.73 of the
    truth's 0.43 (in the units the trajectory aligns to), the steps after it right: that one
    frame took 0.40 of its 0.14 m ATE. The join places such a frame at its resection."""
    be, truth, out = _early_map(parallax=0.3, glitch_m=0.02)
    assert be.early_resected == 1 and "(1 at their resection)" in be.log_lines()[0]
    err = np.linalg.norm((out[:40] - out[40]) - (truth[:40] - truth[40]), axis=1)
    assert err[20] < GLITCH_TOL_M and np.delete(err, 20).max() < EARLY_POSITION_TOL_M
    _, _, kept = _early_map(parallax=0.3, glitch_m=0.02, glitch=0.0)  # off: the EKF's pose, scaled
    assert np.linalg.norm((kept[20] - kept[40]) - (truth[20] - truth[40])) > 0.015
    clean, _, _ = _early_map(parallax=0.3)
    assert clean.early_resected == 0  # nothing off its path: nothing moved


def test_an_early_map_whose_points_disagree_with_its_camera_does_not_join_by_their_similarity() -> None:
    """On the MH_05 replay with a window of 20 keyframes the take-off's points gave a join scale
    of 0.55 where the chain's was 1.0: the early frames came out at half the map's scale (3 s
    windowed Sim(3) scale 0.26 against 0.13). A join whose scales jump from those of the solved
    keyframes after them beyond ``max_scale_jump`` is refused and logged."""
    be, _, out = _early_map(parallax=0.3, points_off=2.0, resection=0.0)
    assert be.early_joined == 0 and len(be.early_refused) == 1 and be.missed_early
    _, at, chain = be.early_refused[0]
    assert at < 0.6 and abs(chain - 1.0) < 0.05
    assert any("did not join" in line for line in be.log_lines())
    _, _, alone = _early_map(parallax=0.0)  # the early frames stay the EKF's
    np.testing.assert_allclose(out[:40], alone[:40], atol=1e-9)


def test_the_early_frames_resected_against_the_refined_points_join_whatever_the_ekf_s_points_say() -> None:
    """The same early map, its frames placed against the refined points by their own pixels:
    the EKF's points twice off do not matter, the frames join at the refined map's scale."""
    be, truth, out = _early_map(parallax=0.3, points_off=2.0)
    assert be.early_joined >= 40 and not be.early_refused
    early = slice(0, 40)
    scale = np.linalg.norm(out[early] - out[early].mean(0)) / np.linalg.norm(truth[early] - truth[early].mean(0))
    assert abs(scale - 1.0) < EARLY_SCALE_TOL
    assert np.abs((out[early] - out[40]) - (truth[early] - truth[40])).max() < EARLY_POSITION_TOL_M


def test_only_well_triangulated_points_join_the_early_map() -> None:
    """Driving forward, a point near the epipole leaves a bundle adjustment at 1000 times its
    depth (the real KITTI clip); held against the EKF's points it pulled the early map's
    similarity to half its scale. Only points the window's keyframes saw from directions
    ``early_map_min_angle_deg`` apart count."""
    from mono_slam.frontend.backend import _Keyframe

    be = KeyframeBackend(EUROC_CAM0, BackendConfig(kind="window", early_map_min_angle_deg=2.0))
    centres = {k: np.array([0.5 * k, 0.0, 0.0]) for k in range(3)}
    for k, c in centres.items():
        T = np.eye(4)
        T[:3, 3] = c
        obs = {1: np.zeros(2), 2: np.zeros(2)} | ({3: np.zeros(2)} if k == 0 else {})
        be.keyframes.append(_Keyframe(k, T, T, obs, 0))
    solved = {1: np.array([0.5, 0.0, 3.0]),  # 3 m ahead, seen across a 1 m baseline: 19 degrees
              2: np.array([0.5, 0.0, 3000.0]),  # the bundle adjustment sent it away: 0.02 degrees
              3: np.array([0.0, 0.0, 3.0])}  # seen by one keyframe only  # fmt: skip
    assert set(be._well_triangulated(solved, centres)) == {1}


# ----------------------------------------------------------------------------- the chain re-solved
CHAIN_POSITION_TOL_M = 0.01  # an early keyframe re-solved against the held window (placed 1.2x off: up to 16 cm)
CHAIN_RATIO_TOL = 0.01  # its ratio (refined path over the EKF's) against the truth's 1 / 1.2


def _chain(shared: bool = True) -> tuple[KeyframeBackend, list[np.ndarray]]:
    """20 keyframes sliding sideways 10 cm apart past points about 2 m ahead. The first 8 are
    placed 1.2 times too far apart (about the 9th: as windows without parallax carried the
    EKF's take-off scale on), and so are the points only they see; the last 12 (a window with
    the parallax) and their points are right. ``shared``: the early keyframes see the window's
    points (else points of their own alone)."""
    from mono_slam.frontend.backend import _Keyframe

    rng = np.random.default_rng(5)
    pts = np.column_stack([rng.uniform(-1.0, 3.0, 300), rng.uniform(-1.0, 1.0, 300), rng.uniform(1.5, 3.0, 300)])
    be = KeyframeBackend(EUROC_CAM0, BackendConfig(kind="window", window=12, chain_resolve_max=80))
    centre = np.array([0.8, 0.0, 0.0])
    stretch = lambda p: centre + 1.2 * (p - centre)  # noqa: E731
    truth = []
    for k in range(20):
        T = np.eye(4)
        T[:3, 3] = [0.1 * k, 0.0, 0.0]
        truth.append(T)
        early = k < 8
        seen = _observe(T, pts, rng, 0.3)
        ids = [i + (1000 if early and not shared else 0) for i in seen]
        uv = be._undistorted(np.array(list(seen.values())))
        placed = T.copy()
        if early:
            placed[:3, 3] = stretch(T[:3, 3])
        be.keyframes.append(_Keyframe(k * 100_000_000, placed.copy(), placed, dict(zip(ids, uv, strict=True)), 0,
                                      solved=k >= 3))  # fmt: skip
        for i, j in zip(seen, ids, strict=True):
            be.points.setdefault(j, stretch(pts[i]) if early else pts[i])
            be.seen_by.setdefault(j, []).append(k)
    return be, truth


def test_a_later_window_with_parallax_re_solves_the_chain_s_early_keyframes() -> None:
    be, truth = _chain()
    be._resolve_chain(list(range(8, 20)))
    assert be.resolved_chains == 1 and be.resolved_keyframes == 8
    for kf, T in zip(be.keyframes, truth, strict=True):
        assert np.linalg.norm(kf.sTc[:3, 3] - T[:3, 3]) < CHAIN_POSITION_TOL_M
    for kf in be.keyframes[1:7]:
        assert abs(kf.ratio - 1 / 1.2) < CHAIN_RATIO_TOL and kf.solved


def test_early_keyframes_that_share_no_points_with_the_window_stay_where_they_were() -> None:
    be, _ = _chain(shared=False)
    before = [kf.sTc.copy() for kf in be.keyframes[:8]]
    be._resolve_chain(list(range(8, 20)))
    assert be.resolved_keyframes == 0
    for kf, T in zip(be.keyframes[:8], before, strict=True):
        np.testing.assert_array_equal(kf.sTc, T)


@pytest.mark.parametrize("missed, limit, resolved", [(True, 80, True), (False, 80, False), (True, 0, False),
                                                     (True, 15, False)])  # fmt: skip
def test_the_chain_is_re_solved_once_by_the_first_window_with_parallax_after_the_early_map_was_missed(
    missed: bool, limit: int, resolved: bool
) -> None:
    """Only when the window left the early map before it could join it; not with the re-solve
    off (0) nor when the chain has more keyframes than the re-solve may hold (20 > 15)."""
    be, _ = _chain()
    be.cfg = replace(be.cfg, chain_resolve_max=limit)
    be.early_complete, be.missed_early = True, missed
    be._solve()  # the window: the last 12 keyframes, 1.1 m across points about 2 m away
    assert be.history[-1].parallax >= be.cfg.early_map_parallax
    assert (be.resolved_chains == 1) is resolved
    assert be.missed_early is (missed and limit == 0)  # tried once, whatever came of it
    be._solve()
    assert be.resolved_chains <= 1


def test_after_a_refused_join_the_chain_waits_for_a_window_that_has_left_the_early_map() -> None:
    """A refused join leaves the window on the early map: re-solving then would hold the very
    keyframes it should free, so it waits (a window of all 20 keyframes holds the first solved
    one), and runs once a window has left them (the last 12)."""
    be, _ = _chain()
    be.cfg = replace(be.cfg, window=20)
    be.early_complete, be.missed_early = True, True
    be._solve()
    assert be.history[-1].parallax >= be.cfg.early_map_parallax
    assert be.resolved_chains == 0 and be.missed_early
    be.cfg = replace(be.cfg, window=12)
    be._solve()
    assert be.resolved_chains == 1 and not be.missed_early


LOCAL_RATIO_TOL_M = 1e-9  # a frame between keyframes where the EKF's scale is steady (placed exactly)
WINDOW_RATIO_ERROR_M = 5e-3  # the same frames at the window's ratio: 20 % of a 5 cm wiggle off


def _ekf_scale_moves(local_ratio_keyframes: int) -> tuple[np.ndarray, np.ndarray]:
    """16 keyframes 10 cm apart, placed right, 10 frames each on a path that wiggles 5 cm
    sideways between them; the EKF's motion is the truth's at 0.8 of its scale for the first 8
    keyframe steps and at 1.0 after (as the EKF's take-off scale settles), and every keyframe
    has its window's ratio 1.0. Returns the frames' true and output positions."""
    from mono_slam.frontend.backend import _Frame, _Keyframe

    be = KeyframeBackend(EUROC_CAM0, BackendConfig(kind="window", local_ratio_keyframes=local_ratio_keyframes))
    n_frames = 15 * 10 + 1
    u = np.arange(n_frames) / 10.0  # in keyframe steps
    truth = np.column_stack([0.1 * u, 0.05 * np.sin(np.pi * u), np.zeros(n_frames)])
    ekf_scale = np.where(u[1:] <= 8, 0.8, 1.0)
    ekf = np.vstack([truth[:1], truth[:1] + np.cumsum(ekf_scale[:, None] * np.diff(truth, axis=0), axis=0)])
    for n in range(n_frames):
        T_ekf, T = np.eye(4), np.eye(4)
        T_ekf[:3, 3], T[:3, 3] = ekf[n], truth[n]
        if n % 10 == 0:
            be.keyframes.append(_Keyframe(n * 50_000_000, T_ekf, T, {}, 0, solved=True))
        be.frames.append(_Frame(n * 50_000_000, T_ekf, len(be.keyframes) - 1))
    return truth, be.trajectory().positions


def test_frames_between_keyframes_take_the_ekf_s_scale_there_not_the_window_s() -> None:
    truth, out = _ekf_scale_moves(2)
    steady = np.r_[0:50, 110:151]  # frames whose 2 keyframe steps each side share one EKF scale
    assert np.abs(out[steady] - truth[steady]).max() < LOCAL_RATIO_TOL_M
    _, before = _ekf_scale_moves(0)  # the window's ratio, as before: the wiggle at 0.8 of its size
    assert np.abs(before[steady[:50]] - truth[steady[:50]]).max() > WINDOW_RATIO_ERROR_M
    assert np.abs(before[steady[50:]] - truth[steady[50:]]).max() < LOCAL_RATIO_TOL_M


FINAL_POSE_TOL_M = 0.005  # keyframes after the final bundle adjustment (their input 3 cm off, 0.3 px noise)


def _solved_chain(offset_m: float, stretch: float = 1.0) -> tuple[KeyframeBackend, list[np.ndarray], list[np.ndarray]]:
    """12 solved keyframes of ``_scene`` seeing its points (0.3 px of noise): the 3 in the
    middle (those the final bundle adjustment holds) at the truth, the others and the points
    ``offset_m`` off at random and ``stretch`` times as far from the middle (as windows of 30
    would leave a long chain)."""
    from mono_slam.frontend.backend import _Keyframe

    rng, pts, poses = _scene(3)
    be = KeyframeBackend(EUROC_CAM0, BackendConfig(kind="window"))
    mid = (len(poses) - be.cfg.fixed) // 2
    held = range(mid, mid + be.cfg.fixed)
    origin = poses[mid][:3, 3]
    given = []
    for k, T in enumerate(poses):
        seen = _observe(T, pts, rng, 0.3)
        uv = be._undistorted(np.array(list(seen.values())))
        placed = T.copy()
        if k not in held:
            placed[:3, 3] = origin + stretch * (T[:3, 3] - origin) + rng.normal(0, offset_m, 3)
        given.append(placed[:3, 3].copy())
        be.keyframes.append(_Keyframe(k * 100_000_000, placed.copy(), placed, dict(zip(seen, uv, strict=True)), 0,
                                      solved=True))  # fmt: skip
        for i in seen:
            be.points.setdefault(i, origin + stretch * (pts[i] - origin) + rng.normal(0, offset_m, 3))
            be.refined.add(i)
    return be, poses, given


def test_the_final_bundle_adjustment_brings_every_solved_keyframe_to_the_truth() -> None:
    be, truth, given = _solved_chain(0.03)
    assert max(np.linalg.norm(g - T[:3, 3]) for g, T in zip(given, truth, strict=True)) > 0.03
    be.adjust_all()
    for kf, T in zip(be.keyframes, truth, strict=True):
        assert np.linalg.norm(kf.sTc[:3, 3] - T[:3, 3]) < FINAL_POSE_TOL_M
    assert len(be.final_log) == 1 and "not taken" not in be.final_log[0]
    off, _, given = _solved_chain(0.03)
    off.cfg = replace(off.cfg, final_iterations=0)
    off.adjust_all()
    assert all(np.array_equal(kf.sTc[:3, 3], g) for kf, g in zip(off.keyframes, given, strict=True))


def test_the_final_bundle_adjustment_moves_the_keyframes_held_at_the_ekf_s_take_off() -> None:
    """The chain's first keyframes, held where the EKF put them while its first depths
    converged (here 15 % nearer the middle than the truth, never solved by a window), join the
    final bundle adjustment: it brings them to the truth with the others."""
    be, truth, _ = _solved_chain(0.0)
    centre = truth[(len(truth) - be.cfg.fixed) // 2][:3, 3]
    for kf in be.keyframes[:3]:
        kf.sTc = kf.sTc.copy()
        kf.sTc[:3, 3] = centre + 0.85 * (kf.sTc[:3, 3] - centre)
        kf.solved = False
    assert max(np.linalg.norm(kf.sTc[:3, 3] - T[:3, 3]) for kf, T in zip(be.keyframes, truth, strict=True)) > 0.03
    be.adjust_all()
    for kf, T in zip(be.keyframes, truth, strict=True):
        assert np.linalg.norm(kf.sTc[:3, 3] - T[:3, 3]) < FINAL_POSE_TOL_M


def test_a_short_map_s_final_bundle_adjustment_counts_the_keyframes_held_at_the_take_off() -> None:
    """Seven keyframes, four of them solved by windows (the real 20-frame KITTI clip's map):
    too few for the final adjustment alone, enough with the three held at the EKF's take-off,
    which it then brings to the truth (it used to skip the map: seed 1 of the clip, 0.141 m
    against the EKF alone's 0.104)."""
    be, truth, _ = _solved_chain(0.0)
    del be.keyframes[7:]
    centre = truth[2][:3, 3]
    for kf in be.keyframes[:3]:
        kf.sTc = kf.sTc.copy()
        kf.sTc[:3, 3] = centre + 0.85 * (kf.sTc[:3, 3] - centre)
        kf.solved = False
    assert sum(kf.solved for kf in be.keyframes) == be.cfg.fixed + 1
    assert np.linalg.norm(be.keyframes[0].sTc[:3, 3] - truth[0][:3, 3]) > 0.01
    be.adjust_all()
    assert len(be.final_log) == 1 and "7 keyframes" in be.final_log[0]
    for kf, T in zip(be.keyframes, truth, strict=False):
        assert np.linalg.norm(kf.sTc[:3, 3] - T[:3, 3]) < FINAL_POSE_TOL_M


def test_each_map_s_final_bundle_adjustment_uses_its_own_points() -> None:
    """A re-initialised tracker numbers its features from 0 again: the second map's points
    have the first map's ids. Each map is adjusted with its own points (the first map was
    adjusted against the last map's: on a long-gap render `62 keyframes, 220 points, error
    5750344 -> 5750344`, or moved by metres and taken)."""
    from mono_slam.frontend.backend import _Keyframe

    be, truth, _ = _solved_chain(0.03)
    be.new_map()
    shift = np.array([5.0, 0.0, 0.0])  # the second map: the same views 5 m further on, the same ids
    for k, kf in enumerate(list(be.keyframes)):
        T = kf.sTc_ekf.copy()
        T[:3, 3] = truth[k][:3, 3] + shift
        be.keyframes.append(_Keyframe(kf.t_ns + 10**10, T, T.copy(), dict(kf.obs), 1, solved=True))
    for i, p in be.ended_maps[0].points.items():
        be.points[i] = p + shift
        be.refined.add(i)
    be.adjust_all()
    assert len(be.final_log) == 2 and all("not taken" not in line for line in be.final_log)
    for kf, T in zip(be.keyframes[: len(truth)], truth, strict=True):
        assert np.linalg.norm(kf.sTc[:3, 3] - T[:3, 3]) < FINAL_POSE_TOL_M


def test_a_final_bundle_adjustment_that_re_decides_the_scale_is_not_taken() -> None:
    """The chain placed twice as far as its held keyframes say: the adjustment would
    halve its path, beyond max_scale_jump (1.5x), so the windows' chain stands and the log says so."""
    be, _, given = _solved_chain(0.0, stretch=2.0)
    be.adjust_all()
    assert all(np.array_equal(kf.sTc[:3, 3], g) for kf, g in zip(be.keyframes, given, strict=True))
    assert "not taken" in be.final_log[0]


def test_an_interrupted_run_ends_without_the_final_bundle_adjustment() -> None:
    """After a Ctrl-C the run ends with what was done: ``finish(final=False)`` leaves the
    windows' keyframes and says so in the log; ``finish()`` adjusts them."""
    from mono_slam.frontend.backend_worker import InlineBackend

    for final in (False, True):
        be, _, given = _solved_chain(0.03)
        runner = InlineBackend(EUROC_CAM0, be.cfg)
        runner.backend = be
        report = runner.finish(0, final=final)
        unchanged = all(np.array_equal(kf.sTc[:3, 3], g) for kf, g in zip(be.keyframes, given, strict=True))
        assert unchanged is not final
        assert any("interrupted" in line for line in report.log) is not final


def test_a_frame_on_few_observations_is_no_keyframe_but_a_map_s_first_is() -> None:
    """Rule 1's floor: a frame that moved far enough is a keyframe on ``min_observations``
    inliers and rescued matches, not on one fewer (after a gap of frames its pose is the
    EKF's guess); a map's first frame is one whatever it has."""
    from mono_slam.frontend.backend import KeyframeRule

    cfg = BackendConfig()
    points = {i: np.array([0.0, 0.0, 4.0]) + 0.1 * i for i in range(40)}
    obs = {i: np.zeros(2) for i in range(40)}
    rule = KeyframeRule(cfg)
    assert rule.keep(np.zeros(3), {}, {})  # a map's first frame, with nothing
    far = np.array([1.0, 0.0, 0.0])  # a quarter of the depth: beyond the parallax
    few = dict(list(obs.items())[: cfg.min_observations - 1])
    assert not rule.keep(far, few, points)
    assert rule.keep(far, dict(list(obs.items())[: cfg.min_observations]), points)
    rule.new_map()
    assert rule.keep(far, few, points)


def _with_a_point_at_a_centre(min_point_depth: float) -> tuple[KeyframeBackend, list[np.ndarray], list[np.ndarray]]:
    """``_solved_chain(0.03)`` and one more point, seen by keyframes 1 and 2 where both see it
    without error, 0.01 mm in front of keyframe 1's centre and off its axis (keyframe 2 sees
    it): where a window left a point seen twice on the 2x long-gap render, seed 2 (0.00035
    units in front of a keyframe whose median point depth is 7.5)."""
    be, truth, given = _solved_chain(0.03)
    be.cfg = replace(be.cfg, min_point_depth=min_point_depth)
    a, b = be.keyframes[2], be.keyframes[1]
    p = b.sTc[:3, 3] + 1e-5 * b.sTc[:3, 2] + 3e-6 * b.sTc[:3, 0]
    fid = max(be.points) + 1
    be.points[fid] = p
    be.refined.add(fid)
    for kf in (a, b):
        pc = (p - kf.sTc[:3, 3]) @ kf.sTc[:3, :3]
        kf.obs[fid] = EUROC_CAM0.project(pc[None])[0]
    assert EUROC_CAM0.in_image(a.obs[fid][None], 5)[0], "the point must be in keyframe 2's view"
    return be, truth, given


def test_a_point_at_a_keyframe_s_centre_does_not_stop_the_final_bundle_adjustment() -> None:
    """Such a point's projection has an unbounded derivative: kept, the final bundle adjustment
    cannot take a step (Levenberg-Marquardt gives up; every keyframe stays where the windows
    left it, as map 1 of that run did: error 7195 -> 7195); left out, it brings the keyframes
    to the truth, and its line says a point was left out."""
    kept, _, given = _with_a_point_at_a_centre(0.0)
    kept.adjust_all()
    assert all(np.array_equal(kf.sTc[:3, 3], g) for kf, g in zip(kept.keyframes, given, strict=True)), kept.final_log
    assert kept.final_log[0].endswith("took no step (Levenberg-Marquardt could not lower the error)")
    be, truth, _ = _with_a_point_at_a_centre(BackendConfig().min_point_depth)
    be.adjust_all()
    for kf, T in zip(be.keyframes, truth, strict=True):
        assert np.linalg.norm(kf.sTc[:3, 3] - T[:3, 3]) < FINAL_POSE_TOL_M
    assert len(be.final_log) == 1 and "1 points left out" in be.final_log[0], be.final_log


def _window_with_a_point_at_a_centre(min_point_depth: float) -> tuple[KeyframeBackend, list[np.ndarray]]:
    """``_run()``'s windows, but before the fourth frame one point the third keyframe sees is
    moved to 0.01 mm in front of its centre, off its axis (as a solve left one on the 2x
    long-gap render, seed 2)."""
    rng, pts, poses = _scene(0)
    cfg = BackendConfig(kind="window", window=12, fixed=2, parallax=0.0, min_point_depth=min_point_depth)
    be = KeyframeBackend(EUROC_CAM0, cfg)
    for k, T in enumerate(poses):
        obs = _observe(T, pts, rng, 0.5)
        r, q = (T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat()[[3, 0, 1, 2]]) if k < 2 else \
            _perturbed(T, rng, 0.03, np.radians(1.0))  # fmt: skip
        guesses = {i: pts[i] + rng.normal(0, 0.05, 3) for i in obs}
        if k == 3:
            kf = be.keyframes[-1]
            fid = next(i for i in kf.obs if i in be.points)
            be.points[fid] = kf.sTc[:3, 3] + 1e-5 * kf.sTc[:3, 2] + 3e-6 * kf.sTc[:3, 0]
        be.add_frame(k * 50_000_000, r, q, obs, guesses)
    return be, poses


def test_a_point_at_a_keyframe_s_centre_does_not_stop_the_windows() -> None:
    """Kept, the point stalls the windows that hold it (a keyframe left 0.23 m off; the log
    counts the solves that took no step, and none of them counts as a solve: the keyframes
    that only stalled windows held stay unsolved); left out, every keyframe comes within
    ``POSE_TOL_M`` of the truth, no solve stalls, and the log counts the point."""
    kept, truth = _window_with_a_point_at_a_centre(0.0)
    off = [np.linalg.norm(kf.sTc[:3, 3] - T[:3, 3]) for kf, T in zip(kept.keyframes, truth, strict=True)]
    assert max(off) > 0.1 and not kept.near_points
    assert kept.stalled > 0 and f"{kept.stalled} solves took no step" in kept.log_lines()[0]
    assert len(kept.history) == kept.solves < len(kept.keyframes) - 2
    assert not any(kf.solved for kf in kept.keyframes[4:])
    be, truth = _window_with_a_point_at_a_centre(BackendConfig().min_point_depth)
    for kf, T in zip(be.keyframes, truth, strict=True):
        assert np.linalg.norm(kf.sTc[:3, 3] - T[:3, 3]) < POSE_TOL_M
    assert len(be.near_points) == 1 and "1 points left out at a keyframe centre" in be.log_lines()[0]
    assert be.stalled == 0 and "took no step" not in be.log_lines()[0]


def _found_again_once(old_keyframes: int) -> tuple[KeyframeBackend, np.ndarray]:
    """Twelve keyframes past the points; half of them (set A) seen only by the first six, then
    retired. A thirteenth frame back at the start finds set A's points again; the window (five
    keyframes) holds none of the six that saw them, and at most ``old_keyframes`` of those are
    held beside it. Returns the back end and the revisit's true position."""
    rng, pts, poses = _scene(0)
    redetect = replace(BackendConfig().redetect, old_keyframes=old_keyframes)
    be = KeyframeBackend(EUROC_CAM0, BackendConfig(kind="window", window=5, fixed=2, parallax=0.0, redetect=redetect))
    a = set(range(0, len(pts), 2))
    for k, T in enumerate(poses):
        obs = {i: uv for i, uv in _observe(T, pts, rng, 0.5).items() if k < 6 or i not in a}
        r, q = T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat()[[3, 0, 1, 2]]
        be.add_frame(k * 50_000_000, r, q, obs, {i: pts[i] + rng.normal(0, 0.02, 3) for i in obs})
    be.retire([Retired(i, _dummy_patch(), pts[i], True) for i in a if i in be.points])
    assert len(be.retired) > 10
    T = poses[0].copy()
    T[:3, 3] = [0.02, 0.0, 0.0]
    obs = _observe(T, pts, rng, 0.5)
    found = {i: uv for i, uv in obs.items() if i in be.retired}
    be.retired.search = lambda *a, **k: dict(found)  # type: ignore[method-assign]
    new = {10_000 + i: uv for i, uv in obs.items() if i not in a}
    q = Rotation.from_matrix(T[:3, :3]).as_quat()[[3, 0, 1, 2]]
    be.add_frame(20 * 50_000_000, T[:3, 3] + [0.03, 0, 0], q, new, {10_000 + i: pts[i] for i in obs if i not in a},
                 image=np.zeros((480, 752), np.uint8))  # fmt: skip
    return be, T[:3, 3]


def test_a_point_found_again_that_the_window_sees_once_waits_for_a_second_view() -> None:
    """Held beside the window, the first visit's keyframes see the points found again: they
    tie the revisit to the first visit. With none held, each is seen once in the window's
    graph (its depth along that ray free: the system singular; on a long-gap render of V1_01
    one window with seven of them took no step): left out and counted, the window solves."""
    tied, truth = _found_again_once(old_keyframes=10)
    assert tied.revisits > 10 and not tied.seen_once
    assert np.linalg.norm(tied.keyframes[-1].sTc[:3, 3] - truth) < REVISIT_TOL_M
    alone, _ = _found_again_once(old_keyframes=0)
    assert alone.revisits > 10 and len(alone.seen_once) == alone.revisits
    assert f"{len(alone.seen_once)} points found again left out of a window that saw them once" in alone.log_lines()[0]
    assert alone.stalled == 0
