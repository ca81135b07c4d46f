"""Scale estimation from any up-to-scale pose source, as a recipe of named steps.

alignment = align_frames(poses, imu)          # scale.frames
inputs    = fusion_inputs(alignment, ...)     # measurements in the nav / vehicle frames
history   = run_fusion(filter, inputs, cfg)   # scale.fusion, once per filter
metric    = metric_trajectory(history, ...)   # lambda * x(t) as camera poses (final or live)
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field

import numpy as np

from mono_slam.datasets import cancel
from mono_slam.datasets.errors import InputError, MonoSlamError
from mono_slam.datasets.poses import segment_starts
from mono_slam.datasets.sequence import ImuData
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.scale.checks import CheckReport, check_bridges, check_motion, check_rotation
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.filters import ScaleEstimator, labels, make_filter
from mono_slam.scale.filters.base import Estimator, EstimatorFailedError
from mono_slam.scale.frames import AlignmentError, FrameAlignment, ImuError, align_frames, rotation_between
from mono_slam.scale.fusion import FusionInputs, run_fusion
from mono_slam.scale.history import ScaleHistory
from mono_slam.scale.initial import fit_motion
from mono_slam.scale.model import LAM, PHI, X
from mono_slam.scale.noise import measured_imu_noise, measured_jerk_density, measured_position_noise


def motion_onset_ns(
    imu: ImuData, alignment: FrameAlignment, after_ns: int, accel_tol: float = 0.3, gyro_tol: float = 0.1
) -> int:
    """First IMU time after ``after_ns`` where the smoothed specific force leaves its rest
    value by ``accel_tol`` m/s^2 or the rate exceeds ``gyro_tol`` rad/s; the last sample
    if the vehicle never moves."""
    from scipy.ndimage import gaussian_filter1d

    f = gaussian_filter1d(imu.accel, 10.0, axis=0)
    w = gaussian_filter1d(imu.gyro - alignment.gyro_bias, 10.0, axis=0)
    rest = alignment.R_vb.T @ np.array([0.0, 0.0, 1.0]) * np.linalg.norm(imu.accel[:50].mean(axis=0))
    moving = (np.linalg.norm(f - rest, axis=1) > accel_tol) | (np.linalg.norm(w, axis=1) > gyro_tol)
    idx = np.flatnonzero(moving & (imu.timestamps_ns > after_ns))
    return int(imu.timestamps_ns[idx[0]]) if idx.size else int(imu.timestamps_ns[-1])


def fusion_inputs(
    alignment: FrameAlignment, sTc: Trajectory, imu: ImuData, start_ns: int | None = None,
    segments: np.ndarray | None = None, position_sigma: np.ndarray | None = None,
) -> FusionInputs:  # fmt: skip
    """Measurements from ``start_ns`` on (default: all); ``segments``: the map id of each pose;
    ``position_sigma``: the pose source's own position sigma per pose (SLAM units)."""
    gyro_v, accel_v = alignment.imu_in_vehicle(imu.timestamps_ns, imu.gyro, imu.accel)
    z = alignment.vision_measurements(sTc)
    v = sTc.timestamps_ns >= (start_ns or 0)
    i = imu.timestamps_ns >= (start_ns or 0)
    seg = None if segments is None else np.asarray(segments, np.int64)[v]
    sig = None if position_sigma is None else np.asarray(position_sigma, np.float64)[v]
    return FusionInputs(sTc.timestamps_ns[v], z[v], imu.timestamps_ns[i], gyro_v[i], accel_v[i], seg,
                        vision_sigma=sig)  # fmt: skip


def metric_trajectory(history: ScaleHistory, alignment: FrameAlignment, live: bool = False,
                      map_of: np.ndarray | None = None) -> Trajectory:  # fmt: skip
    """Camera poses in the navigation frame with metric positions, one per vision state.

    ``live``: each pose as it was placed while the estimator ran, ``lambda(t) x(t)`` with the
    estimate of its own time (causal; the paper's metric trajectory). Otherwise the trajectory
    the product hands out: every pose with the last estimate of its map, ``lambda_end x(t)``:
    what the online estimator knows when the run ends, with no further optimisation (a scale
    known only at 60 s no longer leaves the first minute at the take-off's guess).
    ``map_of``: the map id of each vision state (None: one map). An estimator that made its own
    trajectories (``history.metric_live`` / ``metric_final``) is given those."""
    own = history.metric_live if live else history.metric_final
    if own is not None:
        return own
    Y = history.vision_states
    lam = Y[:, LAM].copy()
    if not live and lam.size:
        maps = np.zeros(lam.size, np.int64) if map_of is None else np.asarray(map_of)
        for m in np.unique(maps):
            mine = np.flatnonzero(maps == m)
            lam[mine] = lam[mine[-1]]
    positions = Y[:, X] * lam[:, None]
    rotations = alignment.camera_rotation_nav(Y[:, PHI])
    return Trajectory(history.vision_t_ns, positions, rotations.as_quat(), "nav", "cam0")


