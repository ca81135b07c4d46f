"""The front end's own check of the scale it hands on (issue 20): no ground truth needed.

A monocular front end cannot see its scale drift, but it has two estimates of it that fail
in different ways: the EKF's map holds its scale through its features' inverse depths, the
keyframe back end's chain holds it through the oldest keyframes of each window. After each
bundle adjustment the back end records (:class:`Solve`)

- ``ratio``: the chain's path across the window over the EKF's path across the same
  keyframes, i.e. the back end's scale against the EKF's (1 when they agree);
- ``parallax``: the window's baseline (its first to its last keyframe) over the median
  distance of its points from the last keyframe: how well the window itself sees depth.

Two rules use them:

1. a solve whose ``ratio`` differs from the last accepted solve's by more than
   ``max_scale_jump`` (a factor, either way) is rejected: one window cannot legitimately
   re-decide the scale (consecutive windows share all but one keyframe); a chain shrinking
   to a point, or blown up by points at infinity, does exactly that. The window keeps the
   poses it had, the EKF's motion at the last accepted ratio;
2. the scale handed on is *not to be trusted* when a solve was rejected, or when the two
   estimates move apart by more than a factor ``max_disagreement`` within ``window``
   consecutive solves (the largest over the smallest accepted ``ratio`` in any such stretch
   of one map): one of them is losing its scale, and without a ground truth nothing says
   which. A slow drift of the EKF that the back end corrects moves them apart slowly and is
   not a verdict; the whole run's span is reported (``ratio_span``) beside it.

   The stretch is counted in solves, not seconds: a solve follows each new keyframe, and a
   keyframe follows motion (parallax), so a count of solves is a stretch of the flight's
   path whatever its speed. The EKF drifts with the path it covers: a flight at four times
   the speed drifts as much in 2.5 s as at its own speed in 10 (a clock-time window flagged
   such a render, whose back end held its scale to 1 %, and trusted it at half the speed).

3. the scale across a gap of frames (dropped frames: the front end's map goes on by the
   gyroscope's rotation and its constant velocity) is not to be trusted when the map went on
   after it held by few low-innovation inliers (:class:`GapWatch`): on renders of V1_01 at 2x
   and 4x with bursts of dropped frames, the maps that drifted by 16-49 % with the EKF and the
   back end together (which rule 2 cannot see) each had a gap whose next 6 frames kept a
   median of 2-5 such inliers, the flights that held their scale 11 or more after every gap.
   With a back end the frames from such a gap on are a map of their own (the pose source
   starts it); if it joins the map before by its places (:func:`mono_slam.frontend.loop.join_maps`),
   the join measured the scale across the gap and the gap is verified (:meth:`GapWatch.rejoined`),
   provided the join knows that scale to ``loop.join_max_scale_sigma``: a join that does not
   (few keyframes over a short span) verifies nothing, and its map is said wherever it started.

A low parallax alone is not a verdict (a hovering camera has none, and its scale holds):
it is reported, as the fraction of solves below ``low_parallax``, to say why.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Solve:
    """One bundle adjustment of the back end's window."""

    t_ns: int  # the newest keyframe's time
    map_id: int
    ratio: float  # the window's scale against the EKF's (its refined path over the EKF's)
    parallax: float  # the window's baseline over its points' median depth
    accepted: bool


@dataclass(frozen=True)
class FrontendHealth:
    """The verdict on a run's solves (:func:`assess`); ``summary`` is JSON-ready."""

    trusted: bool | None  # None: nothing to judge by (no back end, or no solve)
    why: str
    solves: int
    rejected: int
    ratio_span: float | None  # largest over smallest accepted ratio, within one map
    ratio_change: float | None  # the same within any ``window`` solves of one map: what rule 2 judges
    low_parallax_fraction: float | None
    loops_closed: int = 0  # loop closures the back end accepted (mono_slam.frontend.loop), not a verdict
    loop_candidates_rejected: int = 0  # places recognised that failed verification
    maps_joined: int = 0  # maps started anew that joined the map before them by its places (one scale)
    weak_gaps: int = 0  # gaps of frames after which the map went on held by few inliers (rule 3)
    weak_gaps_verified: int = 0  # of such gaps, those whose map after them joined the one before (rule 3 met)
    unverified_joins: int = 0  # maps joined at a scale the join knew to worse than loop.join_max_scale_sigma

    def summary(self) -> dict[str, Any]:
        return asdict(self)


def jumped(ratio: float, last_ratio: float, max_scale_jump: float) -> bool:
    """Rule 1: ``ratio`` is more than a factor ``max_scale_jump`` from ``last_ratio``."""
    if not (np.isfinite(ratio) and ratio > 0.0):
        return True
    return max(ratio / last_ratio, last_ratio / ratio) > max_scale_jump


