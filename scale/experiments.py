"""The paper's experiments (Sect. 4 and 5), as functions that return numbers (no I/O).

- :func:`scenarios`: Figs. 2-5, the scale over time for the four filters;
- :func:`robustness`: Fig. 6 / eq. 44, max bias vs contamination and break points;
- :func:`accuracy`: Fig. 7 / Table 1, mean RMSE of lambda vs the fraction of outliers;
- :func:`real_sequences`: Table 2's layout on the real EuRoC IMU + simulated SLAM box.

Definitions where the paper is silent (NOTES.md, and the docs):
- scenario 2's "atypical scale 0.8" is one SLAM pose at mid-run generated with lambda = 0.8;
- robustness: one pose at ``t_c`` carries the scale lambda / (1 + c) (its position is
  scaled by 1 + c); lambda_i is the estimate of trial i from t_c on, lambda_Ref the same
  trial's estimate without contamination; the max bias is max over trials and time of
  |lambda_i - lambda_Ref|; the break point is the smallest c whose max bias exceeds 0.1;
- accuracy: a random fraction f of the poses (not the first, used for alignment)
  carries lambda = 0.88; the RMSE of lambda_hat(t) is against the nominal scale 1, from
  10 s on (the first seconds are the rest, where the scale is not observable, and the
  take-off); Table 1 is its mean over f = 0..100 %.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scale.config import ScaleConfig
from scale.estimate import estimate_scale
from scale.filters import FILTERS
from scale.simulation import simulate_run

FILTER_NAMES = tuple(FILTERS)


def _profile(values: Callable[[np.ndarray], np.ndarray]) -> Callable[[np.ndarray], np.ndarray]:
    return values


def scenario_profile(k: int, duration_s: float, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    """lambda(t) of the paper's scenarios 1-4 (Sect. 4.1)."""
    rng = np.random.default_rng([seed, 77])
    if k == 1:
        return lambda t: np.ones_like(t)
    if k == 2:

        def atypical(t: np.ndarray) -> np.ndarray:
            lam = np.ones_like(t)
            lam[int(np.argmin(np.abs(t - duration_s / 2)))] = 0.8
            return lam

        return atypical
    if k == 3:
        return lambda t: 1.0 + rng.normal(0.0, 1e-4, t.shape)
    if k == 4:
        return lambda t: 1.0 + np.sin(2 * np.pi * t / duration_s) / 40.0
    raise ValueError(f"no scenario {k}")


@dataclass
class ScenarioResult:
    scenario: int
    t: np.ndarray  # seconds
    true_t: np.ndarray
    true_scale: np.ndarray
    scale: dict[str, np.ndarray]
    sigma: dict[str, np.ndarray]
    converged_s: dict[str, float | None]
    error_after: dict[str, float]  # mean |lambda - true| / true after convergence
    steps_per_second: dict[str, float]


def run_scenario(k: int, duration_s: float = 60.0, seed: int = 0, cfg: ScaleConfig | None = None) -> ScenarioResult:
    cfg = cfg or ScaleConfig()
    cfg.initial.scale = 0.5  # the paper's bad initialisation lambda0 = 0.5
    sim = simulate_run(duration_s, seed, scenario_profile(k, duration_s, seed))
    res = estimate_scale(sim.poses, sim.imu, sim.bTc, list(FILTER_NAMES), cfg)
    t_true = sim.poses.times_s
    out = ScenarioResult(k, np.zeros(0), t_true, sim.true_scale, {}, {}, {}, {}, {})
    for name, h in res.histories.items():
        t = (h.t_ns - sim.poses.timestamps_ns[0]) * 1e-9
        truth = np.interp(t, t_true, sim.true_scale) if k != 2 else np.ones_like(t)
        out.t = t
        out.scale[name], out.sigma[name] = h.scale, h.sigma
        conv = h.converged_s(truth, cfg.convergence_tolerance)
        out.converged_s[name] = conv
        t_filter = (h.t_ns - h.t_ns[0]) * 1e-9  # converged_s counts from the filter's start
        after = t_filter >= (conv if conv is not None else t_filter[-1])
        out.error_after[name] = (
            float(np.mean(np.abs(h.scale[after] / truth[after] - 1.0))) if after.any() else float("nan")
        )
        out.steps_per_second[name] = h.steps_per_second
    return out