def bridge_maps(traj: Trajectory, maps: np.ndarray | None, fit_s: float) -> Trajectory:
    """The metric poses of each map after the first moved (translated) so that its first pose is
    where the map before would have gone by then at its last velocity (fitted over its last
    ``fit_s`` seconds); orientations as they are.

    Why: a map of its own scale places its poses through its own scale and frame. Ours starts
    at the pose where the last one was lost, in the same SLAM frame, so ``lambda_new x(t)``
    starts ``(lambda_new - lambda_old) x`` away from where the camera was: on a render of V1_01
    at 4x that lost its map at 15 s the product's metric trajectory jumped by metres there and
    its SE(3) ATE was 3.1 m with every estimator consistent, each map's scale right (2026-12-24).
    An estimator that starts a map afresh (the fixed-lag smoother: its own ``s`` and ``T``)
    places it wherever its gauge says. Neither knows where the new map starts in the old one's
    metric frame; the camera's motion across the gap (a fraction of a second) does."""
    if maps is None or len(traj) == 0:
        return traj
    maps = np.asarray(maps)
    starts = segment_starts(maps)
    if starts.size == 0:
        return traj
    t, p = traj.times_s, traj.positions.copy()
    for k in starts:
        before = np.flatnonzero(maps[:k] == maps[k - 1])
        recent = before[t[before] >= t[k - 1] - fit_s]
        v = np.zeros(3)
        if recent.size >= 2 and t[recent[-1]] > t[recent[0]]:
            v = np.polyfit(t[recent], p[recent], 1)[0]
        mine = np.flatnonzero(maps == maps[k])
        p[mine] += p[k - 1] + v * (t[k] - t[k - 1]) - p[k]
    return Trajectory(traj.timestamps_ns, p, traj.quaternions, traj.frame, traj.child)


# the online estimators in the order the product prefers them: the fixed-lag smoother (the most
# accurate on the rendered MH replays and the built-in sequence, docs/scale.md), then the filters
# by their accuracy there
PRODUCT_ORDER = ("fixed-lag", "svsf-ekf", "ekf", "asvsf", "svsf")


