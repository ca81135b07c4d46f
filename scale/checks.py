"""Verdicts on the inputs of a scale run, before any filter runs: one clear line or a note.

From the closed-form fits of :mod:`scale.initial`:

- :func:`check_rotation` (the gyroscope against the poses' rotation): a gyroscope in the
  wrong unit, with its sign flipped or its axes turned, poses whose rotation is not the
  IMU's (reversed in time, another flight), each an error naming what was found; a clock
  offset between the two, applied when it is beyond ``apply_offset_above_s`` and reported;
  the gyroscope's bias, which the filters then use.
- :func:`check_motion` (the poses' positions against the twice-integrated IMU): poses that
  do not follow the IMU's manoeuvre (a constant velocity against an accelerating body,
  a mirrored frame) are an error; a scale that the motion does not show (a constant
  velocity, a pure rotation) is reported as not observable.
- :func:`check_bridges` (the gaps between the maps of a re-initialised front end): the
  product's metric trajectory places each later map where the one before would have taken the
  camera at its last velocity; where the IMU says the body moved further than
  ``max_bridge_miss_m`` from that velocity across the gap, the placement is an extrapolation the
  data contradicts, and the run is not to be trusted (:meth:`scale.estimate.ScaleRun.trusted`).

Each verdict is testable on its own; :func:`scale.estimate.estimate_scale` runs them in
order and keeps their notes with the run.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mono_slam.datasets.poses import segment_starts
from mono_slam.datasets.sequence import GRAVITY, ImuData
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.scale.config import InputChecks
from mono_slam.scale.frames import AlignmentError, ImuError
from mono_slam.scale.inertial import strapdown
from mono_slam.scale.initial import MotionFit, RateComparison, compare_rotation_rates, fit_motion

DEG_PER_RAD = 180.0 / np.pi


class InconsistentInputsError(AlignmentError):
    """The poses and the IMU cannot both be right (a mirrored frame, reversed poses, ...)."""


@dataclass(frozen=True)
class Bridge:
    """The gap before a later map (:func:`check_bridges`)."""

    at_s: float  # where the map before ends, seconds since the first pose
    gap_s: float  # from the map before's last pose to this map's first
    miss_m: float  # how far the IMU moved the body from the map before's last velocity across it
    bad: bool  # beyond ``max_bridge_miss_m``


@dataclass
class CheckReport:
    """What the checks found, kept with the run (and written to metrics.json)."""

    notes: list[str] = field(default_factory=list)
    rates: RateComparison | None = None
    motion: MotionFit | None = None
    time_offset_applied_s: float = 0.0
    observable_from_s: float | None = None  # seconds since the first pose; None: never
    bridges: list[Bridge] = field(default_factory=list)  # one per map after the first


def check_rotation(sTc: Trajectory, imu: ImuData, bTc: np.ndarray, cfg: InputChecks,
                   report: CheckReport) -> RateComparison | None:  # fmt: skip
    """The gyroscope against the poses' rotation; raises on a verdict, notes the rest."""
    rc = compare_rotation_rates(sTc, imu, bTc, cfg.max_time_offset_s)
    report.rates = rc
    if rc is None:
        report.notes.append("the poses and the IMU overlap too little to compare their rotation")
        return None
    if not rc.enough_rotation:
        report.notes.append(f"the poses turn too little ({rc.rotation_rms:.3f} rad/s RMS) to check the gyroscope "
                            "against them")  # fmt: skip
        return None
    if rc.explained < cfg.min_rate_explained:
        raise InconsistentInputsError(
            "the poses' rotation does not follow the gyroscope (the best clock offset explains "
            f"{100 * rc.explained:.0f} % of its rate): poses reversed in time, or not the same motion?")  # fmt: skip
    if rc.sign_flipped:
        raise ImuError(f"the gyroscope's sign is flipped against the poses' rotation (it reads -{rc.gain:.2f} times "
                       "their rate)")  # fmt: skip
    if rc.mirrored:
        raise InconsistentInputsError(
            f"the poses' rotation is the gyroscope's mirrored ({rc.axes_deg:.0f} deg and a reflection): a left-handed "
            "pose frame, or a mirrored axis")  # fmt: skip
    if rc.axes_deg > cfg.max_axes_deg:
        raise InconsistentInputsError(
            f"the gyroscope's axes are turned by {rc.axes_deg:.0f} deg against the poses' rotation (more than "
            f"{cfg.max_axes_deg:g}): a wrong camera-IMU rotation (T_BS) or swapped axes")  # fmt: skip
    if abs(rc.gain - 1.0) > cfg.max_gain_error:
        hint = " (deg/s instead of rad/s?)" if abs(rc.gain / DEG_PER_RAD - 1.0) < 0.2 else ""
        raise ImuError(f"the gyroscope reads {rc.gain:.3g} times the poses' rotation rate{hint}")
    if abs(rc.time_offset_s) >= cfg.max_time_offset_s - 1e-9 and cfg.max_time_offset_s > 0:
        raise InconsistentInputsError(
            "the poses and the IMU agree best at the end of the clock offsets searched "
            f"(+-{cfg.max_time_offset_s:g} s): their clocks differ by more, or they are not the same "
            "motion")  # fmt: skip
    late = "late" if rc.time_offset_s > 0 else "early"
    if abs(rc.time_offset_s) > cfg.apply_offset_above_s:
        report.time_offset_applied_s = rc.time_offset_s
        report.notes.append(f"the IMU's clock is {1e3 * abs(rc.time_offset_s):.1f} ms {late} against the poses' (found "
                            "by correlating the two angular rates): applied")  # fmt: skip
    else:
        report.notes.append(f"the IMU's clock agrees with the poses' within {1e3 * abs(rc.time_offset_s):.1f} ms")
    return rc


