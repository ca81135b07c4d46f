"""The MonoSLAM filter state: camera (13) plus features, one covariance over all of them.

Layout of ``x``: ``[r (3), q (4), v (3), w (3)]`` then, per feature, 6 numbers (inverse
depth ``c, theta, phi, rho``) or 3 (Euclidean ``X, Y, Z``). ``features`` lists each
feature's kind and offset; deleting or converting a feature rewrites ``x`` and ``P``.

Operations (each a plain method, each tested in ``tests/test_front_end_state.py``):
- :meth:`predict`: the constant-velocity model, ``P <- F P F^T + G Q G^T`` (camera block and
  camera-feature cross terms only: features are static);
- :meth:`add_feature`: undelayed inverse-depth initialisation with the paper's prior
  (``rho0 = 0.1``, ``sigma_rho = 0.5``) and covariance augmentation through the
  initialisation Jacobians;
- :meth:`to_xyz`: conversion of a well-estimated feature to Euclidean form;
- :meth:`predict_pixel`: the measurement prediction and its Jacobian over the whole state;
- :meth:`update`: an EKF update (Joseph form) with any set of feature measurements.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from datasets.camera import PinholeRadtan
from mono_slam.geometry import (
    constant_velocity,
    init_from_pixel,
    inverse_depth_to_xyz,
    project_inverse_depth,
    project_point,
)

CAMERA = 13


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
        for f in self.features:
            if f.id == fid:
                return f
        raise KeyError(fid)

    def _reindex(self) -> None:
        off = CAMERA
        for f in self.features:
            f.offset = off
            off += f.size

    # ------------------------------------------------------------------------- predict
    def predict(self, dt: float, sigma_a: float = 4.0, sigma_alpha: float = 6.0) -> None:
        """Constant velocity with white linear and angular acceleration (m/s^2, rad/s^2)."""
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
    def add_feature(
        self, uv: np.ndarray, cam: PinholeRadtan, sigma_pixel: float = 1.0, rho0: float = 0.1, sigma_rho: float = 0.5
    ) -> int:
        y, J_pose, J_pix = init_from_pixel(uv, self.r, self.q, cam, rho0)
        n = self.x.size
        J = np.zeros((6, n))
        J[:, 0:7] = J_pose
        P = self.P
        P_new = J @ P @ J.T + J_pix @ J_pix.T * sigma_pixel**2
        P_new[5, 5] += sigma_rho**2
        cross = J @ P
        self.P = np.block([[P, cross.T], [cross, P_new]])
        self.x = np.concatenate([self.x, y])
        f = Feature(self.next_id, "inverse_depth", n)
        self.features.append(f)
        self.next_id += 1
        return f.id

    def remove(self, fid: int) -> None:
        f = self.feature(fid)
        keep = np.r_[np.arange(f.offset), np.arange(f.offset + f.size, self.x.size)]
        self.x = self.x[keep]
        self.P = self.P[np.ix_(keep, keep)]
        self.features.remove(f)
        self._reindex()

    def to_xyz(self, fid: int) -> None:
        """Replace an inverse-depth feature by its Euclidean point (first-order covariance)."""
        f = self.feature(fid)
        if f.kind != "inverse_depth":
            return
        o = f.offset
        p, J6 = inverse_depth_to_xyz(self.x[o : o + 6])
        n = self.x.size
        # the linear map from the old state to the new: identity except the feature block
        rows_before, rows_after = np.arange(o), np.arange(o + 6, n)
        T = np.zeros((n - 3, n))
        T[np.arange(o), rows_before] = 1.0
        T[o : o + 3, o : o + 6] = J6
        T[np.arange(o + 3, n - 3), rows_after] = 1.0
        self.P = T @ self.P @ T.T
        self.x = np.concatenate([self.x[:o], p, self.x[o + 6 :]])
        f.kind = "xyz"
        self._reindex()

    # ------------------------------------------------------------------------- measurement
    def predict_pixel(self, fid: int, cam: PinholeRadtan) -> tuple[np.ndarray, np.ndarray]:
        """Predicted pixel of a feature and d(uv)/dx over the whole state (2 x n)."""
        uv, H, _ = self.project(fid, cam)
        return uv, H

    def project(self, fid: int, cam: PinholeRadtan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`predict_pixel`, plus the feature's direction in the camera frame (its z
        is positive when the feature is in front of the camera)."""
        f = self.feature(fid)
        o = f.offset
        H = np.zeros((2, self.x.size))
        if f.kind == "inverse_depth":
            uv, J_pose, J_y, h_c = project_inverse_depth(self.x[o : o + 6], self.r, self.q, cam)
            H[:, o : o + 6] = J_y
        else:
            uv, J_pose, J_y, h_c = project_point(self.x[o : o + 3], self.r, self.q, cam)
            H[:, o : o + 3] = J_y
        H[:, 0:7] = J_pose
        return uv, H, h_c

    def update(self, residual: np.ndarray, H: np.ndarray, R: np.ndarray) -> float:
        """EKF update with stacked measurements; Joseph form (robust to rounding). Returns the NIS."""
        S = H @ self.P @ H.T + R
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x + K @ residual
        self.x[3:7] /= np.linalg.norm(self.x[3:7])
        IKH = np.eye(self.x.size) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ R @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        return float(residual @ np.linalg.solve(S, residual))
