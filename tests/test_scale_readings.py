"""The paper's literal reading of the SVSF family (H = I16, the scale measured from the INS)."""

from __future__ import annotations

import numpy as np
import pytest

from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.eval.paper.slambox import constant_scale
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.estimate import estimate_scale, fusion_inputs
from mono_slam.scale.filters import Measurement, SVSFParams, make_filter
from mono_slam.scale.frames import align_frames
from mono_slam.scale.model import H_VISION, VISION_ROWS
from mono_slam.scale.pseudo import scale_pseudo_measurements

LITERAL = SVSFParams(pseudo_inverse="moore-penrose")


def _pseudo(noise: bool, lam: float, sigma_position: float) -> tuple[np.ndarray, np.ndarray]:
    sim = simulate_run(30.0, 1, constant_scale(lam), imu_noise=noise, sigma_position=sigma_position)
    al = align_frames(sim.poses, sim.imu.timestamps_ns, sim.imu.gyro, sim.imu.accel, sim.bTc)
    inp = fusion_inputs(al, sim.poses, sim.imu)
    return scale_pseudo_measurements(inp.vision_t, inp.vision_z[:, :3], inp.vision_z[:, 3:], inp.imu_t,
                                     inp.imu_accel_v, 0.01 / lam, 0.028)  # fmt: skip


@pytest.mark.parametrize("lam", [1.0, 2.5])
def test_ins_scale_pseudo_measurement_recovers_a_known_scale(lam: float) -> None:
    """Noise-free IMU and poses: what is left is the model's own error (the 6.5 cm lever arm
    the paper ignores, attitude interpolation), within 2 % at the median."""
    z, sigma = _pseudo(False, lam, 1e-6)
    ok = np.isfinite(z)
    assert 0.7 < ok.mean() < 1.0  # no measurement at rest, nor in the first window
    assert np.median(z[ok]) == pytest.approx(lam, rel=0.02)
    assert np.all(sigma[ok] > 0)


def test_ins_scale_pseudo_measurement_sigma_is_of_the_right_size() -> None:
    z, sigma = _pseudo(True, 1.0, 0.01)
    ok = np.isfinite(z)
    normalised = (z[ok] - 1.0) / sigma[ok]
    assert 0.5 < np.std(normalised) < 3.0  # consistent within the unmodelled lever arm
    assert np.mean(np.abs(normalised) < 3.0) > 0.8


def test_literal_reading_corrects_each_measured_state_by_its_own_component() -> None:
    rng = np.random.default_rng(3)
    Y = rng.normal(size=16)
    Y[15] = 1.0
    A = rng.normal(size=(16, 16))
    P = 1e-3 * (A @ A.T + 16 * np.eye(16))  # every state correlated with every other
    R = 1e-4 * np.eye(6)
    z = H_VISION @ Y + 0.05 * rng.normal(size=6)
    for name in ("svsf", "svsf-ekf", "asvsf"):
        literal = make_filter(name, LITERAL).correct(Y, P, Measurement("vision", z, H_VISION, R))
        weighted = make_filter(name).correct(Y, P, Measurement("vision", z, H_VISION, R))
        unmeasured = np.setdiff1d(np.arange(16), VISION_ROWS)
        np.testing.assert_array_equal(literal.Y[unmeasured], Y[unmeasured])
        assert np.abs(weighted.Y[unmeasured] - Y[unmeasured]).max() > 1e-6  # the weighted H+ reaches them


def test_literal_reading_estimates_the_scale_through_the_ins_and_runs_in_numpy() -> None:
    sim = simulate_run(30.0, 2, constant_scale(1.7))
    cfg = ScaleConfig(svsf=LITERAL)
    run = estimate_scale(sim.poses, sim.imu, sim.bTc, ["ekf", "svsf"], cfg)
    lit, ekf = run.histories["svsf"], run.histories["ekf"]
    assert lit.scale[-1] == pytest.approx(1.7, rel=0.05)
    assert ekf.scale[-1] == pytest.approx(1.7, rel=0.02)  # the EKF keeps eqs. (6)-(7): the reading is the SVSF's
    weighted = estimate_scale(sim.poses, sim.imu, sim.bTc, ["svsf"], ScaleConfig()).histories["svsf"]
    assert np.max(np.abs(lit.scale - weighted.scale)) > 1e-3


def test_weighted_pinv_moves_lambda_harder_than_the_ekf_at_a_contaminated_pose(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Why the paper's Fig. 6 ranking cannot appear under the weighted reading (docs/scale.md
    15): at the pose of the robustness study contaminated by 50 %, lambda's row of H+ (which
    maps every SVSF-family correction) is 6.5 times the EKF gain's (0.084 vs 0.013)."""
    from mono_slam.eval.paper.experiments import ROBUST_DURATION_S, ROBUST_T_C, scenario_profile
    from mono_slam.scale.filters import base, ekf

    rows: list[tuple[float, float, float]] = []
    original = ekf.EKF.gain_step

    def spy(self, P, m, prior):  # type: ignore[no-untyped-def]
        if m.sensor == "vision":
            Hp = base.weighted_pinv_from(prior)
            rows.append((float(np.linalg.norm(prior.K_kf[15])), float(np.linalg.norm(Hp[15])),
                         float(np.abs(prior.e[:3]).max())))  # fmt: skip
        return original(self, P, m, prior)

    monkeypatch.setattr(ekf.EKF, "gain_step", spy)
    noise = scenario_profile(3, ROBUST_DURATION_S, 0)(np.zeros(int(ROBUST_DURATION_S * 20) + 1))

    def lam(t: np.ndarray) -> np.ndarray:
        v = noise[: t.size].copy()
        v[int(np.argmin(np.abs(t - ROBUST_T_C)))] /= 1.5
        return v

    sim = simulate_run(ROBUST_DURATION_S, 0, lam)
    cfg = ScaleConfig()
    cfg.backend = "reference"
    estimate_scale(sim.poses, sim.imu, sim.bTc, ["ekf"], cfg)
    k_ekf, k_pinv, _ = max(rows, key=lambda r: r[2])  # the contaminated pose: the largest innovation
    assert k_ekf == pytest.approx(0.013, abs=0.002)
    assert k_pinv == pytest.approx(0.084, abs=0.005)
