"""Maps joined (mono_slam.frontend.loop, step 5): a map started anew is placed in the map before
by its keyframes' keypoints, and joins it only where one similarity explains them."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from testkit import look_at

from mono_slam.datasets.camera import PinholeRadtan
from mono_slam.frontend.loop import Keypoints, LoopConfig, MapPlaces, Resection, Sim3, join_maps, scale_sigma

CAMERA = PinholeRadtan(458.0, 457.0, 367.0, 248.0, 752, 480)
PIXEL_NOISE = 0.3  # px, on the keypoints
FLIPPED_BITS = 8  # of 256, between a point's descriptor in the old map and its keypoint's in the new
SCALE_TOL = 0.01  # relative: the join's scale against the true one (PnP poses from 0.3 px keypoints)
ANGLE_TOL_DEG = 0.3
CENTRE_TOL_M = 0.01  # a new keyframe's centre, mapped by the join, against its true centre (4 m from its points)
# the new map's frame: its scale is its own depth prior's (a re-initialised map), as if 2.5 times off
DRIFT = Sim3(Rotation.from_rotvec([0.05, -0.02, 0.3]).as_matrix(), np.array([0.8, -0.4, 0.1]), 1.0 / 2.5)


def _pixels(T: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted pixels of the points ``p`` in the camera ``T``, and which are in the image."""
    p_c = (p - T[:3, 3]) @ T[:3, :3]
    uv = CAMERA.normalized_to_pixels(p_c[:, :2] / p_c[:, 2:3])
    inside = (p_c[:, 2] > 0.1) & (uv[:, 0] > 20) & (uv[:, 0] < 732) & (uv[:, 1] > 20) & (uv[:, 1] < 460)
    return uv, inside


def _flip(rng: np.random.Generator, d: np.ndarray, bits: int) -> np.ndarray:
    out = np.unpackbits(d.copy())
    at = rng.choice(out.size, bits, replace=False)
    out[at] ^= 1
    return np.packbits(out)


def _scene(seed: int, n_points: int = 300):  # type: ignore[no-untyped-def]
    """A wall of points 4 m ahead, its descriptors, and the old map (the truth's frame)."""
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-3, 3, n_points), np.full(n_points, 4.0), rng.uniform(-1, 3, n_points)])
    pts[:, 1] += rng.uniform(-0.5, 0.5, n_points)
    desc = rng.integers(0, 256, (n_points, 32), dtype=np.uint8)
    old = MapPlaces({i: pts[i] for i in range(n_points)}, {i: desc[i] for i in range(n_points)}, {})
    return rng, pts, desc, old


def _new_map(rng: np.random.Generator, pts: np.ndarray, desc: np.ndarray, centres: np.ndarray,
             drift: Sim3 = DRIFT, distractors: int = 300) -> tuple[MapPlaces, list[np.ndarray]]:  # fmt: skip
    """Keyframes at ``centres`` (true frame) looking at the wall, in a map ``drift`` of the truth:
    their keypoints are the points they see (noisy pixels, descriptors a few bits off) and
    ``distractors`` random ones. Returns the map and the keyframes' true poses."""
    views, truth = {}, []
    for k, c in enumerate(centres):
        T = look_at(c, c + np.array([0.0, 4.0, 0.0]))
        uv, inside = _pixels(T, pts)
        seen = np.flatnonzero(inside)
        kp_uv = np.vstack([uv[seen] + rng.normal(0, PIXEL_NOISE, (seen.size, 2)),
                           rng.uniform([0, 0], [752, 480], (distractors, 2))])  # fmt: skip
        kp_desc = np.vstack([np.array([_flip(rng, desc[i], FLIPPED_BITS) for i in seen]).reshape(-1, 32),
                             rng.integers(0, 256, (distractors, 32), dtype=np.uint8)])  # fmt: skip
        views[k] = ((drift @ Sim3.from_pose(T)).pose(), Keypoints(kp_uv, kp_desc))
        truth.append(T)
    return MapPlaces({}, {}, views), truth


