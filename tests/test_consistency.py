"""The consistency monitor: quiet on a consistent flight, loud within a few seconds of an
injected inconsistency (the poses' scale doubling unmarked, an accelerometer bias step)."""

from __future__ import annotations

import numpy as np
import pytest

from mono_slam.app.config import application_scale
from mono_slam.datasets.sequence import ImuData
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.eval.paper.simulation import SimulatedRun, simulate_run
from mono_slam.eval.paper.slambox import constant_scale
from mono_slam.scale.consistency import chi2_quantile, inconsistent_at
from mono_slam.scale.estimate import ScaleRun, estimate_scale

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
    assert not trusted and "no estimator is consistent" in why
