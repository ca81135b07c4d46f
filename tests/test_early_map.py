"""The early map's numerical core (mono_slam/frontend/early_map.py) against closed forms."""

from __future__ import annotations

import numpy as np

from mono_slam.frontend.early_map import glitches, moving_scale, resected_centre

SCALE_EXACT_TOL = 1e-9  # a scale linear in time, noise-free: recovered to rounding
SCALE_NOISY_TOL = 0.01  # 2 mm of noise on 10 cm of bobbing, 0.5 s windows at 20 Hz, 1 s from the ends
SCALE_NOISY_END_TOL = 0.02  # at the ends the window is one-sided and the scale's slope extrapolates
CENTRE_TOL_M = 1e-6  # a noise-free resection
RESECTION_NOISE_M = 0.01  # the centres' noise in the glitch tests; a glitch is 10 times it


def _bobbing(n: int = 80, rate_hz: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) / rate_hz
    x = np.column_stack([0.1 * np.sin(2.0 * np.pi * 0.8 * t), 0.05 * np.cos(2.0 * np.pi * 0.5 * t), 0.01 * t])
    return t, x


def _scaled_steps(t: np.ndarray, x: np.ndarray, s) -> np.ndarray:  # type: ignore[no-untyped-def]
    """The track whose steps are x's scaled by s at each step's mid-time (the join's model)."""
    mid = 0.5 * (t[1:] + t[:-1])
    return np.vstack([np.zeros(3), np.cumsum(s(mid)[:, None] * np.diff(x, axis=0), axis=0)]) + 1.0


def test_a_scale_linear_in_time_is_recovered_exactly() -> None:
    t, x = _bobbing()
    s = lambda tt: 1.3 - 0.2 * tt  # noqa: E731  (the EKF's converging scale, 1.3 -> 0.5 over 4 s)
    y = _scaled_steps(t, x, s)
    got = moving_scale(t, x, y, t, 0.5, 0.05)
    np.testing.assert_allclose(got, s(t), atol=SCALE_EXACT_TOL)


def test_a_constant_scale_through_noise_and_none_without_motion() -> None:
    t, x = _bobbing()
    rng = np.random.default_rng(4)
    y = 0.8 * x + rng.normal(0.0, 0.002, x.shape)
    got = moving_scale(t, x, y, t, 0.5, 0.05)
    inner = (t >= t[0] + 1.0) & (t <= t[-1] - 1.0)
    assert np.isfinite(got).all() and np.abs(got[inner] - 0.8).max() < SCALE_NOISY_TOL
    assert np.abs(got - 0.8).max() < SCALE_NOISY_END_TOL
    still = np.zeros_like(x)  # a hover: nothing to fit
    assert np.isnan(moving_scale(t, still, y, t, 0.5, 0.05)).all()


def test_a_resection_finds_the_camera_centre_from_a_guess_off_by_10_cm() -> None:
    rng = np.random.default_rng(2)
    K = np.array([[450.0, 0.0, 370.0], [0.0, 450.0, 250.0], [0.0, 0.0, 1.0]])
    pts = np.column_stack([rng.uniform(-1, 1, 40), rng.uniform(-0.7, 0.7, 40), rng.uniform(2, 4, 40)])
    centre = np.array([0.2, -0.1, 0.3])
    uv = (pts - centre) @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    guess = np.eye(4)
    guess[:3, 3] = centre + np.array([0.1, 0.0, -0.05])
    got = resected_centre(pts, uv, K, guess, 8, 3.0)
    assert got is not None and np.linalg.norm(got - centre) < CENTRE_TOL_M
    assert resected_centre(pts[:5], uv[:5], K, guess, 8, 3.0) is None  # fewer than 8


def _glitch_case(seed: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 1 m/s path at 10 Hz, its placement exact, its resected centres 1 cm noisy."""
    rng = np.random.default_rng(seed)
    t = np.arange(12) / 10.0
    placed = np.column_stack([t, 0.05 * np.sin(t), np.zeros_like(t)])
    return t, placed, placed + rng.normal(0.0, RESECTION_NOISE_M, placed.shape)


def test_an_early_frame_placed_off_its_path_is_a_glitch_and_nothing_else_is() -> None:
    t, placed, centres = _glitch_case()
    after = np.array([1.2, 0.05 * np.sin(1.2), 0.0])
    assert not glitches(t, placed, centres, 1.2, after, 3.0).any()  # noise alone: none
    off = placed.copy()
    off[1] += [0.10, 0.05, 0.0]  # the EKF's first step after starting in motion (the KITTI clip: 0.3 m of 0.43)
    off[11] += [0.0, 0.0, 0.12]  # the last early frame: its next neighbour is the anchor
    assert np.flatnonzero(glitches(t, off, centres, 1.2, after, 3.0)).tolist() == [1, 11]


def test_a_failed_resection_is_not_taken_for_a_glitch() -> None:
    t, placed, centres = _glitch_case()
    after = np.array([1.2, 0.05 * np.sin(1.2), 0.0])
    centres[4] += [0.0, 0.3, 0.0]  # the resection is off, the placement on the neighbours' line
    assert not glitches(t, placed, centres, 1.2, after, 3.0).any()


def test_no_glitch_without_enough_resections_a_factor_or_a_frame_before_it() -> None:
    t, placed, centres = _glitch_case()
    after = np.array([1.2, 0.05 * np.sin(1.2), 0.0])
    off = placed.copy()
    off[0] += [0.2, 0.0, 0.0]  # the first frame: no neighbour before it to judge by
    off[6] += [0.2, 0.0, 0.0]
    assert np.flatnonzero(glitches(t, off, centres, 1.2, after, 3.0)).tolist() == [6]
    assert not glitches(t, off, centres, 1.2, after, 0.0).any()
    few = np.full_like(centres, np.nan)
    few[4:8] = centres[4:8]  # four resections: no median to judge by
    assert not glitches(t, off, few, 1.2, after, 3.0).any()
