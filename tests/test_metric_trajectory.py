"""The metric trajectory handed out (every pose with the last estimate of its map) against the
live one (each pose as placed while the estimator ran): closed forms for both kinds of
estimator, and on a seeded flight with two maps, the first seconds of each map at the scale
the estimator ends with."""

from __future__ import annotations

import numpy as np
import pytest

from mono_slam.eval.align import umeyama
from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.eval.paper.slambox import step_scale
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.estimate import ScaleRun, estimate_scale
from mono_slam.scale.model import LAM, X

SPLIT_S = 30.0  # the SLAM unit halves here, marked as a new map
EXACT = 1e-9  # relative: a closed form evaluated two ways
# relative: one map's final metric distances against the truth's, from its first pose on (the
# estimators end within 3 % of each map's scale: tests/test_segments.py, tests/test_fixed_lag.py)
SEGMENT_SCALE = 0.03


@pytest.fixture(scope="module")
def two_maps() -> tuple[ScaleRun, object, np.ndarray]:
    sim = simulate_run(60.0, seed=7, scale=step_scale(SPLIT_S, 2.0, 1.0))
    seg = (sim.true_scale < 2.0).astype(np.int64)
    return estimate_scale(sim.poses, sim.imu, sim.bTc, ["ekf", "fixed-lag"], ScaleConfig(), seg), sim, seg


def test_a_filter_hands_out_its_maps_last_lambda_and_lives_on_its_own(two_maps) -> None:  # type: ignore[no-untyped-def]
    run, _, _ = two_maps
    h = run.histories["ekf"]
    maps = run.map_of(h.vision_t_ns)
    assert maps is not None and set(np.unique(maps)) == {0, 1}
    Y = h.vision_states
    final, live = run.metric("ekf"), run.metric("ekf", live=True)

    def same_up_to_a_shift(a: np.ndarray, b: np.ndarray, shift: bool) -> None:
        """Equal, or (the second map: bridged to the first, test below) equal but for one shift."""
        if shift:
            a, b = a - a[0], b - b[0]
        np.testing.assert_allclose(a, b, rtol=EXACT, atol=EXACT * np.abs(b).max())

    for m in (0, 1):
        mine = np.flatnonzero(maps == m)
        same_up_to_a_shift(live.positions[mine], Y[mine][:, X] * Y[mine, LAM : LAM + 1], shift=m > 0)
        same_up_to_a_shift(final.positions[mine], Y[mine][:, X] * Y[mine[-1], LAM], shift=m > 0)
    np.testing.assert_allclose(final.quaternions, live.quaternions, rtol=EXACT)  # the scale moves positions only


def test_the_smoother_hands_out_one_similarity_per_map(two_maps) -> None:  # type: ignore[no-untyped-def]
    """Each map's final trajectory is its SLAM positions through one scale and one transform:
    the last the smoother estimated for that map; after that estimate the live one is the same."""
    run, _, _ = two_maps
    h = run.histories["fixed-lag"]
    final, live = run.metric("fixed-lag"), run.metric("fixed-lag", live=True)
    assert len(final) == len(live) == len(run.poses)
    for m in (0, 1):
        mine = np.asarray(run.segments) == m
        R, t, s = umeyama(run.poses.positions[mine], final.positions[mine], True)
        residual = final.positions[mine] - (run.poses.positions[mine] @ R.T * s + t)
        assert np.abs(residual).max() < 1e-6 * np.abs(final.positions[mine]).max()
        t_map = run.poses.timestamps_ns[mine]
        last = np.flatnonzero((h.t_ns >= t_map[0]) & (h.t_ns <= t_map[-1]))[-1]
        assert s == pytest.approx(h.scale[last], rel=1e-9)
    late = run.poses.timestamps_ns > h.t_ns[-1] + int(0.5e9)  # placed after the last estimate
    np.testing.assert_allclose(final.positions[late], live.positions[late], rtol=EXACT, atol=1e-12)


@pytest.mark.parametrize("name", ["ekf", "fixed-lag"])
def test_each_maps_first_seconds_are_at_the_scale_it_ends_with(two_maps, name: str) -> None:  # type: ignore[no-untyped-def]
    """From its first pose on, each map's final metric trajectory has the truth's distances
    to SEGMENT_SCALE (the live one, at each map's first guesses there, is 7 % and 18 % off on
    this flight: the test fails on it)."""
    run, sim, _ = two_maps
    final = run.metric(name)
    maps = run.map_of(final.timestamps_ns)
    assert maps is not None
    wTc = sim.groundtruth.interpolate(final.timestamps_ns).matrices() @ sim.bTc
    for m in (0, 1):
        mine = np.flatnonzero(maps == m)
        first = mine[final.times_s[mine] < final.times_s[mine][0] + 5.0]  # the map's first 5 s
        d_est = np.linalg.norm(final.positions[first] - final.positions[mine[-1]], axis=1)
        d_gt = np.linalg.norm(wTc[first, :3, 3] - wTc[mine[-1], :3, 3], axis=1)
        assert np.median(d_est / d_gt) == pytest.approx(1.0, abs=SEGMENT_SCALE), (name, m)


def test_a_map_too_short_for_its_own_estimate_keeps_its_live_placement() -> None:
    """A last map of 0.8 s (fewer poses than the smoother's first two keyframes need): its
    poses are handed out as they were placed live, the earlier map at its own last estimate."""
    sim = simulate_run(30.0, seed=3, scale=step_scale(29.2, 2.0, 1.0))
    seg = (sim.true_scale < 2.0).astype(np.int64)
    run = estimate_scale(sim.poses, sim.imu, sim.bTc, ["fixed-lag"], ScaleConfig(), seg)
    h = run.histories["fixed-lag"]
    assert run.segments is not None
    short = np.asarray(run.segments) == 1
    t_short = run.poses.timestamps_ns[short]
    assert 0 < short.sum() < 2 * ScaleConfig().fixed_lag.keyframe_every  # too short to be solved
    assert not np.any((h.t_ns >= t_short[0]) & (h.t_ns <= t_short[-1]))  # and it was not
    final, live = run.metric("fixed-lag"), run.metric("fixed-lag", live=True)
    # the same placement; each bridged from its own first map's end (test below)
    np.testing.assert_allclose(final.positions[short] - final.positions[short][0],
                               live.positions[short] - live.positions[short][0], rtol=EXACT, atol=1e-12)  # fmt: skip
    assert not np.allclose(final.positions[~short], live.positions[~short])  # the first map did move
