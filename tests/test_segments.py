"""Segments: a re-initialised front end starts a new map with a scale of its own; the
outputs mark it and the scale step starts a new scale there."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mono_slam.datasets.errors import ParseError
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.datasets.trajio import read_poses, read_trajectory, write_euroc_csv
from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.estimate import estimate_scale

SWITCH_S = 30.0  # the second map begins here
SCALE_TOL = 0.03  # relative: each segment's scale at its end


def two_maps(second_scale: float, switch_s: float = SWITCH_S):  # type: ignore[no-untyped-def]
    """A 60 s simulated flight whose SLAM poses change scale at ``switch_s``: positions stay
    continuous (the new map starts at the current pose, as ours does), the SLAM unit
    becomes ``second_scale`` metres; segment ids 0 then 1."""
    sim = simulate_run(60.0, seed=4)
    t = sim.poses.times_s
    k = int(np.searchsorted(t, switch_s))
    p = sim.poses.positions.copy()
    p[k:] = p[k - 1] + (p[k:] - p[k - 1]) / second_scale
    poses = Trajectory(sim.poses.timestamps_ns, p, sim.poses.quaternions, "slam", "cam0")
    return sim, poses, (t >= t[k]).astype(np.int64), k


@pytest.mark.parametrize("backend", ["numba", "reference"])
def test_two_segments_get_two_scales(backend: str) -> None:
    sim, poses, segments, k = two_maps(2.0)
    cfg = ScaleConfig(backend=backend)
    run = estimate_scale(poses, sim.imu, sim.bTc, ["ekf", "asvsf"], cfg, segments)
    for h in run.histories.values():
        before = h.t_ns < poses.timestamps_ns[k]
        assert h.scale[before][-1] == pytest.approx(1.0, rel=SCALE_TOL)
        assert h.scale[-1] == pytest.approx(2.0, rel=SCALE_TOL)
        assert [r.t_ns for r in h.resets if "segment" in r.reason] == [int(poses.timestamps_ns[k])]
    # one scale for both maps cannot follow the jump: the same poses without their segments
    one = estimate_scale(poses, sim.imu, sim.bTc, ["ekf"], cfg).histories["ekf"]
    assert abs(one.scale[-1] / 2.0 - 1.0) > 3 * SCALE_TOL


def test_compiled_and_reference_loops_agree_across_a_segment() -> None:
    sim, poses, segments, _ = two_maps(0.5)
    runs = [estimate_scale(poses, sim.imu, sim.bTc, ["ekf", "svsf"], ScaleConfig(backend=b), segments)
            for b in ("numba", "reference")]  # fmt: skip
    for name in ("ekf", "svsf"):
        np.testing.assert_allclose(runs[0].histories[name].scale, runs[1].histories[name].scale, atol=1e-9, rtol=0)


def test_a_segment_starts_from_its_own_motion_when_lambda0_is_fitted() -> None:
    sim, poses, segments, k = two_maps(3.0)
    cfg = ScaleConfig()
    cfg.initial.scale_from_motion = True
    h = estimate_scale(poses, sim.imu, sim.bTc, ["ekf"], cfg, segments).histories["ekf"]
    after = np.flatnonzero(h.t_ns >= poses.timestamps_ns[k])
    assert h.scale[after[0]] == pytest.approx(3.0, rel=0.5)  # the fit of its first 6 s, not the old 1.0
    assert h.scale[-1] == pytest.approx(3.0, rel=SCALE_TOL)


def test_trajectory_csv_carries_the_segment_column(tmp_path: Path) -> None:
    traj = Trajectory(np.arange(1, 6, dtype=np.int64) * 10**9, np.zeros((5, 3)), np.tile([0, 0, 0, 1.0], (5, 1)))
    write_euroc_csv(tmp_path / "t.csv", traj, np.array([0, 0, 1, 1, 2]))
    np.testing.assert_array_equal(read_poses(tmp_path / "t.csv")[1], [0, 0, 1, 1, 2])
    assert len(read_trajectory(tmp_path / "t.csv")) == 5
    write_euroc_csv(tmp_path / "one.csv", traj)
    assert read_poses(tmp_path / "one.csv")[1] is None
    lines = (tmp_path / "t.csv").read_text().splitlines()
    lines[4] = lines[4].rsplit(",", 1)[0] + ",0"  # a segment going back
    (tmp_path / "bad.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(ParseError, match=r"bad\.csv:5: segment \[\] 0 is not a non-decreasing whole number"):
        read_poses(tmp_path / "bad.csv")


def test_a_reinitialised_front_end_marks_its_new_map(euroc_root: Path, tmp_path: Path) -> None:
    """Real V1_01 frames with 15 blank ones in the middle: the tracker loses its features,
    gives up its map after 5 frames and starts a new one; every output says where."""
    import cv2
    from typer.testing import CliRunner

    from mono_slam.app.cli import app
    from mono_slam.frontend.sources import FrontendConfig, TrajectoryFile

    seq = tmp_path / "v101"
    shutil.copytree(euroc_root / "V1_01_easy_micro", seq)
    for p in seq.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    images = sorted((seq / "mav0/cam0/data").iterdir())
    for p in images[30:45]:
        cv2.imwrite(str(p), np.full((480, 752), 128, np.uint8))
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["slam", str(seq), "--out", str(out)])
    assert r.exit_code == 0, r.output
    rows = [ln.split(",") for ln in (out / "frames.csv").read_text().splitlines()]
    header, body = rows[0], rows[1:]
    seg = np.array([int(b[header.index("segment")]) for b in body])
    assert seg[0] == 0 and seg[-1] >= 1 and np.all(np.diff(seg) >= 0)
    first_new = int(np.flatnonzero(seg >= 1)[0])
    assert 30 + 5 <= first_new <= 45  # after the blank frames began, not before
    traj, traj_seg = read_poses(out / "trajectory.csv")
    assert traj_seg is not None and len(traj_seg) == len(traj) and traj_seg[-1] == seg[-1]
    # the file source reads the maps back
    back = TrajectoryFile(FrontendConfig(source="file", poses=str(out / "trajectory.csv"))).run(None)  # type: ignore[arg-type]
    np.testing.assert_array_equal(back.segments, traj_seg)


def test_frames_that_keep_one_inlier_but_are_not_tracked_re_initialise_the_map(
    short_synth: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A 1-point RANSAC keeps its own hypothesis as an inlier whenever anything matches, so a
    lost track shows one inlier a frame, not none: 5 untracked frames in a row with features in
    view re-initialise the map (the rule was "no inlier", which such frames never met)."""
    from dataclasses import replace

    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.frontend.sources import FrontendConfig, run_source
    from mono_slam.frontend.tracker import FrameStats, Tracker

    process = Tracker.process
    calls = {"n": 0}

    def lost_from_frame_30(self: Tracker, t_ns: int, image: np.ndarray, turn: np.ndarray | None = None,
                           rate: np.ndarray | None = None) -> FrameStats:  # fmt: skip
        st = process(self, t_ns, image, turn, rate)
        k, calls["n"] = calls["n"], calls["n"] + 1
        if 30 <= k < 40:  # what a lost track looks like: its own hypothesis, nothing else
            return replace(st, inliers=1, rescued=0, tracked=False)
        return st

    monkeypatch.setattr(Tracker, "process", lost_from_frame_30)
    res = run_source(open_sequence(short_synth), tmp_path / "out", FrontendConfig())
    assert len(res.reinitialised) == 1
    t = open_sequence(short_synth).camera.timestamps  # type: ignore[union-attr]
    assert res.reinitialised[0] == int(t[30 + 5 - 1])  # the fifth such frame


