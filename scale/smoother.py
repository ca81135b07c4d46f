"""A GTSAM smoother for the scale: the offline reference for the four filters, and the
factors the online fixed-lag smoother (:mod:`scale.filters.fixed_lag`) adds one keyframe
at a time.

Factor graph over keyframes (every ``keyframe_every``-th pose):

- variables: body poses ``X_k`` (``wTb``, world = the gravity-aligned navigation frame of
  :mod:`scale.frames`), velocities ``V_k``, IMU biases ``B_k``, the scale ``s`` (metres per
  SLAM unit) and the SLAM-to-world transform ``T`` (``wTs``);
- ``CombinedImuFactor`` between consecutive keyframes (preintegrated 200 Hz IMU, bias
  random walk included);
- one ``CustomFactor`` per keyframe tying the up-to-scale SLAM pose to the metric pose:
  ``T^-1 wTb_k bTc = (sRc_k, s * sPc_k)``, residual = (rotation log, position difference in
  SLAM units), with analytic Jacobians (:func:`pose_error`), a Huber loss beyond 3 sigma;
- priors fixing the gauge: ``X_0`` (yaw and position), ``V_0`` (the fitted initial
  velocity, zero for a run that starts at rest), ``B_0`` (the gyro bias found by
  comparing the gyroscope with the poses' rotation, zero accelerometer bias).

Levenberg-Marquardt, then the scale's marginal sigma.

Two choices make it the optimum it is meant to be on real data (docs/scale.md 16, with the
measurements):

- The position residual is in SLAM units, where the poses' noise is. Written in metres
  (``wTb_k - T (s sPc_k) cTb``) the noise term of the residual is ``s`` times the SLAM noise,
  so a smaller ``s`` buys a smaller cost: the estimate was pulled low by 0.5-6 % (more the
  more keyframes and the tighter their sigma), also with a noise-free IMU, and not at all
  with noise-free poses.
- The IMU is low-passed (zero phase, 10 Hz) before the preintegration. The rotors' vibration
  (0.5-1.1 m/s^2 above 4 Hz on the MH flights) is not white noise; preintegrated as if it were,
  it pulled the scale low by another 1-2 %. The low-pass is a linear-phase FIR filter whose
  output at ``t`` needs the IMU up to ``t + LOWPASS_TAPS // 2`` samples (0.25 s at 200 Hz):
  the online smoother runs that far behind the IMU, the offline one sees all of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import gtsam
import numpy as np

from mono_slam.datasets.sequence import GRAVITY, ImuData
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.scale.config import ImuDensities
from mono_slam.scale.frames import FrameAlignment, align_frames
from mono_slam.scale.initial import fit_motion
from mono_slam.scale.noise import measured_imu_noise

X = partial(gtsam.symbol, "x")
V = partial(gtsam.symbol, "v")
B = partial(gtsam.symbol, "b")
S_KEY = gtsam.symbol("s", 0)
T_KEY = gtsam.symbol("t", 0)

HUBER_K = 3.0  # the pose factor's Huber threshold, in its sigmas
VELOCITY_SIGMA = 0.05  # m/s: the prior on the first keyframe's velocity (from the motion fit, or carried)
LOWPASS_TAPS = 101  # a Kaiser-windowed FIR (beta 6): passband to ~6.5 Hz at a 10 Hz cut-off, stopband from ~14 Hz


@dataclass
class SmootherResult:
    scale: float
    sigma: float
    keyframes: int
    iterations: int
    error_initial: float
    error_final: float
    initial_scale: float
    keyframe_t_ns: np.ndarray | None = None  # the keyframes' times
    accel_bias: np.ndarray | None = None  # (K, 3) m/s^2, body frame, at each keyframe
    gyro_bias: np.ndarray | None = None  # (K, 3) rad/s, body frame


@dataclass(frozen=True)
class SmootherSettings:
    """The noise model of both smoothers (the IMU's densities of :class:`scale.config.ImuDensities`,
    ADIS16448 by default, each white noise raised to what the IMU's data shows)."""

    keyframe_every: int = 10  # poses between keyframes (2 Hz at EuRoC's 20 Hz)
    sigma_position_m: float = 0.02  # the poses' position sigma at the first guess of the scale
    sigma_rotation: float = 0.01  # rad
    imu: ImuDensities = field(default_factory=ImuDensities)
    imu_lowpass_hz: float | None = 10.0


def lowpass_imu(imu: ImuData, cutoff_hz: float, taps: int = LOWPASS_TAPS) -> ImuData:
    """The IMU through a zero-phase (linear-phase, delay-compensated) FIR low-pass; the ends
    are extended by odd reflection, as ``scipy.signal.filtfilt`` does."""
    from scipy.signal import firwin

    n = imu.timestamps_ns.size
    rate = 1e9 / float(np.median(np.diff(imu.timestamps_ns))) if n > 1 else 0.0
    if cutoff_hz >= rate / 2 or n <= taps:
        return imu  # nothing to remove, or too short to filter
    h = firwin(taps, cutoff_hz, fs=rate, window=("kaiser", 6.0))
    half = taps // 2

    def run(x: np.ndarray) -> np.ndarray:
        ext = np.concatenate([2 * x[0] - x[half:0:-1], x, 2 * x[-1] - x[-2 : -half - 2 : -1]])
        return np.stack([np.convolve(ext[:, k], h, mode="valid") for k in range(x.shape[1])], axis=1)

    return ImuData(imu.timestamps_ns, run(imu.gyro), run(imu.accel))


def lowpass_delay_s(imu: ImuData, taps: int = LOWPASS_TAPS) -> float:
    """How far behind the IMU a causal user of :func:`lowpass_imu` must run."""
    rate = 1e9 / float(np.median(np.diff(imu.timestamps_ns)))
    return (taps // 2) / rate


def pose_error(sRc: gtsam.Rot3, sPc: np.ndarray, bTc: gtsam.Pose3, factor, values, jacobians):  # type: ignore[no-untyped-def]
    """The pose factor: ``sTc = T^-1 X bTc`` against the SLAM pose ``(sRc, s sPc)``;
    residual ``(Log(sRc^-1 R), t / s - sPc)``, the position in SLAM units. Jacobians on
    GTSAM's tangent spaces (a pose's ``[w, v]``: ``R Exp(w)``, ``t + R v``), to first order."""
    kx, kt, ks = factor.keys()
    x, t, s = values.atPose3(kx), values.atPose3(kt), float(values.atVector(ks)[0])
    Hx = np.zeros((6, 6), order="F")
    wTc = x.compose(bTc, Hx, None)
    Ht, Hw = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
    sTc = t.between(wTc, Ht, Hw)
    R, p = sTc.rotation(), sTc.translation()
    Hlog = np.zeros((3, 3), order="F")
    r = gtsam.Rot3.Logmap(sRc.between(R), Hlog)
    if jacobians is not None:
        Je = np.zeros((6, 6))
        Je[:3, :3] = Hlog
        Je[3:, 3:] = R.matrix() / s
        jacobians[0] = Je @ Hw @ Hx
        jacobians[1] = Je @ Ht
        Js = np.zeros((6, 1))
        Js[3:, 0] = -p / (s * s)
        jacobians[2] = Js
    return np.concatenate([r, p / s - sPc])


class ScaleGraph:
    """The factors of the scale smoother over keyframes of ``sTc`` (see the module
    docstring), made one at a time: the offline smoother adds them all, the online one as
    their keyframes arrive. ``imu`` is the low-passed IMU on the poses' clock."""

    def __init__(self, sTc: Trajectory, imu: ImuData, bTc: np.ndarray, alignment: FrameAlignment,
                 settings: SmootherSettings, s0: float, keyframes: np.ndarray,
                 raw_noise: tuple[float, float]) -> None:  # fmt: skip
        self.sTc, self.imu, self.alignment, self.settings, self.s0 = sTc, imu, alignment, settings, s0
        self.keyframes = keyframes
        self.t_kf = sTc.timestamps_ns[keyframes]
        self.bTc = gtsam.Pose3(bTc)
        self.cTb = self.bTc.inverse()
        self.sR = [gtsam.Rot3(m) for m in sTc.rotations.as_matrix()]
        # the IMU's white noise is at least what is measured above ~4 Hz on the IMU before the
        # low-pass (``raw_noise``, :func:`scale.noise.measured_imu_noise` of the caller's IMU).
        # The low-pass removes the vibration from the signal, not the error of its slow part,
        # which the preintegration sums: against the ground truth the MH flights' accelerometer
        # error is 0.012-0.069 m/s^2/sqrt(Hz) at 0.05-1 Hz, as the raw IMU's 0.053-0.058 above
        # 4 Hz, not the low-passed one's 0.009-0.011 (benchmarks/bench_imu_noise.py; docs/scale.md,
        # "What bounds the fixed-lag smoother")
        sa, sg = raw_noise
        rate = 1e9 / float(np.median(np.diff(imu.timestamps_ns)))
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(GRAVITY)
        d = settings.imu
        p.setAccelerometerCovariance(np.eye(3) * max(d.accelerometer_noise_density, sa / np.sqrt(rate)) ** 2)
        p.setGyroscopeCovariance(np.eye(3) * max(d.gyroscope_noise_density, sg / np.sqrt(rate)) ** 2)
        p.setIntegrationCovariance(np.eye(3) * 1e-8)
        p.setBiasAccCovariance(np.eye(3) * d.accelerometer_random_walk**2)
        p.setBiasOmegaCovariance(np.eye(3) * d.gyroscope_random_walk**2)
        self.params = p
        # the poses' noise lives in SLAM units: sigma_position_m at the first guess of the scale;
        # Huber beyond 3 sigma, so that a front end's glitch (a jump of its pose) is not a fact
        self.slam_noise_gauss = gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[np.full(3, settings.sigma_rotation), np.full(3, settings.sigma_position_m / s0)])  # fmt: skip
        self.slam_noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K),
                                                         self.slam_noise_gauss)  # fmt: skip
        self.bias0 = gtsam.imuBias.ConstantBias(alignment.accel_bias, alignment.gyro_bias)

    def __len__(self) -> int:
        return int(self.keyframes.size)

    def initial_transform(self) -> gtsam.Pose3:
        """``wTs`` from the frame alignment and the first guess of the scale."""
        R_ns, p0 = self.alignment.R_ns, self.alignment.slam_origin
        return gtsam.Pose3(gtsam.Rot3(R_ns), -self.s0 * R_ns @ p0)

    def body_pose(self, k: int, T: gtsam.Pose3, s: float) -> gtsam.Pose3:
        """The metric body pose keyframe ``k`` implies through ``T`` and ``s``."""
        i = int(self.keyframes[k])
        return T.compose(gtsam.Pose3(self.sR[i], s * self.sTc.positions[i])).compose(self.cTb)

    def pose_factor(self, k: int, x_key: int, t_key: int = T_KEY, s_key: int = S_KEY, robust: bool = True
                    ) -> gtsam.CustomFactor:  # fmt: skip
        """Keyframe ``k``'s pose factor (``robust``: with the Huber loss; without, for an NIS)."""
        i = int(self.keyframes[k])
        return gtsam.CustomFactor(self.slam_noise if robust else self.slam_noise_gauss, [x_key, t_key, s_key],
                                  partial(pose_error, self.sR[i], self.sTc.positions[i].copy(), self.bTc))  # fmt: skip

    def preintegrate(self, k: int, bias: gtsam.imuBias.ConstantBias | None = None
                     ) -> gtsam.PreintegratedCombinedMeasurements:  # fmt: skip
        """The IMU between keyframes ``k`` and ``k + 1``."""
        return self.preintegrate_between(int(self.t_kf[k]), int(self.t_kf[k + 1]), bias)

    def preintegrate_between(self, a: int, b: int, bias: gtsam.imuBias.ConstantBias | None = None
                             ) -> gtsam.PreintegratedCombinedMeasurements:  # fmt: skip
        """The IMU from time ``a`` to ``b`` (ns)."""
        pim = gtsam.PreintegratedCombinedMeasurements(self.params, bias or self.bias0)
        ti = self.imu.timestamps_ns
        lo_i, hi_i = (int(i) for i in np.searchsorted(ti, [a, b]))
        for m in range(max(lo_i - 1, 0), min(hi_i, ti.size - 1)):
            lo, hi = max(ti[m], a), min(ti[m + 1], b)
            if hi > lo:
                pim.integrateMeasurement(self.imu.accel[m], self.imu.gyro[m], (hi - lo) * 1e-9)
        return pim

    def imu_factor(self, k: int, pim: gtsam.PreintegratedCombinedMeasurements) -> gtsam.CombinedImuFactor:
        return gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim)

    def priors(self, x0: gtsam.Pose3, v0: np.ndarray, v_sigma: float = VELOCITY_SIGMA
               ) -> list[gtsam.NonlinearFactor]:  # fmt: skip
        """The gauge (yaw and position of the first pose) and the first velocity (``v_sigma``
        m/s) and bias.

        The yaw is the rotation about the navigation frame's vertical, which the IMU cannot
        see: held at 1e-3 rad, the two tilts (which gravity shows) left at 0.05. GTSAM's
        pose prior measures the rotation error in the body's own axes, so the covariance is
        turned into them (``Sigma_b = wRb^T Sigma_w wRb``): a diagonal in body axes held the
        body's z axis instead, which is horizontal on EuRoC (its IMU's x axis points up), so it
        pinned a tilt and left the yaw at 0.05 rad; a new map's smoother then placed its
        trajectory 24 deg off the map before it about the vertical (a render of V1_01 at 4x
        that re-initialised three times, 2026-12-24)."""
        wRb = x0.rotation().matrix()
        cov = np.zeros((6, 6))
        cov[:3, :3] = wRb.T @ np.diag([0.05**2, 0.05**2, 1e-3**2]) @ wRb
        cov[3:, 3:] = np.eye(3) * 1e-3**2
        return [
            gtsam.PriorFactorPose3(X(0), x0, gtsam.noiseModel.Gaussian.Covariance(cov)),
            gtsam.PriorFactorVector(V(0), v0, gtsam.noiseModel.Isotropic.Sigma(3, v_sigma)),
            gtsam.PriorFactorConstantBias(B(0), self.bias0, gtsam.noiseModel.Diagonal.Sigmas(
                np.r_[np.full(3, 0.1), np.full(3, 0.01)])),
        ]  # fmt: skip


