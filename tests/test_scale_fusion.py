"""Frame alignment, multi-rate fusion and the safeguards, on simulated runs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mono_slam.datasets.errors import InputError
from mono_slam.datasets.sequence import ImuData
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.eval.paper.slambox import constant_scale
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.estimate import estimate_scale
from mono_slam.scale.frames import AlignmentError, align_frames
from mono_slam.scale.fusion import FusionInputs

# named tolerances for scenario 1 (lambda0 = 0.5, true 1), seed 0, 30 s
CONVERGE_S = {"ekf": 8.0, "svsf": 20.0, "svsf-ekf": 8.0, "asvsf": 8.0}
SCALE_ERROR_AFTER_CONVERGENCE = 0.01


@pytest.fixture(scope="module")
def run30():  # type: ignore[no-untyped-def]
    return simulate_run(30.0, seed=0, scale=constant_scale(1.0))


def test_alignment_undoes_a_known_rotation(run30) -> None:  # type: ignore[no-untyped-def]
    """The SLAM frame is a random rotation of the world: R_ns must undo it up to a yaw."""
    rng = np.random.default_rng(1)
    from mono_slam.eval.paper.slambox import simulate_slam

    sTc, _ = simulate_slam(run30.groundtruth, run30.bTc, run30.poses.timestamps_ns, constant_scale(2.0), rng,
                           sigma_position=0.0, sigma_attitude=0.0)  # fmt: skip
    a = align_frames(sTc, run30.imu.timestamps_ns, run30.imu.gyro, run30.imu.accel, run30.bTc)
    # the world->SLAM rotation from two displacement sets
    d_w = run30.groundtruth.interpolate(sTc.timestamps_ns[[0, 100, 300]]).positions
    wTc = run30.groundtruth.interpolate(sTc.timestamps_ns).matrices() @ run30.bTc
    d_w = wTc[[100, 300], :3, 3] - wTc[0, :3, 3]
    d_n = (sTc.positions[[100, 300]] - sTc.positions[0]) @ a.R_ns.T * 2.0
    # nav and world differ by a rotation about z only: z components and norms agree
    np.testing.assert_allclose(d_n[:, 2], d_w[:, 2], atol=2e-3)
    np.testing.assert_allclose(np.linalg.norm(d_n, axis=1), np.linalg.norm(d_w, axis=1), atol=1e-9)
    z = a.vision_measurements(sTc)
    assert np.abs(z[:20, 3:5]).max() < 2e-3  # at rest the vehicle frame is level
    assert a.rest_is_static


def test_all_four_converge_on_scenario_1(run30) -> None:  # type: ignore[no-untyped-def]
    cfg = ScaleConfig()
    cfg.initial.scale = 0.5
    result = estimate_scale(run30.poses, run30.imu, run30.bTc, ["ekf", "svsf", "svsf-ekf", "asvsf"], cfg)
    for name, h in result.histories.items():
        conv = h.converged_s(1.0)
        assert conv is not None and conv <= CONVERGE_S[name], (name, conv)
        t = (h.t_ns - h.t_ns[0]) * 1e-9
        assert np.abs(h.scale[t > conv] - 1.0).max() < SCALE_ERROR_AFTER_CONVERGENCE
        assert not h.resets and h.sigma[-1] < 0.05
        imu_t = run30.imu.timestamps_ns
        np.testing.assert_array_equal(h.t_ns, imu_t[imu_t > h.vision_t_ns[0]])  # lambda at every IMU step


def test_metric_trajectory_is_metric(run30) -> None:  # type: ignore[no-untyped-def]
    from mono_slam.eval.paper.slambox import simulate_slam

    sTc, _ = simulate_slam(run30.groundtruth, run30.bTc, run30.poses.timestamps_ns, constant_scale(3.0),
                           np.random.default_rng(2))  # fmt: skip
    result = estimate_scale(sTc, run30.imu, run30.bTc, ["ekf"])
    metric = result.metric("ekf")
    wTc = run30.groundtruth.interpolate(metric.timestamps_ns).matrices() @ run30.bTc
    late = metric.times_s > 15
    d_est = np.linalg.norm(metric.positions[late] - metric.positions[late][0], axis=1)
    d_gt = np.linalg.norm(wTc[late, :3, 3] - wTc[late][0, :3, 3], axis=1)
    assert np.abs(d_est - d_gt).max() < 0.05  # metres, after convergence


def test_garbage_in_gives_clear_errors(run30) -> None:  # type: ignore[no-untyped-def]
    imu = run30.imu
    bad = imu.accel.copy()
    bad[500, 1] = np.nan
    with pytest.raises(InputError, match="imu accel sample 500 is not finite"):
        estimate_scale(run30.poses, ImuData(imu.timestamps_ns, imu.gyro, bad), run30.bTc, ["ekf"])
    empty = Trajectory(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)))
    with pytest.raises(AlignmentError, match="at least two poses"):
        estimate_scale(empty, imu, run30.bTc, ["ekf"])
    later = Trajectory(run30.poses.timestamps_ns + 10**12, run30.poses.positions, run30.poses.quaternions)
    with pytest.raises(AlignmentError, match="do not overlap"):
        estimate_scale(later, imu, run30.bTc, ["ekf"])
    with pytest.raises(InputError, match="need at least two vision poses"):
        FusionInputs(np.zeros(1, np.int64), np.zeros((1, 6)), imu.timestamps_ns, imu.gyro, imu.accel)


def test_a_divergent_scale_is_detected_and_the_filter_reset(run30) -> None:  # type: ignore[no-untyped-def]
    cfg = ScaleConfig()
    cfg.initial.scale = 0.5
    cfg.safeguards.scale_max = 1.5  # lambda > 0.75 counts as divergent here; the truth is 1
    h = estimate_scale(run30.poses, run30.imu, run30.bTc, ["ekf"], cfg).histories["ekf"]
    assert h.resets and "divergent scale" in h.resets[0].reason and h.resets[0].filter == "ekf"
    assert np.all(np.isfinite(h.scale)) and h.scale.max() < 0.75 + 1e-9


def test_frames_with_an_arbitrary_slam_frame_and_scale(run30) -> None:  # type: ignore[no-untyped-def]
    """Same run, SLAM frame rotated by 120 deg about a tilted axis and scaled by 1/4."""
    R = Rotation.from_rotvec([1.2, -0.8, 1.5])
    p = R.apply(run30.poses.positions) / 4.0
    q = (R * run30.poses.rotations).as_quat()
    sTc = Trajectory(run30.poses.timestamps_ns, p, q)
    h = estimate_scale(sTc, run30.imu, run30.bTc, ["ekf"]).histories["ekf"]
    assert h.scale[-1] == pytest.approx(4.0, rel=0.01)


def test_position_noise_is_measured_in_the_sources_units(run30) -> None:  # type: ignore[no-untyped-def]
    from mono_slam.eval.paper.slambox import simulate_slam
    from mono_slam.scale.noise import measured_position_noise

    for lam in (0.37, 1.0, 4.0):
        sTc, _ = simulate_slam(run30.groundtruth, run30.bTc, run30.poses.timestamps_ns, constant_scale(lam),
                               np.random.default_rng(3), sigma_position=0.01)  # fmt: skip
        assert measured_position_noise(sTc) * lam == pytest.approx(0.01, rel=0.1)


@pytest.mark.parametrize("lam", [0.2, 1.0, 8.0])
def test_scale_guess_from_motion_is_within_a_few_percent_of_the_truth(run30, lam: float) -> None:  # type: ignore[no-untyped-def]
    from mono_slam.eval.paper.slambox import simulate_slam
    from mono_slam.scale.estimate import motion_onset_ns, scale_guess

    sTc, _ = simulate_slam(run30.groundtruth, run30.bTc, run30.poses.timestamps_ns, constant_scale(lam),
                           np.random.default_rng(4))  # fmt: skip
    a = align_frames(sTc, run30.imu.timestamps_ns, run30.imu.gyro, run30.imu.accel, run30.bTc)
    start = motion_onset_ns(run30.imu, a, int(sTc.timestamps_ns[0])) - 500_000_000
    guess = scale_guess(sTc, run30.imu, run30.bTc, start, 6.0)
    assert guess is not None and 0.95 < guess / lam < 1.05
    cfg = ScaleConfig()
    cfg.initial.scale_from_motion = True
    h = estimate_scale(sTc, run30.imu, run30.bTc, ["ekf"], cfg).histories["ekf"]
    assert h.scale[-1] == pytest.approx(lam, rel=0.01)


@pytest.mark.parametrize("q", [4.0, 40.0, 400.0])
def test_the_jerk_density_of_a_white_jerk_in_closed_form(q: float) -> None:
    """An accelerometer that reads a random walk of density q (plus gravity, a bias and 0.5
    m/s^2 of white vibration) reads q (1 - 2 s / (sqrt(pi) T)) (s = 10 samples of 5 ms,
    T = 0.25 s), within 10 % (the sample variance of 200 s), over 3 seeds; a constant reads 0."""
    from mono_slam.datasets.sequence import ImuData
    from mono_slam.scale.noise import measured_jerk_density

    n, dt = 40_000, 0.005
    expected = q * (1 - 2 * 0.05 / (np.sqrt(np.pi) * 0.25))
    for seed in range(3):
        rng = np.random.default_rng(seed)
        a = np.cumsum(rng.normal(0, np.sqrt(q * dt), (n, 3)), axis=0) + np.array([0.1, -0.05, 9.81])
        a = a + rng.normal(0, 0.5, (n, 3))
        imu = ImuData(np.arange(n, dtype=np.int64) * 5_000_000, np.zeros((n, 3)), a)
        assert measured_jerk_density(imu) == pytest.approx(expected, rel=0.10), seed
    still = ImuData(np.arange(n, dtype=np.int64) * 5_000_000, np.zeros((n, 3)), np.tile([0.1, 0.0, 9.81], (n, 1)))
    assert measured_jerk_density(still) == pytest.approx(0.0, abs=1e-12)


def test_the_acceleration_noise_is_raised_to_the_measured_jerk(run30) -> None:  # type: ignore[no-untyped-def]
    """The settings as used: every filter's acceleration noise is at least ``jerk_margin``
    times the jerk the IMU shows (the SVSF's own Q too), and stays as configured when off."""
    from mono_slam.app.config import application_scale
    from mono_slam.scale.noise import measured_jerk_density

    sim = run30
    jerk = measured_jerk_density(sim.imu)
    cfg = application_scale()
    cfg.process.jerk_margin = cfg.svsf_process.jerk_margin = 1e4 / jerk
    run = estimate_scale(sim.poses, sim.imu, sim.bTc, ["ekf"], cfg)
    assert run.cfg.process.acceleration == pytest.approx(1e4)
    assert run.cfg.svsf_process.acceleration == pytest.approx(1e4)
    cfg.process.acceleration_from_data = False
    run = estimate_scale(sim.poses, sim.imu, sim.bTc, ["ekf"], cfg)
    assert run.cfg.process.acceleration == 40.0
