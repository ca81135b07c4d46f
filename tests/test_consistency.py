"""The consistency monitor: quiet on a consistent flight, loud within a few seconds of an
injected inconsistency (the poses' scale doubling unmarked, an accelerometer bias step); the
cross-check against the fixed-lag smoother: its closed form, and a constant accelerometer
bias (outside the paper's model) caught where the filters' own innovations stay small."""

from __future__ import annotations

import numpy as np
import pytest

from mono_slam.app.config import application_scale
from mono_slam.datasets.sequence import ImuData
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.eval.paper.simulation import SimulatedRun, simulate_run
from mono_slam.eval.paper.slambox import constant_scale
from mono_slam.scale.config import ConsistencyConfig
from mono_slam.scale.consistency import agreement, chi2_quantile, cross_check, flagged_at, inconsistent_at, normal_bound
from mono_slam.scale.estimate import ScaleRun, estimate_scale
from mono_slam.scale.history import ScaleHistory

FLAG_WITHIN_S = 5.0  # an injected inconsistency is flagged within this many seconds
INJECT_AT_S = 20.0
ALL = ["ekf", "svsf", "svsf-ekf", "asvsf", "fixed-lag"]


@pytest.fixture(scope="module")
def sim() -> SimulatedRun:
    return simulate_run(40.0, seed=5, scale=constant_scale(4.0))


def _first_flag_after(run: ScaleRun, name: str, t0: int, after_s: float) -> float | None:
    c = run.histories[name].consistency
    t = (c.t_ns - t0) * 1e-9
    late = t[c.inconsistent & (t >= after_s)]
    return float(late[0] - after_s) if late.size else None


@pytest.mark.parametrize("dof", [12, 30, 60, 300, 1200])
def test_chi2_quantile_matches_scipy(dof: int) -> None:
    from scipy.stats import chi2

    for q in (0.5, 0.99, 0.999):
        assert chi2_quantile(q, dof) == pytest.approx(chi2.ppf(q, dof), rel=6e-3 if dof < 60 else 1e-3)


def test_the_monitor_is_quiet_on_a_consistent_flight(sim: SimulatedRun) -> None:
    run = estimate_scale(sim.poses, sim.imu, sim.bTc, ALL, application_scale())
    for name, h in run.histories.items():
        assert not h.consistency.flagged and h.consistency.fraction == 0.0, name
        assert name == "fixed-lag" or h.agreement.fraction == 0.0, name  # the cross-check agrees
        np.testing.assert_array_equal(h.sigma, h.sigma_filter)  # nothing inflated
        assert run.trusted(name) == (True, "consistent")


def test_an_unmarked_scale_change_is_flagged_and_its_sigma_inflated(sim: SimulatedRun) -> None:
    p, t0 = sim.poses, int(sim.poses.timestamps_ns[0])
    later = (p.timestamps_ns - t0) * 1e-9 > INJECT_AT_S
    k = int(np.flatnonzero(later)[0])
    positions = p.positions.copy()
    positions[later] = positions[k] + 2.0 * (positions[later] - positions[k])  # the SLAM unit halves
    run = estimate_scale(Trajectory(p.timestamps_ns, positions, p.quaternions, "slam"), sim.imu, sim.bTc, ALL,
                         application_scale())  # fmt: skip
    for name, h in run.histories.items():
        delay = _first_flag_after(run, name, t0, INJECT_AT_S)
        assert delay is not None and delay < FLAG_WITHIN_S, (name, delay)
        assert _first_flag_after(run, name, t0, 0.0) == pytest.approx(INJECT_AT_S + delay)  # nothing before it
        assert h.consistency.flagged and not run.trusted(name)[0]
        bad = inconsistent_at(h.consistency, h.t_ns)
        assert np.all(h.sigma[bad] > h.sigma_filter[bad])  # where inconsistent, the reported sigma is inflated
    assert not run.product()[1]


@pytest.mark.parametrize("name", ["ekf", "svsf-ekf", "asvsf", "fixed-lag"])
def test_an_accelerometer_bias_step_is_flagged(sim: SimulatedRun, name: str) -> None:
    """0.5 m/s^2 from 20 s on. Not the SVSF: outside its layer it moves the state onto each
    measurement, so its own innovations stay small (docs/scale.md, the consistency monitor)."""
    t, t0 = sim.imu.timestamps_ns, int(sim.poses.timestamps_ns[0])
    accel = sim.imu.accel.copy()
    accel[(t - t0) * 1e-9 > INJECT_AT_S] += [0.5, 0.0, 0.0]
    run = estimate_scale(sim.poses, ImuData(t, sim.imu.gyro, accel), sim.bTc, [name], application_scale())
    delay = _first_flag_after(run, name, t0, INJECT_AT_S)
    assert delay is not None and delay < FLAG_WITHIN_S
    assert _first_flag_after(run, name, t0, 0.0) == pytest.approx(INJECT_AT_S + delay)


def test_an_accelerometer_bias_step_leaves_nothing_trusted(sim: SimulatedRun) -> None:
    """1 m/s^2 from 20 s on, every estimator together: the SVSF's own innovations stay small
    and its scale goes 4 % off at 20 own sigmas, but it disagrees with the fixed-lag smoother
    (on the smoother's inflated sigma: that one's NIS flagged it). Nothing is trusted, and the
    product says so (the SVSF, last in the order, used to be handed out, trusted)."""
    t, t0 = sim.imu.timestamps_ns, int(sim.poses.timestamps_ns[0])
    accel = sim.imu.accel.copy()
    accel[(t - t0) * 1e-9 > INJECT_AT_S] += [1.0, 0.0, 0.0]
    run = estimate_scale(sim.poses, ImuData(t, sim.imu.gyro, accel), sim.bTc, ALL, application_scale())
    svsf = run.histories["svsf"]
    assert not svsf.consistency.flagged and svsf.agreement.flagged
    assert not any(run.trusted(name)[0] for name in ALL)
    assert not run.product()[1]


