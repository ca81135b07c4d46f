"""Loop closure (docs/frontend.md, "Loop closure"): a rendered flight that comes back to its start.

A render of :func:`mono_slam.datasets.synthetic.motion.circle_flight` (1.15 turns of a 1.5 m
circle looking out, 27 s; cached in ``~/.cache/mono-slam``), the front end with and without
loop closure, and with and without the per-keyframe search for retired points (which ties
this render's revisit by itself); the same flight cut at 22 s, where every place is seen
once. For each: the ATE after Sim(3), the end pose's error after aligning 2-10 s alone (the
drift a loop takes out: ``eval.frontend.end_error_m``), the loops closed and candidates
rejected, and the time the loop closure took.

Run: ``.venv/bin/python benchmarks/bench_loop.py`` (about 5 minutes here the first time).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from mono_slam.datasets.sequence import open_sequence
from mono_slam.datasets.synthetic.default import cache_dir
from mono_slam.datasets.synthetic.generate import render_motion
from mono_slam.datasets.synthetic.motion import circle_flight
from mono_slam.eval.frontend import end_error_m, frontend_accuracy
from mono_slam.frontend.backend import BackendConfig
from mono_slam.frontend.loop import LoopConfig
from mono_slam.frontend.pointmap import RedetectConfig
from mono_slam.frontend.sources import FrontendConfig, run_source

CASES = {  # name: (re-detection at each keyframe, loop closure)
    "default": (True, True),
    "no-loop": (True, False),
    "loop, no re-detection": (False, True),
    "neither": (False, False),
}


def circle() -> Path:
    seq = cache_dir() / "circle-v1"
    if not (seq / "synthetic.yaml").is_file():
        print(f"rendering {seq} (first use)", flush=True)
        seq.parent.mkdir(parents=True, exist_ok=True)
        render_motion(seq, *circle_flight(), overwrite=True)
    return seq


def main() -> None:
    seq = circle()
    gt = open_sequence(seq).groundtruth_cam0()
    assert gt is not None
    print(f"  {'flight':<10} {'back end':<22} {'ATE (m)':>8} {'end (m)':>8} {'loops':>6} {'rejected':>8} "
          f"{'loop s':>6}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        for flight, end_s in (("circle", None), ("arc 22 s", 22.0)):
            for name, (redetect, loop) in CASES.items():
                if end_s is not None and not loop:
                    continue
                backend = BackendConfig(redetect=RedetectConfig(enabled=redetect), loop=LoopConfig(enabled=loop))
                r = run_source(seq, Path(tmp) / f"{flight}-{name}", FrontendConfig(end_s=end_s, backend=backend))
                a = frontend_accuracy(r.trajectory, gt, r.tracked_fraction)
                assert r.health is not None
                closed, rejected = r.health["loops_closed"], r.health["loop_candidates_rejected"]
                spent = next(ln for ln in r.log if " loops closed, " in ln).rsplit(", ", 1)[-1]  # its time
                print(f"  {flight:<10} {name:<22} {a.ate_rmse_m:>8.4f} {end_error_m(r.trajectory, gt):>8.4f} "
                      f"{closed:>6} {rejected:>8} {spent:>6}", flush=True)  # fmt: skip
    print(
        "  end: the last pose's error after a Sim(3) alignment of 2-10 s alone; loops: closed; rejected: "
        "candidates that failed verification"
    )


if __name__ == "__main__":
    main()
