"""Typed configuration of the scale module, with the paper's values where it gives them.

The paper gives gamma = 0.5 I and Pi = 0.9 I (Sect. 3.3-3.4), the SLAM noise
sigma_v = 0.01 m and the ADIS16448 densities (Sect. 3.1.1). It gives neither Q, nor R
for the IMU rows, nor psi, nor the initial covariance: the values below are ours,
chosen from the sensors' noise and documented field by field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from mono_slam.datasets.errors import InputError
from mono_slam.datasets.ranges import bounded
from mono_slam.scale.filters.base import SVSFParams
from mono_slam.scale.model import per_block


@dataclass
class ProcessNoise:
    """Q = diag(q) * T (Q scales with the prediction interval T of eq. 5). Densities per second."""

    position: float = 1e-6  # SLAM units^2 / s: the model is exact kinematics, little slack
    velocity: float = 1e-4  # (m/s)^2 / s
    acceleration: float = 4.0  # (m/s^2)^2 / s: white jerk of a MAV (about 2 m/s^3 / sqrt(Hz))
    attitude: float = 1e-6  # rad^2 / s
    attitude_rate: float = 1.0  # (rad/s)^2 / s: white angular acceleration
    scale: float = 1e-6  # 1 / s: lets lambda follow a slow drift (scenario 4: 2.5 % over a run)
    # Raise ``acceleration`` to ``jerk_margin`` times the manoeuvres' white-jerk density
    # measured in the IMU (:func:`scale.noise.measured_jerk_density`): a flight four times
    # faster than another has 64 times its jerk density (133 (m/s^2)^2/s on V1_01 at 4x, 0.8-1.3
    # on the MH flights: bench_scale_ablation.py's headers), and an acceleration state held to
    # a smaller one lags the manoeuvres: the filters' scale came out 3-23 % low there.
    acceleration_from_data: bool = True
    jerk_margin: float = bounded(3.0, 0.0, low_open=True)

    def diagonal(self) -> np.ndarray:
        return per_block(self.position, self.velocity, self.acceleration, self.attitude, self.attitude_rate,
                         self.scale)  # fmt: skip


@dataclass
class MeasurementNoise:
    """Standard deviations of R_v (eq. 14) and R_i (eq. 17)."""

    position: float = 0.01  # SLAM units: the paper's sigma_v = 0.01 m (at unit scale)
    position_metres: float = 0.02  # used instead when lambda_0 comes from the motion (scale_from_motion)
    attitude: float = 0.005  # rad: SLAM attitude noise (not given by the paper)
    # m/s^2: ADIS white noise at 200 Hz is 2e-3 * sqrt(200) = 0.028; the rest covers the
    # unestimated accelerometer bias (~0.05-0.1) and attitude errors leaking gravity
    acceleration: float = 0.1
    attitude_rate: float = 0.01  # rad/s: gyro white noise at 200 Hz is 2.4e-3, plus residual bias
    # Raise the IMU rows of R to the noise measured in the data when that is larger: the
    # real ADIS16448 on the Firefly sees rotor vibration of 0.5-1.1 m/s^2 (std of the
    # accelerometer above ~4 Hz on MH_01/03/05), 20-40 times its datasheet white noise.
    imu_from_data: bool = True
    # Likewise raise the vision position sigma to the pose source's own noise, measured in
    # its (arbitrary) units from second differences: a source whose unit is 0.37 m has
    # 2.7x the noise in its units of one whose unit is 1 m.
    vision_from_data: bool = True

    def vision(self) -> np.ndarray:
        return np.diag(np.r_[np.full(3, self.position**2), np.full(3, self.attitude**2)])

    def imu(self) -> np.ndarray:
        return np.diag(np.r_[np.full(3, self.acceleration**2), np.full(3, self.attitude_rate**2)])


@dataclass
class InitialState:
    """Y0 from the first vision pose (position, attitude), at rest (v = a = dphi = 0)."""

    scale: float = 1.0  # lambda_0; the paper's scenario 1 starts at 0.5
    # Replace lambda_0 by a least-squares fit of the first seconds of motion (SLAM
    # displacement vs the twice-integrated IMU), with sigma = 50 % of it. Off for the
    # paper's experiments, which prescribe lambda_0; on by default in `mono-slam scale`.
    scale_from_motion: bool = False
    sigma_scale: float = 1.0  # a poor prior: the scale of a SLAM system is arbitrary
    sigma_position: float = 0.01
    sigma_velocity: float = 0.05
    sigma_acceleration: float = 0.5
    sigma_attitude: float = 0.01
    sigma_attitude_rate: float = 0.05

    def covariance(self) -> np.ndarray:
        s = per_block(self.sigma_position, self.sigma_velocity, self.sigma_acceleration, self.sigma_attitude,
                      self.sigma_attitude_rate, self.sigma_scale)  # fmt: skip
        return np.diag(s**2)


@dataclass
class Safeguards:
    """When a filter is reset instead of producing garbage."""

    scale_min: float = 1e-3  # lambda must stay in (scale_min, scale_max) x its initial value
    scale_max: float = 1e3
    check_every: int = 200  # steps between Cholesky (positive-definiteness) checks
    # A vision pose whose NIS (before the update, 6 dof) exceeds vision_gate_nis is not
    # used: a front end's tracking glitch (a jump of its pose) would otherwise pull the
    # scale. 0 turns the gate off (the paper's filters have none). After reanchor_after
    # gated poses in a row the jump is taken as permanent: position and attitude are
    # re-anchored on the pose (their covariance reset), velocity and scale kept.
    vision_gate_nis: float = bounded(0.0, 0.0)  # 0: off
    reanchor_after: int = 20
    # The IMU must cover the poses: no gap longer than this (s) between the filter's start
    # and the last pose, and no pose more than this after the IMU's last sample. A 2 s gap
    # in flight made the scale 5.6x too small with no sign of it; 0.2-0.5 s gaps did not.
    max_imu_gap_s: float = 0.5
    # The poses must move: their extent over the fused window must exceed this many times
    # their own noise (measured from second differences), or the scale is unobservable.
    min_excitation: float = 20.0

    def __post_init__(self) -> None:
        if not self.scale_min < 1.0 < self.scale_max:
            raise InputError(f"'scale.safeguards': scale_min < 1 < scale_max, got {self.scale_min:g} and "
                             f"{self.scale_max:g}")  # fmt: skip


@dataclass
class FixedLagConfig:
    """The online fixed-lag smoother (:mod:`scale.filters.fixed_lag`): the offline smoother's
    factors over a sliding window of keyframes, what leaves the window marginalised."""

    window_s: float = bounded(10.0, 0.5)  # seconds of keyframes kept in the window (the lag)
    keyframe_every: int = bounded(10, 1)  # poses between keyframes (2 Hz at EuRoC's 20 Hz)
    init_s: float = bounded(6.0, 0.5)  # the first seconds of keyframes solved in batch before going incremental
    sigma_position_m: float = bounded(0.02, 0.0, low_open=True)
    sigma_rotation: float = bounded(0.01, 0.0, low_open=True)  # rad
    # random walks, per sqrt(s): of the scale (relative) and of the SLAM frame's attitude
    # (rad), so that the window follows a pose source whose scale and frame drift; 0 holds
    # them constant, the offline smoother's model
    scale_walk: float = bounded(0.0, 0.0)
    frame_walk: float = bounded(0.0, 0.0)
    imu_lowpass_hz: float = bounded(10.0, 0.0)  # 0: no low-pass


@dataclass
class InputChecks:
    """Thresholds of the verdicts on the inputs before any filter runs (:mod:`scale.checks`)."""

    enabled: bool = True
    max_time_offset_s: float = bounded(1.0, 0.0)  # the clock offsets searched, +-
    # a smaller offset is reported, not applied (the search's own noise is 1-2 ms)
    apply_offset_above_s: float = bounded(0.005, 0.0)
    max_axes_deg: float = bounded(10.0, 0.0)  # the gyroscope's axes may differ from the poses' by this
    max_gain_error: float = bounded(0.2, 0.0)  # |gain - 1| beyond this: another unit
    min_rate_explained: float = bounded(0.5, 0.0, 1.0)  # below: the poses' rotation is not the IMU's
    motion_window_s: float = bounded(10.0, 1.0)  # the motion fit: the first seconds of the fusion
    min_manoeuvre_m: float = bounded(0.05, 0.0)  # an IMU manoeuvre the poses must explain, metres RMS
    min_motion_explained: float = bounded(0.5, 0.0, 1.0)  # below: the positions are not the IMU's motion
    observable_sigma: float = bounded(0.1, 0.0, low_open=True)  # the scale is observable below this relative sigma
    # gravity from the first seconds of motion instead of the rest when the two differ by more
    # than an accelerometer bias explains (0.25 m/s^2 is 1.5 deg of g)
    max_rest_motion_deg: float = bounded(1.5, 0.0)
    # a map after the first is placed where the map before would have taken the camera at its
    # last velocity (scale.estimate.bridge_maps); when across the gap between them the IMU moves
    # the body further than this from that velocity, the metric trajectory is not to be trusted
    max_bridge_miss_m: float = bounded(0.1, 0.0)


@dataclass
class ConsistencyConfig:
    """The windowed-NIS monitor of every estimator, and the cross-check of each against the
    reference estimator (:mod:`scale.consistency`)."""

    window_s: float = bounded(5.0, 0.1)  # seconds of vision innovations per verdict
    quantile: float = bounded(0.999, 0.5, 1.0, low_open=True)  # of the windowed mean NIS's chi-square law
    action: Literal["inflate", "none"] = "inflate"
    # the run is called inconsistent (a warning line, a flag) when more than this fraction of
    # the time after the first window is inconsistent, or when the last window is
    warn_fraction: float = bounded(0.05, 0.0, 1.0)
    # the estimator every other is cross-checked against when it ran, on its reported sigma
    # (its model holds the IMU's biases, the paper's filters' does not); "": no cross-check
    reference: str = "fixed-lag"


@dataclass
class ImuDensities:
    """The IMU's continuous-time noise: white noise and bias random walks per sqrt(Hz), as
    Kalibr's imu.yaml and EuRoC's imu0/sensor.yaml write them (``--imu-calib``). Defaults:
    the ADIS16448 of EuRoC's VI-Sensor. The smoothers' preintegration uses them as they are
    (each white noise raised to what the data show); the filters' R_i rows are
    ``max(measurement.acceleration, accelerometer_noise_density sqrt(rate))`` and likewise
    for the gyro: their configured sigmas keep room for the unestimated biases."""

    gyroscope_noise_density: float = bounded(1.6968e-4, 0.0, low_open=True)  # rad / s / sqrt(Hz)
    gyroscope_random_walk: float = bounded(1.9393e-5, 0.0, low_open=True)  # rad / s^2 / sqrt(Hz)
    accelerometer_noise_density: float = bounded(2.0e-3, 0.0, low_open=True)  # m / s^2 / sqrt(Hz)
    accelerometer_random_walk: float = bounded(3.0e-3, 0.0, low_open=True)  # m / s^3 / sqrt(Hz)


@dataclass
class ScaleConfig:
    process: ProcessNoise = field(default_factory=ProcessNoise)  # Q of every filter but the SVSF
    svsf_process: ProcessNoise = field(default_factory=ProcessNoise)  # the SVSF's (application_scale says why)
    measurement: MeasurementNoise = field(default_factory=MeasurementNoise)
    initial: InitialState = field(default_factory=InitialState)
    svsf: SVSFParams = field(default_factory=SVSFParams)
    safeguards: Safeguards = field(default_factory=Safeguards)
    fixed_lag: FixedLagConfig = field(default_factory=FixedLagConfig)
    checks: InputChecks = field(default_factory=InputChecks)
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    imu: ImuDensities = field(default_factory=ImuDensities)
    rest_s: float = 1.0  # seconds of IMU at rest used to align the frames
    # Start the fusion at motion onset (minus a lead): at rest lambda is unobservable and
    # a filter started there only wanders on noise (a deviation: the paper is silent)
    start_at_motion: bool = True
    start_lead_s: float = bounded(0.5, 0.0)
    convergence_tolerance: float = bounded(0.01, 0.0, 1.0, low_open=True)  # converged: within 1 % from then on
    # a map after the first continues the metric trajectory at the last velocity of the map
    # before, fitted over this many seconds (scale.estimate.bridge_maps)
    bridge_fit_s: float = bounded(0.5, 0.0)
    # "numba": the compiled loop of scale.fast; "reference": the plain-numpy classes of
    # scale.filters (same results, ~10x slower; the readable definition)
    backend: Literal["numba", "reference"] = "numba"

    def process_of(self, estimator: str) -> ProcessNoise:
        """The process noise of filter ``estimator``: the SVSF's own, every other's ``process``."""
        return self.svsf_process if estimator == "svsf" else self.process
