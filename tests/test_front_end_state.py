"""The MonoSLAM filter state: covariance bookkeeping against explicit formulas."""

from __future__ import annotations

import numpy as np
import pytest

from mono_slam.datasets.formats.euroc import EUROC_CAM0
from mono_slam.frontend.geometry import constant_velocity, init_from_pixel, inverse_depth_to_xyz
from mono_slam.frontend.state import CAMERA, MonoSlamState, cholesky_solve_parts
from mono_slam.frontend.tracker import TrackerConfig

NOISE = TrackerConfig()  # the noise and the inverse-depth prior the tracker gives the state


def moving_state() -> MonoSlamState:
    s = MonoSlamState.at_rest()
    s.x[7:10] = [0.2, 0.0, 0.1]
    s.x[10:13] = [0.0, 0.1, 0.0]
    rng = np.random.default_rng(0)
    A = rng.normal(size=(CAMERA, CAMERA)) * 0.01
    s.P = A @ A.T + s.P
    return s


def test_predict_matches_the_full_jacobian_form() -> None:
    s = moving_state()
    s.add_feature(np.array([300.0, 200.0]), EUROC_CAM0, NOISE.sigma_pixel, NOISE.rho0, NOISE.sigma_rho)
    x0, P0 = s.x.copy(), s.P.copy()
    s.predict(0.05, NOISE.sigma_accel, NOISE.sigma_alpha)
    _, F, G = constant_velocity(x0[:CAMERA], 0.05)
    n = x0.size
    Ff = np.eye(n)
    Ff[:CAMERA, :CAMERA] = F
    Gf = np.zeros((n, 6))
    Gf[:CAMERA] = G
    Q = np.diag(np.r_[np.full(3, (4.0 * 0.05) ** 2), np.full(3, (6.0 * 0.05) ** 2)])
    np.testing.assert_allclose(s.P, Ff @ P0 @ Ff.T + Gf @ Q @ Gf.T, atol=1e-12)
    np.testing.assert_allclose(s.x[CAMERA:], x0[CAMERA:])  # features do not move


def test_add_feature_augments_the_covariance() -> None:
    s = moving_state()
    P0 = s.P.copy()
    fid = s.add_feature(np.array([100.0, 380.0]), EUROC_CAM0, NOISE.sigma_pixel, NOISE.rho0, NOISE.sigma_rho)
    f = s.feature(fid)
    y, J_pose, J_pix = init_from_pixel(np.array([100.0, 380.0]), s.r, s.q, EUROC_CAM0)
    np.testing.assert_allclose(s.x[f.offset :], y)
    J = np.zeros((6, CAMERA))
    J[:, :7] = J_pose
    expected = J @ P0 @ J.T + J_pix @ J_pix.T
    expected[5, 5] += 0.5**2
    np.testing.assert_allclose(s.P[f.offset :, f.offset :], expected, atol=1e-12)
    np.testing.assert_allclose(s.P[f.offset :, :CAMERA], J @ P0, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(s.P) > -1e-12)


def test_conversion_keeps_the_pixel_and_transforms_the_covariance() -> None:
    s = moving_state()
    a = s.add_feature(np.array([300.0, 200.0]), EUROC_CAM0, NOISE.sigma_pixel, NOISE.rho0, NOISE.sigma_rho)
    b = s.add_feature(np.array([500.0, 300.0]), EUROC_CAM0, NOISE.sigma_pixel, NOISE.rho0, NOISE.sigma_rho)
    o = s.feature(a).offset
    s.x[o + 5] = 0.4  # pretend it has been estimated
    uv_before, _ = s.predict_pixel(a, EUROC_CAM0)
    uv_b_before, _ = s.predict_pixel(b, EUROC_CAM0)
    P_before, y = s.P.copy(), s.x[o : o + 6].copy()
    s.to_xyz(a)
    assert s.feature(a).kind == "xyz" and s.x.size == CAMERA + 3 + 6 and s.feature(b).offset == CAMERA + 3
    np.testing.assert_allclose(s.predict_pixel(a, EUROC_CAM0)[0], uv_before, atol=1e-9)
    np.testing.assert_allclose(s.predict_pixel(b, EUROC_CAM0)[0], uv_b_before, atol=1e-12)
    _, J6 = inverse_depth_to_xyz(y)
    np.testing.assert_allclose(s.P[o : o + 3, o : o + 3], J6 @ P_before[o : o + 6, o : o + 6] @ J6.T, atol=1e-12)
    s.remove(b)
    assert [f.id for f in s.features] == [a] and s.x.size == CAMERA + 3


