"""A simulated Mono-SLAM box: up-to-scale camera poses made from a ground truth.

From body poses ``wTb`` and cam0's ``bTc``: camera poses ``wTc``, expressed in an
arbitrary SLAM frame (a random rotation and offset), divided by the scale
``lambda(t)`` (metres per SLAM unit), plus noise: ``sigma_position`` metres on
positions (the paper's sigma_v = 0.01 m), ``sigma_attitude`` rad on attitude.
``lambda(t)`` may be constant, drift slowly, or carry the paper's scenarios.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from mono_slam.datasets.trajectory import Trajectory

ScaleProfile = Callable[[np.ndarray], np.ndarray]  # seconds since start -> lambda(t)


def constant_scale(value: float, drift_per_s: float = 0.0) -> ScaleProfile:
    return lambda t: value * (1.0 + drift_per_s * t)


def step_scale(at_s: float, before: float, after: float) -> ScaleProfile:
    """``before`` until ``at_s`` seconds, ``after`` from then on (a re-initialised map's scale)."""
    return lambda t: np.where(t < at_s, before, after)


def simulate_slam(
    wTb: Trajectory,
    bTc: np.ndarray,
    timestamps_ns: np.ndarray,
    scale: ScaleProfile,
    rng: np.random.Generator,
    sigma_position: float = 0.01,
    sigma_attitude: float = 0.002,
    random_frame: bool = True,
) -> tuple[Trajectory, np.ndarray]:
    """Up-to-scale ``sTc`` at ``timestamps_ns`` (inside the ground truth's span) and lambda(t)."""
    gt = wTb.interpolate(timestamps_ns)
    wTc = gt.matrices() @ bTc
    t_s = (gt.timestamps_ns - gt.timestamps_ns[0]) * 1e-9
    lam = np.asarray(scale(t_s), dtype=np.float64) * np.ones(t_s.size)
    if random_frame:
        sRw = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
        offset = rng.normal(0.0, 5.0, 3)
    else:
        sRw, offset = np.eye(3), np.zeros(3)
    p_w = wTc[:, :3, 3] + rng.normal(0.0, sigma_position, (t_s.size, 3))
    p_s = (p_w - wTc[0, :3, 3]) @ sRw.T / lam[:, None] + offset
    noise = Rotation.from_rotvec(rng.normal(0.0, sigma_attitude, (t_s.size, 3)))
    sRc = Rotation.from_matrix(sRw) * Rotation.from_matrix(wTc[:, :3, :3]) * noise
    return Trajectory(gt.timestamps_ns, p_s, sRc.as_quat(), "slam", "cam0"), lam
