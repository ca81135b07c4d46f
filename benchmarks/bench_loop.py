"""Loop closure (docs/frontend.md, "Loop closure"): a rendered flight that comes back to its start.

A render of :func:`mono_slam.datasets.synthetic.motion.circle_flight` (1.15 turns of a 1.5 m
circle looking out, 27 s; cached in ``~/.cache/mono-slam``), the front end with and without
loop closure, and with and without the per-keyframe search for retired points (which ties
this render's revisit by itself); the same flight cut at 22 s, where every place is seen
once. For each: the ATE after Sim(3) and the windowed scale drift, the end pose's error after aligning 2-10 s alone (the
drift a loop takes out: ``eval.frontend.end_error_m``), the loops closed and candidates
rejected, and the time the loop closure took.

With ``--wide``, also a flight not tuned on: 1.2 turns of a 2.5 m circle in 49 s.

Run: ``.venv/bin/python benchmarks/bench_loop.py [--wide]`` (about 5 minutes here the first time,
10 more with ``--wide``).
"""

from __future__ import annotations

import sys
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


FLIGHTS = {  # name: (cache folder, circle_flight's turns, period (s), radius (m))
    "circle": ("circle-v1", 1.15, 25.0, 1.5),
    "wide circle": ("circle-wide-v1", 1.2, 40.0, 2.5),
}


def circle(name: str) -> Path:
    folder, turns, period_s, radius_m = FLIGHTS[name]
    seq = cache_dir() / folder
    if not (seq / "synthetic.yaml").is_file():
        print(f"rendering {seq} (first use)", flush=True)
        seq.parent.mkdir(parents=True, exist_ok=True)
        render_motion(seq, *circle_flight(turns, period_s, radius_m), overwrite=True)
    return seq


def main() -> None:
    wide = "--wide" in sys.argv[1:]
    print(f"  {'flight':<11} {'back end':<22} {'ATE (m)':>8} {'drift':>6} {'end (m)':>8} {'loops':>6} {'rejected':>8} "
          f"{'loop s':>6}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        for flight, end_s in (("circle", None), ("arc 22 s", 22.0), *((("wide circle", None),) if wide else ())):
            seq = circle("wide circle" if flight == "wide circle" else "circle")
            gt = open_sequence(seq).groundtruth_cam0()
            assert gt is not None
            for name, (redetect, loop) in CASES.items():
                if end_s is not None and not loop:
                    continue
                backend = BackendConfig(redetect=RedetectConfig(enabled=redetect), loop=LoopConfig(enabled=loop))
                r = run_source(seq, Path(tmp) / f"{flight}-{name}", FrontendConfig(end_s=end_s, backend=backend))
                a = frontend_accuracy(r.trajectory, gt, r.tracked_fraction)
                drift = "-" if a.scale_drift is None else f"{100 * a.scale_drift:.1f} %"
                assert r.health is not None
                closed, rejected = r.health["loops_closed"], r.health["loop_candidates_rejected"]
                spent = next(ln for ln in r.log if " loops closed, " in ln).rsplit(", ", 1)[-1]  # its time
                end = end_error_m(r.trajectory, gt)
                print(f"  {flight:<11} {name:<22} {a.ate_rmse_m:>8.4f} {drift:>6} {end:>8.4f} {closed:>6} "
                      f"{rejected:>8} {spent:>6}", flush=True)  # fmt: skip
    print("  drift: the 10 s windowed Sim(3) scale's max / min - 1 (what a bend can make worse); end: the last "
          "pose's error after a Sim(3) alignment of 2-10 s alone; loops: closed; rejected: candidates that failed "
          "verification")  # fmt: skip


if __name__ == "__main__":
    main()
