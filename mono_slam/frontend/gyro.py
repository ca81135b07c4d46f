"""The camera's rotation across a gap of frames, and its rate between frames, from the gyroscope.

The 2008 model predicts the camera across a gap of frames with constant velocity. Over a
few dropped frames of a fast flight the camera turns by degrees the model does not know, the
features' search regions miss their patches or hold wrong matches, the features of known
depth are lost, and the map goes on on prior depths with a scale of its own
(docs/frontend.md, "Gaps of frames"). A gyroscope measured the rotation the frames did not:
over the gap, its rates integrated on SO(3) (``b0Rb1 = prod Exp(w_k dt_k)``, the midpoint
of consecutive samples, interpolated at the gap's ends) and turned into the camera's frame
by the extrinsic rotation (``c0Rc1 = cRb b0Rb1 bRc``). The tracker takes it as a measurement
of its orientation (:meth:`~mono_slam.frontend.tracker.Tracker.process`); only the rotation,
since the accelerometer's translation needs the metric scale the front end does not have.
Between frames without a gap, ``Log(c0Rc1) / dt`` is the camera's mean rate, a measurement of
the EKF's angular velocity (:meth:`~mono_slam.frontend.state.MonoSlamState.update_angular_rate`):
on a fast turn the images alone let the EKF take rotation for translation (docs/frontend.md,
"Fast turns").

The gyroscope's bias is estimated from the frames without a gap, where the EKF's own
rotation between two tracked frames is good (``b ~ Log(c0Rc1_vis^T c0Rc1_gyro) / dt``,
first order in the bias, in the body frame): the median of the last ``window`` frame pairs.
It is not the smoother's bias (scale/), only what the front end needs to bridge a gap of a
fraction of a second: a residual bias ``db`` turns a gap of ``T`` seconds by ``db T``.

Pure numpy, no I/O: the pose source (:mod:`mono_slam.frontend.slam`) feeds it.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Exp of a rotation vector (Rodrigues' formula); exact at 0 to second order."""
    a = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if a < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(a) / a * K + (1.0 - np.cos(a)) / a**2 * K @ K


def so3_exp_many(w: np.ndarray) -> np.ndarray:
    """:func:`so3_exp` of each row of ``w`` (m, 3) at once: (m, 3, 3)."""
    a = np.linalg.norm(w, axis=1)
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    small = a < 1e-8
    safe = np.where(small, 1.0, a)
    s = np.where(small, 1.0, np.sin(safe) / safe)  # the series' first terms below 1e-8
    c = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + s[:, None, None] * K + c[:, None, None] * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """The rotation vector of ``R`` (angles below pi)."""
    c = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    a = float(np.arccos(c))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if a < 1e-6:
        return 0.5 * v
    return a / (2.0 * np.sin(a)) * v


@dataclass
class _Pair:
    """A frame pair the camera measured (``c0Rc1``), whose bias is worked out when asked for."""

    t0_ns: int
    t1_ns: int
    c0Rc1: np.ndarray


@dataclass
class GyroBridge:
    """The gyroscope's samples (``t_ns`` on the camera's clock, ``gyro`` rad/s in the body
    frame) and the camera's orientation in the body (``bRc``)."""

    t_ns: np.ndarray
    gyro: np.ndarray
    bRc: np.ndarray
    window: int = 200  # frame pairs the bias is the median of (10 s at 20 Hz)
    min_pairs: int = 20  # fewer pairs than this: the bias is taken as zero
    # the frame pairs observed since the bias was last asked for, each one's bias worked out
    # then; the last ``window`` pairs' biases, in a ring (the median does not need their order)
    _pending: deque[_Pair] = field(init=False, repr=False)
    _biases: np.ndarray = field(init=False, repr=False)
    _done: int = field(init=False, default=0)  # pair biases written into the ring so far

    def __post_init__(self) -> None:
        self._pending = deque(maxlen=self.window)
        self._biases = np.empty((self.window, 3))

    def covers(self, t0_ns: int, t1_ns: int) -> bool:
        """Whether the samples span ``[t0, t1]``."""
        return self.t_ns.size >= 2 and int(self.t_ns[0]) <= t0_ns and t1_ns <= int(self.t_ns[-1])

    @property
    def bias_known(self) -> bool:
        """Whether enough frame pairs were seen for :attr:`bias` to be more than zero."""
        return min(self._done + len(self._pending), self.window) >= self.min_pairs  # the pairs of the window

    @property
    def bias(self) -> np.ndarray:
        """The gyroscope's bias (rad/s, body frame): the median of the last ``window`` frame
        pairs' biases."""
        if not self.bias_known:
            return np.zeros(3)
        while self._pending:  # oldest first, so the ring keeps the newest ``window``
            pair = self._pending.popleft()
            self._biases[self._done % self.window] = self._pair_bias(pair.t0_ns, pair.t1_ns, pair.c0Rc1)
            self._done += 1
        return np.median(self._biases[: min(self._done, self.window)], axis=0)

    def body_rotation(self, t0_ns: int, t1_ns: int, bias: np.ndarray | None = None) -> np.ndarray:
        """``b0Rb1``: the rates minus ``bias`` integrated from ``t0`` to ``t1`` (inside the span)."""
        lo, hi = np.searchsorted(self.t_ns, [t0_ns, t1_ns], side="right")
        ts = np.concatenate([[t0_ns], self.t_ns[lo:hi], [t1_ns]]).astype(np.int64)
        ts = ts[np.concatenate([[True], np.diff(ts) > 0])]  # a sample at t0 or t1 is the end itself
        a, b = max(lo - 1, 0), min(hi + 1, self.t_ns.size)  # the samples around the interval
        t, ts_near = (ts - ts[0]) * 1e-9, (self.t_ns[a:b] - ts[0]) * 1e-9
        w = np.stack([np.interp(t, ts_near, self.gyro[a:b, i]) for i in range(3)], axis=1)
        if bias is not None:
            w = w - bias
        R = np.eye(3)
        for step in so3_exp_many(0.5 * (w[:-1] + w[1:]) * np.diff(t)[:, None]):
            R = R @ step
        return R

    def camera_rotation(self, t0_ns: int, t1_ns: int) -> np.ndarray:
        """``c0Rc1``, the camera's rotation from ``t0`` to ``t1``, bias removed."""
        return self.bRc.T @ self.body_rotation(t0_ns, t1_ns, self.bias) @ self.bRc

    def camera_rate(self, t0_ns: int, t1_ns: int) -> np.ndarray:
        """The camera's mean angular velocity from ``t0`` to ``t1`` (rad/s, camera frame, bias
        removed): ``Log(c0Rc1) / dt``, the constant rate that turns the camera so."""
        return so3_log(self.camera_rotation(t0_ns, t1_ns)) / ((t1_ns - t0_ns) * 1e-9)

    def observe(self, t0_ns: int, t1_ns: int, c0Rc1: np.ndarray) -> None:
        """A frame pair whose rotation the camera measured (``c0Rc1``, no gap between them):
        one more sample of the bias."""
        if t1_ns > t0_ns and self.covers(t0_ns, t1_ns):
            self._pending.append(_Pair(t0_ns, t1_ns, c0Rc1))

    def _pair_bias(self, t0_ns: int, t1_ns: int, c0Rc1: np.ndarray) -> np.ndarray:
        """The bias one frame pair gives: the gyroscope's rotation against the camera's, per second."""
        b0Rb1_vis = self.bRc @ c0Rc1 @ self.bRc.T
        return so3_log(b0Rb1_vis.T @ self.body_rotation(t0_ns, t1_ns)) / ((t1_ns - t0_ns) * 1e-9)
