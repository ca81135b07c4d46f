"""Memory over a long run: resident set size of the front end (and of the back end's process) every 200 frames.

Run: ``.venv/bin/python benchmarks/bench_memory.py [SEQUENCE]``. Default: the MH_01 replay
(182 s, 3,638 frames) that ``bench_frontend.py --accuracy`` renders into the cache, else
the 60 s default sequence. Target (issue 6): memory flat on a 180 s sequence; the figure
printed is the growth from the first sample after 20 s to the last, in MB and per minute.

``--bag``: the 60 s default sequence written as a ROS 1 bag (raw mono8 images: about 430 MB),
then read frame by frame as the front end reads it; the resident set's growth over the read
against the bag's size (issue 22: a bag is never loaded whole; frames stream).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from mono_slam.datasets.synthetic.default import cache_dir, ensure_default_sequence
from mono_slam.frontend.slam import run_slam


def _rss_mb(pid: str) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:  # a child that ended between the listing and the read
        return 0.0
    return float("nan")


def rss_mb() -> float:
    """This process's resident set and its children's (the back end runs in one of them)."""
    children = [pid for task in Path("/proc/self/task").iterdir() for pid in (task / "children").read_text().split()]
    return _rss_mb("self") + sum(_rss_mb(pid) for pid in children)


def bag_streaming() -> None:
    import tempfile

    from mono_slam.datasets.formats.rosbag import write_bag
    from mono_slam.datasets.sequence import SequenceOptions, open_sequence

    folder = ensure_default_sequence(log=print)
    with tempfile.TemporaryDirectory() as tmp:
        bag = write_bag(open_sequence(folder), Path(tmp) / "default.bag")
        size = bag.stat().st_size / 2**20
        seq = open_sequence(bag, SequenceOptions(calib=str(folder / "mav0" / "cam0" / "sensor.yaml")))
        cam = seq.camera
        assert cam is not None
        start, peak = rss_mb(), 0.0
        for k in range(cam.frames):
            cam.image(k)
            peak = max(peak, rss_mb())
    print(f"bag: {cam.frames} frames, {size:.0f} MB; reading it frame by frame: resident set {start:.0f} MB at "
          f"the start, {peak:.0f} MB at its peak ({peak - start:+.0f} MB, {100 * (peak - start) / size:.1f} % of the "
          "bag)")  # fmt: skip


def main() -> None:
    if "--bag" in sys.argv:
        bag_streaming()
        return
    seq = Path(sys.argv[1]) if len(sys.argv) > 1 else cache_dir() / "replay-MH_01_easy"
    if not (seq / "mav0").is_dir():
        seq = ensure_default_sequence(log=print)
    rss: list[tuple[int, float]] = []

    def progress(done: int, total: int, _status: str) -> None:
        if done % 200 == 0 or done == total:
            rss.append((done, rss_mb()))

    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        r = run_slam(seq, tmp, progress=progress)
    samples = [(n, mb, r.stats[min(n, len(r.stats)) - 1].state_size) for n, mb in rss]
    print(f"{seq.name}: {len(r.stats)} frames ({len(r.stats) / 20:.0f} s at 20 Hz), {len(r.stats) / r.runtime_s:.1f} "
          "frames/s")  # fmt: skip
    print(f"{'frame':>6} {'RSS (MB)':>9} {'state':>6}")
    for n, mb, size in samples:
        print(f"{n:>6} {mb:>9.1f} {size:>6}")
    base = next((s for s in samples if s[0] >= 400), samples[0])
    minutes = (samples[-1][0] - base[0]) / 20 / 60
    growth = samples[-1][1] - base[1]
    rate = growth / max(minutes, 1e-9)
    print(f"growth after the first 20 s: {growth:+.1f} MB over {minutes:.1f} min ({rate:+.1f} MB/min)")


if __name__ == "__main__":
    main()
