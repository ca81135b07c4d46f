"""The front end's own check of its scale (mono_slam.frontend.health, issue 20): a back end
whose chain shrinks to a point is refused, and a run whose two scale estimates drift apart
says so, without a ground truth."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from mono_slam.datasets.formats.euroc import EUROC_CAM0
from mono_slam.datasets.sequence import open_sequence
from mono_slam.frontend import slam
from mono_slam.frontend.backend import BackendConfig, KeyframeBackend
from mono_slam.frontend.backend_worker import InlineBackend
from mono_slam.frontend.health import FrontendHealth, GapWatch, Solve, assess, jumped
from mono_slam.frontend.slam import ScaleAnchor
from mono_slam.frontend.tracker import FrameStats

DISAGREE = 1.5  # within WINDOW solves
WINDOW = 24
LOW = 0.05


def _solves(ratios: list[float], accepted: list[bool] | None = None, maps: list[int] | None = None,
            parallax: float = 0.2, per_s: float = 1.0) -> list[Solve]:  # fmt: skip
    n = len(ratios)
    acc = accepted or [True] * n
    ids = maps or [0] * n
    return [Solve(round(k * 1e9 / per_s), ids[k], r, parallax, acc[k]) for k, r in enumerate(ratios)]


def test_a_jump_is_a_factor_either_way() -> None:
    assert not jumped(1.4, 1.0, 1.5) and not jumped(1 / 1.4, 1.0, 1.5)
    assert jumped(1.6, 1.0, 1.5) and jumped(1 / 1.6, 1.0, 1.5)
    assert jumped(0.0, 1.0, 1.5) and jumped(float("nan"), 1.0, 1.5)


def test_no_solve_is_nothing_to_judge_by() -> None:
    h = assess([], DISAGREE, WINDOW, LOW)
    assert h.trusted is None and "unchecked" in h.why


def test_a_slow_drift_is_trusted_and_a_fast_one_is_not() -> None:
    """1 -> 0.5 over 60 solves moves 2 ** (23 / 60) = 1.30x within 24 (an EKF drifting as on a
    good flight, the back end holding); 1 -> 0.2 over 20 solves moves 5x within 24."""
    slow = assess(_solves(list(np.geomspace(1.0, 0.5, 61))), DISAGREE, WINDOW, LOW)
    assert slow.trusted is True and slow.why == "" and slow.ratio_span == pytest.approx(2.0)
    assert slow.ratio_change == pytest.approx(2.0 ** ((WINDOW - 1) / 60))
    fast = assess(_solves([1.0] * 20 + list(np.geomspace(1.0, 0.2, 21)) + [0.2] * 20), DISAGREE, WINDOW, LOW)
    assert fast.trusted is False and "moved apart by a factor 5.00 within 24 bundle adjustments (" in fast.why, fast.why
    # the first stretch of 24 solves that holds the whole ramp (19..42 s) is the one reported
    t0, t1 = (float(v) for v in re.search(r"\(([0-9.]+)-([0-9.]+) s;", fast.why).groups())  # type: ignore[union-attr]
    assert t1 - t0 == pytest.approx(WINDOW - 1) and t0 <= 20.0 and t1 >= 40.0, fast.why


def test_the_stretch_is_of_solves_not_seconds() -> None:
    """The same ratios judged alike whether the solves come once a second or four times (a
    flight at four times the speed makes its keyframes, and drifts, four times as fast)."""
    ramp = list(np.geomspace(1.0, 0.6, 40))
    slow, fast = (assess(_solves(ramp, per_s=r), DISAGREE, WINDOW, LOW) for r in (1.0, 4.0))
    assert slow.trusted is True and fast.trusted is True
    assert slow.ratio_change == pytest.approx(fast.ratio_change)


def test_a_rejected_solve_is_said_with_its_time() -> None:
    acc = [True] * 10 + [False] + [True] * 5
    h = assess(_solves([1.0] * 16, acc), DISAGREE, WINDOW, LOW, origin_ns=2 * 10**9)
    assert h.trusted is False and h.rejected == 1 and "first at 8.00 s" in h.why


def test_each_map_keeps_its_own_scale() -> None:
    """A re-initialised map's scale is its own: ratios of 1 and 3 in two maps agree within each."""
    h = assess(_solves([1.0] * 10 + [3.0] * 10, maps=[0] * 10 + [1] * 10), DISAGREE, WINDOW, LOW)
    assert h.trusted is True and h.ratio_span == pytest.approx(1.0)