def first_guess(sTc: Trajectory, imu: ImuData, bTc: np.ndarray, alignment: FrameAlignment, window_s: float = 6.0,
                ) -> tuple[float, np.ndarray] | None:  # fmt: skip
    """The scale and the first body velocity (navigation frame) from the motion fit of the
    first ``window_s`` seconds of ``sTc`` (:func:`scale.initial.fit_motion`), or of 2, 4, 8
    times that while the motion does not show the scale to 20 %; None if none does."""
    t0 = int(sTc.timestamps_ns[0])
    for w in window_s * 2.0 ** np.arange(4):  # longer windows until the motion shows the scale
        sub = sTc.subset(sTc.timestamps_ns <= t0 + int(w * 1e9))
        fit = fit_motion(sub, imu, bTc) if len(sub) >= 10 else None
        if fit is not None and fit.scale > 0 and fit.relative_sigma < 0.2:
            return fit.scale, alignment.R_ns @ fit.velocity_s
        if sub.timestamps_ns[-1] >= sTc.timestamps_ns[-1]:
            break
    return None


def smooth_scale(
    sTc: Trajectory, imu: ImuData, bTc: np.ndarray, keyframe_every: int = 10, sigma_position_m: float = 0.02,
    sigma_rotation: float = 0.01, initial_scale: float | None = None, imu_lowpass_hz: float | None = 10.0,
    alignment: FrameAlignment | None = None, imu_noise: ImuDensities | None = None,
) -> SmootherResult:  # fmt: skip
    """The offline smoother over the whole of ``sTc``; ``imu_noise``: the IMU's densities
    (default: ADIS16448's); ``alignment`` (default: :func:`scale.frames.align_frames`)
    gives the navigation frame, the gyro bias and the first velocity's frame."""
    settings = SmootherSettings(keyframe_every, sigma_position_m, sigma_rotation, imu_noise or ImuDensities(),
                                imu_lowpass_hz)  # fmt: skip
    raw_noise = measured_imu_noise(imu)
    imu = lowpass_imu(imu, imu_lowpass_hz) if imu_lowpass_hz else imu
    alignment = alignment or align_frames(sTc, imu.timestamps_ns, imu.gyro, imu.accel, bTc)
    s0, v0 = first_guess(sTc, imu, bTc, alignment) or (1.0, np.zeros(3))
    s0 = initial_scale or s0
    g = ScaleGraph(sTc, imu, bTc, alignment, settings, s0, np.arange(0, len(sTc), keyframe_every), raw_noise)

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    T0 = g.initial_transform()
    values.insert(S_KEY, np.array([s0]))
    values.insert(T_KEY, T0)
    poses = []
    for k in range(len(g)):
        x0 = g.body_pose(k, T0, s0)
        poses.append(x0)
        values.insert(X(k), x0)
        values.insert(B(k), g.bias0)
        graph.add(g.pose_factor(k, X(k)))
    t_s = (g.t_kf - g.t_kf[0]) * 1e-9
    pos = np.array([p.translation() for p in poses])
    vel = np.gradient(pos, t_s, axis=0)
    for k in range(len(g)):
        values.insert(V(k), vel[k])
    for f in g.priors(poses[0], v0):
        graph.add(f)
    for k in range(len(g) - 1):
        graph.add(g.imu_factor(k, g.preintegrate(k)))

    lm_params = gtsam.LevenbergMarquardtParams()
    lm_params.setMaxIterations(100)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params)
    e0 = graph.error(values)
    result = optimizer.optimize()
    marginals = gtsam.Marginals(graph, result)
    sigma = float(np.sqrt(marginals.marginalCovariance(S_KEY)[0, 0]))
    biases = [result.atConstantBias(B(k)) for k in range(len(g))]
    return SmootherResult(float(result.atVector(S_KEY)[0]), sigma, len(g), optimizer.iterations(), e0,
                          graph.error(result), s0, g.t_kf, np.array([b.accelerometer() for b in biases]),
                          np.array([b.gyroscope() for b in biases]))  # fmt: skip
