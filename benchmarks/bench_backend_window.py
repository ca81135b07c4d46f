"""The back end's window (``frontend.backend.window``, ``relative_tol``): the default front end
against the same with the window of 12 keyframes and GTSAM's own tolerance (before
2026-12-22), in alternated pairs (the machine's rate moves between runs, so only pairs
compare): frames/s end to end, the Sim(3) ATE and the 10 s windowed scale drift.

Run: ``.venv/bin/python benchmarks/bench_backend_window.py [--pairs 4] [--replay MH_05_difficult]``
(about 20 s a run on the built-in sequence; ``--replay`` a cached render of
``bench_frontend.py --accuracy`` instead, about a minute a run). docs/frontend.md, "The
window's length", has the figures.
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from mono_slam.datasets.sequence import open_sequence
from mono_slam.datasets.synthetic.default import cache_dir, ensure_default_sequence
from mono_slam.eval.frontend import frontend_accuracy
from mono_slam.frontend.backend import BackendConfig
from mono_slam.frontend.slam import run_slam

ARMS = {
    "window 12, GTSAM's tolerance": replace(BackendConfig(), window=12, relative_tol=1e-5),
    f"default (window {BackendConfig().window})": BackendConfig(),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--replay", help="a cached replay's name (bench_frontend.py --accuracy renders them)")
    args = ap.parse_args()
    seq = cache_dir() / f"replay-{args.replay}" if args.replay else ensure_default_sequence(log=print)
    if not (seq / "synthetic.yaml").is_file():
        raise SystemExit(f"{seq}: not rendered (run benchmarks/bench_frontend.py --accuracy first)")
    gt = open_sequence(seq).groundtruth_cam0()
    assert gt is not None
    fps: dict[str, list[float]] = {name: [] for name in ARMS}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.pairs):
            for name, backend in ARMS.items():
                r = run_slam(seq, Path(tmp) / f"{k}-{len(fps[name])}-{name[:6]}", backend=backend)
                acc = frontend_accuracy(r.trajectory, gt, r.tracked_fraction)
                fps[name].append(len(r.stats) / r.runtime_s)
                print(f"pair {k + 1}: {name:<30} {fps[name][-1]:6.1f} frames/s, Sim(3) ATE {acc.ate_rmse_m:.4f} m, "
                      f"drift {100 * (acc.scale_drift or 0.0):.1f} %", flush=True)  # fmt: skip
    for name, got in fps.items():
        print(f"{name:<30} mean {np.mean(got):.1f} frames/s (min {min(got):.1f}, max {max(got):.1f})")
    before, now = (np.array(v) for v in fps.values())
    print(f"the default faster in {int(np.sum(now > before))} of {args.pairs} pairs")


if __name__ == "__main__":
    main()
