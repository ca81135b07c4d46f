"""Scale-module benchmark: estimation steps per second of each estimator on one core.

Run: ``.venv/bin/python benchmarks/bench_scale.py``. A 180 s simulated flight (36,000
IMU + 3,600 vision updates, the size of a long EuRoC sequence); each filter runs it
with the compiled loop (best of 3) and with the plain-numpy reference (once); the online
fixed-lag smoother (its own loop) best of 3, with how many times faster than the flight.
Targets: >= 20,000 steps/s per filter (issue 3), so a 180 s sequence takes < 2 s per filter;
the fixed-lag smoother at least 10 times faster than real time (issue 19).
"""

from __future__ import annotations

from mono_slam.eval.paper.simulation import simulate_run
from mono_slam.scale.config import ScaleConfig
from mono_slam.scale.estimate import estimate_scale
from mono_slam.scale.filters import paper_filters


def main() -> None:
    sim = simulate_run(180.0, seed=0)
    print(f"{'filter':<10} {'backend':<10} {'steps':>8} {'best time':>10} {'steps/s':>10} {'target':>8} {'ratio':>6}")
    for backend, repeats in (("numba", 3), ("reference", 1)):
        cfg = ScaleConfig()
        cfg.backend = backend
        for name in paper_filters():
            best = None
            for _ in range(repeats):  # the first compiled run includes JIT compilation
                h = estimate_scale(sim.poses, sim.imu, sim.bTc, [name], cfg).histories[name]
                if best is None or h.runtime_s < best.runtime_s:
                    best = h
            assert best is not None
            rate = best.steps_per_second
            print(
                f"{name:<10} {backend:<10} {best.steps:>8} {best.runtime_s:>9.2f}s {rate:>10,.0f} {20000:>8,} "
                f"{rate / 20000:>5.2f}x"
            )
    runs = [estimate_scale(sim.poses, sim.imu, sim.bTc, ["fixed-lag"], ScaleConfig()).histories["fixed-lag"]
            for _ in range(3)]  # fmt: skip
    best = min(runs, key=lambda h: h.runtime_s)
    flight = (sim.poses.timestamps_ns[-1] - sim.poses.timestamps_ns[0]) * 1e-9
    print(f"fixed-lag  its loop   {best.steps:>8} {best.runtime_s:>9.2f}s {best.steps_per_second:>10,.0f} "
          f"({flight / best.runtime_s:,.0f} x real time over {best.t_ns.size} keyframes; target 10 x)")  # fmt: skip


if __name__ == "__main__":
    main()
