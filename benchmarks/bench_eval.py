"""Evaluation benchmark: ATE/RPE of a 3,600-pose trajectory against 36,382 ground-truth rows.

Run: ``.venv/bin/python benchmarks/bench_eval.py [--data ../shared/data/euroc]``. Target
(issue 5): under 1 s. Prints the in-process time (read both files, associate, align,
ATE + RPE) and the time of the whole ``mono-slam evaluate`` command (Python start-up and
imports included).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    default = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "euroc"
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("MONO_SLAM_DATA") or default))
    args = ap.parse_args()
    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.datasets.trajio import read_trajectory, write_tum
    from mono_slam.eval.metrics import evaluate
    from mono_slam.eval.paper.slambox import constant_scale, simulate_slam

    seq_path = args.data / "MH_01_easy"
    gt = open_sequence(seq_path).groundtruth_body()
    assert gt is not None
    stamps = gt.timestamps_ns[5::10][:3600]
    est, _ = simulate_slam(gt, np.eye(4), stamps, constant_scale(1.5), np.random.default_rng(0))
    with tempfile.TemporaryDirectory() as tmp:
        est_path = Path(tmp) / "est.tum"
        write_tum(est_path, est)
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            e = evaluate(read_trajectory(est_path), read_trajectory(seq_path), "sim3")
            best = min(best, time.perf_counter() - t0)
        print(
            f"in process: {len(est)} poses vs {len(gt)} rows, {e.matched} matched: "
            f"{best:.3f} s (target < 1 s, ratio {1 / best:.1f}x)"
        )
        cli = Path(sys.executable).with_name("mono-slam")
        t0 = time.perf_counter()
        cmd = [str(cli), "evaluate", "--est", str(est_path), "--gt", str(seq_path), "--est-frame", "body", "--json"]
        subprocess.run(cmd, check=True, capture_output=True)
        print(f"mono-slam evaluate, whole command: {time.perf_counter() - t0:.3f} s")


if __name__ == "__main__":
    main()
