"""A small typed trajectory: timestamps, positions and orientations.

Frame convention: a trajectory of poses ``wTx`` holds, for each time, the position of
frame ``x`` (e.g. ``body`` or ``cam0``) in the parent frame ``w`` (e.g. EuRoC's world
``R``, or a SLAM frame) and the rotation ``wRx`` that maps ``x`` coordinates into
``w``: ``p_w = wRx p_x + wPx``. Quaternions are stored in scipy's order
``(qx, qy, qz, qw)``; the file readers convert from EuRoC's ``w x y z``.

Rotations are handled by :class:`scipy.spatial.transform.Rotation` (and ``Slerp``),
not by hand-written quaternion algebra.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from mono_slam.datasets.errors import MonoSlamError


class TrajectoryError(MonoSlamError):
    """An ill-formed trajectory or a request it cannot answer (no overlap, out of range)."""


def path_length(positions: np.ndarray) -> float:
    """Length of the polyline through ``positions`` (N, 3); 0 for fewer than two."""
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum()) if len(positions) > 1 else 0.0


@dataclass(frozen=True)
class Trajectory:
    timestamps_ns: np.ndarray  # (N,) int64, strictly increasing
    positions: np.ndarray  # (N, 3) float64, wPx
    quaternions: np.ndarray  # (N, 4) float64, wRx as (x, y, z, w), unit norm
    frame: str = "world"
    child: str = "body"

    def __post_init__(self) -> None:
        t = np.asarray(self.timestamps_ns)
        p = np.asarray(self.positions, dtype=np.float64)
        q = np.asarray(self.quaternions, dtype=np.float64)
        if t.ndim != 1 or not np.issubdtype(t.dtype, np.integer):
            raise TrajectoryError("timestamps_ns must be a 1-D integer array of nanoseconds")
        n = t.shape[0]
        if p.shape != (n, 3) or q.shape != (n, 4):
            raise TrajectoryError(f"shapes disagree: {n} times, positions {p.shape}, quaternions {q.shape}")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise TrajectoryError("positions and quaternions must be finite")
        if n > 1 and np.any(np.diff(t) <= 0):
            i = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
            raise TrajectoryError(f"timestamps must increase strictly (pose {i})")
        norms = np.linalg.norm(q, axis=1)
        if n and np.any(norms < 1e-9):
            raise TrajectoryError(f"zero quaternion at pose {int(np.argmin(norms))}")
        object.__setattr__(self, "timestamps_ns", t.astype(np.int64))
        object.__setattr__(self, "positions", p)
        object.__setattr__(self, "quaternions", q / norms[:, None] if n else q)

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def empty(cls, frame: str = "slam", child: str = "cam0") -> Trajectory:
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)), frame, child)

    @classmethod
    def from_rotations(
        cls,
        timestamps_ns: np.ndarray,
        positions: np.ndarray,
        rotations: Rotation,
        frame: str = "world",
        child: str = "body",
    ) -> Trajectory:
        return cls(np.asarray(timestamps_ns, np.int64), positions, rotations.as_quat(), frame, child)

    @classmethod
    def from_matrices(
        cls, timestamps_ns: np.ndarray, T: np.ndarray, frame: str = "world", child: str = "body"
    ) -> Trajectory:
        T = np.asarray(T, dtype=np.float64)
        return cls(
            np.asarray(timestamps_ns, np.int64), T[:, :3, 3], Rotation.from_matrix(T[:, :3, :3]).as_quat(), frame, child
        )

    # -- views ----------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.timestamps_ns.shape[0])

    @property
    def rotations(self) -> Rotation:
        return Rotation.from_quat(self.quaternions)

    @property
    def times_s(self) -> np.ndarray:
        """Seconds since the first pose (float64; exact relative times)."""
        if len(self) == 0:
            return np.zeros(0)
        return (self.timestamps_ns - self.timestamps_ns[0]).astype(np.float64) * 1e-9

    @property
    def duration_s(self) -> float:
        return float((self.timestamps_ns[-1] - self.timestamps_ns[0]) * 1e-9) if len(self) > 1 else 0.0

    def matrices(self) -> np.ndarray:
        """(N, 4, 4) homogeneous poses wTx."""
        T = np.tile(np.eye(4), (len(self), 1, 1))
        T[:, :3, :3] = self.rotations.as_matrix()
        T[:, :3, 3] = self.positions
        return T

    def path_length(self) -> float:
        return path_length(self.positions)

    # -- editing --------------------------------------------------------------------------
    def subset(self, index: np.ndarray | slice) -> Trajectory:
        return Trajectory(
            self.timestamps_ns[index], self.positions[index], self.quaternions[index], self.frame, self.child
        )

    def between(self, start_ns: int, end_ns: int) -> Trajectory:
        """The poses from ``start_ns`` to ``end_ns`` (both included)."""
        keep = (self.timestamps_ns >= start_ns) & (self.timestamps_ns <= end_ns)
        return self.subset(keep)

    def transformed(
        self,
        aTw: np.ndarray | None = None,
        xTy: np.ndarray | None = None,
        frame: str | None = None,
        child: str | None = None,
    ) -> Trajectory:
        """Left- and right-compose: returns ``aTw @ wTx @ xTy`` (change of parent and child frame)."""
        T = self.matrices()
        if aTw is not None:
            T = np.asarray(aTw) @ T
        if xTy is not None:
            T = T @ np.asarray(xTy)
        return Trajectory.from_matrices(self.timestamps_ns, T, frame or self.frame, child or self.child)

    # -- time -----------------------------------------------------------------------------
    def interpolate(self, timestamps_ns: np.ndarray) -> Trajectory:
        """Poses at the given times: linear in position, spherical-linear in rotation.

        Every requested time must lie inside the trajectory's span.
        """
        t = np.asarray(timestamps_ns, dtype=np.int64)
        if len(self) < 2:
            raise TrajectoryError("interpolation needs at least two poses")
        if t.size and (t.min() < self.timestamps_ns[0] or t.max() > self.timestamps_ns[-1]):
            raise TrajectoryError("interpolation time outside the trajectory's span")
        t0 = self.timestamps_ns[0]
        x = (self.timestamps_ns - t0).astype(np.float64)
        xi = (t - t0).astype(np.float64)
        pos = np.stack([np.interp(xi, x, self.positions[:, k]) for k in range(3)], axis=1)
        rot = Slerp(x, self.rotations)(xi)
        return Trajectory(t, pos, rot.as_quat(), self.frame, self.child)

    def nearest(self, timestamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index of the nearest pose for each time, and the absolute time difference (ns)."""
        t = np.asarray(timestamps_ns, dtype=np.int64)
        if len(self) == 0:
            raise TrajectoryError("empty trajectory")
        j = np.searchsorted(self.timestamps_ns, t)
        j0 = np.clip(j - 1, 0, len(self) - 1)
        j1 = np.clip(j, 0, len(self) - 1)
        d0 = np.abs(t - self.timestamps_ns[j0])
        d1 = np.abs(self.timestamps_ns[j1] - t)
        idx = np.where(d1 < d0, j1, j0)
        return idx, np.minimum(d0, d1)