CENTRES = np.array([[x, 0.0, 1.0] for x in np.linspace(-1.0, 1.0, 8)])  # a 2 m pass, 4 m from the wall


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_map_that_sees_the_map_before_again_joins_it_by_the_true_similarity(seed: int) -> None:
    rng, pts, desc, old = _scene(seed)
    new, truth = _new_map(rng, pts, desc, CENTRES)
    join = join_maps(CAMERA, new, [old], LoopConfig(), rng)
    assert join.S is not None, join.why
    true = DRIFT.inverse()
    assert join.S.s == pytest.approx(true.s, rel=SCALE_TOL)
    assert _angle_deg(join.S.R.T @ true.R) < ANGLE_TOL_DEG
    for (sTc, _), T in zip(new.views.values(), truth, strict=True):
        assert np.linalg.norm(join.S(sTc[:3, 3]) - T[:3, 3]) < CENTRE_TOL_M
    assert len(join.keyframes) == len(CENTRES) and join.points >= LoopConfig().min_confirmed


def test_a_map_of_another_place_does_not_join() -> None:
    """The new map's keyframes see a wall of other points (their own descriptors): nothing
    places them in the map before."""
    rng, pts, desc, old = _scene(3)
    other = rng.integers(0, 256, desc.shape, dtype=np.uint8)
    new, _ = _new_map(rng, pts, other, CENTRES)
    join = join_maps(CAMERA, new, [old], LoopConfig(), rng)
    assert join.S is None and join.resected == 0, join
    assert "placed there" in join.why


def test_keyframes_placed_by_wrong_similarities_are_outvoted_and_alone_are_refused() -> None:
    """Three keyframes of the new map are resected where other similarities put them, each its
    own (a place's appearance repeated elsewhere: their poses in the old map are exact, but not
    where the new map's own poses and the one similarity put them). Beside ten right ones they
    are left out; with only two right ones beside them, no similarity has three agreeing
    keyframes and nothing joins; with eight right ones beside six wrong, the right ones are not
    three quarters of those placed and nothing joins."""
    rng, pts, desc, old = _scene(4)
    centres = np.array([[x, 0.0, 1.0] for x in np.linspace(-1.2, 1.2, 10)])
    right, _ = _new_map(rng, pts, desc, centres)
    wrong: dict[int, tuple[np.ndarray, Keypoints]] = {}
    for n, (k, shift) in enumerate(zip((1, 4, 6), (0.5, -0.7, 0.9), strict=True)):
        drift = Sim3(DRIFT.R, DRIFT.t + np.array([shift, 0.0, 0.0]), DRIFT.s * (1.2 + 0.2 * n))
        wrong[100 + k] = _new_map(rng, pts, desc, centres[[k]], drift=drift)[0].views[0]
    join = join_maps(CAMERA, MapPlaces({}, {}, {**right.views, **wrong}), [old], LoopConfig(), rng)
    assert join.S is not None, join.why  # 10 of 13 agree: above join_min_agreeing
    assert sorted(join.keyframes) == list(range(len(centres)))
    assert join.S.s == pytest.approx(DRIFT.inverse().s, rel=SCALE_TOL)
    few = {k: right.views[k] for k in (0, 9)} | wrong
    refused = join_maps(CAMERA, MapPlaces({}, {}, few), [old], LoopConfig(), rng)
    assert refused.S is None and "agree" in refused.why, refused
    assert refused.resected == 5
    # eight right and six wrong: the right ones agree, but they are not enough of those placed
    more_wrong = {200 + k: v for k, v in wrong.items()} | {300 + k: v for k, v in wrong.items()}
    most = {k: right.views[k] for k in range(8)} | more_wrong
    half = join_maps(CAMERA, MapPlaces({}, {}, most), [old], LoopConfig(), rng)
    assert half.S is None and "need 75 %" in half.why, half


