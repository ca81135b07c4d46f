"""The MonoSLAM filter state: camera (13) plus features, one covariance over all of them.

Layout of ``x``: ``[r (3), q (4), v (3), w (3)]`` then, per feature, 6 numbers (inverse
depth ``c, theta, phi, rho``) or 3 (Euclidean ``X, Y, Z``). ``features`` lists each
feature's kind and offset; deleting or converting a feature rewrites ``x`` and ``P``.

Operations (each a plain method, each tested in ``tests/test_front_end_state.py``):
- :meth:`predict`: the constant-velocity model, ``P <- F P F^T + G Q G^T`` (camera block and
  camera-feature cross terms only: features are static);
- :meth:`add_feature`: undelayed inverse-depth initialisation with the paper's prior
  (``TrackerConfig.rho0``, ``sigma_rho``) and covariance augmentation through the
  initialisation Jacobians;
- :meth:`to_xyz`: conversion of a well-estimated feature to Euclidean form;
- :meth:`predict_pixel`: the measurement prediction and its Jacobian over the whole state;
- :meth:`project_batch`: the same for many features at once, with the Jacobian kept sparse
  (a feature's row touches only the camera pose and its own block);
- :meth:`update`: an EKF update with any set of feature measurements;
- :meth:`update_features_iterated`: the same re-linearised from a start of the caller's (the
  iterated EKF), for a prediction far from the truth;
- :meth:`update_orientation`: one with a measurement of the camera's orientation (the
  rotation prior of :mod:`mono_slam.frontend.rotation_prior`).

Cost: with ``n`` state entries and ``m`` measurements, every operation here is
``O(n^2 m)`` or less; nothing forms an ``n x n`` product of two ``n x n`` matrices, which
at n ~ 400 would cost more than the rest of a frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import LinAlgError
from scipy.linalg.lapack import dtrtrs

from mono_slam.datasets.camera import Pinhole
from mono_slam.frontend.geometry import (
    constant_velocity,
    init_from_pixel,
    inverse_depth_point,
    inverse_depth_to_xyz,
    project_inverse_depth,
    project_many,
    project_point,
)

CAMERA = 13
MIN_RHO = 1e-3  # inverse depth below which a point is placed at 1 / MIN_RHO (it may be at infinity or beyond)


def cholesky_solve_parts(L: np.ndarray, B: np.ndarray, transpose: bool) -> np.ndarray:
    """``L^-1 B`` (``transpose=False``) or ``L^-T B`` (``transpose=True``) for the lower
    Cholesky factor ``L`` (C-ordered, as numpy returns it): LAPACK's ``dtrtrs`` on the
    Fortran-ordered ``L^T``, exactly as scipy's ``solve_triangular`` calls it for these layouts
    (so the same numbers to the bit), without that function's per-call validation, which cost
    more than the solve on the EKF's sizes (0.1-0.2 ms of 0.2-0.4 per call at 60 x 250)."""
    x, info = dtrtrs(L.T, B, lower=0, trans=0 if transpose else 1)
    if info > 0:
        raise LinAlgError(f"singular matrix: resolution failed at diagonal {info - 1}")
    return np.asarray(x)


@dataclass
class Feature:
    id: int
    kind: str  # "inverse_depth" or "xyz"
    offset: int

    @property
    def size(self) -> int:
        return 6 if self.kind == "inverse_depth" else 3