def test_measurement_jacobian_against_finite_differences() -> None:
    s = moving_state()
    fid = s.add_feature(np.array([250.0, 120.0]), EUROC_CAM0, NOISE.sigma_pixel, NOISE.rho0, NOISE.sigma_rho)
    s.x[s.feature(fid).offset + 5] = 0.3
    s.predict(0.05, NOISE.sigma_accel, NOISE.sigma_alpha)
    _, H = s.predict_pixel(fid, EUROC_CAM0)
    num = np.zeros_like(H)
    h = 1e-6
    for i in range(s.x.size):
        if 3 <= i < 7:
            continue  # quaternion: checked on the tangent in test_front_end_geometry
        x0 = s.x.copy()
        s.x[i] += h
        up = s.predict_pixel(fid, EUROC_CAM0)[0]
        s.x[i] -= 2 * h
        down = s.predict_pixel(fid, EUROC_CAM0)[0]
        s.x = x0
        num[:, i] = (up - down) / (2 * h)
    cols = [i for i in range(s.x.size) if not 3 <= i < 7]
    np.testing.assert_allclose(H[:, cols], num[:, cols], atol=1e-4)


def test_update_equals_a_textbook_kalman_update() -> None:
    s = moving_state()
    fid = s.add_feature(np.array([250.0, 120.0]), EUROC_CAM0, NOISE.sigma_pixel, NOISE.rho0, NOISE.sigma_rho)
    uv, H = s.predict_pixel(fid, EUROC_CAM0)
    R = np.eye(2)
    x0, P0 = s.x.copy(), s.P.copy()
    z = uv + np.array([0.5, -0.3])
    nis = s.update(z - uv, H, R)
    S = H @ P0 @ H.T + R
    K = P0 @ H.T @ np.linalg.inv(S)
    x_ref = x0 + K @ (z - uv)
    x_ref[3:7] /= np.linalg.norm(x_ref[3:7])
    np.testing.assert_allclose(s.x, x_ref, atol=1e-10)
    np.testing.assert_allclose(s.P, (np.eye(x0.size) - K @ H) @ P0, atol=1e-10)
    assert nis == pytest.approx((z - uv) @ np.linalg.solve(S, z - uv))


def test_batch_projection_equals_the_per_feature_reference() -> None:
    s = moving_state()
    for uv in ([300.0, 200.0], [500.0, 300.0], [100.0, 380.0], [650.0, 60.0]):
        s.add_feature(np.array(uv), EUROC_CAM0, NOISE.sigma_pixel, NOISE.rho0, NOISE.sigma_rho)
    s.x[s.feature(1).offset + 5] = 0.4
    s.to_xyz(1)
    s.x[s.feature(2).offset + 5] = 0.25
    s.predict(0.05, NOISE.sigma_accel, NOISE.sigma_alpha)
    proj = s.project_batch(EUROC_CAM0)
    sel = np.arange(len(s.features))
    H_dense = s.dense_rows(proj, sel)
    R = np.eye(2) * 1.5
    S = s.innovation_covariances(proj, sel, R)
    PHt = s.gain_columns(proj, sel)
    for k, f in enumerate(s.features):
        uv, H = s.predict_pixel(f.id, EUROC_CAM0)
        np.testing.assert_allclose(proj.uv[k], uv, atol=1e-9)
        np.testing.assert_allclose(H_dense[2 * k : 2 * k + 2], H, atol=1e-9)
        np.testing.assert_allclose(S[k], H @ s.P @ H.T + R, atol=1e-9)
        np.testing.assert_allclose(PHt[k], s.P @ H.T, atol=1e-12)
    uv_only = s.project_batch(EUROC_CAM0, jacobians=False)
    np.testing.assert_allclose(uv_only.uv, proj.uv)


def test_expanded_joseph_update_equals_the_factored_form_for_any_gain() -> None:
    s = moving_state()
    fid = s.add_feature(np.array([250.0, 120.0]), EUROC_CAM0, NOISE.sigma_pixel, NOISE.rho0, NOISE.sigma_rho)
    _uv, H = s.predict_pixel(fid, EUROC_CAM0)
    R = np.eye(2) * 0.7
    P0 = s.P.copy()
    s.update(np.array([0.2, 0.1]), H, R)
    K = P0 @ H.T @ np.linalg.inv(H @ P0 @ H.T + R)
    IKH = np.eye(P0.shape[0]) - K @ H
    np.testing.assert_allclose(s.P, IKH @ P0 @ IKH.T + K @ R @ K.T, atol=1e-10)
    assert np.all(np.linalg.eigvalsh(s.P) > -1e-10)


