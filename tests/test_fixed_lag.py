"""The online fixed-lag smoother: the offline smoother when its window holds the whole flight,
near the truth with a short one, its sigma consistent after marginalisation (NEES over
seeds), its pose factor's Jacobians right."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest

from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.eval.paper.slambox import constant_scale
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.estimate import estimate_scale
from mono_slam.scale.smoother import smooth_scale

# relative: online with the whole flight in its window against the offline optimum (iSAM2 relinearises,
# and so re-weighs the pose factors' Huber loss, only past its threshold: 3e-4 measured; 4e-6 without the loss)
EQUAL_OFFLINE = 5e-4
NEAR_TRUTH = 0.01  # relative, final scale with a 3 s window on a 30 s flight
TRUE_SCALE = 2.0


def _cfg(window_s: float) -> ScaleConfig:
    cfg = ScaleConfig()
    cfg.fixed_lag.window_s = window_s
    # the SLAM box's own noise, so that the sigma can be judged (NEES)
    cfg.fixed_lag.sigma_position_m, cfg.fixed_lag.sigma_rotation = 0.01, 0.002
    return cfg


def test_a_window_over_the_whole_flight_is_the_offline_smoother() -> None:
    sim = simulate_run(30.0, seed=2, scale=constant_scale(TRUE_SCALE))
    run = estimate_scale(sim.poses, sim.imu, sim.bTc, ["fixed-lag"], _cfg(1000.0))
    h = run.histories["fixed-lag"]
    assert run.poses is not None and run.imu is not None
    off = smooth_scale(run.poses, run.imu, sim.bTc, sigma_position_m=0.01, sigma_rotation=0.002,
                       alignment=run.alignment)  # fmt: skip
    assert h.scale[-1] == pytest.approx(off.scale, rel=EQUAL_OFFLINE)
    assert h.sigma_filter[-1] == pytest.approx(off.sigma, rel=0.1)  # a marginal at its own linearisation's weights
    assert h.runtime_s < 10 * (h.t_ns[-1] - h.t_ns[0]) * 1e-9  # far faster than the flight (benchmarks say how much)


def test_a_short_window_stays_near_the_truth_and_its_sigma_is_consistent() -> None:
    """12 seeded 30 s flights, a 3 s window: every final scale within NEAR_TRUTH, and the
    normalised errors' mean square (NEES, 1 dof) inside chi2(12)'s 99 % interval over 12."""
    errors = []
    for seed in range(12):
        sim = simulate_run(30.0, seed=10 + seed, scale=constant_scale(TRUE_SCALE))
        h = estimate_scale(sim.poses, sim.imu, sim.bTc, ["fixed-lag"], _cfg(3.0)).histories["fixed-lag"]
        assert h.scale[-1] == pytest.approx(TRUE_SCALE, rel=NEAR_TRUTH), seed
        errors.append((h.scale[-1] - TRUE_SCALE) / h.sigma_filter[-1])
    nees = float(np.mean(np.square(errors)))
    assert 0.26 < nees < 2.18, nees  # chi2.ppf([0.005, 0.995], 12) / 12


def test_it_emits_after_its_first_window_and_places_every_pose() -> None:
    sim = simulate_run(20.0, seed=3, scale=constant_scale(TRUE_SCALE))
    cfg = ScaleConfig()
    run = estimate_scale(sim.poses, sim.imu, sim.bTc, ["fixed-lag"], cfg)
    h = run.histories["fixed-lag"]
    assert run.poses is not None
    first = (h.t_ns[0] - run.poses.timestamps_ns[0]) * 1e-9
    assert cfg.fixed_lag.init_s - 0.5 <= first <= cfg.fixed_lag.init_s + 0.5  # nothing before its first batch
    metric = run.metric("fixed-lag")
    assert len(metric) == len(run.poses) and np.all(np.isfinite(metric.positions))


def test_the_pose_factor_jacobians_match_finite_differences() -> None:
    import gtsam

    from mono_slam.scale.smoother import pose_error

    rng = np.random.default_rng(0)
    bTc = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.5, 3)), rng.normal(0, 0.1, 3))
    keys = [gtsam.symbol("x", 0), gtsam.symbol("t", 0), gtsam.symbol("s", 0)]
    sRc, sPc = gtsam.Rot3.Expmap(rng.normal(0, 1, 3)), rng.normal(0, 2, 3)
    factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(6), keys, partial(pose_error, sRc, sPc, bTc))
    values = gtsam.Values()
    values.insert(keys[0], gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 1, 3)), rng.normal(0, 3, 3)))
    values.insert(keys[1], gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 1, 3)), rng.normal(0, 3, 3)))
    values.insert(keys[2], np.array([1.7]))
    # at a pose consistent with the measurement, so that the residual is small
    x = values.atPose3(keys[1]).compose(gtsam.Pose3(sRc, 1.7 * sPc)).compose(bTc.inverse())
    x = x.retract(rng.normal(0, 0.01, 6))
    values.update(keys[0], x)
    analytic = factor.linearize(values).jacobian()[0]
    h = 1e-6
    numeric = np.zeros_like(analytic)
    col = 0
    for key, dim in zip(keys, (6, 6, 1), strict=True):
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = h
            plus, minus = gtsam.Values(values), gtsam.Values(values)
            if dim == 6:
                plus.update(key, values.atPose3(key).retract(d))
                minus.update(key, values.atPose3(key).retract(-d))
            else:
                plus.update(key, values.atVector(key) + d)
                minus.update(key, values.atVector(key) - d)
            numeric[:, col] = (factor.unwhitenedError(plus) - factor.unwhitenedError(minus)) / (2 * h)
            col += 1
    np.testing.assert_allclose(analytic, numeric, atol=2e-5)


def test_a_new_segment_starts_a_new_scale() -> None:
    """A 60 s flight whose SLAM unit doubles at 30 s, marked as a new segment: the smoother
    starts again there, and each segment's scale ends within 3 % (tests/test_segments.py
    holds the filters to the same)."""
    from mono_slam.eval.paper.slambox import step_scale

    sim = simulate_run(60.0, seed=7, scale=step_scale(30.0, 2.0, 1.0))
    seg = (sim.true_scale < 2.0).astype(np.int64)
    run = estimate_scale(sim.poses, sim.imu, sim.bTc, ["fixed-lag"], ScaleConfig(), seg)
    h = run.histories["fixed-lag"]
    k = int(np.flatnonzero(seg)[0])
    before = h.t_ns < sim.poses.timestamps_ns[k]
    assert h.scale[before][-1] == pytest.approx(2.0, rel=0.03)
    assert h.scale[-1] == pytest.approx(1.0, rel=0.03)
    assert any("segment" in r.reason for r in h.resets)
