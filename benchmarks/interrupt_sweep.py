"""An interrupt at every moment: SIGINT and SIGTERM sent into ``mono-slam run`` at fixed delays.

For each signal, each delay (0.1, 0.3, 0.5, 1, 2, 5, 10 s after the process starts) and each
of two commands (``run`` on the built-in sequence, and ``run --poses`` on the same sequence
with a trajectory file: no front end, so the scale step and the smoother are where the
signal lands), ``--tries`` times: the process must end with exit 130 and exactly one
``error: interrupted...`` line and no traceback, or, if the run had finished before the
signal, with exit 0 (a signal in the interpreter's own start, before the first line of ours
runs, is counted apart: no handler of ours can exist yet); no temporary file may be left,
and where a run directory exists its ``steps.json`` must say ``interrupted`` for the step
that was cut and ``not run`` for every step after it. Prints one line per case and a
summary; exits 1 if any case failed.

Run: ``.venv/bin/python benchmarks/interrupt_sweep.py [--tries 5]`` (about 20 minutes at 5).
``tests/test_faults.py`` runs one try of a few moments.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DELAYS_S = (0.1, 0.3, 0.5, 1.0, 2.0, 5.0, 10.0)


def before_our_code(err: str) -> bool:
    """A KeyboardInterrupt raised in the interpreter's own start (runpy finding the module),
    before the first line of ours could install a handler: nothing of ours can answer it."""
    frames = [ln for ln in err.splitlines() if ln.strip().startswith("File ")]
    return bool(frames) and all("<frozen" in ln for ln in frames) and err.rstrip().endswith("KeyboardInterrupt")


def check(code: int, err: str, out: Path) -> str:
    """'' when the outcome is right, else why not."""
    if "Traceback" in err:
        return "the interpreter's start (before our code)" if before_our_code(err) else "a traceback"
    if code == 0:
        return ""  # finished before the signal
    if code != 130:
        return f"exit {code}"
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    if len(lines) != 1 or "interrupted" not in lines[0]:
        return f"error lines {lines}"
    left = [p for p in out.rglob("*") if p.name.endswith(".tmp") or ".partial" in p.name]
    if left:
        return f"left {left[0]}"
    steps_files = list(out.glob("*/steps.json"))
    if steps_files:
        steps = json.loads(steps_files[0].read_text())
        status = [s["status"] for s in steps]
        if "interrupted" in status:
            k = status.index("interrupted")
            if any(s not in ("not run",) for s in status[k + 1 :]):
                return f"steps after the interrupted one: {status}"
        elif "pending" in status:
            return f"steps.json says {status}"
    return ""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tries", type=int, default=5)
    args = ap.parse_args()
    from mono_slam.datasets.synthetic.default import ensure_default_sequence

    seq = ensure_default_sequence(log=print)
    failures = 0
    total = 0
    startup = 0
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        # a trajectory for `run --poses`: the built-in sequence's ground truth, halved in scale
        from mono_slam.datasets.sequence import open_sequence
        from mono_slam.datasets.trajectory import Trajectory
        from mono_slam.datasets.trajio import write_tum

        gt = open_sequence(seq).groundtruth_cam0()
        assert gt is not None
        poses = root / "poses.tum"
        write_tum(poses, Trajectory(gt.timestamps_ns[::10], gt.positions[::10] / 2, gt.quaternions[::10], "slam"))
        commands = {
            "run": [sys.executable, "-m", "mono_slam", "run", str(seq)],
            "run --poses": [sys.executable, "-m", "mono_slam", "run", str(seq), "--poses", str(poses)],
        }
        env = {**os.environ, "MPLBACKEND": "Agg"}
        for name, cmd in commands.items():
            for sig in (signal.SIGINT, signal.SIGTERM):
                for delay in DELAYS_S:
                    for k in range(args.tries):
                        out = root / f"o{total}"
                        p = subprocess.Popen([*cmd, "--out", str(out)], stdout=subprocess.PIPE,
                                             stderr=subprocess.PIPE, env=env)  # fmt: skip
                        time.sleep(delay)
                        p.send_signal(sig)
                        _, err_b = p.communicate(timeout=300)
                        why = check(p.returncode, err_b.decode(errors="replace"), out)
                        total += 1
                        early = why.startswith("the interpreter's start")
                        startup += early
                        failures += bool(why) and not early
                        print(f"{name:<12} {sig.name:<8} {delay:>5.1f} s try {k}: exit {p.returncode:>4} "
                              f"{'ok' if not why else 'FAILED: ' + why}", flush=True)  # fmt: skip
    print(f"{total - failures - startup} of {total} cases ended as they should; {startup} landed in the interpreter's "
          f"own start, before the first line of ours (no handler can be there yet), and {failures} failed")  # fmt: skip
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