@dataclass
class MonoSlamState:
    x: np.ndarray
    P: np.ndarray
    features: list[Feature] = field(default_factory=list)
    next_id: int = 0
    _by_id: dict[int, Feature] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._by_id = {f.id: f for f in self.features}

    @classmethod
    def at_rest(cls, sigma_v: float = 0.025, sigma_w: float = 0.025) -> MonoSlamState:
        """The camera at the origin of its own world frame, at rest (EuRoC sequences start so)."""
        x = np.zeros(CAMERA)
        x[3] = 1.0
        P = np.zeros((CAMERA, CAMERA))
        P[7:10, 7:10] = np.eye(3) * sigma_v**2
        P[10:13, 10:13] = np.eye(3) * sigma_w**2
        return cls(x, P)

    # ------------------------------------------------------------------------- access
    @property
    def r(self) -> np.ndarray:
        return self.x[0:3]

    @property
    def q(self) -> np.ndarray:
        return self.x[3:7]

    def feature(self, fid: int) -> Feature:
        f = self._by_id.get(fid)
        if f is None:  # not indexed: the list may have changed behind the index's back
            self._by_id = {g.id: g for g in self.features}
            f = self._by_id.get(fid)
            if f is None:
                raise KeyError(fid)
        return f

    def _reindex(self) -> None:
        """Every feature's offset in ``x`` from the list's order, and the index by id."""
        off = CAMERA
        for f in self.features:
            f.offset = off
            off += f.size
        self._by_id = {f.id: f for f in self.features}

    # ------------------------------------------------------------------------- predict
    def predict(self, dt: float, sigma_a: float, sigma_alpha: float) -> None:
        """Constant velocity with white linear and angular acceleration (m/s^2, rad/s^2; their
        values are ``TrackerConfig``'s)."""
        xc, F, G = constant_velocity(self.x[:CAMERA], dt)
        Q = np.diag(np.r_[np.full(3, (sigma_a * dt) ** 2), np.full(3, (sigma_alpha * dt) ** 2)])
        P = self.P
        Pcc = F @ P[:CAMERA, :CAMERA] @ F.T + G @ Q @ G.T
        Pcf = F @ P[:CAMERA, CAMERA:]
        P[:CAMERA, :CAMERA] = Pcc
        P[:CAMERA, CAMERA:] = Pcf
        P[CAMERA:, :CAMERA] = Pcf.T
        self.x[:CAMERA] = xc
        self.x[3:7] /= np.linalg.norm(self.x[3:7])

    # ------------------------------------------------------------------------- features
    def add_feature(self, uv: np.ndarray, cam: Pinhole, sigma_pixel: float, rho0: float, sigma_rho: float) -> int:
        """A feature at pixel ``uv`` with the inverse-depth prior ``rho0 +- sigma_rho`` (the
        values are ``TrackerConfig``'s); returns its id."""
        y, J_pose, J_pix = init_from_pixel(uv, self.r, self.q, cam, rho0)
        n = self.x.size
        P = self.P
        cross = J_pose @ P[0:7, :]  # J P with J non-zero on the pose only
        P_new = cross[:, 0:7] @ J_pose.T + J_pix @ J_pix.T * sigma_pixel**2
        P_new[5, 5] += sigma_rho**2
        P_aug = np.empty((n + 6, n + 6))
        P_aug[:n, :n] = P
        P_aug[n:, :n] = cross
        P_aug[:n, n:] = cross.T
        P_aug[n:, n:] = P_new
        self.P = P_aug
        self.x = np.concatenate([self.x, y])
        f = Feature(self.next_id, "inverse_depth", n)
        self.features.append(f)
        self._by_id[f.id] = f
        self.next_id += 1
        return f.id

    def remove(self, fid: int) -> None:
        f = self.feature(fid)
        keep = np.r_[np.arange(f.offset), np.arange(f.offset + f.size, self.x.size)]
        self.x = self.x[keep]
        self.P = self.P[np.ix_(keep, keep)]
        self.features.remove(f)
        self._reindex()

    def point(self, f: Feature) -> np.ndarray:
        """A feature's current point in the SLAM frame: an inverse-depth one converted at
        ``rho >= MIN_RHO`` (a point at or beyond infinity is placed at ``1 / MIN_RHO``)."""
        y = self.x[f.offset : f.offset + f.size].copy()
        if f.kind == "xyz":
            return y
        y[5] = max(float(y[5]), MIN_RHO)
        return inverse_depth_point(y)

    def points(self) -> np.ndarray:
        """Every feature's :meth:`point` (N, 3)."""
        return np.array([self.point(f) for f in self.features]).reshape(-1, 3)

    def to_xyz(self, fid: int) -> None:
        """Replace an inverse-depth feature by its Euclidean point (first-order covariance)."""
        f = self.feature(fid)
        if f.kind != "inverse_depth":
            return
        o = f.offset
        p, J6 = inverse_depth_to_xyz(self.x[o : o + 6])
        n = self.x.size
        # the linear map from the old state to the new: identity except the feature block
        # T P T^T, done by blocks: only the feature's rows and columns change; what is
        # before the feature (:o) and after it (o + 6: in P, o + 3: in P_new) is copied
        P = self.P
        rows = J6 @ P[o : o + 6, :]  # (3, n)
        P_new = np.empty((n - 3, n - 3))
        a, b = slice(o + 6, n), slice(o + 3, n - 3)  # the entries after the feature, before and after
        P_new[:o, :o], P_new[:o, b] = P[:o, :o], P[:o, a]
        P_new[b, :o], P_new[b, b] = P[a, :o], P[a, a]
        P_new[o : o + 3, :o], P_new[o : o + 3, b] = rows[:, :o], rows[:, a]
        P_new[:o, o : o + 3], P_new[b, o : o + 3] = rows[:, :o].T, rows[:, a].T
        P_new[o : o + 3, o : o + 3] = rows[:, o : o + 6] @ J6.T
        self.P = P_new
        self.x = np.concatenate([self.x[:o], p, self.x[o + 6 :]])
        f.kind = "xyz"
        self._reindex()

    # ------------------------------------------------------------------------- measurement
    def predict_pixel(self, fid: int, cam: Pinhole) -> tuple[np.ndarray, np.ndarray]:
        """Predicted pixel of a feature and d(uv)/dx over the whole state (2 x n): the
        per-feature reference that :meth:`project_batch` is tested against."""
        f = self.feature(fid)
        o = f.offset
        H = np.zeros((2, self.x.size))
        if f.kind == "inverse_depth":
            uv, J_pose, J_y, _ = project_inverse_depth(self.x[o : o + 6], self.r, self.q, cam)
            H[:, o : o + 6] = J_y
        else:
            uv, J_pose, J_y, _ = project_point(self.x[o : o + 3], self.r, self.q, cam)
            H[:, o : o + 3] = J_y
        H[:, 0:7] = J_pose
        return uv, H

    def layout(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Feature ids, offsets and inverse-depth flags as arrays (in list order)."""
        ids = np.array([f.id for f in self.features], int)
        offs = np.array([f.offset for f in self.features], int)
        inv = np.array([f.kind == "inverse_depth" for f in self.features], bool)
        return ids, offs, inv

    def project_batch(self, cam: Pinhole, x: np.ndarray | None = None, jacobians: bool = True) -> BatchProjection:
        """Every feature projected with the state ``x`` (default: the current one)."""
        x = self.x if x is None else x
        ids, offs, inv = self.layout()
        cols = offs[:, None] + np.arange(6)[None, :]
        cols = np.where(inv[:, None], cols, offs[:, None] + np.array([0, 1, 2, 0, 1, 2])[None, :])
        y = x[np.minimum(cols, x.size - 1)] if ids.size else np.zeros((0, 6))
        uv, h_c, J_pose, J_y = project_many(y, inv, x[0:3], x[3:7], cam, jacobians)
        return BatchProjection(ids, uv, h_c, J_pose, J_y, cols)

    def innovation_covariances(self, proj: BatchProjection, sel: np.ndarray, R: np.ndarray) -> np.ndarray:
        """S_i = H_i P H_i^T + R for the selected features (k, 2, 2), from the sparse rows."""
        J, cols = proj.rows(sel)
        Pb = self.P[cols[:, :, None], cols[:, None, :]]  # (k, 13, 13)
        return J @ Pb @ J.transpose(0, 2, 1) + R

    def gain_columns(self, proj: BatchProjection, sel: np.ndarray) -> np.ndarray:
        """P H_i^T for the selected features (k, n, 2)."""
        J, cols = proj.rows(sel)
        return np.einsum("nkc,kjc->knj", self.P[:, cols], J)

    def dense_rows(self, proj: BatchProjection, sel: np.ndarray) -> np.ndarray:
        """The stacked measurement Jacobian (2k, n) of the selected features: the dense
        form that the sparse update avoids, kept for the tests that compare the two."""
        J, cols = proj.rows(sel)
        k = J.shape[0]
        H = np.zeros((k, 2, self.x.size))
        for j in range(2):
            np.add.at(H[:, j, :], (np.arange(k)[:, None], cols), J[:, j, :])
        return H.reshape(2 * k, -1)

    def update(self, residual: np.ndarray, H: np.ndarray, R: np.ndarray) -> float:
        """EKF update with stacked measurements and a dense Jacobian ``H``. Returns the NIS."""
        PHt = self.P @ H.T
        return self._correct(residual, PHt, H @ PHt + R, R)

    def update_orientation(self, q_meas: np.ndarray, sigma_rad: float, min_nis: float = 0.0) -> float:
        """EKF update with a measurement of the camera's quaternion ``q`` (w, x, y, z), ``sigma_rad``
        the angle's standard deviation per axis (a quaternion's vector part moves by half the
        angle, so its components get ``sigma_rad / 2``), applied only if its NIS exceeds
        ``min_nis`` (the measurement disagrees with the prediction). ``q_meas`` and ``-q_meas``
        are one rotation: the one nearer the state's is used. Returns the NIS."""
        q_meas = np.asarray(q_meas, float) / np.linalg.norm(q_meas)
        if q_meas @ self.q < 0:
            q_meas = -q_meas
        residual = q_meas - self.q
        R = np.eye(4) * (sigma_rad / 2) ** 2
        S = self.P[3:7, 3:7] + R  # H = [0 I4 0]: H P H^T is P's orientation block
        nis = float(residual @ np.linalg.solve(S, residual))
        if nis > min_nis:
            self._correct(residual, self.P[:, 3:7].copy(), S, R)
        return nis

    def update_angular_rate(self, w_meas: np.ndarray, sigma_rad_s: float) -> float:
        """EKF update with a measurement of the camera's angular velocity ``w`` (rad/s, camera
        frame: the state's ``w``, eq. 1-2), ``sigma_rad_s`` per axis. After :meth:`predict` the
        state's ``w`` is the rate that turned the last frame's orientation into this one's
        (``q_{k+1} = q_k x q((w_k + Omega) dt)``, ``w_{k+1} = w_k + Omega``), so a measured mean
        rate over the interval corrects the orientation through their covariance, with no
        assumption about the last frame's orientation (a measurement of ``q`` built on the last
        frame's estimate would count that estimate twice, frame after frame). Returns the NIS."""
        residual = np.asarray(w_meas, float) - self.x[10:13]
        PHt = self.P[:, 10:13].copy()  # H = [0 I3 0] at w: P H^T is P's columns of w
        R = np.eye(3) * sigma_rad_s**2
        # the short covariance form: at every frame, and with a 3 x 3 S the gain is exact to
        # rounding (tests/test_gyro.py compares it with the Joseph form)
        return self._correct(residual, PHt, PHt[10:13] + R, R, joseph=False)

    def update_features(self, residual: np.ndarray, proj: BatchProjection, sel: np.ndarray, R: np.ndarray) -> float:
        """:meth:`update` for feature measurements, with ``P H^T`` and ``S`` built from the
        sparse rows of ``proj`` (13 non-zero columns per feature) instead of a dense ``H``."""
        PHt, S = self._gain_terms(proj, sel, R)
        return self._correct(residual, PHt, S, R)

    def update_features_iterated(self, z: np.ndarray, cam: Pinhole, sel: np.ndarray, R: np.ndarray,
                                 x_start: np.ndarray, iterations: int = 3) -> float:  # fmt: skip
        """:meth:`update_features` with the matches ``z`` (k, 2) of the features at rows ``sel``,
        re-linearised: the iterated EKF (Bell & Cathey 1993), Gauss-Newton on the update's MAP
        cost from ``x_start`` instead of from the prediction. Each step linearises at ``x_i``,
        ``x_{i+1} = x + K_i (z - h(x_i) - H_i (x - x_i))``; the last ``H_i`` gives the covariance.
        For a prediction far from the truth (after a gap of frames) whose better pose is known
        (``x_start``: the P3P hypothesis): one linearisation at the prediction lands short.
        Returns the NIS of the last step."""
        if iterations < 1:
            raise ValueError(f"iterations must be at least 1, got {iterations}")
        x_i = x_start
        for step in range(iterations):
            proj = self.project_batch(cam, x_i)
            J, cols = proj.rows(sel)
            residual = (z - proj.uv[sel] - np.einsum("kjc,kc->kj", J, (self.x - x_i)[cols])).ravel()
            if step == iterations - 1:
                break
            PHt, S = self._gain_terms(proj, sel, R)
            x_i = self.x + PHt @ np.linalg.solve(S, residual)
            x_i[3:7] /= np.linalg.norm(x_i[3:7])
        return self._correct(residual, *self._gain_terms(proj, sel, R), R)

    def _gain_terms(self, proj: BatchProjection, sel: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``P H^T`` (n, 2k) and ``S = H P H^T + R`` (2k, 2k) of the selected features."""
        J, cols = proj.rows(sel)
        k = J.shape[0]
        PHt = np.einsum("nkc,kjc->nkj", self.P[:, cols], J).reshape(self.x.size, 2 * k)
        S = np.einsum("kic,kcm->kim", J, PHt[cols, :]).reshape(2 * k, 2 * k) + R
        return PHt, 0.5 * (S + S.T)

    def _correct(self, residual: np.ndarray, PHt: np.ndarray, S: np.ndarray, R: np.ndarray,
                 joseph: bool = True) -> float:  # fmt: skip
        """x += K r and the covariance in the Joseph form, expanded,
        ``P - K H P - (K H P)^T + K S K^T``: equal to ``(I - KH) P (I - KH)^T + K R K^T`` for
        any gain (so it stays right when K is not exactly optimal, as after rounding), but
        built from ``n x m`` products in ``O(n^2 m)`` instead of the ``O(n^3)`` of the
        factored form; ``K S K^T = (K L)(K L)^T`` with ``S = L L^T``. With ``joseph=False``,
        ``P - K S K^T``: the same for the optimal gain, two passes over P instead of five.
        Returns the NIS."""
        if not (np.isfinite(PHt).all() and np.isfinite(residual).all()):
            raise ValueError("the EKF update's gain or residual is not finite")
        L = np.linalg.cholesky(S)
        # K = PHt S^-1 through the Cholesky factor: KL = PHt L^-T, K = KL L^-1
        KL = cholesky_solve_parts(L, PHt.T, transpose=False).T
        w = cholesky_solve_parts(L, residual, transpose=False)
        if not joseph:
            self.x = self.x + KL @ w  # K r = KL L^-1 r
            self.x[3:7] /= np.linalg.norm(self.x[3:7])
            self.P -= KL @ KL.T
            return float(w @ w)
        K = cholesky_solve_parts(L, KL.T, transpose=True).T
        self.x = self.x + K @ residual
        self.x[3:7] /= np.linalg.norm(self.x[3:7])
        KHP = K @ PHt.T
        P = self.P - KHP - KHP.T + KL @ KL.T
        self.P = 0.5 * (P + P.T)
        return float(w @ w)

    def remove_many(self, fids: list[int]) -> None:
        """:meth:`remove` for several features with one copy of the covariance."""
        if not fids:
            return
        gone = set(fids)
        drop = [np.arange(f.offset, f.offset + f.size) for f in self.features if f.id in gone]
        keep = np.setdiff1d(np.arange(self.x.size), np.concatenate(drop))
        self.x = self.x[keep]
        self.P = self.P[np.ix_(keep, keep)]
        self.features = [f for f in self.features if f.id not in gone]
        self._reindex()


@dataclass
class BatchProjection:
    """Projections of the features of a state, one row per feature (in list order).

    A feature's measurement Jacobian is non-zero on 13 state columns only: the camera
    pose (0..6) and its own block (``cols``: 6 indices, Euclidean features repeat their 3
    with zero Jacobian in the repeats).
    """

    ids: np.ndarray
    uv: np.ndarray
    h_c: np.ndarray
    J_pose: np.ndarray | None
    J_y: np.ndarray | None
    cols: np.ndarray

    def rows(self, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Jacobian blocks (k, 2, 13) and their state columns (k, 13) of the selection."""
        assert self.J_pose is not None and self.J_y is not None
        k = len(sel)
        J = np.concatenate([self.J_pose[sel], self.J_y[sel]], axis=2)
        cols = np.concatenate([np.broadcast_to(np.arange(7), (k, 7)), self.cols[sel]], axis=1)
        return J, cols