BRIDGE_ATE_M = 0.06  # the whole flight's metric SE(3) ATE, both maps: 0.023 / 0.031 m bridged, 0.64 m not
STEP_TOL_M = 0.03  # the metric step into the second map against the true one (0.096 m): 0.011 bridged, 1.2 m not


@pytest.mark.parametrize("name", ["ekf", "fixed-lag"])
def test_the_second_map_continues_the_metric_trajectory_where_the_first_left_off(name: str) -> None:
    """Ours starts a new map at the pose where the last was lost, in the same SLAM frame, at a
    scale of its own: lambda_new x(t) would start (lambda_new - lambda_old) x away from the
    camera; the smoother starts a map where its gauge says. The product's trajectory continues
    the first map's at its last velocity (scale.estimate.bridge_maps), so one SE(3) fits both."""
    from mono_slam.eval.align import umeyama

    sim, poses, segments, _ = two_maps(2.0)
    run = estimate_scale(poses, sim.imu, sim.bTc, [name], ScaleConfig(), segments)
    metric = run.metric(name)
    wTc = sim.groundtruth.interpolate(metric.timestamps_ns).matrices() @ sim.bTc
    R, t, _ = umeyama(metric.positions, wTc[:, :3, 3], False)
    err = np.linalg.norm(metric.positions @ R.T + t - wTc[:, :3, 3], axis=1)
    assert np.sqrt(np.mean(err**2)) < BRIDGE_ATE_M
    maps = run.map_of(metric.timestamps_ns)
    assert maps is not None
    j = int(np.flatnonzero(np.diff(maps))[0]) + 1
    step, true_step = (np.linalg.norm(p[j] - p[j - 1]) for p in (metric.positions, wTc[:, :3, 3]))
    assert abs(step - true_step) < STEP_TOL_M


