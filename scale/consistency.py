"""The consistency monitor: does an estimator's own uncertainty explain its innovations?

A filter whose noise model is right sees vision innovations whose NIS ``e^T S^-1 e`` is
chi-square with ``dof`` degrees of freedom (6 for a pose); the mean over a window of ``n``
of them is ``chi2(n dof) / n``. Over a trailing window of ``window_s`` seconds (causal:
the verdict at ``t`` uses the innovations up to ``t``) the monitor compares that mean with
the chi-square bound of probability ``quantile``; above it the estimator is inconsistent:
its innovations are larger than its covariance says, and its sigma is not to be believed.

Then (``action``):

- ``inflate`` (the default): the reported sigma is the estimator's own times
  ``sqrt(mean NIS / dof)`` wherever the window is inconsistent (covariance matching: the
  factor that would make the window's NIS consistent); the estimator's own sigma is kept
  beside it (``ScaleHistory.sigma_filter``);
- ``none``: the verdict only.

The NIS sees only what an estimator's own model can explain. The paper's 16 states have no
accelerometer bias: on a slow flight a bias of 0.1 m/s^2 moves the positions as much as the
manoeuvres do, the filters take it for scale, and their innovations stay small while their
scale is 3 times the truth (a render of V1_01 at half speed, docs/scale.md). So each estimator
is also **cross-checked** against a reference estimator whose model holds the biases (the
fixed-lag smoother, ``reference``), on its reported sigma (inflated where its own NIS found
it inconsistent: an accelerometer bias step flags the smoother and leaves the SVSF's
innovations small, and the SVSF was then handed out, trusted): at each of the reference's
estimates, ``z = (lambda - lambda_ref) / sqrt(sigma^2 + sigma_ref^2)`` (the
estimator's newest value at that time: causal); beyond the two-sided normal bound of the same
``quantile`` (3.29 at 0.999) the estimator disagrees. The two share their data, so the
difference's true variance is smaller than the sum used: the test errs toward quiet. The
verdict (flagged at the end, or over more than ``warn_fraction`` of the comparisons) and, with
``inflate``, the sigma: wherever it disagrees, at least ``sqrt(d^2 - sigma_ref^2)`` for the
difference ``d``, the sigma that puts the disagreement at one sigma.

The chi-square quantile is the Wilson-Hilferty approximation (relative error below 0.6 %
from 12 degrees of freedom on, 0.1 % from 60), with the normal quantile from the standard library: no
scipy.stats on this path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from mono_slam.scale.config import ConsistencyConfig
from mono_slam.scale.history import ScaleHistory


def chi2_quantile(q: float, k: float) -> float:
    """The q-quantile of chi-square with k degrees of freedom (Wilson-Hilferty)."""
    z = NormalDist().inv_cdf(q)
    h = 2.0 / (9.0 * k)
    return k * max(1.0 - h + z * math.sqrt(h), 0.0) ** 3


class _Verdict:
    """The rule the NIS monitor and the cross-check share: an estimator is flagged when it
    fails at the end, or over more than ``warn_fraction`` of the time judged."""

    fraction: float
    at_end: bool
    warn_fraction: float

    @property
    def flagged(self) -> bool:
        return bool(self.at_end or self.fraction > self.warn_fraction)

    def where(self) -> str:
        """Where it failed, in words."""
        return "at the end" if self.at_end else f"over {100 * self.fraction:.0f} % of the time"


def _newest_at(t_ns: np.ndarray, at_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per time of ``at_ns``: the index of the newest of ``t_ns`` at or before it (clipped
    into range), and whether there is one."""
    j = np.searchsorted(t_ns, at_ns, side="right") - 1
    return np.clip(j, 0, max(t_ns.size - 1, 0)), j >= 0


def _flag_at(t_ns: np.ndarray, flags: np.ndarray, at_ns: np.ndarray) -> np.ndarray:
    """Whether the newest of ``flags`` (at times ``t_ns``) at or before each of ``at_ns`` is set."""
    if not t_ns.size:
        return np.zeros(np.asarray(at_ns).size, bool)
    k, has = _newest_at(t_ns, np.asarray(at_ns, np.int64))
    return has & flags[k]


@dataclass(frozen=True)
class Consistency(_Verdict):
    """The monitor's verdict on one history."""

    t_ns: np.ndarray  # the vision innovations' times
    mean_nis: np.ndarray  # the trailing window's mean NIS at each (NaN before a full window)
    bound: np.ndarray  # its chi-square bound
    inconsistent: np.ndarray  # bool per innovation
    fraction: float  # of the innovations after the first window
    at_end: bool
    dof: int
    action: str
    warn_fraction: float

    def worst(self) -> float:
        """The largest windowed mean NIS over its dof (1: consistent on average)."""
        m = self.mean_nis[np.isfinite(self.mean_nis)]
        return float(m.max() / self.dof) if m.size else float("nan")


