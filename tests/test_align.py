"""Umeyama alignment (used for Table 2's ATE): round trips and degenerate inputs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mono_slam.eval.align import DegenerateAlignmentError, apply, ate_rmse, umeyama


def test_sim3_round_trip_recovers_a_known_transform() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(100, 3)) * 3
    R = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    t = np.array([1.0, -2.0, 0.5])
    y = 1.234 * x @ R.T + t
    R_, t_, s_ = umeyama(x, y, with_scale=True)
    np.testing.assert_allclose(R_, R, atol=1e-12)
    np.testing.assert_allclose(t_, t, atol=1e-12)
    assert s_ == pytest.approx(1.234, abs=1e-12)
    np.testing.assert_allclose(apply(R_, t_, s_, x), y, atol=1e-11)
    R2, t2, s2 = umeyama(x, x @ R.T + t, with_scale=False)
    assert s2 == 1.0 and np.allclose(R2, R, atol=1e-12) and np.allclose(t2, t, atol=1e-12)


def test_se3_alignment_does_not_hide_a_wrong_scale() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(size=(50, 3))
    rmse_se3, _ = ate_rmse(1.1 * x, x, with_scale=False)
    rmse_sim3, s = ate_rmse(1.1 * x, x, with_scale=True)
    assert rmse_se3 > 0.05 and rmse_sim3 < 1e-12 and s == pytest.approx(1 / 1.1)


def test_degenerate_alignments_are_refused() -> None:
    with pytest.raises(DegenerateAlignmentError, match="at least 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.linspace(0, 1, 10), [1.0, 2.0, 3.0])
    with pytest.raises(DegenerateAlignmentError, match="collinear"):
        umeyama(line, line + 1.0)