def test_a_front_end_that_loses_its_scale_is_never_trusted() -> None:
    """Issue 19's Vicon-room case: the front end's unit grows 80-fold in 2 s at 25 s and keeps
    it (the back end's chain collapsing). Every estimator is flagged within a second, none is
    trusted, and the product says so (it used to report a scale 70 times off, small sigma)."""
    from mono_slam.eval.paper.slambox import ScaleProfile

    def collapse(t: np.ndarray) -> np.ndarray:
        return np.where(t < 25.0, 0.03, 0.03 * np.clip(1 + (t - 25.0) / 2.0 * 79, 1, 80))

    profile: ScaleProfile = collapse
    sim = simulate_run(60.0, seed=8, scale=profile)
    run = estimate_scale(sim.poses, sim.imu, sim.bTc, ALL, application_scale())
    t0 = int(sim.poses.timestamps_ns[0])
    for name in ALL:
        delay = _first_flag_after(run, name, t0, 25.0)
        assert delay is not None and delay < 1.0, (name, delay)
        assert not run.trusted(name)[0], name
    name, trusted, why = run.product()
    assert not trusted and "no estimator is to be trusted" in why


def _history(t_s: np.ndarray, scale: np.ndarray, sigma: np.ndarray, name: str) -> ScaleHistory:
    t = np.round(np.asarray(t_s) * 1e9).astype(np.int64)
    empty = np.zeros(0)
    return ScaleHistory(name, t, np.asarray(scale, float), np.asarray(sigma, float), t, np.zeros((t.size, 16)),
                        empty, empty, 0.0, t.size, 0.0)  # fmt: skip


def test_the_cross_check_in_closed_form() -> None:
    """z at each of the reference's times from the estimator's newest value at or before it;
    beyond 3.29 (the 0.999 two-sided bound) it disagrees, and from then on the reported sigma
    is sqrt(d^2 - sigma_ref^2) until the next comparison."""
    cfg = ConsistencyConfig()
    assert normal_bound(0.999) == pytest.approx(3.2905, abs=1e-4)
    t = np.arange(0.0, 10.0, 0.1)
    est = _history(t, np.where(t < 5.0, 1.0, 1.2), np.full(t.size, 0.03), "ekf")
    ref = _history(np.array([2.05, 4.95, 5.05, 7.0]), np.full(4, 1.0), np.full(4, 0.04), "fixed-lag")
    a = agreement(est, ref, cfg)
    # at 5.05 s the newest estimate is the one of 5.0 s: 1.2
    np.testing.assert_allclose(a.z, [0.0, 0.0, 0.2 / 0.05, 0.2 / 0.05])
    np.testing.assert_array_equal(a.disagrees, [False, False, True, True])
    assert a.fraction == 0.5 and a.at_end and a.flagged and a.worst() == pytest.approx(4.0)
    cross_check(est, ref, cfg)
    need = np.sqrt(0.2**2 - 0.04**2)
    np.testing.assert_allclose(est.sigma[t < 5.05], 0.03)  # before the first disagreement: its own
    np.testing.assert_allclose(est.sigma[t >= 5.05], need)
    np.testing.assert_array_equal(flagged_at(est, est.t_ns), t >= 5.05)
    quiet = _history(t, np.full(t.size, 1.1), np.full(t.size, 0.03), "svsf")
    assert not agreement(quiet, ref, cfg).flagged  # 0.1 / 0.05 = 2 sigma: within


def test_a_constant_accelerometer_bias_is_caught_by_the_cross_check(sim: SimulatedRun) -> None:
    """An accelerometer bias of (0.3, 0.2, 0) m/s^2 throughout: the paper's filters have no bias
    state and take it for scale, many of their own sigmas off; the fixed-lag smoother estimates
    it. Every filter is flagged (the SVSF by the cross-check alone: its innovations stay small),
    its reported sigma covers its error, and the product is the smoother, trusted."""
    imu = ImuData(sim.imu.timestamps_ns, sim.imu.gyro, sim.imu.accel + np.array([0.3, 0.2, 0.0]))
    run = estimate_scale(sim.poses, imu, sim.bTc, ALL, application_scale())
    smoother = run.histories["fixed-lag"]
    assert abs(smoother.scale[-1] / 4.0 - 1) < 0.005 and run.trusted("fixed-lag")[0]
    for name in ("ekf", "svsf", "svsf-ekf", "asvsf"):
        h = run.histories[name]
        error = h.scale[-1] - 4.0
        assert abs(error) > 4 * h.sigma_filter[-1], name  # a confident wrong answer, left alone (5.5-9.3 here)
        assert not run.trusted(name)[0], name
        assert h.agreement.flagged, name
        assert abs(error) < 1.5 * h.sigma[-1], name  # what it reports now covers it
    assert not run.histories["svsf"].consistency.flagged  # its own NIS does not see it
    assert "disagrees with the fixed-lag smoother (online)'s" in run.trusted("svsf")[1]
    assert run.product()[:2] == ("fixed-lag", True)


def test_no_cross_check_without_a_consistent_reference(sim: SimulatedRun) -> None:
    """Without the fixed-lag smoother nothing is cross-checked."""
    run = estimate_scale(sim.poses, sim.imu, sim.bTc, ["ekf", "svsf"], application_scale())
    assert all(h.agreement is None for h in run.histories.values())