@dataclass
class ScaleRun:
    """One prepared scale problem and the histories of the estimators run on it."""

    alignment: FrameAlignment
    histories: dict[str, ScaleHistory]
    cfg: ScaleConfig  # as used: with the noises measured from the data and the fitted lambda_0
    inputs: FusionInputs  # the measurements every filter ran on
    origin_ns: int  # t = 0 of every reported time: the first pose
    poses: Trajectory | None = None  # the up-to-scale camera poses from the fusion's start on
    imu: ImuData | None = None  # the IMU on the poses' clock (a found time offset applied)
    bTc: np.ndarray | None = None
    segments: np.ndarray | None = None  # the map id of each of ``poses`` (None: one map)
    checks: CheckReport = field(default_factory=CheckReport)  # what the input checks found

    @property
    def notes(self) -> list[str]:
        return self.checks.notes

    def metric(self, name: str, live: bool = False) -> Trajectory:
        """Estimator ``name``'s metric camera trajectory: the one handed out (each pose with the
        last scale of its map), or ``live``, as placed while it ran (:func:`metric_trajectory`);
        each map after the first continuing where the one before left off (:func:`bridge_maps`)."""
        h = self.histories[name]
        maps = self.map_of(h.vision_t_ns)
        return bridge_maps(metric_trajectory(h, self.alignment, live, maps), maps, self.cfg.bridge_fit_s)

    def map_of(self, t_ns: np.ndarray) -> np.ndarray | None:
        """The map id of the pose at or before each of ``t_ns`` (None: one map)."""
        if self.segments is None or self.poses is None or len(self.poses) == 0:
            return None
        i = np.searchsorted(self.poses.timestamps_ns, t_ns, side="right") - 1
        return np.asarray(self.segments)[np.clip(i, 0, len(self.poses) - 1)]

    def trusted(self, name: str) -> tuple[bool, str]:
        """Whether estimator ``name``'s metric trajectory may be believed, and if not, why: its
        consistency monitor flagged it, its scale disagreed with the reference estimator's
        (the cross-check), the motion never showed the scale, a later map is placed across a
        gap by a velocity the IMU contradicts (:func:`scale.checks.check_bridges`), or a map had
        no estimate of its own (:meth:`unsolved_maps`)."""
        h = self.histories[name]
        if self.checks.observable_from_s is None and self.cfg.checks.enabled:
            return False, "the motion does not show the scale"
        c = h.consistency
        if c is not None and c.flagged:
            return False, (f"its innovations are larger than its uncertainty says ({c.where()}; windowed NIS up to "
                           f"{c.worst():.3g} times its dof)")  # fmt: skip
        a = h.agreement
        if a is not None and a.flagged:
            ref = labels().get(a.reference, a.reference)
            return False, (f"its scale disagrees with the {ref}'s beyond both sigmas ({a.where()}; up to "
                           f"{a.worst():.3g} sigma)")  # fmt: skip
        bad = [b for b in self.checks.bridges if b.bad]
        if bad:
            return False, (f"{len(bad)} of its maps placed across a gap by a velocity the IMU contradicts (up to "
                           f"{max(b.miss_m for b in bad):.2f} m off; the first at {bad[0].at_s:.1f} s)")  # fmt: skip
        unsolved = self.unsolved_maps(h)
        if unsolved:
            at, n = unsolved[0]
            return False, (f"{len(unsolved)} of its maps had no estimate of their own (the first at {at:.1f} s, {n} "
                           "poses): their poses carry another map's scale")  # fmt: skip
        return True, "consistent"

    def unsolved_maps(self, h: ScaleHistory) -> list[tuple[float, int]]:
        """The maps (their start, seconds since the first pose, and their poses) in which
        estimator history ``h`` emitted nothing: a map too short for the fixed-lag smoother to
        solve places its poses with another map's estimate. The filters emit at every IMU step."""
        if self.segments is None or self.poses is None or len(self.poses) == 0:
            return []
        seg, t = np.asarray(self.segments), self.poses.timestamps_ns
        out = []
        for m in np.unique(seg):
            mine = t[seg == m]
            if not np.any((h.t_ns >= mine[0]) & (h.t_ns <= mine[-1])):
                out.append(((int(mine[0]) - self.origin_ns) * 1e-9, int(mine.size)))
        return out

    def product(self) -> tuple[str, bool, str]:
        """The estimate the product hands out (its metric trajectory is ``run``'s headline):
        the first trusted estimator in :data:`PRODUCT_ORDER` (then any other that ran), or,
        when none is trusted, the first that ran, marked untrusted. (name, trusted, why)."""
        order = [n for n in PRODUCT_ORDER if n in self.histories]
        order += [n for n in self.histories if n not in PRODUCT_ORDER]
        if not order:
            raise InputError("no estimator ran")
        for n in order:
            ok, _ = self.trusted(n)
            if ok:
                return n, True, "the first consistent estimator in the order " + ", ".join(order)
        ok, why = self.trusted(order[0])
        return order[0], False, f"no estimator is to be trusted; {order[0]}: {why}"

    def run_filter(self, estimator: ScaleEstimator) -> ScaleHistory:
        """One more estimator over the same measurements and settings (a second reading of a
        filter, say), without preparing them again: a filter of the paper's family through
        the shared loop, any other estimator by its own ``run``."""
        if isinstance(estimator, Estimator):
            return run_fusion(estimator, self.inputs, self.cfg, self.origin_ns)
        return estimator.run(self)


class UnobservableScaleError(MonoSlamError):
    """The poses do not move enough for the scale to be observable."""


