"""A frame whose prediction missed is tracked again with a wider prediction (Tracker.widen_below):
the decision, what is restored, and that the wider prediction's search regions are wider."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_front_end_patches_ransac import CAM, known_map

from mono_slam.frontend.tracker import Tracker, Visible

FRAME = np.zeros((CAM.height, CAM.width), np.uint8)


def scripted(tracker: Tracker, inliers: dict[float, int]) -> list[float]:
    """Replace the tracking of a frame by one that moves the state and the counts as a real
    try would, and reports ``inliers[widen]`` of 30 visible; returns the widen factors asked for."""
    asked: list[float] = []

    def track(image, small, dt, turn, rate, first, widen):  # type: ignore[no-untyped-def]
        asked.append(widen)
        rates.append(rate)
        tracker.state.x = tracker.state.x + widen  # each try leaves its own state
        for info in tracker.info.values():
            info.attempts += 1
        tracker.pnp_used += 1
        tracker._times["ransac"] = tracker._times.get("ransac", 0.0)
        visible = Visible(tracker.state.project_batch(CAM), np.arange(30), np.zeros((30, 2, 2)))
        return visible, {}, inliers[widen], 0

    rates: list[np.ndarray | None] = []
    tracker.rates_asked = rates  # type: ignore[attr-defined]
    tracker._track = track  # type: ignore[method-assign]
    tracker.manage = lambda image, visible: 0  # type: ignore[method-assign]  # the map as it was
    return asked


def test_a_frame_that_explains_enough_is_tracked_once() -> None:
    tracker, _, _ = known_map(1)
    tracker.t_last = 0
    asked = scripted(tracker, {1.0: 20, 2.0: 29})
    tracker.process(50_000_000, FRAME)
    assert asked == [1.0] and tracker.widened == 0


def test_a_missed_frame_is_tracked_again_wider_and_the_better_try_stands() -> None:
    tracker, _, _ = known_map(1)
    tracker.t_last = 0
    x0, attempts0 = tracker.state.x.copy(), {f: i.attempts for f, i in tracker.info.items()}
    asked = scripted(tracker, {1.0: 8, 2.0: 25})
    st = tracker.process(50_000_000, FRAME)
    assert asked == [1.0, 2.0] and tracker.widened == tracker.widened_kept == 1
    assert st.inliers == 25
    # the wider try started from the last frame's state, not from the first try's
    np.testing.assert_array_equal(tracker.state.x[: x0.size], x0 + 2.0)
    assert all(tracker.info[f].attempts == a + 1 for f, a in attempts0.items())  # counted once
    assert tracker.pnp_used == 1


def test_a_wider_try_that_is_no_better_leaves_the_first_try_as_it_was() -> None:
    tracker, _, _ = known_map(1)
    tracker.t_last = 0
    x0 = tracker.state.x.copy()
    asked = scripted(tracker, {1.0: 8, 2.0: 8})
    st = tracker.process(50_000_000, FRAME)
    assert asked == [1.0, 2.0] and tracker.widened == 1 and tracker.widened_kept == 0
    assert st.inliers == 8
    np.testing.assert_array_equal(tracker.state.x[: x0.size], x0 + 1.0)
    assert tracker.pnp_used == 1


def test_the_wider_try_is_the_tracker_without_the_gyroscope_s_rate() -> None:
    """The first try takes the gyroscope's rate; the wider one does not: with the rotation pinned
    a fast flight's miss is its translation, which the rotation's share of the search regions
    covered (docs/frontend.md, "Fast turns")."""
    tracker, _, _ = known_map(1)
    tracker.t_last = 0
    asked = scripted(tracker, {1.0: 8, 2.0: 25})
    rate = np.array([0.1, -0.2, 0.3])
    tracker.process(50_000_000, FRAME, rate=rate)
    rates = tracker.rates_asked  # type: ignore[attr-defined]
    assert asked == [1.0, 2.0] and rates[0] is rate and rates[1] is None


def test_off_means_one_try_whatever_the_frame() -> None:
    tracker, _, _ = known_map(1)
    tracker.cfg = replace(tracker.cfg, widen_below=0.0)
    tracker.t_last = 0
    asked = scripted(tracker, {1.0: 0, 2.0: 25})
    tracker.process(50_000_000, FRAME)
    assert asked == [1.0]


@pytest.mark.parametrize("widen", [2.0, 3.0])
def test_the_wider_prediction_s_search_regions_grow_with_the_motion_noise(widen: float) -> None:
    def regions(w: float) -> np.ndarray:
        tracker, _, _ = known_map(1)
        tracker.state.predict(0.05, w * tracker.cfg.sigma_accel, w * tracker.cfg.sigma_alpha)
        v = tracker.predict_visible()
        return np.sqrt(np.linalg.det(v.S))  # the 95 % ellipse's area, up to a constant

    small, wide = regions(1.0), regions(widen)
    assert np.all(wide > small)
