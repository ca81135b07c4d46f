"""The GTSAM smoothing baseline recovers a known scale on a simulated run."""

from __future__ import annotations

import pytest

from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.eval.paper.slambox import constant_scale
from mono_slam.scale.smoother import smooth_scale

SCALE_TOL = 0.005  # relative, on a 40 s simulated flight


@pytest.mark.parametrize("true_scale", [0.3, 2.0])
def test_smoother_recovers_a_known_scale(true_scale: float) -> None:
    sim = simulate_run(40.0, seed=1, scale=constant_scale(true_scale))
    r = smooth_scale(sim.poses, sim.imu, sim.bTc)
    assert r.scale == pytest.approx(true_scale, rel=SCALE_TOL)
    assert 0 < r.sigma < 0.01 * true_scale
    assert abs(r.scale - true_scale) < 4 * r.sigma  # consistent with its own uncertainty
    assert r.error_final < r.error_initial


REAL_TOL = 0.005  # relative: the smoother's scale on the real MH flights (issue 12's target)


def _mh_box(euroc_root, name: str, seed: int = 0):  # type: ignore[no-untyped-def]
    """The real flight's ground truth and a simulated SLAM box at scale 2 (sigma 1 cm)."""
    import numpy as np

    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.eval.paper.slambox import simulate_slam

    seq = open_sequence(euroc_root / name)
    gt = seq.groundtruth_body()
    cam_t = seq.camera.timestamps
    cam_t = cam_t[(cam_t >= gt.timestamps_ns[0]) & (cam_t <= gt.timestamps_ns[-1])]
    sTc, _ = simulate_slam(gt, seq.bTc, cam_t, constant_scale(2.0), np.random.default_rng([seed, 5]))
    return seq, gt, sTc


def test_smoother_is_not_pulled_low_by_pose_noise_at_a_high_keyframe_rate(euroc_root) -> None:  # type: ignore[no-untyped-def]
    """The real MH_01 motion (slow: little acceleration between keyframes) with an ideal IMU and
    poses of 1 cm noise at 5 Hz keyframes. With the position residual in metres a smaller
    scale made the noise term cheaper: -1.6 % here; in SLAM units it is not pulled."""
    import numpy as np

    from mono_slam.datasets.sequence import ImuData
    from mono_slam.datasets.synthetic.imu import synthesize_imu
    from mono_slam.datasets.synthetic.motion import SplineTrajectory
    from mono_slam.datasets.trajectory import Trajectory
    from mono_slam.eval.paper.slambox import simulate_slam

    seq, gt, _ = _mh_box(euroc_root, "MH_01_easy")
    spline = SplineTrajectory.fit(gt.timestamps_ns, gt.positions, gt.rotations)
    t = seq.imu.timestamps_ns
    t = t[(t >= spline.start_ns) & (t <= spline.end_ns)]
    m = spline.sample(t)
    cam_t = seq.camera.timestamps
    cam_t = cam_t[(cam_t >= t[0]) & (cam_t <= t[-1])]
    sTc, _ = simulate_slam(Trajectory(t, m.position, m.rotation.as_quat()), seq.bTc, cam_t, constant_scale(2.0),
                           np.random.default_rng([0, 5]))  # fmt: skip
    ideal = synthesize_imu(spline, t, None, np.random.default_rng(1))
    r = smooth_scale(sTc, ImuData(t, ideal.gyro, ideal.accel), seq.bTc, keyframe_every=4, sigma_position_m=0.01)
    assert r.scale == pytest.approx(2.0, rel=REAL_TOL)


REAL_SEEDS = 6  # simulated SLAM boxes per flight: the mean of their errors is the smoother's bias


@pytest.mark.parametrize("name", ["MH_01_easy", "MH_03_medium", "MH_05_difficult"])
def test_smoother_on_the_real_imu_is_within_half_a_percent(euroc_root, name: str) -> None:  # type: ignore[no-untyped-def]
    """The real imu0 (rotor vibration and all) against the real flight, at 2 Hz keyframes over
    ``REAL_SEEDS`` SLAM boxes of 1 cm noise, and at 5 Hz on the first: each within 3 sigma, and
    their mean within half a percent. The IMU's noise is measured before the low-pass (its error
    in the band the preintegration sums is that large): each box's error is then 0.4-0.5 % (std
    over seeds; 0.25 % with the noise measured after the low-pass, which claimed half the sigma)."""
    import numpy as np

    errors = []
    for seed in range(REAL_SEEDS):
        seq, _, sTc = _mh_box(euroc_root, name, seed)
        for keyframe_every in (10, 4) if seed == 0 else (10,):
            r = smooth_scale(sTc, seq.imu, seq.bTc, keyframe_every=keyframe_every)
            assert abs(r.scale - 2.0) < 3 * r.sigma, (seed, keyframe_every)
            if keyframe_every == 10:
                errors.append(r.scale / 2.0 - 1.0)
    assert abs(float(np.mean(errors))) < REAL_TOL, errors


def test_imu_lowpass_keeps_the_motion_and_removes_the_vibration() -> None:
    import numpy as np

    from mono_slam.datasets.sequence import ImuData
    from mono_slam.scale.smoother import lowpass_imu

    t = np.arange(0, 20 * 200) * 5_000_000
    ts = t * 1e-9
    motion, vibration = np.sin(2 * np.pi * 1.5 * ts), 0.8 * np.sin(2 * np.pi * 45.0 * ts)
    sig = np.column_stack([motion + vibration] * 3)
    out = lowpass_imu(ImuData(t, sig, sig), 10.0)
    inner = slice(400, -400)  # away from the ends
    np.testing.assert_allclose(out.accel[inner, 0], motion[inner], atol=0.01)  # no attenuation, no delay
    np.testing.assert_allclose(out.gyro[inner, 1], motion[inner], atol=0.01)


@pytest.mark.parametrize("up_axis", [0, 2])  # EuRoC's IMU has its x axis up; a body with z up
def test_the_gauge_prior_holds_the_yaw_about_the_vertical_whatever_the_body_axes(up_axis: int) -> None:
    """The first pose's prior: a turn about the navigation frame's vertical (the yaw the IMU
    cannot see) costs 1e-3 rad a sigma, a tilt (which gravity shows) 0.05, whichever body
    axis points up."""
    from types import SimpleNamespace

    import gtsam
    import numpy as np
    from scipy.spatial.transform import Rotation

    from mono_slam.scale.smoother import ScaleGraph, X

    up = np.eye(3)[up_axis]
    # a body turned so that its axis ``up_axis`` points along the world's z, then yawed by 40 deg
    wRb = Rotation.from_euler("z", 40, degrees=True) * Rotation.align_vectors([[0, 0, 1]], [up])[0]
    x0 = gtsam.Pose3(gtsam.Rot3(wRb.as_matrix()), np.array([1.0, 2.0, 3.0]))
    fake = SimpleNamespace(bias0=gtsam.imuBias.ConstantBias())
    prior = ScaleGraph.priors(fake, x0, np.zeros(3))[0]  # type: ignore[arg-type]
    for axis, sigma in (((0, 0, 1), 1e-3), ((1, 0, 0), 0.05), ((0, 1, 0), 0.05)):
        turned = Rotation.from_rotvec(1e-4 * np.asarray(axis, float)) * wRb  # a small turn in world axes
        v = gtsam.Values()
        v.insert(X(0), gtsam.Pose3(gtsam.Rot3(turned.as_matrix()), x0.translation()))
        whitened = np.linalg.norm(prior.whitenedError(v))
        assert whitened == pytest.approx(1e-4 / sigma, rel=1e-3), axis