def check_coverage(imu: ImuData, sTc: Trajectory, start_ns: int, max_gap_s: float) -> None:
    """The IMU covers the poses from ``start_ns`` on: an ImuError names the first gap over
    ``max_gap_s`` (or the poses past the IMU's end), in seconds since the first pose."""
    t0, end = int(sTc.timestamps_ns[0]), int(sTc.timestamps_ns[-1])
    t = imu.timestamps_ns
    if (end - int(t[-1])) * 1e-9 > max_gap_s:
        raise ImuError(f"the IMU ends {(end - int(t[-1])) * 1e-9:.2f} s before the last pose: the scale cannot be "
                       f"estimated where there is no IMU (safeguards.max_imu_gap_s = {max_gap_s:g})")  # fmt: skip
    inside = (t >= start_ns) & (t <= end)
    span = np.concatenate([[start_ns], t[inside], [end]])
    gaps = np.diff(span) * 1e-9  # span holds both ends: never empty
    k = int(np.argmax(gaps))
    if gaps[k] > max_gap_s:
        at = (span[k] - t0) * 1e-9
        raise ImuError(f"the IMU has a {gaps[k]:.2f} s gap at {at:.2f} s after the first pose: the scale cannot "
                       f"be estimated across it (safeguards.max_imu_gap_s = {max_gap_s:g})")  # fmt: skip


def check_excitation(sTc: Trajectory, start_ns: int, min_excitation: float) -> None:
    """The poses move: their extent from ``start_ns`` on is over ``min_excitation`` times
    their noise; otherwise the scale is not observable, whatever the IMU says."""
    p = sTc.positions[sTc.timestamps_ns >= start_ns]
    extent = float(np.max(np.ptp(p, axis=0))) if len(p) else 0.0
    noise = measured_position_noise(sTc) if len(sTc) > 2 else 0.0
    if extent <= min_excitation * noise or extent == 0.0:
        raise UnobservableScaleError(f"the poses move {extent:.3g} SLAM units (their noise is {noise:.3g}): the "
                                     "scale is not observable from them; nothing was estimated")  # fmt: skip


def trim_to_imu(sTc: Trajectory, imu: ImuData, segments: np.ndarray | None, notes: list[str]
                ) -> tuple[Trajectory, np.ndarray | None]:  # fmt: skip
    """The poses inside the IMU's time span; those outside are dropped with a note."""
    t0 = int(sTc.timestamps_ns[0])
    inside = (sTc.timestamps_ns >= imu.timestamps_ns[0]) & (sTc.timestamps_ns <= imu.timestamps_ns[-1])
    if inside.sum() < 2:
        raise AlignmentError("the poses and the IMU do not overlap in time")
    if not inside.all():
        before = int(np.sum(sTc.timestamps_ns < imu.timestamps_ns[0]))
        after = int(np.sum(sTc.timestamps_ns > imu.timestamps_ns[-1]))
        kept = sTc.timestamps_ns[inside]
        a, b = (kept[0] - t0) * 1e-9, (kept[-1] - t0) * 1e-9
        notes.append(f"{before + after} poses outside the IMU's time span were dropped ({before} before it, {after} "
                     f"after it): the scale is estimated from {a:.2f} to {b:.2f} s after the first pose")  # fmt: skip
    return sTc.subset(inside), None if segments is None else np.asarray(segments)[inside]


def scale_guess(sTc: Trajectory, imu: ImuData, bTc: np.ndarray, from_ns: int, window_s: float) -> float | None:
    """A first lambda from the motion fit of ``window_s`` seconds from ``from_ns`` (twice
    that, and so on, while the motion does not show it to 20 %); None if it never does."""
    end = int(sTc.timestamps_ns[-1])
    w = window_s
    while True:
        sub = sTc.subset((sTc.timestamps_ns >= from_ns) & (sTc.timestamps_ns <= from_ns + int(w * 1e9)))
        fit = fit_motion(sub, imu, bTc) if len(sub) >= 10 else None
        if fit is not None and fit.scale > 0 and fit.relative_sigma < 0.2:
            return fit.scale
        if from_ns + int(w * 1e9) >= end:
            return None
        w *= 2.0


