"""The frame reader's priority (datasets.prefetch.READER_NICENESS): the default front end on
the built-in sequence with the reader lowered and at the tracker's priority, in alternated
pairs (the machine's rate moves between runs, so only pairs compare).

Run: ``.venv/bin/python benchmarks/bench_reader_priority.py [--pairs 7]`` (about 40 s a run).

Per run: frames/s end to end, and the frames whose covariance copy in ``Tracker._keep`` (a
0.05-0.3 ms step) took more than 2 ms of wall time: the sign of the tracker's core taken
from it (docs/frontend.md, "The tracker's own time"). Linux only: elsewhere the reader keeps
its priority and both arms are the same.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core for the tracker, as bench_frontend.py (before numpy is imported)

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from mono_slam.datasets import prefetch  # noqa: E402
from mono_slam.datasets.synthetic.default import ensure_default_sequence  # noqa: E402
from mono_slam.frontend import tracker as tracker_module  # noqa: E402
from mono_slam.frontend.sources import FrontendConfig, run_source  # noqa: E402

SLOW_KEEP_S = 2e-3  # a keep slower than this: the tracker was off its core


def one_run(seq: Path, out: Path, niceness: int) -> tuple[float, int]:
    """frames/s and slow keeps of the default front end with the reader at ``niceness``."""
    keeps: list[float] = []
    keep = tracker_module.Tracker._keep

    def timed(self: tracker_module.Tracker, slot: int) -> tracker_module.Kept:
        t0 = time.perf_counter()
        kept = keep(self, slot)
        keeps.append(time.perf_counter() - t0)
        return kept

    saved = prefetch.READER_NICENESS
    tracker_module.Tracker._keep = timed  # type: ignore[method-assign]
    prefetch.READER_NICENESS = niceness
    try:
        r = run_source(seq, out, FrontendConfig())
    finally:
        tracker_module.Tracker._keep = keep  # type: ignore[method-assign]
        prefetch.READER_NICENESS = saved
    return len(r.frames.rows) / r.runtime_s, int(np.sum(np.array(keeps) > SLOW_KEEP_S))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=7)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    seq = ensure_default_sequence(log=print)
    arms = {"same priority": 0, f"lowered by {prefetch.READER_NICENESS}": prefetch.READER_NICENESS}
    got: dict[str, list[tuple[float, int]]] = {name: [] for name in arms}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.pairs):
            for name, niceness in arms.items():
                got[name].append(one_run(seq, Path(tmp) / f"{k}-{niceness}", niceness))
                print(f"pair {k + 1}: {name:<16} {got[name][-1][0]:6.1f} frames/s, "
                      f"{got[name][-1][1]:4d} slow keeps")  # fmt: skip
    fps = {name: np.array([f for f, _ in got[name]]) for name in arms}
    for name in arms:
        slow = [s for _, s in got[name]]
        print(f"{name:<16} mean {fps[name].mean():.1f} frames/s (min {fps[name].min():.1f}, max "
              f"{fps[name].max():.1f}); slow keeps {min(slow)}-{max(slow)} of each run's frames")  # fmt: skip
    base, low = fps.values()
    print(f"lowered faster in {int(np.sum(low > base))} of {args.pairs} pairs")


if __name__ == "__main__":
    main()