def test_keyframes_without_a_baseline_give_no_scale() -> None:
    """Keyframes that all stand within 2 cm (4 m from the wall) are placed and agree, but the
    ratio of their baselines is no scale: refused."""
    rng, pts, desc, old = _scene(5)
    new, _ = _new_map(rng, pts, desc, CENTRES * 0.01)
    join = join_maps(CAMERA, new, [old], LoopConfig(), rng)
    assert join.S is None and "no scale" in join.why, join
    assert join.resected == len(CENTRES)


SIGMA_RTOL = 0.15  # the closed-form standard error of the scale against its spread over 2000 draws


def test_the_scale_sigma_is_the_spread_of_the_fitted_scale() -> None:
    """Six keyframes' centres, placed in the old frame with 3 cm of noise per axis: the scale of
    the fit varies over draws as :func:`scale_sigma` says (on average over the draws)."""
    from mono_slam.frontend.loop import _similarity

    rng = np.random.default_rng(11)
    true = DRIFT.inverse()
    centres = rng.uniform(-1.0, 1.0, (6, 3))
    scales, sigmas = [], []
    for _ in range(2000):
        res = []
        for k, c in enumerate(centres):
            T = look_at(c, c + np.array([0.0, 4.0, 0.0]))
            T_old = T.copy()
            T_old[:3, 3] += rng.normal(0.0, 0.03, 3)
            res.append(Resection(k, (DRIFT @ Sim3.from_pose(T)).pose(), T_old, 20, 4.0, frozenset()))
        S = _similarity(res)
        scales.append(S.s / true.s)
        sigmas.append(scale_sigma(res, S))
    assert float(np.mean(sigmas)) == pytest.approx(float(np.std(scales)), rel=SIGMA_RTOL)
    assert scale_sigma(res[:1], S) == float("inf")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_join_that_does_not_measure_the_scale_is_not_verified(seed: int) -> None:
    """A 1 m pass 4 m from the wall (a quarter of the depth: baseline enough) whose keyframes'
    own poses are 6 cm off each (a new map's own error): placed and agreeing, so the map joins,
    but its scale is known to a few percent, which verifies nothing. The same pass without that
    error is verified."""
    rng, pts, desc, old = _scene(20 + seed)
    exact, _ = _new_map(rng, pts, desc, CENTRES * 0.5)
    good = join_maps(CAMERA, exact, [old], LoopConfig(), rng)
    assert good.verified(LoopConfig()) and good.scale_sigma < 0.5 * LoopConfig().join_max_scale_sigma, good
    views = {}
    for k, (sTc, kp) in exact.views.items():
        off = sTc.copy()
        off[:3, 3] += DRIFT.s * rng.normal(0.0, 0.06, 3)
        views[k] = (off, kp)
    join = join_maps(CAMERA, MapPlaces({}, {}, views), [old], LoopConfig(), rng)
    assert join.S is not None, join.why
    assert not join.verified(LoopConfig()) and join.scale_sigma > LoopConfig().join_max_scale_sigma


def test_a_map_joined_at_an_unverified_scale_is_not_to_be_trusted() -> None:
    """The back end's verdict: a run whose solves agree is trusted, unless a map joined the
    one before at a scale the join did not know to ``join_max_scale_sigma``; that map is named."""
    from mono_slam.frontend.backend import BackendConfig, KeyframeBackend
    from mono_slam.frontend.health import Solve

    be = KeyframeBackend(CAMERA, BackendConfig())
    be.history = [Solve(int(k * 1e8), 0, 1.0 + 0.001 * k, 0.3, True) for k in range(40)]
    assert be.health().trusted is True
    be.unverified_joins.append((2, int(64.45e9), 3.154, 0.055))
    h = be.health()
    assert h.trusted is False and h.unverified_joins == 1
    assert "map 2 from 64.45 s at 3.154 +- 5.5 %" in h.why and "not verified" in h.why