# ------------------------------------------------------------------------------ Monte Carlo
def _pool_map(fn: Callable[[Any], Any], jobs: Sequence[Any], workers: int) -> list[Any]:
    if workers <= 1:
        return [fn(j) for j in jobs]
    import multiprocessing as mp

    # spawn: a forked child of a process that has used OpenCV's or numba's threads can deadlock
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        return list(pool.map(fn, jobs, chunksize=1))


ROBUST_DURATION_S = 20.0
ROBUST_T_C = 12.0  # contamination time: the filters have converged (they start at the truth)


def _robust_trial(job: tuple[int, tuple[float, ...]]) -> dict[str, list[float]]:
    seed, contaminations = job
    cfg = ScaleConfig()  # lambda0 = 1: start converged, as the paper's "typical scale" point
    base = scenario_profile(3, ROBUST_DURATION_S, seed)
    out: dict[str, list[float]] = {n: [] for n in FILTER_NAMES}
    noise = base(np.zeros(int(ROBUST_DURATION_S * 20) + 1))

    def profile_for(c: float) -> Callable[[np.ndarray], np.ndarray]:
        def lam(t: np.ndarray) -> np.ndarray:
            v = noise[: t.size].copy()
            v[int(np.argmin(np.abs(t - ROBUST_T_C)))] /= 1.0 + c
            return v

        return lam

    ref = None
    for c in (0.0, *contaminations):
        sim = simulate_run(ROBUST_DURATION_S, seed, profile_for(c))
        res = estimate_scale(sim.poses, sim.imu, sim.bTc, list(FILTER_NAMES), cfg)
        if ref is None:
            ref = res
            continue
        for name in FILTER_NAMES:
            h, h0 = res.histories[name], ref.histories[name]
            after = (h.t_ns - sim.poses.timestamps_ns[0]) * 1e-9 >= ROBUST_T_C - 1e-6
            out[name].append(float(np.max(np.abs(h.scale[after] - h0.scale[after]))))
    return out


@dataclass
class RobustnessResult:
    contaminations: np.ndarray  # fractions, 0..1
    max_bias: dict[str, np.ndarray]
    break_point: dict[str, float | None]  # smallest contamination with max bias > tolerance
    tolerance: float
    trials: int


def robustness(
    trials: int = 10, seed: int = 0, step: float = 0.05, tolerance: float = 0.1, workers: int | None = None
) -> RobustnessResult:
    cs = tuple(float(c) for c in np.round(np.arange(step, 1.0 + 1e-9, step), 6))
    workers = workers or min(2, os.cpu_count() or 1)
    per_trial = _pool_map(_robust_trial, [(seed + i, cs) for i in range(trials)], workers)
    grid = np.array([0.0, *cs])
    max_bias = {n: np.r_[0.0, np.max([tr[n] for tr in per_trial], axis=0)] for n in FILTER_NAMES}
    breaks: dict[str, float | None] = {}
    for n, mb in max_bias.items():
        over = np.flatnonzero(mb > tolerance)
        breaks[n] = float(grid[over[0]]) if over.size else None
    return RobustnessResult(grid, max_bias, breaks, tolerance, trials)


ACCURACY_DURATION_S = 30.0
ACCURACY_FROM_S = 10.0
OUTLIER_SCALE = 0.88


def _accuracy_trial(job: tuple[int, tuple[float, ...]]) -> dict[str, list[float]]:
    seed, fractions = job
    cfg = ScaleConfig()
    out: dict[str, list[float]] = {n: [] for n in FILTER_NAMES}
    n_poses = int(ACCURACY_DURATION_S * 20) + 1
    rng = np.random.default_rng([seed, 99])
    order = 1 + rng.permutation(n_poses - 1)  # which poses turn outlier first (never the first)
    noise = scenario_profile(3, ACCURACY_DURATION_S, seed)(np.zeros(n_poses))
    for f in fractions:
        lam = noise.copy()
        lam[order[: round(f * (n_poses - 1))]] = OUTLIER_SCALE
        sim = simulate_run(ACCURACY_DURATION_S, seed, _fixed_profile(lam))
        res = estimate_scale(sim.poses, sim.imu, sim.bTc, list(FILTER_NAMES), cfg)
        for name in FILTER_NAMES:
            h = res.histories[name]
            late = (h.t_ns - sim.poses.timestamps_ns[0]) * 1e-9 >= ACCURACY_FROM_S
            out[name].append(float(np.sqrt(np.mean((h.scale[late] - 1.0) ** 2))))
    return out


