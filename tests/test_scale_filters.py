"""The four estimators: closed forms, cross-checks between formulations, consistency."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mono_slam.datasets.errors import InputError
from mono_slam.scale.filters import FILTERS, Measurement, SVSFParams, make_filter, paper_filters
from mono_slam.scale.filters.asvsf import ASVSF
from mono_slam.scale.filters.ekf import EKF
from mono_slam.scale.filters.svsf import SVSF
from mono_slam.scale.filters.svsf_ekf import SVSFEKF
from mono_slam.scale.kalman import weighted_pinv
from mono_slam.scale.model import H_IMU, H_VISION, predict_state, process_jacobian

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
    assert list(FILTERS) == ["ekf", "svsf", "svsf-ekf", "asvsf", "fixed-lag"]
    assert paper_filters() == ["ekf", "svsf", "svsf-ekf", "asvsf"]
    assert all(make_filter(n).name == n for n in FILTERS)
    with pytest.raises(InputError, match="unknown filter"):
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


def _diagonal_prior(p_sigma: float, r_sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A prior whose measured block is diagonal: S = H P H^T + R is diagonal."""
    Y = np.zeros(16)
    Y[15] = 1.0
    return Y, p_sigma**2 * np.eye(16), r_sigma**2 * np.eye(6)


def test_asvsf_is_the_ekf_when_every_component_is_inside_its_bound() -> None:
    rng = np.random.default_rng(1)
    Y, P, R = _prior(rng)
    P = P + 1e-2 * np.eye(16)  # the prior dominates R: S (H P H^T)^-1 ~ I, Psi_opt ~ diag(A)
    z = H_VISION @ Y + 1e-3 * rng.normal(size=6)  # a tenth of a sigma of R
    m = Measurement("vision", z, H_VISION, R)
    asvsf = ASVSF()
    ra, re = asvsf.correct(Y, P, m), EKF().correct(Y, P, m)
    assert np.all(np.diag(ra.boundary_layer) < asvsf.psi_max(m)) and not ra.saturated.any()
    np.testing.assert_allclose(ra.Y, re.Y, atol=EQUAL_TOL, rtol=0)
    np.testing.assert_allclose(ra.P, re.P, atol=EQUAL_TOL, rtol=0)


def test_asvsf_is_the_svsf_with_its_bound_when_every_component_is_beyond_it() -> None:
    rng = np.random.default_rng(2)
    Y, P, R = _prior(rng)
    P = 1e-8 * np.eye(16)  # a confident prior: S (H P H^T)^-1 is large, so is Psi_opt
    z = H_VISION @ Y + 2.0 * np.sqrt(np.diag(R)) * rng.choice([-1.0, 1.0], 6)
    m = Measurement("vision", z, H_VISION, R)
    asvsf, svsf = ASVSF(SVSFParams(psi_max_sigmas=5.0)), SVSF(SVSFParams(psi_sigmas=5.0))
    for f in (asvsf, svsf):  # the same previous posterior error
        f._e_post["vision"] = np.full(6, 1e-3)
    ra, rs = asvsf.correct(Y, P, m), svsf.correct(Y, P, m)
    assert np.all(np.diag(ra.boundary_layer) > asvsf.psi_max(m)) and ra.saturated.all()
    np.testing.assert_allclose(ra.Y, rs.Y, atol=EQUAL_TOL, rtol=0)
    np.testing.assert_allclose(ra.P, rs.P, atol=EQUAL_TOL, rtol=0)


