"""Our metrics equal evo's (the dev dependency used as an oracle) on real trajectories."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mono_slam.datasets.sequence import open_sequence
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.eval.metrics import associate, evaluate, posyaw_alignment
from mono_slam.eval.paper.slambox import constant_scale, simulate_slam

evo_sync = pytest.importorskip("evo.core.sync")
from evo.core import metrics as evo_metrics  # noqa: E402
from evo.core.trajectory import PoseTrajectory3D  # noqa: E402

EVO_TOL = 1e-6


def to_evo(t: Trajectory) -> PoseTrajectory3D:
    return PoseTrajectory3D(t.positions, t.quaternions[:, [3, 0, 1, 2]], t.timestamps_ns * 1e-9)


@pytest.fixture(scope="module")
def pair(euroc_root: Path) -> tuple[Trajectory, Trajectory]:
    """MH_05's real ground truth, and a noisy, scaled, rotated estimate at the cam0 stamps."""
    seq = open_sequence(euroc_root / "MH_05_difficult")
    gt = seq.groundtruth.trajectory
    cam = seq.cam0.timestamps
    cam = cam[(cam > gt.timestamps_ns[0]) & (cam < gt.timestamps_ns[-1])]
    est, _ = simulate_slam(gt, np.eye(4), cam + 3_000_000, constant_scale(1.7), np.random.default_rng(0),
                           sigma_position=0.05, sigma_attitude=0.01)  # fmt: skip
    return est, gt


@pytest.mark.realdata
@pytest.mark.parametrize("mode", ["sim3", "se3", "none"])
def test_ate_and_rpe_equal_evo(pair, mode: str) -> None:  # type: ignore[no-untyped-def]
    est, gt = pair
    ours = evaluate(est, gt, mode, rpe_delta=10)  # type: ignore[arg-type]
    ref_e, est_e = evo_sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.01)
    if mode != "none":
        est_e.align(ref_e, correct_scale=mode == "sim3")
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref_e, est_e))
    theirs = ape.get_all_statistics()
    assert ours.matched == ref_e.num_poses
    for key in ("rmse", "mean", "median", "std", "min", "max", "sse"):
        assert ours.ate[key] == pytest.approx(theirs[key], rel=EVO_TOL, abs=EVO_TOL), key
    rpe = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, delta=10, delta_unit=evo_metrics.Unit.frames)
    rpe.process_data((ref_e, est_e))
    for key, value in rpe.get_all_statistics().items():
        assert ours.rpe[key] == pytest.approx(value, rel=EVO_TOL, abs=EVO_TOL), key


@pytest.mark.realdata
def test_association_equals_evo_with_an_offset(pair) -> None:  # type: ignore[no-untyped-def]
    est, gt = pair
    for offset in (0.0, 0.004, -0.02):
        i, j = associate(est, gt, 0.01, offset)
        ref_e, est_e = evo_sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.01, offset_2=-offset)
        np.testing.assert_allclose(est.timestamps_ns[i] * 1e-9, est_e.timestamps, atol=1e-9)
        np.testing.assert_allclose(gt.timestamps_ns[j] * 1e-9, ref_e.timestamps, atol=1e-9)


def test_posyaw_round_trip() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(80, 3))
    R = Rotation.from_euler("z", 1.1).as_matrix()
    y = x @ R.T + np.array([2.0, -1.0, 0.3])
    R_, t_ = posyaw_alignment(x, y)
    np.testing.assert_allclose(R_, R, atol=1e-12)
    np.testing.assert_allclose(t_, [2.0, -1.0, 0.3], atol=1e-12)


@pytest.mark.realdata
def test_evaluate_command_json(euroc_root: Path, tmp_path: Path) -> None:
    import json

    from typer.testing import CliRunner

    from mono_slam.app.cli import app
    from mono_slam.datasets.trajio import write_tum

    seq = open_sequence(euroc_root / "MH_05_difficult")
    gt = seq.groundtruth.trajectory
    cam = seq.cam0.timestamps
    cam = cam[(cam > gt.timestamps_ns[0]) & (cam < gt.timestamps_ns[-1])]
    bTc = seq.cam0.sensor.bTc
    est, _ = simulate_slam(gt, bTc, cam, constant_scale(0.5), np.random.default_rng(1), sigma_position=0.02)
    write_tum(tmp_path / "est.tum", est)
    args = ["evaluate", "--est", str(tmp_path / "est.tum"), "--gt", str(euroc_root / "MH_05_difficult"),
            "--json", "--plots", str(tmp_path / "plots")]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert set(out) >= {"ate_rmse", "ate_mean", "ate_median", "ate_max", "scale", "matched"}
    assert out["matched"] == len(est) and out["scale"] == pytest.approx(0.5, rel=1e-3)
    assert out["ate_rmse"] == pytest.approx(0.02 * np.sqrt(3), rel=0.1)  # cam0 vs cam0: only the added noise
    assert (tmp_path / "plots" / "top_view.png").is_file()