def _fixed_profile(lam: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """lambda at the first ``t.size`` pose times, from a precomputed array."""
    return lambda t: lam[: t.size]


@dataclass
class AccuracyResult:
    fractions: np.ndarray
    rmse: dict[str, np.ndarray]  # mean over trials, per fraction
    mean_rmse: dict[str, float]  # Table 1
    trials: int


def accuracy(trials: int = 5, seed: int = 0, step: float = 0.1, workers: int | None = None) -> AccuracyResult:
    fs = tuple(float(f) for f in np.round(np.arange(0.0, 1.0 + 1e-9, step), 6))
    workers = workers or min(2, os.cpu_count() or 1)
    per_trial = _pool_map(_accuracy_trial, [(seed + 1000 + i, fs) for i in range(trials)], workers)
    rmse = {n: np.mean([tr[n] for tr in per_trial], axis=0) for n in FILTER_NAMES}
    return AccuracyResult(np.array(fs), rmse, {n: float(np.mean(v)) for n, v in rmse.items()}, trials)


# ------------------------------------------------------------------------------ real IMU
@dataclass
class RealResult:
    sequence: str
    length_m: float
    duration_s: float
    true_scale: float
    scale_rmse: dict[str, float]  # relative: lambda_hat / lambda_ref - 1, after the first 10 s
    ate_se3: dict[str, float]  # metres, metric trajectory vs ground truth camera positions
    final_scale: dict[str, float]
    converged_s: dict[str, float | None]
    smoother_error: float | None = None  # relative error of the GTSAM smoother's scale
    smoother_sigma: float | None = None  # its marginal sigma, relative
    curves: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    metric_xy: dict[str, np.ndarray] = field(default_factory=dict)
    truth_xy: np.ndarray | None = None


def real_sequence(
    path: str, true_scale: float = 2.0, seed: int = 0, skip_s: float = 10.0, cfg: ScaleConfig | None = None,
    smoother: bool = False,
) -> RealResult:  # fmt: skip
    """The real imu0 + ground truth of a EuRoC folder, with the simulated SLAM box."""
    from datasets.euroc import open_sequence
    from eval.align import apply, umeyama
    from scale.estimate import ImuData
    from scale.slambox import constant_scale, simulate_slam

    seq = open_sequence(path)
    if seq.groundtruth is None or seq.imu0 is None or seq.cam0 is None:
        raise ValueError(f"{path}: needs cam0 timestamps, imu0 and a pose ground truth")
    gt = seq.groundtruth.trajectory
    bTc = seq.cam0.sensor.bTc
    cam_t = seq.cam0.timestamps[
        (seq.cam0.timestamps >= gt.timestamps_ns[0]) & (seq.cam0.timestamps <= gt.timestamps_ns[-1])
    ]
    sTc, _ = simulate_slam(gt, bTc, cam_t, constant_scale(true_scale), np.random.default_rng([seed, 5]))
    imu = ImuData(seq.imu0.timestamps, seq.imu0.gyro, seq.imu0.accel)
    res = estimate_scale(sTc, imu, bTc, list(FILTER_NAMES), cfg)
    out = RealResult(seq.name, gt.path_length(), gt.duration_s, true_scale, {}, {}, {}, {})
    for name, h in res.histories.items():
        t = (h.t_ns - cam_t[0]) * 1e-9
        keep = t >= skip_s
        out.scale_rmse[name] = float(np.sqrt(np.mean((h.scale[keep] / true_scale - 1.0) ** 2)))
        metric = res.metric(name)
        if out.truth_xy is None or len(out.truth_xy) != len(metric):  # the poses the filters ran over
            out.truth_xy = (gt.interpolate(metric.timestamps_ns).matrices() @ bTc)[:, :3, 3]
        R, tt, s = umeyama(metric.positions, out.truth_xy, with_scale=False)
        out.metric_xy[name] = apply(R, tt, s, metric.positions)
        out.ate_se3[name] = float(np.sqrt(np.mean(np.sum((out.metric_xy[name] - out.truth_xy) ** 2, axis=1))))
        out.final_scale[name] = float(h.scale[-1])
        out.converged_s[name] = h.converged_s(true_scale)
        out.curves[name] = (t, h.scale)
    if smoother:
        from eval.smoother import smooth_scale

        sm = smooth_scale(sTc, imu, bTc)
        out.smoother_error = sm.scale / true_scale - 1.0
        out.smoother_sigma = sm.sigma / true_scale
    return out