def estimate_scale(
    sTc: Trajectory,
    imu: ImuData,
    bTc: np.ndarray,
    filters: list[str],
    cfg: ScaleConfig | None = None,
    segments: np.ndarray | None = None,
    position_sigma: np.ndarray | None = None,
) -> ScaleRun:
    """Each estimator's scale history over the poses ``sTc`` (camera in an up-to-scale SLAM
    frame) and the IMU. ``segments`` (one id per pose, non-decreasing) marks the maps of a
    re-initialised front end: each new one starts a new scale (its lambda re-initialised,
    from its own first seconds of motion when ``initial.scale_from_motion``). ``position_sigma``
    (one per pose, SLAM units): the pose source's own position uncertainty, which the
    filters then use instead of a constant vision R (NaN: the constant).

    The recipe: the noises measured from the data; the poses cut to the IMU's span; the
    gyroscope checked against the poses' rotation (its bias, and a clock offset applied);
    the frames aligned; the fusion's start at motion onset; the IMU's coverage and the
    poses' excitation checked; the positions checked against the IMU (and the scale's first
    guess); every estimator; the consistency monitor on each, and the cross-check of each
    against the reference estimator."""
    from mono_slam.scale import consistency

    cfg = copy.deepcopy(cfg or ScaleConfig())
    if segments is not None and len(segments) != len(sTc):
        raise InputError(f"{len(segments)} segment ids for {len(sTc)} poses")
    if len(sTc) < 2:
        raise AlignmentError("the pose trajectory needs at least two poses")
    origin = int(sTc.timestamps_ns[0])
    report = CheckReport()
    if cfg.measurement.imu_from_data and imu.timestamps_ns.size > 100:
        sa, sg = measured_imu_noise(imu)
        root_rate = np.sqrt(1e9 / float(np.median(np.diff(imu.timestamps_ns))))  # a density's sigma at the IMU's rate
        cfg.measurement.acceleration = max(cfg.measurement.acceleration, sa,
                                           cfg.imu.accelerometer_noise_density * root_rate)  # fmt: skip
        cfg.measurement.attitude_rate = max(cfg.measurement.attitude_rate, sg,
                                            cfg.imu.gyroscope_noise_density * root_rate)  # fmt: skip
    jerk = measured_jerk_density(imu) if imu.timestamps_ns.size > 100 else 0.0
    for q in (cfg.process, cfg.svsf_process):  # the acceleration state must follow the manoeuvres
        if q.acceleration_from_data:
            q.acceleration = max(q.acceleration, q.jerk_margin * jerk)
    if cfg.measurement.vision_from_data and len(sTc) > 20:
        # the units of a pose source are arbitrary: never trust it more than its own noise
        cfg.measurement.position = max(cfg.measurement.position, measured_position_noise(sTc))
    rates = None
    if cfg.checks.enabled:
        inside, seg_inside = trim_to_imu(sTc, imu, segments, [])
        first_map = inside if seg_inside is None else inside.subset(seg_inside == seg_inside[0])
        rates = check_rotation(first_map, imu, bTc, cfg.checks, report)
        if report.time_offset_applied_s:  # the IMU on the poses' clock
            imu = ImuData(imu.timestamps_ns - round(report.time_offset_applied_s * 1e9), imu.gyro, imu.accel)
    if position_sigma is not None:  # carried through the cut as a segment id would be
        sTc_all, position_sigma = sTc, np.asarray(position_sigma, np.float64)
        sTc, segments = trim_to_imu(sTc, imu, segments, report.notes)
        position_sigma = position_sigma[np.isin(sTc_all.timestamps_ns, sTc.timestamps_ns)]
    else:
        sTc, segments = trim_to_imu(sTc, imu, segments, report.notes)
    alignment = align_frames(sTc, imu.timestamps_ns, imu.gyro, imu.accel, bTc, cfg.rest_s)
    if rates is not None:  # the gyroscope's bias from the rotation it saw, not only from a rest
        alignment = dataclasses.replace(alignment, gyro_bias=rates.gyro_bias)
    # the scale is not observable while the vehicle rests: the filter starts at motion onset
    start = None
    if cfg.start_at_motion:
        onset = motion_onset_ns(imu, alignment, int(sTc.timestamps_ns[0]))
        start = max(int(sTc.timestamps_ns[0]), onset - int(cfg.start_lead_s * 1e9))
        if np.sum(sTc.timestamps_ns >= start) < 2:
            start = None  # never moves: run over everything
    fused_from = start if start is not None else int(sTc.timestamps_ns[0])
    check_coverage(imu, sTc, fused_from, cfg.safeguards.max_imu_gap_s)
    check_excitation(sTc, fused_from, cfg.safeguards.min_excitation)
    if cfg.checks.enabled:
        gyro_corrected = ImuData(imu.timestamps_ns, imu.gyro - alignment.gyro_bias, imu.accel)
        first_map = sTc if segments is None else sTc.subset(segments == segments[0])
        fit = check_motion(first_map, gyro_corrected, bTc, fused_from, cfg.checks, report)
        good_fit = (
            fit is not None
            and fit.scale > 0
            and fit.explained > 0.9
            and fit.relative_sigma < cfg.checks.observable_sigma
        )
        if good_fit:
            assert fit is not None
            up_rest = alignment.R_ns.T @ np.array([0.0, 0.0, 1.0])
            turned = float(np.degrees(np.arccos(np.clip(up_rest @ fit.up_s, -1.0, 1.0))))
            # At rest "up" is the accelerometer's, bias included, which the filters then cancel
            # while the attitude stays near the rest's: keep it unless the first seconds of
            # motion put gravity further away than a bias explains: then the first pose is
            # turned against the later map (3 deg on the MH_05 replay), or there was no rest
            if turned > cfg.checks.max_rest_motion_deg or not alignment.rest_is_static:
                alignment = dataclasses.replace(alignment, R_ns=rotation_between(fit.up_s, np.array([0.0, 0.0, 1.0])))
                why = (
                    "the IMU does not rest at the start"
                    if not alignment.rest_is_static
                    else f"it is {turned:.1f} deg from the first pose's"
                )
                report.notes.append(f"gravity's direction in the poses' frame is taken from their first "
                                    f"{(fit.t1_ns - fit.t0_ns) * 1e-9:.0f} s of motion ({why})")  # fmt: skip
        elif not alignment.rest_is_static:
            report.notes.append("the IMU does not rest at the start and the motion does not show gravity's direction: "
                                "the frame alignment may be off")  # fmt: skip
    report.observable_from_s = report.observable_from_s if cfg.checks.enabled else None
    inputs = fusion_inputs(alignment, sTc, imu, start, segments, position_sigma)
    if cfg.checks.enabled and report.motion is not None and report.motion.explained > 0.9:
        # the first pose's velocity from the motion fit: a run that starts in flight is not at rest
        inputs = dataclasses.replace(inputs, initial_velocity=alignment.R_ns @ report.motion.velocity_s)
    gyro_corrected = ImuData(imu.timestamps_ns, imu.gyro - alignment.gyro_bias, imu.accel)
    if cfg.initial.scale_from_motion and inputs.segment_starts().size:
        guesses = np.full(inputs.vision_t.size, np.nan)
        for k in inputs.segment_starts():
            seg_poses = sTc.subset(sTc.timestamps_ns >= inputs.vision_t[k])
            guesses[k] = scale_guess(seg_poses, gyro_corrected, bTc, int(inputs.vision_t[k]),
                                     cfg.checks.motion_window_s) or np.nan  # fmt: skip
        inputs = dataclasses.replace(inputs, segment_scale=guesses)
    if cfg.initial.scale_from_motion:
        first_map = sTc if segments is None else sTc.subset(segments == segments[0])
        guess = scale_guess(first_map, gyro_corrected, bTc, fused_from, cfg.checks.motion_window_s)
        if guess is not None:
            cfg.initial.scale = guess
            cfg.initial.sigma_scale = 0.5 * guess  # a rough guess: +-50 %
            # with a scale in hand, the vision sigma is set in metres (0.02 m = the paper's
            # sigma_v with a margin for the model) and converted to SLAM units
            cfg.measurement.position = max(cfg.measurement.position_metres / guess, measured_position_noise(sTc))
    fused = sTc.timestamps_ns >= (start or 0)
    fused_poses, fused_segments = sTc.subset(fused), None if segments is None else np.asarray(segments)[fused]
    if cfg.checks.enabled:
        check_bridges(fused_poses, fused_segments, gyro_corrected, bTc, alignment.R_ns, alignment.accel_bias, origin,
                      cfg.checks, report)  # fmt: skip
    run = ScaleRun(alignment, {}, cfg, inputs, origin, fused_poses, imu, bTc, fused_segments, report)
    for name in filters:
        cancel.check()  # a safe point: between estimators
        try:
            run.histories[name] = run.run_filter(make_filter(name, cfg.svsf))
        except EstimatorFailedError as e:  # the others stand; the run says which one did not
            report.notes.append(f"{name} did not run: {e}")
    if not run.histories:
        raise UnobservableScaleError("no estimator could run: " + "; ".join(report.notes[-len(filters) :]))
    for h in run.histories.values():
        consistency.apply(h, cfg.consistency)
    ref = run.histories.get(cfg.consistency.reference)
    if ref is not None:  # on its reported sigma: inflated where its own NIS found it inconsistent
        for h in run.histories.values():
            if h is not ref:
                consistency.cross_check(h, ref, cfg.consistency)
    return run