def associate(
    a: Trajectory, b: Trajectory, max_diff_s: float = 0.01, offset_s: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-time pairs ``(i, j)`` with ``|t_a[i] - (t_b[j] + offset)| <= max_diff``, as evo does it.

    evo's rule (``evo.core.sync.matching_time_indices``): the trajectory with fewer poses
    is the base; each of its stamps takes the nearest stamp of the other within
    ``max_diff`` (on a tie, the earlier one). Raises :class:`TrajectoryError` if nothing
    matches.
    """
    if len(a) == 0 or len(b) == 0:
        raise TrajectoryError("cannot associate an empty trajectory")
    t_a = a.timestamps_ns.astype(np.float64) * 1e-9
    t_b = b.timestamps_ns.astype(np.float64) * 1e-9 + offset_s
    b_longer = len(b) > len(a)
    short, long_ = (t_a, t_b) if b_longer else (t_b, t_a)
    j = np.minimum(np.searchsorted(long_, short, side="right"), long_.size - 1)
    diff_ub = long_[j] - short
    diff_lb = np.where(j > 0, short - long_[np.maximum(j - 1, 0)], np.inf)
    in_range = (short >= long_[0] - max_diff_s) & (short <= long_[-1] + max_diff_s)
    take_ub = (diff_ub <= max_diff_s) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff_s) & (diff_lb <= diff_ub)
    ok = in_range & (take_ub | take_lb)
    i_short, i_long = np.flatnonzero(ok), np.where(take_ub, j, j - 1)[ok]
    if i_short.size == 0:
        raise TrajectoryError(
            f"no timestamps match within {max_diff_s} s (time offset {offset_s} s; spans "
            f"{t_a[0]:.3f}-{t_a[-1]:.3f} s and {t_b[0]:.3f}-{t_b[-1]:.3f} s)"
        )
    return (i_short, i_long) if b_longer else (i_long, i_short)
