"""The compiled fusion loop (scale.fast) against the plain-numpy reference (scale.filters)."""

from __future__ import annotations

import numpy as np
import pytest

from mono_slam.eval.paper.experiments import scenario_profile
from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.estimate import estimate_scale
from mono_slam.scale.filters import SVSFParams, paper_filters

AGREE = 1e-9  # the two formulations differ only by floating-point rounding
FILTERS = paper_filters()  # the filters of the shared loop, which the compiled twin mirrors


def both(sim, cfg: ScaleConfig):  # type: ignore[no-untyped-def]
    ref_cfg = ScaleConfig(**{**vars(cfg)})
    ref_cfg.backend = "reference"
    fast_cfg = ScaleConfig(**{**vars(cfg)})
    fast_cfg.backend = "numba"
    names = FILTERS
    return (
        estimate_scale(sim.poses, sim.imu, sim.bTc, names, fast_cfg).histories,
        estimate_scale(sim.poses, sim.imu, sim.bTc, names, ref_cfg).histories,
    )


# the defaults; the second reading of the combined filter with a tight ASVSF bound (so
# that both switch often: the branches of each correction are all exercised)
VARIANTS = [SVSFParams(), SVSFParams(combined="pi-weighted", psi_max_sigmas=4.0)]


@pytest.mark.parametrize("params", VARIANTS, ids=["defaults", "pi-weighted, psi_max 4"])
@pytest.mark.parametrize("scenario", [1, 2])
def test_compiled_loop_equals_the_reference(scenario: int, params: SVSFParams) -> None:
    sim = simulate_run(20.0, seed=3, scale=scenario_profile(scenario, 20.0, 3))
    cfg = ScaleConfig(svsf=params)
    cfg.initial.scale = 0.5
    fast, ref = both(sim, cfg)
    assert 0.0 < ref["asvsf"].saturated_fraction < 1.0  # the bound switches, both ways
    for name in FILTERS:
        a, b = fast[name], ref[name]
        np.testing.assert_array_equal(a.t_ns, b.t_ns)
        np.testing.assert_allclose(a.scale, b.scale, atol=AGREE, rtol=0)
        np.testing.assert_allclose(a.sigma, b.sigma, atol=AGREE, rtol=0)
        np.testing.assert_allclose(a.vision_states, b.vision_states, atol=AGREE, rtol=0)
        np.testing.assert_allclose(a.nis_imu, b.nis_imu, atol=1e-6, rtol=1e-9)
        assert a.saturated_fraction == b.saturated_fraction


def test_compiled_loop_resets_like_the_reference() -> None:
    sim = simulate_run(20.0, seed=0)
    cfg = ScaleConfig()
    cfg.initial.scale = 0.5
    cfg.safeguards.scale_max = 1.5
    fast, ref = both(sim, cfg)
    for name in FILTERS:
        assert [(r.t_ns, r.code) for r in fast[name].resets] == [(r.t_ns, r.code) for r in ref[name].resets]
        assert fast[name].resets, name
        np.testing.assert_allclose(fast[name].scale, ref[name].scale, atol=AGREE, rtol=0)


def test_both_loops_reset_on_a_covariance_that_is_not_positive_definite() -> None:
    """A filter made to predict a vision pose with no uncertainty at all (every sigma of the
    pose, its rates, the process and R zero): S = H P H^T + R is singular at every vision
    update. The numpy loop and the compiled one both reset there, with the same code, at the
    same times (the compiled one used to call np.linalg.solve, which raises in nopython mode)."""
    from mono_slam.scale.resets import Reset

    sim = simulate_run(8.0, seed=1)
    cfg = ScaleConfig()
    cfg.measurement.position = cfg.measurement.attitude = 0.0
    cfg.measurement.vision_from_data = False
    for name in ("sigma_position", "sigma_velocity", "sigma_acceleration", "sigma_attitude", "sigma_attitude_rate"):
        setattr(cfg.initial, name, 0.0)
    for q in (cfg.process, cfg.svsf_process):
        for name in ("position", "velocity", "acceleration", "attitude", "attitude_rate"):
            setattr(q, name, 0.0)
        q.acceleration_from_data = False
    cfg.start_at_motion = False
    cfg.checks.enabled = False
    fast, ref = both(sim, cfg)
    for name in FILTERS:
        codes = [(r.t_ns, r.code) for r in fast[name].resets]
        assert sum(c == Reset.SINGULAR_INNOVATION for _, c in codes) > 10, name  # (P's own checks fail too)
        assert codes == [(r.t_ns, r.code) for r in ref[name].resets], name
        np.testing.assert_allclose(fast[name].scale, ref[name].scale, atol=AGREE, rtol=0)