def test_low_parallax_is_a_reason_given_not_a_verdict() -> None:
    hover = assess(_solves([1.0] * 10, parallax=0.01), DISAGREE, WINDOW, LOW)
    assert hover.trusted is True and hover.low_parallax_fraction == 1.0
    bad = assess(_solves(list(np.geomspace(1.0, 0.2, 10)), parallax=0.01), DISAGREE, WINDOW, LOW)
    assert bad.trusted is False and "100 % of the windows had a parallax below 0.05" in bad.why


# ----------------------------------------------------------------------------- through the back end
def _scene_points(rng: np.random.Generator) -> np.ndarray:
    return np.column_stack([rng.uniform(-1.5, 1.5, 200), rng.uniform(-1.0, 1.0, 200), rng.uniform(1.5, 3.0, 200)])


def _observe(T: np.ndarray, pts: np.ndarray, rng: np.random.Generator) -> dict[int, np.ndarray]:
    pc = (pts - T[:3, 3]) @ T[:3, :3]
    uv = EUROC_CAM0.project(pc) + rng.normal(0, 0.3, (len(pts), 2))
    ok = (pc[:, 2] > 0.1) & EUROC_CAM0.in_image(uv, 5)
    return {int(i): uv[i] for i in np.flatnonzero(ok)}


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, 0.01 * np.sin(20 * x), 0.0]
    return T


def _feed(be: KeyframeBackend, true_x: list[float], ekf_x: list[float], rng: np.random.Generator) -> None:
    """Frames whose pixels come from the true camera centres, whose EKF poses and points are
    the EKF's (its frame: the truth scaled by ekf_x / true_x at each frame)."""
    pts = _scene_points(np.random.default_rng(7))
    q = np.array([1.0, 0.0, 0.0, 0.0])
    for k, (xt, xe) in enumerate(zip(true_x, ekf_x, strict=True)):
        T = _pose(xt)
        obs = _observe(T, pts, rng)
        s = xe / xt if xt > 0 else 1.0
        guesses = {i: pts[i] * s + rng.normal(0, 0.02, 3) for i in obs}
        be.add_frame(k * 50_000_000, _pose(xe)[:3, 3], q, obs, guesses)


def _backend() -> KeyframeBackend:
    return KeyframeBackend(EUROC_CAM0, BackendConfig(kind="window", window=8, fixed=3, parallax=0.0))


def test_an_ekf_that_agrees_with_the_pixels_is_trusted() -> None:
    x = [0.04 * k for k in range(30)]
    be = _backend()
    _feed(be, x, x, np.random.default_rng(1))
    h = be.health()
    assert h.trusted is True and h.rejected == 0 and h.solves > 20
    assert h.ratio_span is not None and h.ratio_span < 1.1


def test_an_ekf_whose_scale_grows_against_the_pixels_is_flagged() -> None:
    """The EKF's steps grow 4-fold while the pixels keep the true steps: the back end keeps the
    scale its held keyframes have, and the two drift apart: not to be trusted."""
    true_x = [0.04 * k for k in range(40)]
    steps = np.diff(true_x, prepend=0.0) * np.geomspace(1.0, 4.0, 40)
    ekf_x = list(np.cumsum(steps))
    be = _backend()
    _feed(be, true_x, ekf_x, np.random.default_rng(2))
    h = be.health()
    assert h.trusted is False and "moved apart" in h.why, h


