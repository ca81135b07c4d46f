"""The vision gate (Safeguards.vision_gate_nis): a front end's glitch must not pull the scale."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mono_slam.datasets.trajectory import Trajectory
from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.estimate import estimate_scale
from mono_slam.scale.filters import paper_filters
from mono_slam.scale.resets import Reset

FILTERS = paper_filters()  # the four of the shared loop (its gate)

GATE = 200.0  # NIS of a 6-dof pose; on a real run of our front end the ungated maximum was 53
SCALE_TOL = 0.02  # relative, at the end
AGREE = 1e-9


def glitched(sim, start_s: float, n: int | None, offset: float):  # type: ignore[no-untyped-def]
    """The poses with ``offset`` (SLAM units) added along x from ``start_s``: for ``n`` poses,
    or (n None) to the end, a jump that persists."""
    p = sim.poses.positions.copy()
    t = (sim.poses.timestamps_ns - sim.poses.timestamps_ns[0]) * 1e-9
    k = int(np.searchsorted(t, start_s))
    p[k : None if n is None else k + n, 0] += offset
    return dataclasses.replace(sim.poses, positions=p)


def run(poses: Trajectory, sim, gate: float, backend: str = "numba"):  # type: ignore[no-untyped-def]
    cfg = ScaleConfig()
    cfg.safeguards.vision_gate_nis = gate
    cfg.backend = backend  # type: ignore[assignment]
    return estimate_scale(poses, sim.imu, sim.bTc, list(FILTERS), cfg).histories


@pytest.fixture(scope="module")
def sim():  # type: ignore[no-untyped-def]
    return simulate_run(40.0, seed=2)


def test_a_short_glitch_is_gated_and_the_scale_holds(sim) -> None:  # type: ignore[no-untyped-def]
    truth = float(sim.true_scale[-1])
    poses = glitched(sim, 25.0, 10, 0.5)
    off, on = run(poses, sim, 0.0), run(poses, sim, GATE)
    for name in FILTERS:
        assert on[name].gated_vision == 10 and not on[name].resets, name
        assert abs(on[name].scale[-1] / truth - 1) < SCALE_TOL, name
        late = slice(-2000, None)  # the last 10 s of IMU steps, after the glitch
        err_on = np.abs(on[name].scale[late] / truth - 1).max()
        err_off = np.abs(off[name].scale[late] / truth - 1).max()
        assert err_off > 2 * err_on, (name, err_off, err_on)


def test_a_persistent_jump_is_re_anchored(sim) -> None:  # type: ignore[no-untyped-def]
    truth = float(sim.true_scale[-1])
    poses = glitched(sim, 25.0, None, 0.5)
    on = run(poses, sim, GATE)
    for name in FILTERS:
        h = on[name]
        assert [r.code for r in h.resets] == [Reset.REANCHORED], name
        assert h.gated_vision == ScaleConfig().safeguards.reanchor_after
        assert abs(h.scale[-1] / truth - 1) < SCALE_TOL, name


@pytest.mark.parametrize("n", [10, None], ids=["short", "persistent"])
def test_the_compiled_gate_equals_the_reference(sim, n: int | None) -> None:  # type: ignore[no-untyped-def]
    poses = glitched(sim, 25.0, n, 0.5)
    fast, ref = run(poses, sim, GATE, "numba"), run(poses, sim, GATE, "reference")
    for name in FILTERS:
        a, b = fast[name], ref[name]
        assert a.gated_vision == b.gated_vision
        assert [(r.t_ns, r.code) for r in a.resets] == [(r.t_ns, r.code) for r in b.resets]
        np.testing.assert_allclose(a.scale, b.scale, atol=AGREE, rtol=0)
        np.testing.assert_allclose(a.vision_states, b.vision_states, atol=AGREE, rtol=0)


def test_the_gate_is_off_by_default_as_in_the_paper() -> None:
    assert ScaleConfig().safeguards.vision_gate_nis == 0.0