@pytest.mark.realdata
def test_rpe_over_metres_equals_evo(pair) -> None:  # type: ignore[no-untyped-def]
    from mono_slam.eval.metrics import rpe

    est, gt = pair
    ours = evaluate(est, gt, "sim3", rpe_delta=None)
    ref_e, est_e = evo_sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.01)
    est_e.align(ref_e, correct_scale=True)
    for delta in (1.0, 5.0):
        theirs = evo_metrics.RPE(
            evo_metrics.PoseRelation.translation_part, delta=delta, delta_unit=evo_metrics.Unit.meters
        )
        theirs.process_data((ref_e, est_e))
        mine = rpe(ours.est_aligned, ours.ref, delta, "meters")
        for key, value in theirs.get_all_statistics().items():
            assert mine[key] == pytest.approx(value, rel=EVO_TOL, abs=EVO_TOL), (delta, key)


def test_scale_metrics_recover_a_known_drift() -> None:
    from mono_slam.eval.scale_metrics import reference_scale, scale_error, scale_rmse, windowed_scale

    t = np.arange(0, 60, 0.05)
    ts = (t * 1e9).astype(np.int64)
    p = np.c_[3 * np.sin(0.3 * t), 2 * np.sin(0.5 * t + 1), 0.5 * np.sin(0.7 * t)]
    q = np.tile([0.0, 0.0, 0.0, 1.0], (t.size, 1))
    ref = Trajectory(ts, p, q)
    lam = 2.0 * (1 + 0.005 * t)  # metres per unit, drifting 0.5 %/s
    est = Trajectory(ts, p / lam[:, None], q)
    assert reference_scale(Trajectory(ts, p / 2.0, q), ref) == pytest.approx(2.0, rel=1e-12)
    centres, s = windowed_scale(est, ref, window_s=4.0, step_s=2.0)
    # each 4 s window holds a 2 % scale change, so the window's single scale is good to ~2 %
    np.testing.assert_allclose(s, 2.0 * (1 + 0.005 * centres), rtol=2e-2)
    assert np.corrcoef(centres, s)[0, 1] > 0.95  # the drift is seen
    assert scale_rmse(t, lam, (t, lam)) == 0.0 and scale_rmse(t, lam * 1.01, (t, lam)) == pytest.approx(0.01)
    assert scale_rmse(t, lam, 2.0, after_s=t[-1] + 1) is None
    assert scale_error(1.1, 1.0) == pytest.approx(0.1) and scale_error(1 / 1.1, 1.0) == pytest.approx(0.1)


@pytest.mark.realdata
def test_first_n_alignment_equals_evo_and_quaternion_sign_does_not_matter(pair) -> None:  # type: ignore[no-untyped-def]
    est, gt = pair
    ours = evaluate(est, gt, "sim3", n=200, rpe_delta=None)
    ref_e, est_e = evo_sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.01)
    est_e.align(ref_e, correct_scale=True, n=200)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref_e, est_e))
    assert ours.ate["rmse"] == pytest.approx(ape.get_all_statistics()["rmse"], rel=EVO_TOL)
    flipped = Trajectory(est.timestamps_ns, est.positions, -est.quaternions)  # q and -q: the same rotation
    a, b = evaluate(est, gt, "se3", rpe_delta=5), evaluate(flipped, gt, "se3", rpe_delta=5)
    assert a.ate == b.ate and a.rpe["rmse"] == pytest.approx(b.rpe["rmse"], abs=1e-12)


def test_no_overlap_is_a_clear_error() -> None:
    from mono_slam.datasets.trajectory import TrajectoryError

    q = np.tile([0.0, 0.0, 0.0, 1.0], (10, 1))
    a = Trajectory(np.arange(10) * 10**8, np.random.default_rng(0).normal(size=(10, 3)), q)
    b = Trajectory(np.arange(10) * 10**8 + 10**12, a.positions, q)
    with pytest.raises(TrajectoryError, match="no timestamps match"):
        evaluate(a, b)


def test_tracking_lag_finds_a_known_delay() -> None:
    from mono_slam.eval.scale_metrics import tracking_lag

    t = np.arange(10.0, 60.0, 0.005)
    truth = 1 + np.sin(2 * np.pi * t / 60) / 40
    assert tracking_lag(t, 1 + np.sin(2 * np.pi * (t - 1.5) / 60) / 40, truth) == pytest.approx(1.5, abs=0.05)
    assert tracking_lag(t, truth, truth) == 0.0
