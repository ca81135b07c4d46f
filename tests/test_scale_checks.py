"""No confident wrong scale: the inputs that cannot both be right give one clear line, and
those that are right but awkward (a late IMU, a clock offset, a start in flight) give the
right scale with a note.

Every case is generated: a 40 s simulated flight (3 s at rest) with the ADIS16448 IMU and the
SLAM box at a true scale of 4 (1 cm noise), then the one thing a user could get wrong.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mono_slam.app.config import application_scale
from mono_slam.datasets.sequence import ImuData
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.eval.paper.simulation import SimulatedRun, simulate_run
from mono_slam.eval.paper.slambox import constant_scale
from mono_slam.scale.checks import InconsistentInputsError
from mono_slam.scale.estimate import UnobservableScaleError, estimate_scale
from mono_slam.scale.frames import ImuError
from mono_slam.scale.initial import compare_rotation_rates, fit_motion

TRUTH = 4.0
RIGHT = 0.02  # relative: a scale within this of the truth is the right answer here
FILTERS = ["ekf", "fixed-lag"]


@pytest.fixture(scope="module")
def sim() -> SimulatedRun:
    return simulate_run(40.0, seed=5, scale=constant_scale(TRUTH))


def _run(poses: Trajectory, imu: ImuData, sim: SimulatedRun):  # type: ignore[no-untyped-def]
    return estimate_scale(poses, imu, sim.bTc, FILTERS, application_scale())


def _poses(sim: SimulatedRun, positions: np.ndarray, rotations: Rotation | None = None) -> Trajectory:
    q = sim.poses.quaternions if rotations is None else rotations.as_quat()
    return Trajectory(sim.poses.timestamps_ns, positions, q, "slam")


def test_a_consistent_flight_passes_every_check(sim: SimulatedRun) -> None:
    run = _run(sim.poses, sim.imu, sim)
    assert all(run.trusted(n)[0] for n in FILTERS)
    for h in run.histories.values():
        assert h.scale[-1] == pytest.approx(TRUTH, rel=RIGHT)
    assert run.checks.rates is not None and abs(run.checks.rates.time_offset_s) < 0.003
    assert run.checks.time_offset_applied_s == 0.0
    np.testing.assert_allclose(run.alignment.gyro_bias, run.checks.rates.gyro_bias)
    assert run.checks.observable_from_s is not None and run.checks.observable_from_s < 20


@pytest.mark.parametrize(("factor", "words"), [(180 / np.pi, r"57\.\d? times|5\d\.\d times.*deg/s"),
                                               (-1.0, "sign is flipped")], ids=["deg/s", "sign"])  # fmt: skip
def test_a_gyroscope_in_another_unit_or_sign_is_one_line(sim: SimulatedRun, factor: float, words: str) -> None:
    imu = ImuData(sim.imu.timestamps_ns, factor * sim.imu.gyro, sim.imu.accel)
    with pytest.raises(ImuError, match=words):
        _run(sim.poses, imu, sim)


def test_turned_gyroscope_axes_are_one_line(sim: SimulatedRun) -> None:
    swapped = ImuData(sim.imu.timestamps_ns, sim.imu.gyro[:, [1, 0, 2]] * [1, -1, 1], sim.imu.accel)  # 90 deg about z
    with pytest.raises(InconsistentInputsError, match=r"axes are turned by 90 deg"):
        _run(sim.poses, swapped, sim)


def test_poses_reversed_in_time_are_one_line(sim: SimulatedRun) -> None:
    p = sim.poses
    reversed_poses = Trajectory(p.timestamps_ns, p.positions[::-1].copy(), p.quaternions[::-1].copy(), "slam")
    with pytest.raises(InconsistentInputsError, match="does not follow the gyroscope"):
        _run(reversed_poses, sim.imu, sim)


def test_a_mirrored_pose_frame_is_one_line(sim: SimulatedRun) -> None:
    M = np.diag([-1.0, 1.0, 1.0])
    with pytest.raises(InconsistentInputsError, match="do not follow the IMU's motion"):
        _run(_poses(sim, sim.poses.positions @ M), sim.imu, sim)  # positions mirrored, rotations kept
    rot = Rotation.from_matrix(M @ sim.poses.rotations.as_matrix() @ M)  # the whole frame mirrored
    with pytest.raises(InconsistentInputsError, match="turned by 180 deg"):
        _run(_poses(sim, sim.poses.positions @ M, rot), sim.imu, sim)


def test_constant_velocity_poses_against_a_manoeuvring_imu_are_one_line(sim: SimulatedRun) -> None:
    t = (sim.poses.timestamps_ns - sim.poses.timestamps_ns[0]) * 1e-9
    straight = sim.poses.positions[0] + np.outer(t, [0.1, 0.05, 0.0])
    with pytest.raises(InconsistentInputsError, match="explain 0 %"):
        _run(_poses(sim, straight), sim.imu, sim)


def test_a_pure_rotation_gives_no_scale(sim: SimulatedRun) -> None:
    still = sim.poses.positions[:1] + np.random.default_rng(0).normal(0.0, 1e-3, sim.poses.positions.shape)
    with pytest.raises(UnobservableScaleError, match="not observable"):
        _run(_poses(sim, still), sim.imu, sim)


def test_motion_that_agrees_but_never_shows_the_scale_is_not_observable() -> None:
    """A constant velocity that the IMU agrees with (the IMU synthesized from the same
    straight flight): nothing contradicts, but nothing shows the scale either: the run says
    so and no estimate is trusted or converged."""
    sim = simulate_run(30.0, seed=1, scale=constant_scale(TRUTH))
    t_imu = (sim.imu.timestamps_ns - sim.imu.timestamps_ns[0]) * 1e-9
    t = (sim.poses.timestamps_ns - sim.poses.timestamps_ns[0]) * 1e-9
    positions = sim.poses.positions[0] + np.outer(t, [0.2, 0.0, 0.0]) / TRUTH  # 0.2 m/s along x throughout
    level = Rotation.from_matrix(np.repeat(sim.poses.rotations[0].as_matrix()[None], len(t), axis=0))
    up_b = sim.imu.accel[:100].mean(axis=0)
    rng = np.random.default_rng(2)
    imu = ImuData(sim.imu.timestamps_ns, rng.normal(0, 2e-3, (t_imu.size, 3)),
                  up_b + rng.normal(0, 0.02, (t_imu.size, 3)))  # fmt: skip
    run = estimate_scale(_poses(sim, positions + rng.normal(0, 1e-3, positions.shape), level), imu, sim.bTc,
                         FILTERS, application_scale())  # fmt: skip
    assert run.checks.observable_from_s is None and any("not observable" in n for n in run.notes)
    assert not any(run.trusted(n)[0] for n in run.histories)
    _, trusted, why = run.product()
    assert not trusted and "does not show the scale" in why


def test_an_imu_that_starts_late_drops_the_poses_before_it(sim: SimulatedRun) -> None:
    t = sim.imu.timestamps_ns
    late = t >= sim.poses.timestamps_ns[0] + 5 * 10**9
    run = _run(sim.poses, ImuData(t[late], sim.imu.gyro[late], sim.imu.accel[late]), sim)
    assert any("100 poses outside the IMU's time span were dropped (100 before it" in n for n in run.notes)
    name, trusted, _ = run.product()
    assert trusted and run.histories[name].scale[-1] == pytest.approx(TRUTH, rel=RIGHT)


@pytest.mark.parametrize("offset_s", [0.05, 0.5, -0.2], ids=["imu 50 ms late", "500 ms late", "200 ms early"])
def test_a_clock_offset_is_found_applied_and_reported(sim: SimulatedRun, offset_s: float) -> None:
    imu = ImuData(sim.imu.timestamps_ns + int(offset_s * 1e9), sim.imu.gyro, sim.imu.accel)
    run = _run(sim.poses, imu, sim)
    assert run.checks.time_offset_applied_s == pytest.approx(offset_s, abs=0.002)
    found = [n for n in run.notes if "applied" in n]
    ms = float(re.search(r"([\d.]+) ms (late|early)", found[0]).group(1))  # type: ignore[union-attr]
    assert ms == pytest.approx(1e3 * abs(offset_s), abs=2.0) and ("late" if offset_s > 0 else "early") in found[0]
    for h in run.histories.values():
        assert h.scale[-1] == pytest.approx(TRUTH, rel=RIGHT)


def test_rate_comparison_recovers_a_known_offset_bias_and_unit() -> None:
    """The closed-form comparison on its own: a known clock offset (to 2 ms), gyro
    bias (to 1e-3 rad/s) and a unit of 1 (to the regression's dilution by the poses' noise)."""
    sim = simulate_run(30.0, seed=4)
    bias = np.array([0.01, -0.02, 0.03])
    imu = ImuData(sim.imu.timestamps_ns + 37_000_000, sim.imu.gyro + bias, sim.imu.accel)
    rc = compare_rotation_rates(sim.poses, imu, sim.bTc)
    assert rc is not None and rc.enough_rotation
    assert rc.time_offset_s == pytest.approx(0.037, abs=0.002)
    np.testing.assert_allclose(rc.gyro_bias, bias, atol=1e-3)
    assert rc.gain == pytest.approx(1.0, abs=0.1) and rc.axes_deg < 2.0 and not rc.mirrored


def test_motion_fit_recovers_scale_and_gravity_of_a_simulated_flight() -> None:
    """Noise-free poses and IMU: the fit's scale within 0.5 % and gravity within 0.2 deg."""
    sim = simulate_run(20.0, seed=6, scale=constant_scale(0.3), imu_noise=False, sigma_position=0.0)
    t0 = sim.poses.timestamps_ns[0]
    sub = sim.poses.subset((sim.poses.timestamps_ns >= t0 + 3 * 10**9) & (sim.poses.timestamps_ns <= t0 + 13 * 10**9))
    fit = fit_motion(sub, sim.imu, sim.bTc)
    assert fit is not None and fit.scale == pytest.approx(0.3, rel=0.005) and fit.explained > 0.99
    # the SLAM box's frame: up is where its rotation took the world's z
    from mono_slam.eval.align import umeyama

    i = np.searchsorted(sim.groundtruth.timestamps_ns, sim.poses.timestamps_ns)
    wTc = sim.groundtruth.matrices()[np.clip(i, 0, len(sim.groundtruth) - 1)] @ sim.bTc
    R, _, _ = umeyama(sim.poses.positions, wTc[:, :3, 3], with_scale=True)
    angle = np.degrees(np.arccos(np.clip(fit.up_s @ (R.T @ [0.0, 0.0, 1.0]), -1, 1)))
    assert angle < 0.2


