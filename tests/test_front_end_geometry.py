"""The inverse-depth geometry of the front end: closed forms and Jacobians against finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mono_slam.datasets.formats.euroc import EUROC_CAM0
from mono_slam.frontend.geometry import (
    d_rotate_dq,
    init_from_pixel,
    inverse_depth_to_xyz,
    linearity_index,
    matrix_to_quat,
    project_inverse_depth,
    project_point,
    quat_to_matrix,
)

FD_TOL = 1e-5


def numeric_jacobian(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:  # type: ignore[no-untyped-def]
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = h
        cols.append((f(x + d) - f(x - d)) / (2 * h))
    return np.stack(cols, axis=-1)


def pose(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_quat()[[3, 0, 1, 2]]
    return rng.normal(0, 1, 3), q


def test_quaternion_matrix_matches_scipy_and_its_derivative() -> None:
    _r, q = pose(0)
    np.testing.assert_allclose(quat_to_matrix(q), Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix(), atol=1e-12)
    p = np.array([0.3, -1.2, 2.0])
    poly = lambda qq: quat_to_matrix(qq) @ p * (qq @ qq)  # noqa: E731 - the unnormalised polynomial
    np.testing.assert_allclose(d_rotate_dq(q, p), numeric_jacobian(poly, q), atol=FD_TOL)


def test_inverse_depth_and_xyz_forms_project_to_the_same_pixel() -> None:
    r, q = pose(1)
    y = np.array([0.2, -0.1, 0.4, 0.3, -0.2, 0.25])
    p, _ = inverse_depth_to_xyz(y)
    uv_id = project_inverse_depth(y, r, q, EUROC_CAM0)[0]
    uv_xyz = project_point(p, r, q, EUROC_CAM0)[0]
    np.testing.assert_allclose(uv_id, uv_xyz, atol=1e-9)


def test_initialised_feature_reprojects_onto_its_pixel_at_any_depth() -> None:
    r, q = pose(2)
    uv = np.array([120.0, 400.0])  # the distorted periphery
    y, _, _ = init_from_pixel(uv, r, q, EUROC_CAM0)
    for rho in (1e-6, 0.1, 2.0):
        y2 = y.copy()
        y2[5] = rho
        np.testing.assert_allclose(project_inverse_depth(y2, r, q, EUROC_CAM0)[0], uv, atol=1e-6)


def test_jacobians_against_finite_differences() -> None:
    r, q = pose(3)
    y = np.array([0.2, -0.1, 0.4, 0.3, -0.2, 0.25])
    _, J_pose, J_y, _ = project_inverse_depth(y, r, q, EUROC_CAM0)
    xq = np.concatenate([r, q])
    f_pose = lambda v: project_inverse_depth(y, v[:3], v[3:], EUROC_CAM0)[0]  # noqa: E731
    # q is normalised inside: compare on the tangent of unit quaternions, i.e. d/dq of f(q/|q|)
    num = numeric_jacobian(f_pose, xq)
    P_tan = np.eye(4) - np.outer(q, q)  # directions that keep |q| = 1 to first order
    np.testing.assert_allclose(J_pose[:, :3], num[:, :3], atol=FD_TOL)
    np.testing.assert_allclose(J_pose[:, 3:] @ P_tan, num[:, 3:] @ P_tan, atol=FD_TOL)
    np.testing.assert_allclose(
        J_y, numeric_jacobian(lambda v: project_inverse_depth(v, r, q, EUROC_CAM0)[0], y), atol=FD_TOL
    )
    p, J_conv = inverse_depth_to_xyz(y)
    np.testing.assert_allclose(J_conv, numeric_jacobian(lambda v: inverse_depth_to_xyz(v)[0], y), atol=FD_TOL)
    _, _J_pose_p, J_p, _ = project_point(p, r, q, EUROC_CAM0)
    np.testing.assert_allclose(J_p, numeric_jacobian(lambda v: project_point(v, r, q, EUROC_CAM0)[0], p), atol=FD_TOL)
    uv = np.array([400.0, 150.0])
    _, J_ip, J_pix = init_from_pixel(uv, r, q, EUROC_CAM0)
    f_init_pose = lambda v: init_from_pixel(uv, v[:3], v[3:], EUROC_CAM0)[0]  # noqa: E731
    num = numeric_jacobian(f_init_pose, xq)
    np.testing.assert_allclose(J_ip[:, :3], num[:, :3], atol=FD_TOL)
    np.testing.assert_allclose(J_ip[:, 3:] @ P_tan, num[:, 3:] @ P_tan, atol=FD_TOL)
    np.testing.assert_allclose(
        J_pix, numeric_jacobian(lambda v: init_from_pixel(v, r, q, EUROC_CAM0)[0], uv, 1e-4), atol=1e-6
    )


def test_linearity_index_falls_with_parallax() -> None:
    y = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.25])  # a point 4 m ahead of the first camera
    P = np.diag([0, 0, 0, 0, 0, 0.02**2])
    far_from_baseline = linearity_index(y, P, np.array([0.0, 0.0, 0.0]))
    with_baseline = linearity_index(y, P, np.array([2.0, 0.0, 2.0]))
    assert far_from_baseline > with_baseline
    assert with_baseline == pytest.approx(4 * (0.02 / 0.0625) / np.hypot(2, 2) * abs(np.cos(np.pi / 4)), rel=1e-9)


def test_motion_model_against_scipy_and_finite_differences() -> None:
    from mono_slam.frontend.geometry import constant_velocity, quat_from_rotvec, quat_multiply

    r, q = pose(4)
    x = np.concatenate([r, q, [0.3, -0.2, 0.1], [0.4, -0.6, 0.9]])
    dt = 0.05
    xn, F, G = constant_velocity(x, dt)
    R_expected = Rotation.from_quat(q[[1, 2, 3, 0]]) * Rotation.from_rotvec(x[10:13] * dt)
    np.testing.assert_allclose(quat_to_matrix(xn[3:7]), R_expected.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(xn[0:3], r + x[7:10] * dt)
    np.testing.assert_allclose(F, numeric_jacobian(lambda v: constant_velocity(v, dt)[0], x), atol=FD_TOL)

    def with_noise(n: np.ndarray) -> np.ndarray:
        y = x.copy()
        y[7:10] += n[0:3]
        y[10:13] += n[3:6]
        return constant_velocity(y, dt)[0]

    np.testing.assert_allclose(G, numeric_jacobian(with_noise, np.zeros(6)), atol=FD_TOL)
    t = np.array([1e-10, -2e-10, 0.0])
    _, J0 = quat_from_rotvec(t)
    np.testing.assert_allclose(
        J0, numeric_jacobian(lambda v: quat_from_rotvec(v)[0], np.array([1e-3, 0, 0])), atol=1e-3
    )
    a, b = Rotation.random(random_state=1), Rotation.random(random_state=2)
    qa, qb = a.as_quat()[[3, 0, 1, 2]], b.as_quat()[[3, 0, 1, 2]]
    np.testing.assert_allclose(quat_to_matrix(quat_multiply(qa, qb)), (a * b).as_matrix(), atol=1e-12)


def test_matrix_to_quat_inverts_quat_to_matrix() -> None:
    for R in Rotation.random(20, random_state=4).as_matrix():
        q = matrix_to_quat(R)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12
        np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-12)