def test_the_join_is_off_when_its_switch_is() -> None:
    from mono_slam.frontend.backend import BackendConfig, KeyframeBackend

    be = KeyframeBackend(CAMERA, BackendConfig(loop=replace(LoopConfig(), join_maps=False)))
    be.new_map()
    assert be.join_maps() == [] and not be.join_log


@pytest.mark.slow
def test_a_flight_that_loses_its_map_joins_the_new_one_to_it(circle: Path, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """The rendered circle (the loop closure's, tests/conftest.py) whose frames 160-169 are
    untracked: the map re-initialises at 9.2 s and the new one, with a scale of its own, sees
    the first one's places and joins it: one segment, and one Sim(3) fits the whole flight
    (2026-12-24: 0.009 m; 0.707 m with the join off, each map alone 0.009 / 0.007 m)."""
    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.eval.frontend import frontend_accuracy
    from mono_slam.frontend.sources import FrontendConfig, run_source
    from mono_slam.frontend.tracker import FrameStats, Tracker

    seq = circle
    process, calls = Tracker.process, {"n": 0}

    def lost_at_160(self: Tracker, t_ns: int, image: np.ndarray, turn: np.ndarray | None = None,
                    rate: np.ndarray | None = None) -> FrameStats:  # fmt: skip
        st = process(self, t_ns, image, turn, rate)
        k, calls["n"] = calls["n"], calls["n"] + 1
        return replace(st, inliers=1, rescued=0, tracked=False) if 160 <= k < 170 else st

    monkeypatch.setattr(Tracker, "process", lost_at_160)
    res = run_source(open_sequence(seq), tmp_path / "out", FrontendConfig())
    assert len(res.reinitialised) == 1 and res.map_starts == [], res.log
    assert any("map 1" in ln and "joined the map before" in ln for ln in res.log), res.log
    assert res.health is not None and res.health["maps_joined"] == 1
    gt = open_sequence(seq).groundtruth_cam0()
    assert gt is not None
    assert frontend_accuracy(res.trajectory, gt, res.tracked_fraction).ate_rmse_m < JOINED_ATE_M


JOINED_ATE_M = 0.03  # the whole flight's Sim(3) ATE once joined: each map alone is within 1 cm


def test_a_keyframe_s_keypoints_are_described_as_its_features_are() -> None:
    """The join matches a later keyframe's keypoints to the old map's features by descriptor:
    the two must be computed alike (upright, 31 px, full resolution), or a corner and the
    feature at the same pixel would not match."""
    import cv2

    from mono_slam.frontend.loop import LoopDetector

    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.integers(0, 256, (480, 752), dtype=np.uint8), (5, 5), 1.5)
    det = LoopDetector()
    uv, desc = det.keypoints(image)
    assert 100 <= len(uv) <= LoopConfig().join_keypoints and desc.shape == (len(uv), 32)
    same = det.describe(image, {n: uv[n] for n in range(len(uv))})
    assert len(same) == len(uv) and all(np.array_equal(same[n], desc[n]) for n in same)


def test_the_report_s_front_end_line_says_a_map_joined() -> None:
    from mono_slam.eval.run_report import frontend_line
    from mono_slam.frontend.health import FrontendHealth

    health = FrontendHealth(True, "", 120, 0, 1.2, 1.1, 0.0, maps_joined=1).summary()
    line = frontend_line({"source": "mono", "frames": 900, "tracked_fraction": 0.99, "reinitialised": 1,
                          "frames_per_s": 60.0, "health": health})  # fmt: skip
    assert "1 re-initialisations" in line and "1 map(s) started anew joined the map before by its places" in line
    alone = FrontendHealth(True, "", 120, 0, 1.2, 1.1, 0.0).summary()
    assert "joined" not in frontend_line({"source": "mono", "frames": 900, "tracked_fraction": 0.99,
                                          "reinitialised": 1, "frames_per_s": 60.0, "health": alone})  # fmt: skip
