"""The four estimators: closed forms, cross-checks between formulations, consistency."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scale.filters import FILTERS, Measurement, SVSFParams, make_filter
from scale.filters.asvsf import ASVSF
from scale.filters.ekf import EKF
from scale.filters.svsf import SVSF
from scale.filters.svsf_ekf import SVSFEKF
from scale.kalman import weighted_pinv
from scale.model import H_IMU, H_VISION, predict_state, process_jacobian

EQUAL_TOL = 1e-10


def random_spd(rng: np.random.Generator, n: int, scale: float = 1.0) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T + n * np.eye(n))


def textbook_kf(x, P, z, H, R):  # type: ignore[no-untyped-def]
    """The textbook linear Kalman update (short covariance form)."""
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    return x + K @ (z - H @ x), (np.eye(len(x)) - K @ H) @ P


def test_registry_has_the_four_filters() -> None:
    assert list(FILTERS) == ["ekf", "svsf", "svsf-ekf", "asvsf"]
    assert all(make_filter(n).name == n for n in FILTERS)
    with pytest.raises(ValueError, match="unknown filter"):
        make_filter("ukf")


def test_ekf_equals_a_textbook_kalman_filter_on_a_linear_system() -> None:
    rng = np.random.default_rng(0)
    n, m = 6, 3
    F = np.eye(n) + 0.05 * rng.normal(size=(n, n))
    Q = random_spd(rng, n, 1e-3)
    H = rng.normal(size=(m, n))
    R = random_spd(rng, m, 1e-2)
    ekf = EKF()
    x_true = rng.normal(size=n)
    x1 = x2 = np.zeros(n)
    P1 = P2 = np.eye(n)
    for _ in range(100):
        x_true = F @ x_true + rng.multivariate_normal(np.zeros(n), Q)
        z = H @ x_true + rng.multivariate_normal(np.zeros(m), R)
        x1, P1 = F @ x1, F @ P1 @ F.T + Q
        x2, P2 = F @ x2, F @ P2 @ F.T + Q
        r = ekf.correct(x1, P1, Measurement("s", z, H, R))
        x1, P1 = r.Y, r.P
        x2, P2 = textbook_kf(x2, P2, z, H, R)
    np.testing.assert_allclose(x1, x2, atol=EQUAL_TOL, rtol=0)
    np.testing.assert_allclose(P1, P2, atol=EQUAL_TOL, rtol=0)


def _prior(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    Y = rng.normal(size=16)
    Y[15] = 1.0
    P = random_spd(rng, 16, 1e-3)
    R = np.diag(rng.uniform(0.5, 2.0, 6) * 1e-4)
    return Y, P, R


def test_asvsf_gain_is_the_kalman_gain_inside_its_boundary_layer() -> None:
    rng = np.random.default_rng(1)
    Y, P, R = _prior(rng)
    asvsf, ekf = ASVSF(), EKF()
    # a large previous posterior error widens A, and so the layer: a small innovation is inside
    asvsf._e_post["vision"] = np.full(6, 1.0)
    z = H_VISION @ Y + 1e-3 * rng.normal(size=6)
    m = Measurement("vision", z, H_VISION, R)
    ra, re = asvsf.correct(Y, P, m), ekf.correct(Y, P, m)
    assert not ra.saturated.any()
    np.testing.assert_allclose(ra.Y, re.Y, atol=EQUAL_TOL, rtol=0)
    np.testing.assert_allclose(ra.P, re.P, atol=EQUAL_TOL, rtol=0)


def test_asvsf_saturates_outside_its_layer_and_stays_bounded() -> None:
    rng = np.random.default_rng(2)
    Y, _, R = _prior(rng)
    # strongly correlated measured states: the Kalman correction of a component can
    # exceed its own innovation, which is where the optimal layer saturates
    rows = np.array([0, 1, 2, 9, 10, 11])
    P = 1e-4 * np.eye(16)
    P[np.ix_(rows, rows)] += 1e-2
    asvsf = ASVSF()
    asvsf._e_post["vision"] = np.full(6, 1e-3)
    e = np.array([0.5, -0.01, 0.02, 0.01, -0.02, 0.01])
    r = asvsf.correct(Y, P, Measurement("vision", H_VISION @ Y + e, H_VISION, R))
    assert r.saturated.any()
    A = np.abs(e) + 0.5 * 1e-3
    assert np.all(np.abs(H_VISION @ (r.Y - Y)) <= A + 1e-12)
    assert r.boundary_layer.shape == (6, 6)  # the full Psi_opt


@pytest.mark.parametrize("cls", [SVSF, SVSFEKF])
def test_svsf_corrections_are_bounded_by_A(cls) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(3)
    for _ in range(20):
        Y, P, R = _prior(rng)
        f = cls(SVSFParams(gamma=0.5))
        prev = np.abs(rng.normal(0, 0.01, 6))
        f._e_post["imu"] = prev
        e = rng.normal(0, 0.2, 6)
        r = f.correct(Y, P, Measurement("imu", H_IMU @ Y + e, H_IMU, R))
        A = np.abs(e) + 0.5 * prev
        assert np.all(np.abs(H_IMU @ (r.Y - Y)) <= A + 1e-12)
        assert np.all(np.isfinite(r.P)) and np.allclose(r.P, r.P.T)


def test_combined_equals_the_ekf_when_every_innovation_is_inside_the_layer() -> None:
    rng = np.random.default_rng(4)
    Y, P, R = _prior(rng)
    psi = 3.0 * np.sqrt(np.diag(R))
    z = H_IMU @ Y + 0.5 * psi * rng.uniform(-1, 1, 6)
    m = Measurement("imu", z, H_IMU, R)
    rc, re = SVSFEKF().correct(Y, P, m), EKF().correct(Y, P, m)
    assert not rc.saturated.any()
    np.testing.assert_allclose(rc.Y, re.Y, atol=EQUAL_TOL, rtol=0)
    np.testing.assert_allclose(rc.P, re.P, atol=EQUAL_TOL, rtol=0)


def test_weighted_pseudo_inverse() -> None:
    rng = np.random.default_rng(5)
    P = random_spd(rng, 16)
    Hp = weighted_pinv(P, H_VISION)
    np.testing.assert_allclose(H_VISION @ Hp, np.eye(6), atol=1e-12)
    H_square = rng.normal(size=(4, 4))
    np.testing.assert_allclose(weighted_pinv(random_spd(rng, 4), H_square), np.linalg.inv(H_square), atol=1e-9)


def test_svsf_handles_an_exactly_zero_innovation() -> None:
    rng = np.random.default_rng(6)
    Y, P, R = _prior(rng)
    r = SVSF().correct(Y, P, Measurement("vision", H_VISION @ Y, H_VISION, R))
    np.testing.assert_array_equal(r.Y, Y)
    assert np.all(np.isfinite(r.P))


def test_process_jacobian_against_finite_differences() -> None:
    rng = np.random.default_rng(7)
    Y = rng.normal(size=16)
    Y[15] = 0.7
    T, h = 0.013, 1e-6
    F = process_jacobian(Y, T)
    num = np.empty((16, 16))
    for j in range(16):
        d = np.zeros(16)
        d[j] = h
        num[:, j] = (predict_state(Y + d, T) - predict_state(Y - d, T)) / (2 * h)
    np.testing.assert_allclose(F, num, atol=1e-8)


def test_ekf_nees_and_nis_are_consistent_on_a_linear_gaussian_simulation() -> None:
    """Average NEES ~ chi2(n)/n and NIS ~ chi2(m)/m over many runs (95 % bounds)."""
    rng = np.random.default_rng(8)
    n, m, runs, steps = 4, 2, 60, 40
    T = 0.1
    F = np.block([[np.eye(2), T * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    Q = np.block([[T**3 / 3 * np.eye(2), T**2 / 2 * np.eye(2)], [T**2 / 2 * np.eye(2), T * np.eye(2)]]) * 0.5
    H = np.hstack([np.eye(2), np.zeros((2, 2))])
    R = 0.05 * np.eye(2)
    nees, nis = np.zeros(steps), np.zeros(steps)
    ekf = EKF()
    for _ in range(runs):
        P = np.eye(n)
        x_true = rng.multivariate_normal(np.zeros(n), P)
        x = np.zeros(n)
        for k in range(steps):
            x_true = F @ x_true + rng.multivariate_normal(np.zeros(n), Q)
            x, P = F @ x, F @ P @ F.T + Q
            r = ekf.correct(x, P, Measurement("s", H @ x_true + rng.multivariate_normal(np.zeros(m), R), H, R))
            x, P = r.Y, r.P
            err = x_true - x
            nees[k] += err @ np.linalg.solve(P, err)
            nis[k] += r.nis
    from scipy.stats import chi2

    lo_n, hi_n = chi2.ppf([0.025, 0.975], runs * n) / runs
    lo_m, hi_m = chi2.ppf([0.025, 0.975], runs * m) / runs
    assert np.mean((nees / runs >= lo_n) & (nees / runs <= hi_n)) > 0.85
    assert np.mean((nis / runs >= lo_m) & (nis / runs <= hi_m)) > 0.85


def test_angle_innovations_wrap() -> None:
    Y = np.zeros(16)
    Y[15] = 1.0
    Y[11] = np.pi - 0.01
    z = np.zeros(6)
    z[5] = -np.pi + 0.01
    m = Measurement("vision", z, H_VISION, np.eye(6) * 1e-4, np.array([False, False, False, True, True, True]))
    assert m.residual(Y)[5] == pytest.approx(0.02)


def test_rotation_helpers_match_scipy() -> None:
    from scale.model import euler_rate_matrix, rotation_nv

    phi = np.array([0.1, -0.3, 2.0])
    ref = Rotation.from_euler("ZYX", phi[::-1]).as_matrix()
    np.testing.assert_allclose(rotation_nv(phi), ref, atol=1e-12)
    # Euler rates: d/dt of the ZYX angles of R(t) with body rate w
    w = np.array([0.2, -0.1, 0.4])
    h = 1e-6
    R1 = Rotation.from_matrix(ref) * Rotation.from_rotvec(w * h)
    num = (R1.as_euler("ZYX")[::-1] - phi) / h
    np.testing.assert_allclose(euler_rate_matrix(phi) @ w, num, atol=1e-5)
