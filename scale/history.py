"""The output of one scale estimator: lambda and sigma over time, the poses it saw, its
innovations, resets, and (set by the consistency monitor) its verdict."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mono_slam.datasets.trajectory import Trajectory
from mono_slam.scale.resets import FilterReset


@dataclass
class ScaleHistory:
    """The output of one filter run."""

    filter: str
    t_ns: np.ndarray  # IMU step times
    scale: np.ndarray
    sigma: np.ndarray
    vision_t_ns: np.ndarray
    vision_states: np.ndarray  # (N, 16) posterior after each vision update
    nis_vision: np.ndarray
    nis_imu: np.ndarray
    saturated_fraction: float
    steps: int
    runtime_s: float
    resets: list[FilterReset] = field(default_factory=list)
    skipped_imu: int = 0  # IMU samples before the first pose (no state yet)
    gated_vision: int = 0  # vision poses left out by the gate (Safeguards.vision_gate_nis)
    # t = 0 of every time this history reports (times_s, converged_s, figures): the first
    # pose of the up-to-scale trajectory, whenever the filter itself started
    origin_ns: int = 0
    # the estimator's own metric camera trajectories, when they are not lambda x(t) in the
    # navigation frame of the filters' state (the fixed-lag smoother's, which has a frame of its
    # own): each pose as placed while running, and each with the last estimate of its map
    # (scale.estimate.metric_trajectory says which is which)
    metric_live: Trajectory | None = None
    metric_final: Trajectory | None = None
    nis_t_ns: np.ndarray | None = None  # the time of each nis_vision entry (None: vision_t_ns)
    # set by the consistency monitor (scale.consistency.apply): the estimator's own sigma
    # (``sigma`` is then the reported one, inflated where the innovations say so) and the verdict
    sigma_filter: np.ndarray | None = None
    consistency: Any = None
    # set by the cross-check (scale.consistency.cross_check) against the reference estimator
    agreement: Any = None

    @property
    def nis_times_ns(self) -> np.ndarray:
        return self.vision_t_ns if self.nis_t_ns is None else self.nis_t_ns

    @property
    def times_s(self) -> np.ndarray:
        """Seconds since ``origin_ns`` of each IMU step (each entry of ``scale``)."""
        return (self.t_ns - self.origin_ns) * 1e-9

    @property
    def steps_per_second(self) -> float | None:
        """Filter steps (prediction + correction) per second of the loop, compiler excluded."""
        return self.steps / self.runtime_s if self.runtime_s > 0 else None

    def converged_s(self, reference: float | np.ndarray | None = None, tol: float = 0.01) -> float | None:
        """The time (seconds since ``origin_ns``) from which lambda stays within ``tol``
        (relative) of ``reference`` (default: its own final value) to the end; None if it
        never does."""
        return within_from(self.times_s, self.scale, self.scale[-1] if reference is None else reference, tol)


def within_from(t_s: np.ndarray, scale: np.ndarray, reference: float | np.ndarray, tol: float) -> float | None:
    """The first of ``t_s`` from which ``scale`` stays within ``tol`` (relative) of
    ``reference`` to the end; None if its last value is outside."""
    bad = np.flatnonzero(np.abs(scale / reference - 1.0) > tol)
    if bad.size == 0:
        return float(t_s[0])
    if bad[-1] == scale.size - 1:
        return None
    return float(t_s[bad[-1] + 1])