def monitor(h: ScaleHistory, cfg: ConsistencyConfig, dof: int = 6) -> Consistency:
    """The windowed NIS verdict of ``h`` (see the module docstring)."""
    t = np.asarray(h.nis_times_ns, np.int64)
    nis = np.asarray(h.nis_vision, np.float64)
    ok = np.isfinite(nis)
    t, nis = t[ok], nis[ok]
    n = t.size
    mean = np.full(n, np.nan)
    bound = np.full(n, np.nan)
    if n:
        csum = np.concatenate([[0.0], np.cumsum(nis)])
        lo = np.searchsorted(t, t - int(cfg.window_s * 1e9), side="right")
        count = np.arange(1, n + 1) - lo
        full = t - t[0] >= int(cfg.window_s * 1e9)
        count_safe = np.maximum(count, 1)
        mean = np.where(full, (csum[1:] - csum[lo]) / count_safe, np.nan)
        bound = np.array([chi2_quantile(cfg.quantile, c * dof) / c for c in count_safe])
    bad = np.isfinite(mean) & (mean > bound)
    judged = np.isfinite(mean)
    fraction = float(bad[judged].mean()) if judged.any() else 0.0
    at_end = bool(bad[-1]) if n else False
    return Consistency(t, mean, bound, bad, fraction, at_end, dof, cfg.action, cfg.warn_fraction)


def inconsistent_at(c: Consistency, t_ns: np.ndarray) -> np.ndarray:
    """Whether the newest window at or before each of ``t_ns`` is inconsistent."""
    return _flag_at(c.t_ns, c.inconsistent, t_ns)


def inflation(h: ScaleHistory, c: Consistency) -> np.ndarray:
    """Per scale sample, ``sqrt(mean NIS / dof)`` of the newest inconsistent window at or
    before its time (1 where the window is consistent)."""
    f = np.ones(h.t_ns.size)
    if not c.t_ns.size:
        return f
    jj, has = _newest_at(c.t_ns, h.t_ns)
    ratio = np.where(c.inconsistent[jj], c.mean_nis[jj] / c.dof, 1.0)
    f[has] = np.sqrt(np.maximum(ratio[has], 1.0))
    return f


def apply(h: ScaleHistory, cfg: ConsistencyConfig, dof: int = 6) -> Consistency:
    """Monitor ``h`` and, with ``action: inflate``, inflate its reported sigma in place
    (its own stays in ``h.sigma_filter``)."""
    c = monitor(h, cfg, dof)
    h.sigma_filter = h.sigma.copy()
    if cfg.action == "inflate":
        h.sigma = h.sigma * inflation(h, c)
    h.consistency = c
    return c


@dataclass(frozen=True)
class Agreement(_Verdict):
    """The cross-check's verdict on one history against the reference estimator's."""

    reference: str  # the estimator compared with
    t_ns: np.ndarray  # the reference's estimate times
    z: np.ndarray  # (lambda - lambda_ref) / sqrt(sigma^2 + sigma_ref^2) at each
    needed_sigma: np.ndarray  # the sigma that puts the difference at one sigma (0: it is within)
    bound: float  # |z| beyond this disagrees
    disagrees: np.ndarray  # bool per comparison
    fraction: float
    at_end: bool
    warn_fraction: float

    def worst(self) -> float:
        """The largest |z|."""
        return float(np.max(np.abs(self.z))) if self.z.size else float("nan")


def normal_bound(quantile: float) -> float:
    """The two-sided bound of a standard normal with probability ``quantile`` inside."""
    return NormalDist().inv_cdf(0.5 + 0.5 * quantile)


def agreement(h: ScaleHistory, reference: ScaleHistory, cfg: ConsistencyConfig) -> Agreement:
    """The cross-check of ``h`` against ``reference`` (see the module docstring), on the
    sigmas as reported (the NIS monitor's inflation included)."""
    t = np.asarray(reference.t_ns, np.int64)
    j, has = _newest_at(np.asarray(h.t_ns, np.int64), t)
    keep = has & (t <= h.t_ns[-1]) if h.t_ns.size else np.zeros(t.size, bool)
    t, j = t[keep], j[keep]
    d = h.scale[j] - reference.scale[keep]
    s_ref = reference.sigma[keep]
    z = d / np.maximum(np.hypot(h.sigma[j], s_ref), 1e-300)
    bound = normal_bound(cfg.quantile)
    bad = np.abs(z) > bound
    needed = np.where(bad, np.sqrt(np.maximum(d**2 - s_ref**2, 0.0)), 0.0)
    fraction = float(bad.mean()) if bad.size else 0.0
    return Agreement(reference.filter, t, z, needed, bound, bad, fraction, bool(bad[-1]) if bad.size else False,
                     cfg.warn_fraction)  # fmt: skip


def cross_check(h: ScaleHistory, reference: ScaleHistory, cfg: ConsistencyConfig) -> Agreement:
    """Cross-check ``h`` against ``reference`` and, with ``action: inflate``, raise its reported
    sigma in place wherever it disagrees (to the newest comparison's ``needed_sigma``)."""
    a = agreement(h, reference, cfg)
    if cfg.action == "inflate" and a.t_ns.size:
        k, has = _newest_at(a.t_ns, np.asarray(h.t_ns, np.int64))
        need = np.where(has & a.disagrees[k], a.needed_sigma[k], 0.0)
        h.sigma = np.maximum(h.sigma, need)
    h.agreement = a
    return a


def flagged_at(h: ScaleHistory, t_ns: np.ndarray) -> np.ndarray:
    """Whether, at each of ``t_ns``, the newest NIS window was inconsistent or the newest
    cross-check disagreed."""
    bad = np.zeros(np.asarray(t_ns).size, bool)
    if h.consistency is not None:
        bad |= inconsistent_at(h.consistency, t_ns)
    if h.agreement is not None:
        bad |= _flag_at(h.agreement.t_ns, h.agreement.disagrees, t_ns)
    return bad
