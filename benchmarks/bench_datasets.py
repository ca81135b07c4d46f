"""Dataset-layer benchmarks: reading speed, lazy images, rendering rate.

Run: ``make bench`` or ``.venv/bin/python benchmarks/bench_datasets.py [--data ../shared/data/euroc]``.
Prints each rate beside its target and the ratio (>1 means the target is met).
Targets (issue 2): imu0 + ground truth of MH_01 read in < 0.5 s; rendering >= 30
frames/s at 752x480 on one core, so that a 180 s sequence renders in < 2 minutes.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np


def best_of(fn, repeats: int = 5) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def row(name: str, value: str, target: str, ratio: float | None) -> None:
    r = f"{ratio:6.2f}x" if ratio is not None else "      "
    print(f"{name:<52} {value:>18} {target:>14} {r}")


def bench_reading(data: Path) -> None:
    from mono_slam.datasets.formats.euroc import read_groundtruth, read_imu
    from mono_slam.datasets.sequence import open_sequence

    mh01 = data / "MH_01_easy" / "mav0"
    t = best_of(lambda: (read_imu(mh01 / "imu0"), read_groundtruth(mh01 / "state_groundtruth_estimate0")))
    rows = 36820 + 36382
    row("read MH_01 imu0 + ground truth (73,202 rows)", f"{t:.3f} s", "< 0.5 s", 0.5 / t)
    row("  rows per second", f"{rows / t:,.0f}", "", None)
    t = best_of(lambda: open_sequence(data / "MH_01_easy"))
    row("open MH_01 (cam0, imu0, ground truth, leica0)", f"{t:.3f} s", "", None)
    v1 = data / "V1_01_easy_micro"
    t_open = best_of(lambda: open_sequence(v1))
    seq = open_sequence(v1)
    t_dec = best_of(lambda: [seq.cam0.image(i) for i in range(seq.cam0.frames)], 3) / seq.cam0.frames
    row("open V1_01 micro (95 images, none decoded)", f"{t_open * 1e3:.1f} ms", "lazy", None)
    row("  decode one 752x480 PNG on request", f"{t_dec * 1e3:.2f} ms", "", None)


def bench_rendering(data: Path | None) -> None:
    from mono_slam.datasets.formats.euroc import EUROC_CAM0, EUROC_bTc0
    from mono_slam.datasets.synthetic.generate import png_params
    from mono_slam.datasets.synthetic.motion import generate_flight
    from mono_slam.datasets.synthetic.render import Renderer
    from mono_slam.datasets.synthetic.textures import make_textures
    from mono_slam.datasets.synthetic.world import build_hall

    cv2.setNumThreads(1)  # one core: the target is per core
    textures = make_textures(0)
    worlds: list[tuple[str, np.ndarray]] = []
    flight = generate_flight(60.0, 0)
    ts = np.arange(flight.start_ns, flight.end_ns, 50_000_000)
    worlds.append(("generated flight (default sequence)", _poses(flight, ts, EUROC_bTc0)))
    if data is not None:
        from mono_slam.datasets.sequence import open_sequence

        gt = open_sequence(data / "MH_01_easy").groundtruth.trajectory
        worlds.append(("MH_01 replay", gt.matrices()[::10] @ EUROC_bTc0))
    for name, wTc in worlds:
        world = build_hall(wTc[:, :3, 3], np.random.default_rng([0, 31]))
        r = Renderer(EUROC_CAM0, world, textures)
        frames = wTc[:: max(1, len(wTc) // 240)]
        r.render(frames[0], 0)
        rates = []
        for chunk in np.array_split(np.arange(len(frames)), 3):
            t0 = time.perf_counter()
            for k in chunk:
                r.render(frames[k], int(k))
            rates.append(len(chunk) / (time.perf_counter() - t0))
        fps = statistics.median(rates)
        row(f"render 752x480, one core: {name}", f"{fps:.1f} frames/s", ">= 30", fps / 30)
        img = r.render(frames[len(frames) // 2], 1)
        for level, label in ((0, "stored"), (1, "deflated")):
            params = png_params(level)
            t_png = best_of(lambda img=img, params=params: cv2.imencode(".png", img, params), 20)
            size = len(cv2.imencode(".png", img, params)[1]) / 1e3
            fps_all = 1.0 / (1.0 / fps + t_png)
            row(f"  with PNG encoding ({label}, {size:.0f} kB/frame)", f"{fps_all:.1f} frames/s", "", None)
            seconds = 3600 / fps_all
            row("    180 s sequence (3,600 frames), one core", f"{seconds:.0f} s", "< 120 s", 120 / seconds)
        print(f"{'':<52} ({len(world.faces)} faces, {len(world.boxes)} boxes)")


def _poses(flight, ts: np.ndarray, bTc: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    m = flight.sample(ts)
    T = np.tile(np.eye(4), (ts.size, 1, 1))
    T[:, :3, :3] = m.rotation.as_matrix()
    T[:, :3, 3] = m.position
    return T @ bTc


def bench_generation() -> None:
    from mono_slam.datasets.synthetic.generate import SynthConfig, generate_sequence

    workers = max(1, min(2, os.cpu_count() or 1))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = generate_sequence(Path(tmp) / "seq", SynthConfig(duration_s=10.0, workers=workers))
        t = time.perf_counter() - t0
    row(f"dataset synth, 10 s flight, {workers} workers (end to end)", f"{res.frames / t:.1f} frames/s", "", None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    default = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "euroc"
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("MONO_SLAM_DATA") or default))
    args = ap.parse_args()
    data = args.data if args.data.is_dir() else None
    print(f"{'benchmark':<52} {'measured':>18} {'target':>14} {'ratio':>7}")
    if data is not None:
        bench_reading(data)
    else:
        print(f"(no real data at {args.data}: reading benchmarks skipped)")
    bench_rendering(data)
    bench_generation()


if __name__ == "__main__":
    main()
