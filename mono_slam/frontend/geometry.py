"""Geometry of the inverse-depth MonoSLAM (Civera, Davison, Montiel, IEEE T-RO 2008), with Jacobians.

Conventions (as in the paper, written once):
- world frame ``W``, camera frame ``C`` (x right, y down, z forward, as :mod:`datasets.camera`);
- camera state ``x_C = (r^WC, q^WC, v^W, w^C)``: position, orientation quaternion
  ``q = (w, x, y, z)`` mapping camera to world coordinates, linear velocity in ``W``,
  angular velocity in ``C``;
- a feature in inverse depth ``y = (x_i, y_i, z_i, theta, phi, rho)``: the camera centre
  when it was first seen, the azimuth and elevation of the ray in ``W``, and the inverse
  depth along it; the point is ``p = (x_i, y_i, z_i) + m(theta, phi) / rho`` with
  ``m = (cos(phi) sin(theta), -sin(phi), cos(phi) cos(theta))`` (eq. 3-4 of the paper);
- a feature in Euclidean form is ``p = (X, Y, Z)`` in ``W``.

Every function returns its value and, where the filter needs it, the Jacobian; the tests
compare each Jacobian with central finite differences.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mono_slam.datasets.camera import Pinhole


# ----------------------------------------------------------------------------- quaternions
def _rotation_entries(w: Any, x: Any, y: Any, z: Any) -> tuple[tuple[Any, Any, Any], ...]:
    """R(q)'s rows for a unit q, floats or arrays alike."""
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """R(q) for q = (w, x, y, z), not assumed unit (the filter normalises it); q may be (..., 4).

    Each entry is written into its place: the tracker calls this several times a frame, and
    stacking nine small arrays cost more than the arithmetic."""
    q = np.asarray(q, float)
    if q.ndim == 1:  # one quaternion: the same products in Python floats, without array overhead
        return np.array(_rotation_entries(*(q / np.linalg.norm(q)).tolist()))
    rows = _rotation_entries(*np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0))
    R = np.empty((*q.shape[:-1], 3, 3))
    for i, row in enumerate(rows):
        for j, entry in enumerate(row):
            R[..., i, j] = entry
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """q = (w, x, y, z) of a rotation matrix, the inverse of :func:`quat_to_matrix` (scipy's
    conversion, reordered from its (x, y, z, w))."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()[[3, 0, 1, 2]]


def d_rotate_dq(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """d(R(q) p)/dq (3x4), q = (w, x, y, z), of the homogeneous form ``R(q) |q|^2``.

    Along directions that keep ``|q| = 1`` (all the filter moves in, as it renormalises)
    this equals the derivative of ``R(q / |q|) p``.
    """
    w, x, y, z = q
    px, py, pz = p
    return 2.0 * np.array(
        [
            [w * px - z * py + y * pz, x * px + y * py + z * pz, -y * px + x * py + w * pz, -z * px - w * py + x * pz],
            [z * px + w * py - x * pz, y * px - x * py - w * pz, x * px + y * py + z * pz, w * px - z * py + y * pz],
            [-y * px + x * py + w * pz, z * px + w * py - x * pz, -w * px + z * py - y * pz, x * px + y * py + z * pz],
        ]
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


# ----------------------------------------------------------------------------- inverse depth
def direction(theta: float, phi: float) -> np.ndarray:
    """m(theta, phi): the unit ray of azimuth theta and elevation phi in W."""
    return np.array([np.cos(phi) * np.sin(theta), -np.sin(phi), np.cos(phi) * np.cos(theta)])


def d_direction(theta: float, phi: float) -> np.ndarray:
    """dm/d(theta, phi), 3x2."""
    return np.array(
        [
            [np.cos(phi) * np.cos(theta), -np.sin(phi) * np.sin(theta)],
            [0.0, -np.cos(phi)],
            [-np.cos(phi) * np.sin(theta), -np.sin(phi) * np.cos(theta)],
        ]
    )


def inverse_depth_point(y: np.ndarray) -> np.ndarray:
    """p = c + m(theta, phi) / rho: an inverse-depth feature's point."""
    return y[0:3] + direction(y[3], y[4]) / y[5]