@pytest.mark.realdata
def test_a_window_that_starts_in_flight_gets_the_right_scale(euroc_root) -> None:  # type: ignore[no-untyped-def]
    """The real MH_01 flight and IMU, a 60 s window from 100 s in (no rest at its start),
    the SLAM box at scale 1.1: every estimator within 5 % or flagged untrusted, the product
    within 3 of its sigmas and 5 %."""
    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.eval.paper.slambox import simulate_slam
    from mono_slam.scale.filters import FILTERS as ALL

    seq = open_sequence(euroc_root / "MH_01_easy")
    gt = seq.groundtruth_body()
    assert gt is not None and seq.imu is not None and seq.camera is not None
    cam_t = seq.camera.timestamps
    t0 = gt.timestamps_ns[0]
    w = (cam_t >= t0 + 100 * 10**9) & (cam_t <= t0 + 160 * 10**9)
    sTc, _ = simulate_slam(gt, seq.bTc, cam_t[w], constant_scale(1.1), np.random.default_rng([0, 5]))
    run = estimate_scale(sTc, seq.imu, seq.bTc, list(ALL), application_scale())
    for n, h in run.histories.items():
        assert abs(h.scale[-1] / 1.1 - 1) < 0.05 or not run.trusted(n)[0], n
    name, trusted, _ = run.product()
    h = run.histories[name]
    assert trusted and abs(h.scale[-1] - 1.1) < min(3 * h.sigma[-1], 0.05 * 1.1)  # right, within its own sigma