def test_asvsf_correction_is_continuous_where_a_component_crosses_its_bound() -> None:
    """For a diagonal S, (Psi_opt)_jj = (S_jj / HPH_jj) A_j: find the innovation of component
    0 at which it meets psi_max and compare the corrections just inside and just beyond."""
    Y, P, R = _diagonal_prior(0.01, 0.01)  # S / HPH = 2 on every component
    params = SVSFParams(psi_max_sigmas=3.0)
    e_post = np.full(6, 0.002)
    psi_max = 3.0 * 0.01
    e_switch = psi_max / 2.0 - params.gamma * e_post[0]  # 2 (|e| + gamma |e_post|) = psi_max
    corrections = []
    for e0 in (e_switch * (1 - 1e-9), e_switch * (1 + 1e-9)):
        f = ASVSF(params)
        f._e_post["vision"] = e_post
        e = np.array([e0, 0.001, -0.001, 0.001, 0.0005, -0.0005])
        r = f.correct(Y, P, Measurement("vision", H_VISION @ Y + e, H_VISION, R))
        corrections.append((r.Y - Y, r.saturated[0]))
    (inside, sat_in), (beyond, sat_out) = corrections
    assert not sat_in and sat_out
    np.testing.assert_allclose(inside, beyond, atol=1e-10, rtol=0)
    assert np.abs(inside).max() > 1e-3  # a real correction, not two zeros


def test_asvsf_differs_from_the_ekf_on_a_run_and_counts_its_switches() -> None:
    from mono_slam.eval.paper.simulation import simulate_run
    from mono_slam.scale.config import ScaleConfig
    from mono_slam.scale.estimate import estimate_scale

    sim = simulate_run(20.0, seed=1)
    h = estimate_scale(sim.poses, sim.imu, sim.bTc, ["ekf", "asvsf"], ScaleConfig()).histories
    assert 0.0 < h["asvsf"].saturated_fraction < 0.2
    assert np.max(np.abs(h["asvsf"].scale - h["ekf"].scale)) > 1e-6


def test_asvsf_corrections_stay_bounded_by_A() -> None:
    rng = np.random.default_rng(2)
    Y, _, R = _prior(rng)
    # strongly correlated measured states: the Kalman correction of a component can
    # exceed its own innovation, which is where eq. (38)'s saturation acts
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


def test_combined_readings_inside_and_outside_the_layer() -> None:
    """``ekf-inside``: the EKF inside; ``pi-weighted``: Pi EKF + (1 - Pi) SVSF inside, the SVSF
    force outside. Diagonal S, so each component's correction is its own."""
    Y, P, R = _diagonal_prior(0.01, 0.01)
    psi = 3.0 * 0.01
    e = np.array([0.5 * psi, -0.2 * psi, 2.0 * psi, -4.0 * psi, 0.1 * psi, 0.0])
    m = Measurement("imu", H_IMU @ Y + e, H_IMU, R)
    d_kf = 0.5 * e  # H P H^T S^-1 e with S = 2 H P H^T
    A = np.abs(e)  # no previous posterior error
    d_svsf = A * np.clip(e / psi, -1, 1)
    outside = np.abs(e) > psi
    expected = {
        "ekf-inside": np.where(outside, np.clip(0.9 * d_kf + 0.1 * d_svsf, -A, A), d_kf),
        "pi-weighted": np.where(outside, d_svsf, 0.9 * d_kf + 0.1 * d_svsf),
    }
    for reading, delta in expected.items():
        r = SVSFEKF(SVSFParams(combined=reading)).correct(Y, P, m)  # type: ignore[arg-type]
        np.testing.assert_allclose(H_IMU @ (r.Y - Y), delta, atol=1e-12, rtol=0)
        np.testing.assert_array_equal(r.saturated, outside)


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
    from mono_slam.scale.model import euler_rate_matrix, rotation_nv

    phi = np.array([0.1, -0.3, 2.0])
    ref = Rotation.from_euler("ZYX", phi[::-1]).as_matrix()
    np.testing.assert_allclose(rotation_nv(phi), ref, atol=1e-12)
    # Euler rates: d/dt of the ZYX angles of R(t) with body rate w
    w = np.array([0.2, -0.1, 0.4])
    h = 1e-6
    R1 = Rotation.from_matrix(ref) * Rotation.from_rotvec(w * h)
    num = (R1.as_euler("ZYX")[::-1] - phi) / h
    np.testing.assert_allclose(euler_rate_matrix(phi) @ w, num, atol=1e-5)