def test_sparse_feature_update_equals_the_dense_one_and_remove_many_equals_remove() -> None:
    a, b = moving_state(), moving_state()
    for s in (a, b):
        for uv in ([300.0, 200.0], [500.0, 300.0], [100.0, 380.0]):
            s.add_feature(np.array(uv), EUROC_CAM0, NOISE.sigma_pixel, NOISE.rho0, NOISE.sigma_rho)
        s.x[s.feature(1).offset + 5] = 0.4
        s.to_xyz(1)
    proj = a.project_batch(EUROC_CAM0)
    sel = np.array([0, 1, 2])
    R = np.eye(6) * 0.8
    r = np.array([0.3, -0.2, 0.1, 0.4, -0.5, 0.2])
    nis_a = a.update_features(r, proj, sel, R)
    nis_b = b.update(r, b.dense_rows(proj, sel), R)
    np.testing.assert_allclose(a.x, b.x, atol=1e-12)
    np.testing.assert_allclose(a.P, b.P, atol=1e-12)
    assert nis_a == pytest.approx(nis_b, rel=1e-10)
    b.x, b.P = a.x.copy(), a.P.copy()
    a.remove_many([0, 2])
    b.remove(0)
    b.remove(2)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.P, b.P)
    assert [(f.id, f.offset) for f in a.features] == [(f.id, f.offset) for f in b.features]


def test_observers_get_the_point_the_tracker_uses_even_at_infinity() -> None:
    """One inverse-depth-to-point conversion: ``points()`` (observers: the back end, the
    recording) clamps rho as the tracker's ``point()`` does, so a feature whose inverse depth
    went through zero is a far point in front of the camera, not one behind it."""
    from mono_slam.frontend.state import MIN_RHO

    s = MonoSlamState.at_rest()
    fid = s.add_feature(np.array([300.0, 200.0]), EUROC_CAM0, NOISE.sigma_pixel, NOISE.rho0, NOISE.sigma_rho)
    f = s.feature(fid)
    s.x[f.offset + 5] = -0.05  # an update pushed rho through zero
    p = s.points()[0]
    np.testing.assert_array_equal(p, s.point(f))
    c = s.x[f.offset : f.offset + 3]
    assert np.linalg.norm(p - c) == pytest.approx(1.0 / MIN_RHO)
    assert p[2] > c[2]  # in front of the first view (its ray looks along +z)


@pytest.mark.parametrize(("m", "n"), [(2, 19), (14, 100), (60, 253)])
def test_the_update_s_triangular_solves_are_scipy_s_to_the_bit(m: int, n: int) -> None:
    """The update's solves with the Cholesky factor skip scipy's per-call validation and call
    its LAPACK routine as it does, so they must give its numbers exactly (a different routine
    or layout would differ in the last bits, and the trajectories would no longer be the
    same); a singular factor is refused."""
    from scipy.linalg import LinAlgError, solve_triangular

    rng = np.random.default_rng(m)
    A = rng.normal(size=(m, m))
    L = np.linalg.cholesky(A @ A.T + m * np.eye(m))
    PHt, r = rng.normal(size=(n, m)), rng.normal(size=m)
    KL = solve_triangular(L, PHt.T, lower=True).T
    np.testing.assert_array_equal(cholesky_solve_parts(L, PHt.T, transpose=False).T, KL)
    np.testing.assert_array_equal(cholesky_solve_parts(L, r, transpose=False), solve_triangular(L, r, lower=True))
    np.testing.assert_array_equal(cholesky_solve_parts(L, KL.T, transpose=True).T,
                                  solve_triangular(L.T, KL.T, lower=False).T)  # fmt: skip
    L[m // 2, m // 2] = 0.0
    with pytest.raises(LinAlgError):
        cholesky_solve_parts(L, r, transpose=False)


def test_an_update_with_a_residual_that_is_not_finite_is_refused() -> None:
    state = MonoSlamState.at_rest()
    x, P = state.x.copy(), state.P.copy()
    H = np.zeros((2, state.x.size))
    H[0, 0] = H[1, 1] = 1.0
    with pytest.raises(ValueError, match="not finite"):
        state.update(np.array([np.nan, 0.0]), H, np.eye(2))
    np.testing.assert_array_equal(state.x, x)
    np.testing.assert_array_equal(state.P, P)
