"""Integrals of inertial samples: the one place where an acceleration becomes a displacement.

Both the visual-inertial initialisation (:mod:`scale.initial`) and the literal reading's
scale pseudo-measurement (:mod:`scale.pseudo`) compare a twice-integrated acceleration with
the poses; they share these running integrals (trapezoid rule on the samples, linear
interpolation between them). :func:`strapdown` carries a body across a stretch without poses
(the gap between two maps of a re-initialised front end, :func:`scale.checks.check_bridges`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def running_integrals(t_s: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``V(t_i) = int_{t_0}^{t_i} a`` and ``P(t_i) = int_{t_0}^{t_i} V`` at every sample,
    trapezoid rule; ``a`` is (N, ...) (vectors, or matrices for a linear map's integral)."""
    dt = np.diff(t_s).reshape((-1,) + (1,) * (a.ndim - 1))
    zero = np.zeros((1, *a.shape[1:]))
    V = np.concatenate([zero, np.cumsum(0.5 * (a[1:] + a[:-1]) * dt, axis=0)])
    P = np.concatenate([zero, np.cumsum(0.5 * (V[1:] + V[:-1]) * dt, axis=0)])
    return V, P


def _at(t_s: np.ndarray, y: np.ndarray, t_eval: np.ndarray | float) -> np.ndarray:
    """``y`` (N, ...) linearly interpolated at ``t_eval``."""
    flat = y.reshape(y.shape[0], -1)
    out = np.stack([np.interp(t_eval, t_s, flat[:, k]) for k in range(flat.shape[1])], axis=-1)
    return out.reshape(np.shape(t_eval) + y.shape[1:])


def displacement(t_s: np.ndarray, a: np.ndarray, t0: float, t_eval: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``D(t) = int_{t0}^{t} int_{t0}^{tau} a`` and ``int_{t0}^{t} a`` at ``t_eval``: the
    displacement and velocity change an acceleration ``a`` gives from ``t0`` on, starting
    at rest (the unknown initial velocity is the caller's)."""
    V, P = running_integrals(t_s, a)
    V0, P0 = _at(t_s, V, t0), _at(t_s, P, t0)
    Vt, Pt = _at(t_s, V, t_eval), _at(t_s, P, t_eval)
    dt = (np.asarray(t_eval) - t0).reshape(np.shape(t_eval) + (1,) * (a.ndim - 1))
    return Pt - P0 - V0 * dt, Vt - V0


def strapdown(t_s: np.ndarray, gyro: np.ndarray, accel: np.ndarray, t0: float, t1: float, wRb0: np.ndarray,
              gravity: float) -> np.ndarray:  # fmt: skip
    """The body's displacement from ``t0`` to ``t1`` beyond its velocity at ``t0`` (from rest),
    in a navigation frame whose z is up: the rates (``gyro``, body frame, bias removed)
    integrated on SO(3) from ``wRb0`` (the midpoint of consecutive samples), the specific force
    (``accel``, bias removed) turned into the navigation frame by them, gravity added
    (``a = wRb f - g e_z``) and integrated twice. Samples interpolated at both ends."""
    inside = (t_s > t0) & (t_s < t1)
    ts = np.concatenate([[t0], t_s[inside], [t1]])
    w, f = _at(t_s, gyro, ts), _at(t_s, accel, ts)
    steps = Rotation.from_rotvec(0.5 * (w[1:] + w[:-1]) * np.diff(ts)[:, None]).as_matrix()
    wRb = np.empty((ts.size, 3, 3))
    wRb[0] = wRb0
    for i, step in enumerate(steps):
        wRb[i + 1] = wRb[i] @ step
    a = np.einsum("nij,nj->ni", wRb, f) - np.array([0.0, 0.0, gravity])
    D, _ = displacement(ts, a, t0, np.array([t1]))
    return np.asarray(D[0])