def check_motion(sTc: Trajectory, imu: ImuData, bTc: np.ndarray, start_ns: int, cfg: InputChecks,
                 report: CheckReport) -> MotionFit | None:  # fmt: skip
    """The positions against the IMU over the first ``motion_window_s`` seconds of the
    fusion (longer windows while the scale is not observable); raises when the poses do
    not follow the IMU's manoeuvre, records when the scale becomes observable."""
    t_end = int(sTc.timestamps_ns[-1])
    origin = int(sTc.timestamps_ns[0])
    fused = sTc.subset(sTc.timestamps_ns >= start_ns)
    fit = None
    w = cfg.motion_window_s
    while True:
        sub = fused.subset(fused.timestamps_ns <= start_ns + int(w * 1e9))
        f = fit_motion(sub, imu, bTc)
        if f is not None:
            if fit is None:
                fit = f
                report.motion = f
                if f.manoeuvre_m > cfg.min_manoeuvre_m and f.explained < cfg.min_motion_explained:
                    sign = " (and with a negative scale)" if f.scale <= 0 else ""
                    raise InconsistentInputsError(
                        f"the poses do not follow the IMU's motion: over the first {w:g} s the IMU manoeuvres by "
                        f"{f.manoeuvre_m:.2f} m RMS beyond a constant velocity, of which the poses explain "
                        f"{100 * max(f.explained, 0):.0f} %{sign}")  # fmt: skip
            if f.scale > 0 and f.relative_sigma < cfg.observable_sigma:
                report.observable_from_s = (f.t1_ns - origin) * 1e-9
                return fit
        if start_ns + int(w * 1e9) >= t_end:
            break
        w *= 2.0
    report.notes.append("the motion does not show the scale (a constant velocity or a pure rotation?): it is not "
                        "observable from these poses")  # fmt: skip
    return fit


def check_bridges(sTc: Trajectory, segments: np.ndarray | None, imu: ImuData, bTc: np.ndarray, R_ns: np.ndarray,
                  accel_bias: np.ndarray, origin_ns: int, cfg: InputChecks, report: CheckReport) -> None:  # fmt: skip
    """Across each gap between two maps (``segments``: one id per pose of ``sTc``), how far
    the IMU moves the body from the velocity it had at the map before's last pose
    (:func:`scale.inertial.strapdown` from that pose's attitude, ``R_ns`` turning the SLAM
    frame into the navigation frame; ``imu``'s gyroscope bias already removed): the error of a
    bridge at that velocity whatever the velocity was (docs/scale.md, "Segments"). Notes each
    beyond ``cfg.max_bridge_miss_m``."""
    if segments is None or len(sTc) < 2:
        return
    seg = np.asarray(segments)
    t = (sTc.timestamps_ns - origin_ns) * 1e-9
    t_imu = (imu.timestamps_ns - origin_ns) * 1e-9
    cRb = bTc[:3, :3].T
    for k in segment_starts(seg):
        e = k - 1
        if t[e] < t_imu[0] or t[k] > t_imu[-1]:
            continue
        wRb = R_ns @ sTc.rotations[e].as_matrix() @ cRb
        miss = float(np.linalg.norm(strapdown(t_imu, imu.gyro, imu.accel - accel_bias, t[e], t[k], wRb, GRAVITY)))
        bridge = Bridge(float(t[e]), float(t[k] - t[e]), miss, miss > cfg.max_bridge_miss_m)
        report.bridges.append(bridge)
        if bridge.bad:
            report.notes.append(
                f"a map starts {bridge.gap_s:.2f} s after the one before ended (at {bridge.at_s:.1f} s), and across "
                f"that gap the IMU moved the body {miss:.2f} m away from its last velocity: the metric trajectory "
                f"places the new map by that velocity (more than checks.max_bridge_miss_m = "
                f"{cfg.max_bridge_miss_m:g} m off)")  # fmt: skip