def test_strapdown_carries_a_turning_body_by_its_acceleration() -> None:
    """A body yawing at 1 rad/s whose specific force keeps a constant acceleration ``a`` in
    the navigation frame: from rest it moves ``a T^2 / 2`` in ``T``, whatever it turned."""
    from scipy.spatial.transform import Rotation

    from mono_slam.datasets.sequence import GRAVITY
    from mono_slam.scale.inertial import strapdown

    t = np.arange(0.0, 2.0, 0.005)
    a = np.array([1.5, -0.7, 0.4])
    wRb0 = Rotation.from_euler("xyz", [10, -20, 30], degrees=True)
    wRb = Rotation.from_rotvec(np.outer(t, [0.0, 0.0, 1.0])) * wRb0  # a turn about the vertical
    w_b = np.tile(wRb0.inv().apply([0.0, 0.0, 1.0]), (t.size, 1))  # its rate, in the body's axes
    f_b = wRb.inv().apply(a + np.array([0.0, 0.0, GRAVITY]))
    D = strapdown(t, w_b, f_b, 0.3, 1.1, wRb[60].as_matrix(), GRAVITY)
    np.testing.assert_allclose(D, 0.5 * a * 0.8**2, atol=1e-4)


BRIDGE_MISS_TOL = 0.2  # relative: the check's miss against the truth's (0.190 / 0.311 m against 0.197 / 0.349)


@pytest.mark.parametrize("gap_s", [0.5, 1.0])
def test_a_map_placed_across_a_gap_the_imu_contradicts_is_not_trusted(gap_s: float) -> None:
    """The poses of the last ``gap_s`` seconds before the second map are missing: the metric
    trajectory places that map at the first one's last velocity. The check measures how far
    the IMU moved the body from that velocity, as far as the truth did (to BRIDGE_MISS_TOL),
    and beyond checks.max_bridge_miss_m no estimator is trusted; with no gap every one is."""
    sim, poses, segments, k = two_maps(2.0)
    t = poses.times_s
    run = estimate_scale(poses, sim.imu, sim.bTc, ["ekf", "fixed-lag"], ScaleConfig(), segments)
    assert len(run.checks.bridges) == 1 and not run.checks.bridges[0].bad
    assert run.product()[1]
    keep = ~((t >= t[k] - gap_s) & (t < t[k]))
    run = estimate_scale(poses.subset(keep), sim.imu, sim.bTc, ["ekf", "fixed-lag"], ScaleConfig(), segments[keep])
    (bridge,) = run.checks.bridges
    gt = sim.groundtruth
    te, tk = poses.timestamps_ns[keep][[k - 1 - int(np.sum(~keep)), k - int(np.sum(~keep))]]
    p = gt.interpolate(np.array([te - 5_000_000, te, tk])).positions  # the body's, 5 ms before for its velocity
    truth = np.linalg.norm(p[2] - p[1] - (p[1] - p[0]) / 0.005 * (tk - te) * 1e-9)
    assert bridge.gap_s == pytest.approx((tk - te) * 1e-9)
    assert bridge.miss_m == pytest.approx(truth, rel=BRIDGE_MISS_TOL)
    assert bridge.bad
    _, trusted, why = run.product()
    assert not trusted and "placed across a gap" in why
    assert any("away from its last velocity" in n for n in run.notes)


