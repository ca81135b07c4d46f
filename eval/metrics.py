"""Trajectory metrics, defined as evo defines them (and tested equal to evo to 1e-6).

- :func:`datasets.trajectory.associate`: evo's nearest-time matching (``evo.core.sync``);
- :func:`align`: ``sim3`` / ``se3`` (Umeyama, :mod:`eval.align`), ``posyaw`` (translation
  and a rotation about gravity, for metric VIO-like output; evo has no such mode) or
  ``none``, over all matched poses or the first ``n``;
- :func:`ate`: absolute translation error of the aligned estimate (evo's APE,
  translation part): rmse, mean, median, std, min, max, sse;
- :func:`rpe`: relative translation error over index steps ``delta`` (evo's RPE with
  ``delta_unit=frames``, consecutive pairs): ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from mono_slam.datasets.errors import InputError
from mono_slam.datasets.trajectory import Trajectory, associate
from mono_slam.eval.align import AlignMode, umeyama

__all__ = [
    "AlignMode", "Evaluation", "align", "associate", "evaluate", "pairs_by_path",
    "posyaw_alignment", "rpe", "statistics",
]  # fmt: skip


def posyaw_alignment(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with R a rotation about z, minimising sum ||y - (R x + t)||^2 (closed form)."""
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    yaw = np.arctan2(
        np.sum(xc[:, 0] * yc[:, 1] - xc[:, 1] * yc[:, 0]), np.sum(xc[:, 0] * yc[:, 0] + xc[:, 1] * yc[:, 1])
    )
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R, my - R @ mx


def align(est: np.ndarray, ref: np.ndarray, mode: AlignMode, n: int = -1) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) mapping estimate positions onto reference positions: ``s R p + t``."""
    x, y = (est, ref) if n < 0 else (est[:n], ref[:n])
    if mode == "sim3":
        return umeyama(x, y, with_scale=True)
    if mode == "se3":
        return umeyama(x, y, with_scale=False)
    if mode == "posyaw":
        R, t = posyaw_alignment(x, y)
        return R, t, 1.0
    if mode == "none":
        return np.eye(3), np.zeros(3), 1.0
    raise InputError(f"unknown alignment {mode!r}: sim3, se3, posyaw or none")


def _transform(T: np.ndarray, R: np.ndarray, t: np.ndarray, s: float) -> np.ndarray:
    out = T.copy()
    out[:, :3, 3] = s * T[:, :3, 3] @ R.T + t
    out[:, :3, :3] = R @ T[:, :3, :3]
    return out


def statistics(err: np.ndarray) -> dict[str, float]:
    return {
        "rmse": float(np.sqrt(np.mean(err**2))),
        "mean": float(np.mean(err)),
        "median": float(np.median(err)),
        "std": float(np.std(err)),
        "min": float(np.min(err)),
        "max": float(np.max(err)),
        "sse": float(np.sum(err**2)),
    }


@dataclass
class Evaluation:
    ate: dict[str, float]
    rpe: dict[str, float] | None
    scale: float  # the alignment's scale (1 unless sim3)
    matched: int
    alignment: AlignMode
    errors: np.ndarray  # per matched pose, metres
    t_ns: np.ndarray  # the estimate's stamps of the matched poses
    est_aligned: np.ndarray  # (N, 4, 4)
    ref: np.ndarray  # (N, 4, 4)


def evaluate(
    est: Trajectory, ref: Trajectory, mode: AlignMode = "sim3", n: int = -1, max_diff_s: float = 0.01,
    offset_s: float = 0.0, rpe_delta: int | None = 1,
) -> Evaluation:  # fmt: skip
    i_est, i_ref = associate(est, ref, max_diff_s, offset_s)
    P, Q = est.matrices()[i_est], ref.matrices()[i_ref]
    R, t, s = align(P[:, :3, 3], Q[:, :3, 3], mode, n)
    P = _transform(P, R, t, s)
    err = np.linalg.norm(P[:, :3, 3] - Q[:, :3, 3], axis=1)
    rpe_stats = rpe(P, Q, rpe_delta) if rpe_delta and len(P) > rpe_delta else None
    return Evaluation(statistics(err), rpe_stats, s, int(i_est.size), mode, err, est.timestamps_ns[i_est], P, Q)


def pairs_by_path(positions: np.ndarray, delta_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive index pairs at least ``delta_m`` metres of travelled path apart (evo's rule)."""
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    ids = [0]
    path = 0.0
    for k, step in enumerate(steps, start=1):
        path += float(step)
        if path >= delta_m:
            ids.append(k)
            path = 0.0
    a = np.asarray(ids)
    return a[:-1], a[1:]


def rpe(
    P: np.ndarray, Q: np.ndarray, delta: float = 1, unit: Literal["frames", "meters"] = "frames"
) -> dict[str, float]:
    """Relative translation error of aligned poses (evo's RPE, consecutive pairs): pairs
    ``delta`` frames apart, or ``delta`` metres of the estimate's path apart."""
    if unit == "frames":
        ids = np.arange(0, len(P), int(delta))
        i, j = ids[:-1], ids[1:]
    else:
        i, j = pairs_by_path(P[:, :3, 3], float(delta))
    if i.size == 0:
        raise InputError(f"no pose pairs {delta} {unit} apart")
    rel_q = np.linalg.inv(Q[i]) @ Q[j]
    rel_p = np.linalg.inv(P[i]) @ P[j]
    E = np.linalg.inv(rel_q) @ rel_p
    return statistics(np.linalg.norm(E[:, :3, 3], axis=1))