def test_a_chain_that_shrinks_to_a_point_is_refused() -> None:
    """The camera stops while the EKF says it goes on: the pixels pull each new keyframe to
    the last place, the window's scale against the EKF's falls, and the solve that would
    re-decide it at once is rejected; the keyframes keep the EKF's motion."""
    true_x = [0.04 * k for k in range(12)] + [0.44] * 16
    ekf_x = [0.04 * k for k in range(28)]
    be = _backend()
    _feed(be, true_x, ekf_x, np.random.default_rng(3))
    h = be.health()
    assert h.rejected > 0 and h.trusted is False and "rejected" in h.why, h
    last = be.keyframes[-1]
    assert np.linalg.norm(last.sTc[:3, 3] - be.keyframes[-2].sTc[:3, 3]) > 0.0


# ----------------------------------------------------------------------------- what the user is told
def _untrusted(self: KeyframeBackend, origin_ns: int = 0) -> FrontendHealth:
    return FrontendHealth(False, "3 of 9 bundle adjustments rejected (pretend)", 9, 3, 1.2, 1.1, 0.0)


def test_slam_writes_the_check_per_frame_and_warns_in_one_line(short_synth: Path, tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    from typer.testing import CliRunner

    from mono_slam.app.cli import app

    out = tmp_path / "ok"
    r = CliRunner().invoke(app, ["slam", str(short_synth), "--out", str(out)])
    assert r.exit_code == 0 and "not to be trusted" not in r.stderr, r.output
    header = (out / "frames.csv").read_text().splitlines()[0]
    assert "backend_scale" in header and "window_parallax" in header
    monkeypatch.setattr(KeyframeBackend, "health", _untrusted)
    monkeypatch.setattr(slam, "start_backend", InlineBackend)  # where the patch above is seen
    r = CliRunner().invoke(app, ["slam", str(short_synth), "--out", str(tmp_path / "bad")])
    warned = [ln for ln in r.stderr.splitlines() if "not to be trusted" in ln]
    assert r.exit_code == 0 and len(warned) == 1 and "(pretend)" in warned[0], r.stderr


def test_a_front_end_that_distrusts_its_scale_makes_the_metric_product_untrusted() -> None:
    from mono_slam.app.pipeline import RunState, _product
    from mono_slam.datasets.poses import FrameTable, PoseSourceResult
    from mono_slam.eval.paper.simulation import simulate_run
    from mono_slam.eval.paper.slambox import constant_scale
    from mono_slam.scale.estimate import estimate_scale

    sim = simulate_run(12.0, seed=4, scale=constant_scale(0.5))
    front = PoseSourceResult("mono", sim.poses, FrameTable(("t_ns", "tracked")), health=None)
    st = RunState(frontend=front, scale=estimate_scale(sim.poses, sim.imu, sim.bTc, ["ekf"]))
    name, trusted, why = _product(st)
    assert name == "ekf" and trusted, why
    front.health = _untrusted(None).summary()  # type: ignore[arg-type]
    name, trusted, why = _product(st)
    assert name == "ekf" and not trusted and why.startswith("the front end's scale is not to be trusted")


# ----------------------------------------------------------------------------- the map's scale anchor
def _frame(t: int, known: int, tracked: bool = True) -> FrameStats:
    return FrameStats(t, 40, 35, 30, 0, 60, 400, 0, tracked=tracked, known_inliers=known)


def test_a_map_that_tracks_on_prior_depths_alone_has_lost_its_scale_from_the_first_such_frame() -> None:
    anchor = ScaleAnchor(min_known=3, lost_frames=10)
    said = [anchor.update(_frame(t, k)) for t, k in enumerate([25] * 20 + [2] * 9 + [25] * 5 + [1] * 12)]
    assert said[:20] == [None] * 20
    assert all(s is None for s in said[20:34])  # 9 such frames are not yet 10
    lost = [s for s in said if s is not None]
    assert lost == [34]  # the first of the ten, not the tenth


def test_a_new_map_holds_no_scale_until_it_has_known_depths() -> None:
    anchor = ScaleAnchor(min_known=3, lost_frames=10)
    assert all(anchor.update(_frame(t, 0)) is None for t in range(50))  # a map's start: all priors
    assert all(anchor.update(_frame(t, 20)) is None for t in range(50, 60))
    assert [anchor.update(_frame(t, 0)) for t in range(60, 70)][-1] == 60
    assert all(anchor.update(_frame(t, 0)) is None for t in range(70, 100))  # said once, then a new start


def test_untracked_frames_and_a_zero_count_leave_the_anchor_alone() -> None:
    anchor = ScaleAnchor(min_known=3, lost_frames=10)
    anchor.update(_frame(0, 20))
    assert all(anchor.update(_frame(t, 0, tracked=False)) is None for t in range(1, 40))
    off = ScaleAnchor(min_known=3, lost_frames=0)
    off.update(_frame(0, 20))
    assert all(off.update(_frame(t, 0)) is None for t in range(1, 40))


def test_a_lost_scale_starts_a_segment_and_says_so(short_synth: Path, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """The wiring: the time ScaleAnchor names starts a segment in trajectory.csv, and slam says
    so in one line."""
    from typer.testing import CliRunner

    from mono_slam.app.cli import app

    seen: list[int] = []

    def at_frame_40(self: ScaleAnchor, st: FrameStats) -> int | None:
        seen.append(st.t_ns)
        return seen[30] if len(seen) == 40 else None

    monkeypatch.setattr(ScaleAnchor, "update", at_frame_40)
    out = tmp_path / "lost"
    r = CliRunner().invoke(app, ["slam", str(short_synth), "--out", str(out)])
    warned = [ln for ln in r.stderr.splitlines() if "lost its scale" in ln]
    assert r.exit_code == 0 and len(warned) == 1, r.output
    rows = [ln.split(",") for ln in (out / "trajectory.csv").read_text().splitlines()[1:]]
    segment = {int(x[0]): int(x[-1]) for x in rows}
    assert segment[seen[29]] == 0 and segment[seen[30]] == 1 and segment[seen[-1]] == 1


def test_each_refused_solve_is_logged_with_its_jump() -> None:
    true_x = [0.04 * k for k in range(12)] + [0.44] * 16
    be = _backend()
    _feed(be, true_x, [0.04 * k for k in range(28)], np.random.default_rng(3))
    lines = be.refusals()
    assert len(lines) == be.rejected > 0
    assert all("refused the bundle adjustment at" in ln and "beyond 1.5x" in ln for ln in lines)


def test_a_lost_scale_whose_map_joined_the_one_before_is_said_as_joined() -> None:
    """Two losses of the scale, the second map joined the first by its places (its start no
    longer a segment's): the warning says which started a segment and which joined."""
    from mono_slam.datasets.poses import FrameTable, PoseSourceResult
    from mono_slam.datasets.trajectory import Trajectory

    t = np.arange(1, 11, dtype=np.int64) * 10**9
    traj = Trajectory(t, np.zeros((10, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (10, 1)))
    res = PoseSourceResult("mono", traj, FrameTable(("t_ns", "tracked")), map_starts=[int(t[6])],
                           scale_lost=[int(t[3]), int(t[6])])  # fmt: skip
    (line,) = res.warnings()
    assert "lost its scale 2 time(s) (at 3.0, 6.0 s" in line
    assert "1 start a new segment with a scale of its own, 1 joined the map before by its places" in line
    assert list(res.segments) == [0] * 6 + [1] * 4


GAP_FRAMES, GAP_MIN = 6, 8.0  # the defaults: the next 6 frames' median of low-innovation inliers below 8


def _watch(inliers_after_gap: list[int], new_map_at: int | None = None) -> GapWatch:
    """Twenty frames of 30 inliers, a gap, then ``inliers_after_gap`` (a new map at that index)."""
    w = GapWatch(GAP_FRAMES, GAP_MIN)
    t = 0
    for _ in range(20):
        t += 50_000_000
        w.frame(t, False, 30)
    for k, n in enumerate(inliers_after_gap):
        t += 50_000_000 if k else 500_000_000
        if k == new_map_at:
            w.new_map()
        w.frame(t, k == 0, n)
    return w


def test_a_gap_after_which_the_map_goes_on_on_few_inliers_is_weak() -> None:
    """The median of the six frames after a gap: 2-5 on the renders whose map drifted with the
    EKF and the back end together, 11 and more on those that held (health.py, rule 3)."""
    weak = _watch([2, 1, 3, 4, 3, 0, 30, 30])
    assert [round(m, 1) for _, m in weak.weak] == [2.5]
    assert not _watch([11, 5, 16, 24, 26, 27, 30]).weak  # one weak frame is not a weak gap
    assert not _watch([2, 1, 3, 4, 3]).weak  # the run ended before six frames: nothing judged
    assert not _watch([2, 1, 3, 4, 3, 0, 1], new_map_at=4).weak  # the map did not go on
    assert not GapWatch(0, GAP_MIN).weak


def test_a_weak_gap_makes_the_verdict_not_to_be_trusted_with_or_without_a_back_end() -> None:
    w = _watch([2, 1, 3, 4, 3, 0])
    trusted = FrontendHealth(True, "", 10, 0, 1.1, 1.05, 0.0).summary()
    out = w.verdict(trusted, origin_ns=0)
    assert out is not None and out["trusted"] is False and out["weak_gaps"] == 1
    assert "1 gap(s) of frames after which the map went on held by few inliers" in out["why"]
    assert "at 1.5 s (2.5)" in out["why"]  # the gap's time after the origin, and its median
    assert trusted["trusted"] is True  # the input is not changed
    none = w.verdict(None)
    assert none is not None and none["trusted"] is False and none["solves"] == 0
    said = FrontendHealth(False, "3 of 100 bundle adjustments rejected", 100, 3, 2.0, 1.6, 0.0).summary()
    assert w.verdict(said)["why"].startswith("3 of 100 bundle adjustments rejected; 1 gap(s)")  # type: ignore[index]
    assert _watch([30] * 8).verdict(trusted) is trusted


def _gap_with_few_inliers_after(short_synth: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                ) -> tuple[Path, int]:  # fmt: skip
    """The synthetic sequence with frames 40-44 left out of its list (its IMU whole), and the
    tracker patched to report 2 low-innovation inliers on the six frames after the gap (still
    tracked); returns the sequence and the gap's end (the first frame after it)."""
    import os
    from dataclasses import replace

    from mono_slam.frontend.tracker import Tracker

    seq = tmp_path / "gap"
    (seq / "mav0" / "cam0").mkdir(parents=True)
    for item in (short_synth / "mav0").iterdir():
        if item.name != "cam0":
            os.symlink(item, seq / "mav0" / item.name)
    for item in ("sensor.yaml", "data"):
        os.symlink(short_synth / "mav0" / "cam0" / item, seq / "mav0" / "cam0" / item)
    lines = (short_synth / "mav0" / "cam0" / "data.csv").read_text().splitlines()
    (seq / "mav0" / "cam0" / "data.csv").write_text("\n".join(lines[:41] + lines[46:]) + "\n")
    t_gap = int(lines[46].split(",")[0])
    process = Tracker.process

    def few_after_the_gap(self: Tracker, t_ns: int, image: np.ndarray, turn: np.ndarray | None = None,
                          rate: np.ndarray | None = None) -> FrameStats:  # fmt: skip
        st = process(self, t_ns, image, turn, rate)
        return replace(st, inliers=2) if t_gap <= t_ns < t_gap + 6 * 50_000_000 else st

    monkeypatch.setattr(Tracker, "process", few_after_the_gap)
    return seq, t_gap


def test_slam_watches_the_frames_after_a_gap(short_synth: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                             ) -> None:  # fmt: skip
    """The wiring: the synthetic sequence with frames 40-44 left out of its list; the tracker
    reports 2 low-innovation inliers on the six frames after the gap (still tracked): the run's
    verdict is not to be trusted, with the gap's time, and the source says so; the frames from
    the gap on are a segment of their own (their map is too short to join the one before)."""
    from mono_slam.frontend.sources import FrontendConfig, run_source

    seq, t_gap = _gap_with_few_inliers_after(short_synth, tmp_path, monkeypatch)
    res = run_source(seq, tmp_path / "out", FrontendConfig())
    assert res.health is not None and res.health["trusted"] is False and res.health["weak_gaps"] == 1, res.health
    t0 = int(res.trajectory.timestamps_ns[0])
    assert f"at {(t_gap - t0) * 1e-9:.1f} s (2)" in res.health["why"]
    assert any("not to be trusted" in w for w in res.warnings())
    assert res.map_starts == [t_gap]  # with a back end, a new segment from the gap on (this one does not join)
    # and those six frames, held by 2 inliers and no rescued match, are the EKF's guess across
    # the gap: left out of the trajectory, untracked in the frame table, said in the log
    guessed = [st.t_ns for st in res.stats if t_gap <= st.t_ns < t_gap + 6 * 50_000_000]
    assert len(guessed) == 6 and not set(guessed) & set(res.trajectory.timestamps_ns.tolist())
    assert not any(st.tracked for st in res.stats if st.t_ns in guessed)
    assert any(line.startswith("gaps of frames: 6 frames after them") for line in res.log), res.log


def test_a_weak_gap_whose_map_joined_the_one_before_is_verified() -> None:
    """The frames from a weak gap on are a map of their own; when it joins the map before by
    its places, the join measured the scale across the gap: the gap no longer makes the run
    untrusted, and is counted as verified. A map started elsewhere verifies nothing."""
    w = _watch([2, 1, 3, 4, 3, 0])
    ((t_gap, _),) = w.weak
    w.rejoined(t_gap + 1)
    assert len(w.weak) == 1 and not w.verified
    w.rejoined(t_gap)
    trusted = FrontendHealth(True, "", 10, 0, 1.1, 1.05, 0.0).summary()
    out = w.verdict(trusted)
    assert out is not None and out["trusted"] is True and out["weak_gaps"] == 0 and out["weak_gaps_verified"] == 1


def test_a_guess_left_out_of_the_trajectory_changes_nothing_the_tracker_sees(
        short_synth: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """Leaving the frames after a gap out of the trajectory (``gap_min_observations``) is a
    verdict on what is handed on, not a change to the tracking: the gyroscope bridge's bias still
    sees those frames, so the EKF's poses after them are the same to the bit. When the bias
    skipped them, the tracker's prediction across later gaps moved (the 2x long-gap render,
    seed 1: 0.022 -> 1.31 m through one re-initialisation). The EKF alone (no back end), so
    that the trajectory is the tracker's own."""
    from dataclasses import replace

    from mono_slam.frontend.sources import FrontendConfig, run_source

    seq, t_gap = _gap_with_few_inliers_after(short_synth, tmp_path, monkeypatch)
    ekf = FrontendConfig()
    ekf = replace(ekf, backend=replace(ekf.backend, kind="none"))
    left_out = run_source(seq, tmp_path / "left_out", ekf)
    kept = run_source(seq, tmp_path / "kept", replace(ekf, gap_min_observations=0))
    assert [st.t_ns for st in left_out.stats] == [st.t_ns for st in kept.stats]
    differ = [st.t_ns for st, other in zip(left_out.stats, kept.stats, strict=True) if st.tracked != other.tracked]
    assert len(differ) == 6 and all(t_gap <= t < t_gap + 6 * 50_000_000 for t in differ)
    for st, other in zip(left_out.stats, kept.stats, strict=True):  # what the tracker saw, frame by frame
        seen = ("inliers", "rescued", "matched", "features", "known_inliers")
        assert [getattr(st, k) for k in seen] == [getattr(other, k) for k in seen]
        assert st.sigma_position == other.sigma_position or np.isnan(st.sigma_position)
    a, b = left_out.trajectory, kept.trajectory
    common = np.isin(b.timestamps_ns, a.timestamps_ns)
    assert len(a.timestamps_ns) == len(b.timestamps_ns) - 6 and common.sum() == len(a.timestamps_ns)
    after = a.timestamps_ns > t_gap + 6 * 50_000_000
    assert after.sum() > 10
    np.testing.assert_array_equal(a.positions, b.positions[common])


# ----------------------------------------------------------------------------- a mirrored map
def test_an_inverse_depth_known_below_zero_is_behind_the_camera() -> None:
    """``Tracker.known_behind`` is ``depth_known`` of the mirrored solution: rho below zero by
    more than its sigma over MAX_RELATIVE_DEPTH_SIGMA (0.25)."""
    from mono_slam.frontend.tracker import Tracker

    tracker = Tracker(EUROC_CAM0)
    fid = tracker.state.add_feature(np.array([300.0, 200.0]), EUROC_CAM0, 1.0, 0.1, 0.5)
    f = tracker.state.feature(fid)
    o = f.offset + 5
    for rho, sigma, behind, known in ((-0.2, 0.04, True, False), (-0.2, 0.06, False, False),
                                      (0.2, 0.04, False, True), (-1e-4, 1e-6, True, False)):  # fmt: skip
        tracker.state.x[o], tracker.state.P[o, o] = rho, sigma**2
        assert tracker.known_behind(f) is behind and tracker.depth_known(f) is known
    tracker.state.to_xyz(fid)
    assert not tracker.known_behind(tracker.state.feature(fid))  # a point behind is not visible, not an inlier


def _mirrored(t: int, behind: int, known: int, tracked: bool = True) -> FrameStats:
    return FrameStats(t, 40, 35, 30, 0, 60, 400, 0, tracked=tracked, known_inliers=known, behind_inliers=behind)


def test_a_frame_with_more_inliers_known_behind_than_in_front_shows_a_mirrored_map() -> None:
    assert slam.mirror_frame(_mirrored(0, 3, 2), 3)
    assert not slam.mirror_frame(_mirrored(0, 3, 3), 3)  # as many in front
    assert not slam.mirror_frame(_mirrored(0, 2, 0), 3)  # too few to say
    assert not slam.mirror_frame(_mirrored(0, 30, 2, tracked=False), 3)  # an untracked frame says nothing
    assert not slam.mirror_frame(_mirrored(0, 30, 2), 0)  # 0: never


def test_a_mirrored_map_is_re_initialised_and_its_frames_left_out(short_synth: Path, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """The wiring: frames 40-44 show a mirrored map; the fifth (``lost_frames``) re-initialises
    it, the five are left out of the trajectory (untracked in the frame table), and the log
    says it in one line."""
    from dataclasses import replace

    from mono_slam.frontend.sources import FrontendConfig, run_source

    seen: list[int] = []
    real = slam.mirror_frame

    def frames_40_to_44(st: FrameStats, min_behind: int) -> bool:
        seen.append(st.t_ns)
        return 40 <= len(seen) - 1 < 45 or real(st, min_behind)

    monkeypatch.setattr(slam, "mirror_frame", frames_40_to_44)
    cfg = FrontendConfig()
    ekf = replace(cfg, backend=replace(cfg.backend, kind="none"))
    res = run_source(open_sequence(short_synth), tmp_path / "mirrored", ekf)
    assert res.reinitialised == [seen[44]]
    left_out = set(seen[40:45])
    assert not left_out & set(res.trajectory.timestamps_ns.tolist())
    assert len(res.trajectory.timestamps_ns) >= len(seen) - 5 - 2  # the others tracked (a new map's first frames)
    said = [ln for ln in res.log if ln.startswith("mirrored map:")]
    assert len(said) == 1 and "5 frames" in said[0] and "1 maps re-initialised" in said[0]
    tracked = res.frames.columns.index("tracked")
    assert [row[tracked] for row in res.frames.rows[40:45]] == [False] * 5
    assert "behind_inliers" in res.frames.columns