def test_segment_starts_invert_the_segment_of_each_time() -> None:
    """``segment_starts`` (the poses that begin a map after the first) and
    ``PoseSourceResult.segment_of`` (the map of each time) are each other's inverse."""
    from mono_slam.datasets.poses import FrameTable, PoseSourceResult, segment_starts

    t = np.arange(12, dtype=np.int64) * 50_000_000
    traj = Trajectory(t, np.zeros((12, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (12, 1)), "slam", "cam0")
    res = PoseSourceResult("file", traj, FrameTable(("t_ns", "tracked"), []), map_starts=[int(t[3]), int(t[8])])
    assert segment_starts(res.segments).tolist() == [3, 8]
    assert [int(t[i]) for i in segment_starts(res.segments)] == res.map_starts
    assert segment_starts(None).size == 0 and segment_starts(np.zeros(5, np.int64)).size == 0


SHORT_MAP_TOL = 0.05  # relative: a 1.5 s second map's scale (the fixed-lag smoother 2.038, sigma 0.23; it was 0.992)


def test_a_short_later_map_gets_its_own_scale_from_the_velocity_carried_into_it() -> None:
    """A second map of the last 1.5 s (SLAM unit 2 m): its own seconds of motion do not show
    the scale (their motion fit said 0.98), but the body's velocity goes on across the new map:
    the fixed-lag smoother starts the map from the velocity the IMU carries from its last
    solved keyframe, and comes out near 2, where the EKF (which carries its velocity too) is,
    so neither is flagged against the other and the product is right."""
    sim, poses, segments, _ = two_maps(2.0, switch_s=58.5)
    run = estimate_scale(poses, sim.imu, sim.bTc, ["ekf", "fixed-lag"], ScaleConfig(), segments)
    lag = run.histories["fixed-lag"]
    assert lag.scale[-1] == pytest.approx(2.0, rel=SHORT_MAP_TOL)
    assert run.trusted("ekf")[0] and run.trusted("fixed-lag")[0]
    assert run.product()[:2] == ("fixed-lag", True)


def test_a_map_too_short_for_the_fixed_lag_smoother_is_not_handed_out_at_another_maps_scale() -> None:
    """A second map of the last 0.6 s (13 poses, fewer than two keyframes' worth): the fixed-lag
    smoother solves nothing in it, so its poses would carry the first map's scale (1.002 +- 0.001
    against the true 2, trusted). It is not trusted, with the reason, and the product is the
    EKF, whose scale of that map is within 3 of its sigmas of the truth."""
    sim, poses, segments, _ = two_maps(2.0, switch_s=59.4)
    run = estimate_scale(poses, sim.imu, sim.bTc, ["ekf", "fixed-lag"], ScaleConfig(), segments)
    ok, why = run.trusted("fixed-lag")
    assert not ok and "no estimate of their own" in why and "13 poses" in why
    name, trusted, _ = run.product()
    assert (name, trusted) == ("ekf", True)
    ekf = run.histories["ekf"]
    assert abs(ekf.scale[-1] - 2.0) < 3 * ekf.sigma[-1]
    assert run.unsolved_maps(ekf) == []