def _spans(ratio: np.ndarray, window: int) -> tuple[float, float, tuple[int, int]]:
    """The whole span of ``ratio`` (largest over smallest), the largest span within any
    ``window`` consecutive entries, and that stretch's first and last index."""
    log_r = np.log(ratio)
    worst, at = 1.0, (0, 0)
    for i in range(log_r.size):
        lo = max(i - window + 1, 0)
        stretch = log_r[lo : i + 1]
        change = float(np.exp(stretch.max() - stretch.min()))
        if change > worst:
            worst, at = change, (lo, i)
    return float(np.exp(log_r.max() - log_r.min())), worst, at


def assess(solves: list[Solve], max_disagreement: float, window: int, low_parallax: float,
           origin_ns: int = 0) -> FrontendHealth:  # fmt: skip
    """Rule 2 over a run's solves (times said in seconds after ``origin_ns``)."""
    if not solves:
        return FrontendHealth(None, "no bundle adjustment ran: the EKF's scale is unchecked", 0, 0, None, None, None)
    rejected = [s for s in solves if not s.accepted]
    span = change = None
    stretch = (0, 0)  # the times of the first and the last solve of the stretch that moved most
    for m in sorted({s.map_id for s in solves}):
        kept = [s for s in solves if s.accepted and s.map_id == m]
        if not kept:
            continue
        whole, worst, at = _spans(np.array([s.ratio for s in kept]), window)
        span = whole if span is None else max(span, whole)
        if change is None or worst > change:
            change, stretch = worst, (kept[at[0]].t_ns, kept[at[1]].t_ns)
    low = float(np.mean([s.parallax < low_parallax for s in solves]))
    why = []
    if rejected:
        first = rejected[0]
        why.append(f"{len(rejected)} of {len(solves)} bundle adjustments rejected (their scale jumped against the "
                   f"window before; first at {(first.t_ns - origin_ns) * 1e-9:.2f} s)")  # fmt: skip
    if change is not None and change > max_disagreement:
        t0, t1 = ((t - origin_ns) * 1e-9 for t in stretch)
        why.append(f"the back end's scale and the EKF's moved apart by a factor {change:.2f} within {window} bundle "
                   f"adjustments ({t0:.1f}-{t1:.1f} s; more than {max_disagreement:g})")  # fmt: skip
    if why and low > 0:
        why.append(f"{100 * low:.0f} % of the windows had a parallax below {low_parallax:g}")
    return FrontendHealth(not why, "; ".join(why), len(solves), len(rejected), span, change, low)


@dataclass
class GapWatch:
    """Rule 3 of the module docstring, frame by frame: after each gap of frames, the median of
    the low-innovation inliers of the next ``frames`` frames; below ``min_inliers``, that gap is
    recorded as weak (its time, the median), unless a new map starts within those frames (the
    map did not go on: a re-initialisation or a lost scale, each a new segment or joined)."""

    frames: int
    min_inliers: float
    weak: list[tuple[int, float]] = field(default_factory=list)
    verified: list[tuple[int, float]] = field(default_factory=list)  # weak gaps whose map after joined the one before
    _pending: tuple[int, list[int]] | None = None

    def frame(self, t_ns: int, after_gap: bool, inliers: int) -> int | None:
        """This frame's low-innovation ``inliers``; the time of the gap it shows to be weak, if
        it is the last of the frames after one, else None."""
        if self.frames <= 0:
            return None
        if after_gap:  # a gap within the frames after another one: the later one is judged
            self._pending = (t_ns, [])
        if self._pending is None:
            return None
        t_gap, seen = self._pending
        seen.append(inliers)
        if len(seen) < self.frames:
            return None
        self._pending = None
        median = float(np.median(seen))
        if median >= self.min_inliers:
            return None
        self.weak.append((t_gap, median))
        return t_gap

    def new_map(self) -> None:
        self._pending = None

    def rejoined(self, t_ns: int) -> None:
        """The map started at ``t_ns`` joined the map before it by its places: if it started at
        a weak gap, the scale across that gap is verified (the join measured it)."""
        for w in [w for w in self.weak if w[0] == t_ns]:
            self.weak.remove(w)
            self.verified.append(w)

    def verdict(self, health: dict[str, Any] | None, origin_ns: int = 0) -> dict[str, Any] | None:
        """``health`` (a :class:`FrontendHealth` summary, or None without one) with this rule
        added: not to be trusted when a gap was weak, and why."""
        if not self.weak and not self.verified:
            return health
        out = dict(health) if health is not None else FrontendHealth(None, "", 0, 0, None, None, None).summary()
        out["weak_gaps"], out["weak_gaps_verified"] = len(self.weak), len(self.verified)
        if not self.weak:
            return out
        at = ", ".join(f"{(t - origin_ns) * 1e-9:.1f} s ({m:g})" for t, m in self.weak[:5])
        why = (f"{len(self.weak)} gap(s) of frames after which the map went on held by few inliers (the median of "
               f"the next {self.frames} frames below {self.min_inliers:g}: at {at}): its scale across them is not "
               "verified")  # fmt: skip
        said = health["why"] if health is not None and health["trusted"] is False else ""  # an earlier rule's reason
        out["trusted"], out["why"] = False, f"{said}; {why}" if said else why
        return out
