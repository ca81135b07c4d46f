"""The GTSAM smoothing baseline recovers a known scale on a simulated run."""

from __future__ import annotations

import pytest

from eval.paper.simulation import simulate_run
from eval.paper.slambox import constant_scale
from scale.smoother import smooth_scale

SCALE_TOL = 0.005  # relative, on a 40 s simulated flight


@pytest.mark.parametrize("true_scale", [0.3, 2.0])
def test_smoother_recovers_a_known_scale(true_scale: float) -> None:
    sim = simulate_run(40.0, seed=1, scale=constant_scale(true_scale))
    r = smooth_scale(sim.poses, sim.imu, sim.bTc)
    assert r.scale == pytest.approx(true_scale, rel=SCALE_TOL)
    assert 0 < r.sigma < 0.01 * true_scale
    assert abs(r.scale - true_scale) < 4 * r.sigma  # consistent with its own uncertainty
    assert r.error_final < r.error_initial