def inverse_depth_to_xyz(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`inverse_depth_point` and dp/dy (3x6): the conversion of a feature to Euclidean form."""
    theta, phi, rho = y[3], y[4], y[5]
    m = direction(theta, phi)
    J = np.zeros((3, 6))
    J[:, 0:3] = np.eye(3)
    J[:, 3:5] = d_direction(theta, phi) / rho
    J[:, 5] = -m / (rho * rho)
    return inverse_depth_point(y), J


def linearity_index(y: np.ndarray, P_y: np.ndarray, r_wc: np.ndarray) -> float:
    """Civera's linearity index of the depth: L = 4 sigma_d / d_1 |cos(alpha)|.

    ``d_1`` is the distance from the current camera to the point, ``sigma_d = sigma_rho /
    rho^2`` the depth uncertainty, ``alpha`` the angle between the ray from the first
    camera and the ray from the current one. Below ~0.1 the point is well enough
    estimated for the Euclidean form (the paper's threshold).
    """
    c, rho = y[0:3], y[5]
    m = direction(y[3], y[4])
    p = c + m / rho
    h = p - r_wc
    d1 = np.linalg.norm(h)
    sigma_d = np.sqrt(max(P_y[5, 5], 0.0)) / (rho * rho)
    cos_a = float(m @ h) / d1
    return float(4.0 * sigma_d / d1 * abs(cos_a))


def init_from_pixel(
    uv: np.ndarray, r_wc: np.ndarray, q_wc: np.ndarray, cam: Pinhole, rho0: float = 0.1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A new feature from its first observation (undelayed initialisation).

    Returns ``y`` (6) and its Jacobians with respect to the camera pose (6x7: r, q) and
    to the pixel (6x2); the inverse depth is the prior ``rho0`` (the caller adds its
    variance, the paper's sigma_rho = 0.5 for rho0 = 0.1, so that infinity is inside 95 %).
    """
    ray_c = cam.unproject(np.asarray(uv, float)[None])[0]  # (x, y, 1), undistorted
    R = quat_to_matrix(q_wc)
    h = R @ ray_c
    hx, hy, hz = h
    s2 = hx * hx + hz * hz
    theta = np.arctan2(hx, hz)
    phi = np.arctan2(-hy, np.sqrt(s2))
    y = np.array([*r_wc, theta, phi, rho0])
    # d(theta, phi)/dh
    dang_dh = np.array(
        [
            [hz / s2, 0.0, -hx / s2],
            [
                hx * hy / ((s2 + hy * hy) * np.sqrt(s2)),
                -np.sqrt(s2) / (s2 + hy * hy),
                hz * hy / ((s2 + hy * hy) * np.sqrt(s2)),
            ],
        ]
    )
    J_pose = np.zeros((6, 7))
    J_pose[0:3, 0:3] = np.eye(3)
    J_pose[3:5, 3:7] = dang_dh @ d_rotate_dq(q_wc / np.linalg.norm(q_wc), ray_c)
    # d(ray_c)/d(uv): the inverse of the distortion Jacobian, scaled by the focal lengths
    xy = ray_c[:2]
    Jd = cam.distort_jacobian(xy[None])[0]
    dxy_duv = np.linalg.inv(Jd) @ np.diag([1.0 / cam.fx, 1.0 / cam.fy])
    J_pix = np.zeros((6, 2))
    J_pix[3:5] = dang_dh @ R[:, 0:2] @ dxy_duv
    return y, J_pose, J_pix


# ----------------------------------------------------------------------------- projection
def project_point(
    p_w: np.ndarray, r_wc: np.ndarray, q_wc: np.ndarray, cam: Pinhole
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Distorted pixel of a Euclidean point, with d(uv)/d(r, q) (2x7) and d(uv)/dp (2x3)."""
    R = quat_to_matrix(q_wc)
    h_c = R.T @ (p_w - r_wc)
    uv, J_hc = project_camera(h_c, cam)
    J_p = J_hc @ R.T
    qc = quat_conj(q_wc / np.linalg.norm(q_wc))
    dqc_dq = np.diag([1.0, -1.0, -1.0, -1.0])
    J_q = J_hc @ d_rotate_dq(qc, p_w - r_wc) @ dqc_dq
    return uv, np.hstack([-J_p, J_q]), J_p, h_c


def project_inverse_depth(
    y: np.ndarray, r_wc: np.ndarray, q_wc: np.ndarray, cam: Pinhole
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Distorted pixel of an inverse-depth feature (eq. 11: h^C = R^CW (rho (c - r) + m)),
    with d(uv)/d(r, q) (2x7) and d(uv)/dy (2x6). Valid at rho -> 0 (points at infinity)."""
    c, theta, phi, rho = y[0:3], y[3], y[4], y[5]
    m = direction(theta, phi)
    R = quat_to_matrix(q_wc)
    v = rho * (c - r_wc) + m
    h_c = R.T @ v
    uv, J_hc = project_camera(h_c, cam)
    J_v = J_hc @ R.T
    qc = quat_conj(q_wc / np.linalg.norm(q_wc))
    J_q = J_hc @ d_rotate_dq(qc, v) @ np.diag([1.0, -1.0, -1.0, -1.0])
    J_y = np.zeros((2, 6))
    J_y[:, 0:3] = J_v * rho
    J_y[:, 3:5] = J_v @ d_direction(theta, phi)
    J_y[:, 5] = J_v @ (c - r_wc)
    return uv, np.hstack([-J_v * rho, J_q]), J_y, h_c


def project_camera(h_c: np.ndarray, cam: Pinhole) -> tuple[np.ndarray, np.ndarray]:
    """Pixel of a camera-frame direction (any positive multiple), and d(uv)/d(h_c) (2x3)."""
    x, y, z = h_c
    xy = np.array([x / z, y / z])
    J_norm = np.array([[1 / z, 0.0, -x / (z * z)], [0.0, 1 / z, -y / (z * z)]])
    Jd = cam.distort_jacobian(xy[None])[0]
    uv = cam.normalized_to_pixels(cam.distort(xy[None]))[0]
    return uv, np.diag([cam.fx, cam.fy]) @ Jd @ J_norm


# ----------------------------------------------------------------------------- motion model
def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b, (w, x, y, z) (tested against scipy's composition)."""
    return left_matrix(a) @ b


def left_matrix(a: np.ndarray) -> np.ndarray:
    """L(a) with a * b = L(a) b."""
    w, x, y, z = a
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def right_matrix(b: np.ndarray) -> np.ndarray:
    """R(b) with a * b = R(b) a."""
    w, x, y, z = b
    return np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])


def quat_from_rotvec(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """q(theta) = (cos(|theta|/2), sin(|theta|/2) theta/|theta|) and dq/dtheta (4x3), exact at 0."""
    a = float(np.linalg.norm(t))
    if a < 1e-8:
        return np.array([1.0, *(0.5 * t)]), np.vstack([-0.25 * t[None], 0.5 * np.eye(3)])
    u = t / a
    s, c = np.sin(a / 2), np.cos(a / 2)
    q = np.array([c, *(s * u)])
    J = np.zeros((4, 3))
    J[0] = -0.5 * s * u
    J[1:] = s / a * (np.eye(3) - np.outer(u, u)) + 0.5 * c * np.outer(u, u)
    return q, J


def constant_velocity(x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The camera motion model of the paper (eq. 1-2): x = (r, q, v, w) (13), noise
    n = (V, Omega) = (a dt, alpha dt) (6). Returns f(x, 0), df/dx (13x13), df/dn (13x6)."""
    r, q, v, w = x[0:3], x[3:7], x[7:10], x[10:13]
    qw, dqw = quat_from_rotvec(w * dt)
    xn = np.concatenate([r + v * dt, quat_multiply(q, qw), v, w])
    F = np.eye(13)
    F[0:3, 7:10] = np.eye(3) * dt
    F[3:7, 3:7] = right_matrix(qw)
    F[3:7, 10:13] = left_matrix(q) @ dqw * dt
    G = np.zeros((13, 6))
    G[0:3, 0:3] = np.eye(3) * dt
    G[3:7, 3:6] = left_matrix(q) @ dqw * dt
    G[7:10, 0:3] = np.eye(3)
    G[10:13, 3:6] = np.eye(3)
    return xn, F, G


# ----------------------------------------------------------------------------- many features at once
def project_many(
    y: np.ndarray, inverse: np.ndarray, r_wc: np.ndarray, q_wc: np.ndarray, cam: Pinhole,
    jacobians: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:  # fmt: skip
    """:func:`project_inverse_depth` and :func:`project_point` for N features in one pass.

    ``y`` is (N, 6): inverse-depth features as they are, Euclidean ones with ``(X, Y, Z)``
    in the first three columns (the rest ignored); ``inverse`` (N,) says which is which.
    Returns ``uv`` (N, 2), ``h_c`` (N, 3) and, if asked, ``J_pose`` (N, 2, 7) and ``J_y``
    (N, 2, 6) (the last three columns zero for Euclidean features). Without Jacobians the
    pose may differ per row (``r_wc`` (N, 3), ``q_wc`` (N, 4)): the RANSAC hypotheses are
    projected in one call so. The tracker calls this
    for every visible feature and every RANSAC hypothesis; the per-feature functions stay
    as the readable reference the tests compare it with.
    """
    y = np.asarray(y, float)
    inv = np.asarray(inverse, bool)
    c = y[:, 0:3]
    theta, phi = y[:, 3], y[:, 4]
    rho = np.where(inv, y[:, 5], 1.0)
    cp, sp, ct, st = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
    m = np.where(inv[:, None], np.stack([cp * st, -sp, cp * ct], axis=1), 0.0)
    d = c - r_wc  # (N, 3)
    v = rho[:, None] * d + m  # a positive multiple of the ray, in W
    if np.ndim(q_wc) == 2:
        if jacobians:
            raise ValueError("Jacobians need one camera pose for all rows")
        Rn = quat_to_matrix(q_wc)  # (N, 3, 3)
        h_c = np.einsum("nij,ni->nj", Rn, v)  # R^T v per row
        xy = h_c[:, :2] / h_c[:, 2:3]
        return cam.normalized_to_pixels(cam.distort(xy)), h_c, None, None
    R = quat_to_matrix(q_wc)
    h_c = v @ R  # R^T v, row-wise
    x_n, y_n = h_c[:, 0] / h_c[:, 2], h_c[:, 1] / h_c[:, 2]
    xy = np.stack([x_n, y_n], axis=1)
    uv = cam.normalized_to_pixels(cam.distort(xy))
    if not jacobians:
        return uv, h_c, None, None
    iz = 1.0 / h_c[:, 2]
    N = y.shape[0]
    J_norm = np.zeros((N, 2, 3))
    J_norm[:, 0, 0] = iz
    J_norm[:, 1, 1] = iz
    J_norm[:, 0, 2] = -x_n * iz
    J_norm[:, 1, 2] = -y_n * iz
    J_hc = np.array([cam.fx, cam.fy])[None, :, None] * (cam.distort_jacobian(xy) @ J_norm)  # (N, 2, 3)
    J_v = J_hc @ R.T  # d uv / d v
    # d(R(qc) v)/dqc for qc = conj(q), then the chain rule through conj: columns 1..3 flip sign
    qn = q_wc / np.linalg.norm(q_wc)
    w, qx, qy, qz = qn[0], -qn[1], -qn[2], -qn[3]
    px, py, pz = v[:, 0], v[:, 1], v[:, 2]
    D = 2.0 * np.stack(
        [
            np.stack([w * px - qz * py + qy * pz, qx * px + qy * py + qz * pz,
                      -qy * px + qx * py + w * pz, -qz * px - w * py + qx * pz], axis=1),
            np.stack([qz * px + w * py - qx * pz, qy * px - qx * py - w * pz,
                      qx * px + qy * py + qz * pz, w * px - qz * py + qy * pz], axis=1),
            np.stack([-qy * px + qx * py + w * pz, qz * px + w * py - qx * pz,
                      -w * px + qz * py - qy * pz, qx * px + qy * py + qz * pz], axis=1),
        ],
        axis=1,
    )  # fmt: skip
    D[:, :, 1:] *= -1.0
    J_pose = np.empty((N, 2, 7))
    J_pose[:, :, 0:3] = -J_v * rho[:, None, None]
    J_pose[:, :, 3:7] = J_hc @ D
    J_y = np.zeros((N, 2, 6))
    J_y[:, :, 0:3] = J_v * rho[:, None, None]
    dm = np.zeros((N, 3, 2))
    dm[:, 0, 0], dm[:, 0, 1] = cp * ct, -sp * st
    dm[:, 1, 1] = -cp
    dm[:, 2, 0], dm[:, 2, 1] = -cp * st, -sp * ct
    J_y[:, :, 3:5] = np.where(inv[:, None, None], J_v @ dm, 0.0)
    J_y[:, :, 5] = np.where(inv[:, None], np.einsum("nij,nj->ni", J_v, d), 0.0)
    return uv, h_c, J_pose, J_y
