"""Helpers more than one test file uses (imported as ``from testkit import ...``: pytest puts
this folder on the path)."""

from __future__ import annotations

import numpy as np

UP = np.array([0.0, 0.0, 1.0])


def look_at(centre: np.ndarray, target: np.ndarray, up: np.ndarray = UP) -> np.ndarray:
    """wTc of a camera at ``centre`` looking at ``target`` (z forward, camera y down)."""
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.c_[x, np.cross(z, x), z]
    T[:3, 3] = centre
    return T
