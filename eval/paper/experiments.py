"""The paper's experiments (Sect. 4 and 5), as functions that return numbers (no I/O).

- :func:`scenarios`: Figs. 2-5, the scale over time for the four filters;
- :func:`robustness`: Fig. 6 / eq. 44, max bias vs contamination and break points;
- :func:`accuracy`: Fig. 7 / Table 1, mean RMSE of lambda vs the fraction of outliers;
- :func:`real_sequences`: Table 2's layout on the real EuRoC IMU + simulated SLAM box.

Definitions where the paper is silent (docs/scale.md says why):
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

import copy
import dataclasses
import math
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mono_slam.datasets.errors import DatasetError, InputError
from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.eval.scale_metrics import scale_rmse, tracking_lag
from mono_slam.eval.scale_results import EvaluationConfig, ScaleReference, estimator_rows
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.estimate import ScaleRun, estimate_scale
from mono_slam.scale.filters import make_filter, paper_filters

FILTER_NAMES = tuple(paper_filters())  # the paper's four (the online smoother is ours: docs/scale.md)


@dataclass(frozen=True)
class Reading:
    """A second reading of one filter, run beside the four (docs/scale.md 6 and 15):
    ``svsf`` overrides fields of :class:`scale.filters.SVSFParams`."""

    key: str  # the column of the tables and the results
    filter: str
    label: str
    svsf: dict[str, Any]


READINGS = (
    Reading("svsf-ekf:pi-weighted", "svsf-ekf", "Combined, Pi-weighted inside", {"combined": "pi-weighted"}),
    Reading("svsf:literal", "svsf", "SVSF, literal H = I16", {"pseudo_inverse": "moore-penrose"}),
    Reading("svsf-ekf:literal", "svsf-ekf", "Combined, literal H = I16", {"pseudo_inverse": "moore-penrose"}),
    Reading("asvsf:literal", "asvsf", "ASVSF, literal H = I16", {"pseudo_inverse": "moore-penrose"}),
)
ESTIMATORS = FILTER_NAMES + tuple(r.key for r in READINGS)  # every column of the studies


def estimate_all(
    sTc: Any, imu: Any, bTc: np.ndarray, cfg: ScaleConfig, readings: Sequence[Reading] = READINGS,
    filters: Sequence[str] = FILTER_NAMES,
) -> ScaleRun:  # fmt: skip
    """The filters with ``cfg``, and each reading with its own SVSF parameters over the same
    measurements; the readings' histories join the run's under their keys."""
    run = estimate_scale(sTc, imu, bTc, list(filters), cfg)
    for r in readings:
        h = run.run_filter(make_filter(r.filter, dataclasses.replace(run.cfg.svsf, **r.svsf)))
        run.histories[r.key] = dataclasses.replace(h, filter=r.key)
    return run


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
    raise InputError(f"no scenario {k}")


@dataclass
class ScenarioResult:
    scenario: int
    t: np.ndarray  # seconds
    true_t: np.ndarray
    true_scale: np.ndarray
    scale: dict[str, np.ndarray]
    sigma: dict[str, np.ndarray]
    converged_s: dict[str, float | None]
    mean_error: dict[str, float]  # mean |lambda / true - 1| over t >= SCENARIO_FROM_S, every filter alike
    lag_s: dict[str, float | None]  # scenario 4: how late lambda follows the sinusoid (None: constant truth)
    steps_per_second: dict[str, float]
    saturated: dict[str, float]  # fraction of measurement components outside the layer (or bound)


SCENARIO_FROM_S = 10.0  # the fixed window of the scenarios' mean error: t >= 10 s since the first pose


def run_scenario(k: int, duration_s: float = 60.0, seed: int = 0, cfg: ScaleConfig | None = None) -> ScenarioResult:
    """Scenario ``k``; times (and ``converged_s``) in seconds since the first pose."""
    cfg = copy.deepcopy(cfg or ScaleConfig())
    cfg.initial.scale = 0.5  # the paper's bad initialisation lambda0 = 0.5
    sim = simulate_run(duration_s, seed, scenario_profile(k, duration_s, seed))
    res = estimate_scale(sim.poses, sim.imu, sim.bTc, list(FILTER_NAMES), cfg)
    t_true = sim.poses.times_s
    out = ScenarioResult(k, np.zeros(0), t_true, sim.true_scale, {}, {}, {}, {}, {}, {}, {})
    for name, h in res.histories.items():
        t = h.times_s
        truth = np.interp(t, t_true, sim.true_scale) if k != 2 else np.ones_like(t)
        out.t = t
        out.scale[name], out.sigma[name] = h.scale, h.sigma
        conv = h.converged_s(truth, cfg.convergence_tolerance)
        out.converged_s[name] = conv
        late = t >= SCENARIO_FROM_S
        out.mean_error[name] = float(np.mean(np.abs(h.scale[late] / truth[late] - 1.0))) if late.any() else math.nan
        out.lag_s[name] = tracking_lag(t[late], h.scale[late], truth[late]) if k == 4 and late.any() else None
        out.steps_per_second[name] = h.steps_per_second or float("nan")
        out.saturated[name] = h.saturated_fraction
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
    out: dict[str, list[float]] = {n: [] for n in ESTIMATORS}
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
        res = estimate_all(sim.poses, sim.imu, sim.bTc, cfg)
        if ref is None:
            ref = res
            continue
        for name in ESTIMATORS:
            h, h0 = res.histories[name], ref.histories[name]
            after = h.times_s >= ROBUST_T_C - 1e-6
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
    max_bias = {n: np.r_[0.0, np.max([tr[n] for tr in per_trial], axis=0)] for n in ESTIMATORS}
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
    out: dict[str, list[float]] = {n: [] for n in ESTIMATORS}
    out.update({f"{n}/saturated": [] for n in ESTIMATORS})
    n_poses = int(ACCURACY_DURATION_S * 20) + 1
    rng = np.random.default_rng([seed, 99])
    order = 1 + rng.permutation(n_poses - 1)  # which poses turn outlier first (never the first)
    noise = scenario_profile(3, ACCURACY_DURATION_S, seed)(np.zeros(n_poses))
    for f in fractions:
        lam = noise.copy()
        lam[order[: round(f * (n_poses - 1))]] = OUTLIER_SCALE
        sim = simulate_run(ACCURACY_DURATION_S, seed, _fixed_profile(lam))
        res = estimate_all(sim.poses, sim.imu, sim.bTc, cfg)
        for name in ESTIMATORS:
            h = res.histories[name]
            out[name].append(scale_rmse(h.times_s, h.scale, 1.0, ACCURACY_FROM_S) or float("nan"))
            out[f"{name}/saturated"].append(h.saturated_fraction)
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
    saturated: dict[str, float]  # mean saturated fraction over trials and fractions


def accuracy(trials: int = 5, seed: int = 0, step: float = 0.1, workers: int | None = None) -> AccuracyResult:
    fs = tuple(float(f) for f in np.round(np.arange(0.0, 1.0 + 1e-9, step), 6))
    workers = workers or min(2, os.cpu_count() or 1)
    per_trial = _pool_map(_accuracy_trial, [(seed + 1000 + i, fs) for i in range(trials)], workers)
    rmse = {n: np.mean([tr[n] for tr in per_trial], axis=0) for n in ESTIMATORS}
    saturated = {n: float(np.mean([tr[f"{n}/saturated"] for tr in per_trial])) for n in ESTIMATORS}
    return AccuracyResult(np.array(fs), rmse, {n: float(np.mean(v)) for n, v in rmse.items()}, trials, saturated)


# ------------------------------------------------------------------------------ real IMU
@dataclass
class RealResult:
    sequence: str
    length_m: float
    duration_s: float
    true_scale: float
    rows: list[dict[str, Any]]  # eval.scale_results rows: one per filter, then the smoother's
    curves: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # t since the first pose
    metric_xy: dict[str, np.ndarray] = field(default_factory=dict)  # after SE(3), for the figures
    truth_xy: np.ndarray | None = None

    def row(self, name: str) -> dict[str, Any]:
        return next(r for r in self.rows if r["filter"] == name)


def real_sequence(
    path: str, true_scale: float = 2.0, seed: int = 0, cfg: ScaleConfig | None = None,
    evaluation: EvaluationConfig | None = None, smoother: bool = False, filters: Sequence[str] = FILTER_NAMES,
    readings: Sequence[Reading] = (),
) -> RealResult:  # fmt: skip
    """The real IMU and ground truth of a sequence, with the simulated SLAM box at
    ``true_scale``: the reference scale is exact, the errors are the estimators' alone.
    ``readings`` (the paper's Table 2: :data:`READINGS`) run beside the filters."""
    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.eval.metrics import evaluate
    from mono_slam.eval.paper.slambox import constant_scale, simulate_slam

    seq = open_sequence(path)
    gt = seq.groundtruth_body()
    if gt is None or seq.imu is None or seq.camera is None:
        raise DatasetError(path, "needs camera timestamps, an IMU and a pose ground truth")
    evaluation = evaluation or EvaluationConfig()
    bTc, cam_t = seq.bTc, seq.camera.timestamps
    cam_t = cam_t[(cam_t >= gt.timestamps_ns[0]) & (cam_t <= gt.timestamps_ns[-1])]
    sTc, _ = simulate_slam(gt, bTc, cam_t, constant_scale(true_scale), np.random.default_rng([seed, 5]))
    res = estimate_all(sTc, seq.imu, bTc, cfg or ScaleConfig(), readings, filters)
    sm = None
    if smoother:
        from mono_slam.scale.smoother import smooth_scale

        sm = smooth_scale(sTc, seq.imu, bTc)
    gt_cam0 = seq.groundtruth_cam0()
    reference = ScaleReference(true_scale, gt_cam0, source="the SLAM box's true scale")
    out = RealResult(seq.name, gt.path_length(), gt.duration_s, true_scale,
                     estimator_rows(res, reference, evaluation, sm))  # fmt: skip
    assert gt_cam0 is not None
    for name, h in res.histories.items():
        out.curves[name] = (h.times_s, h.scale)
        e = evaluate(res.metric(name, live=True), gt_cam0, "se3", max_diff_s=evaluation.max_diff_s)  # the paper's
        out.metric_xy[name] = e.est_aligned[:, :3, 3]
        out.truth_xy = e.ref[:, :3, 3]
    return out
