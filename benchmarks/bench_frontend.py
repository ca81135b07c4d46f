"""Front-end benchmark: frames per second on one core, where the time goes, how the cost grows
with the number of features, and (with ``--accuracy``) accuracy on rendered MH replays.

Run: ``.venv/bin/python benchmarks/bench_frontend.py [--accuracy] [--data ../shared/data/euroc]``.

- Speed: the built-in 60 s default sequence (752x480, generated on first use), all 1,201
  frames, one thread for BLAS and OpenCV. Targets (issue 4): >= 20 frames/s, aim 60.
- Speed, step by step (issue 20): end to end with everything on, frames read in line or on a
  thread of their own, the reference or the compiled matching, the back end in the tracker's
  thread or in a process of its own, against decoding the frames
  alone (the floor), on EuRoC-size frames and on KITTI-size ones (the real KITTI clip forth
  and back). Targets: 60 frames/s on EuRoC-size frames (aim: within 2x of decoding), 30 on KITTI-size.
- Cost vs features: the first 20 s with 25, 50 and 100 visible features wanted.
- Bounded state: the state size and the rate in the first and the second half of the run.
- Real footage (``--real``): TUM fr2_desk and KITTI 00 (``../shared/data/realseq``) over
  RANSAC seeds 0-5: frames tracked and ATE after Sim(3) in % of the path, median and range.
  Aim (issue 4): every frame tracked, ATE < 3 %.
- Accuracy: MH_01, MH_03, MH_05 rendered along their real ground truth
  (``mono-slam dataset synth --trajectory``; cached beside the default sequence, about
  4 minutes to render all three the first time), ATE after Sim(3), frames tracked, scale
  drift. Targets: >= 95 % tracked, ATE <= 1 % of the path.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, as the target says (before numpy is imported)

import argparse  # noqa: E402
import tempfile  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from mono_slam.datasets.sequence import open_sequence  # noqa: E402
from mono_slam.datasets.synthetic.default import cache_dir, ensure_default_sequence  # noqa: E402
from mono_slam.eval.frontend import frontend_accuracy  # noqa: E402
from mono_slam.eval.scale_results import EvaluationConfig, reference_from_groundtruth  # noqa: E402
from mono_slam.frontend.backend import BackendConfig  # noqa: E402
from mono_slam.frontend.loop import LoopConfig  # noqa: E402
from mono_slam.frontend.pointmap import RedetectConfig  # noqa: E402
from mono_slam.frontend.slam import SlamResult, run_slam  # noqa: E402
from mono_slam.frontend.tracker import STEPS, TrackerConfig  # noqa: E402

TARGET_FPS, AIM_FPS = 20.0, 60.0
ANCHORS = {  # ATE (m) of pure monocular systems on the real EuRoC sequences, after Sim(3) (issue 4)
    "MH_01_easy": (0.017, 0.046),
    "MH_03_medium": (0.031, 0.172),
    "MH_05_difficult": (0.044, 0.110),
}


def fps(r: SlamResult) -> float:
    return len(r.stats) / r.runtime_s


def breakdown(r: SlamResult) -> str:
    t = r.time_breakdown()
    return " ".join(f"{k} {t[k]:.1f}" for k in (*STEPS, "read")) + f" | total {sum(t.values()):.1f} ms"


def speed(seq: Path, out: Path) -> None:
    r = run_slam(seq, out / "speed")
    f = fps(r)
    print(f"speed: {len(r.stats)} frames at 752x480, {f:.1f} frames/s end to end "
          f"(target {TARGET_FPS:.0f}: {f / TARGET_FPS:.2f}x, aim {AIM_FPS:.0f}: {f / AIM_FPS:.2f}x)")  # fmt: skip
    vis = np.array([s.visible for s in r.stats])
    inl = np.array([s.inliers + s.rescued for s in r.stats])
    print(f"  features visible {vis.mean():.0f} (median {np.median(vis):.0f}), inliers {inl.mean():.0f}; "
          f"tracked {100 * r.tracked_fraction:.1f} %")  # fmt: skip
    print(f"  ms per frame: {breakdown(r)}")
    half = len(r.stats) // 2
    n = np.array([s.state_size for s in r.stats])
    per_frame = np.array([sum(s.times.values()) for s in r.stats])
    print(f"  state size: max {n.max()} (bound 13 + 6 x {TrackerConfig().max_features} = "
          f"{13 + 6 * TrackerConfig().max_features}); first half mean {n[:half].mean():.0f}, "
          f"second half {n[half:].mean():.0f}; tracker ms/frame first half {1e3 * per_frame[:half].mean():.1f}, "
          f"second half {1e3 * per_frame[half:].mean():.1f}")  # fmt: skip


def decode_fps(seq: Path, end_s: float | None = None) -> float:
    """frames/s of reading and decoding the frames alone: the floor of the front end's time."""
    import time

    cam = open_sequence(seq).camera
    assert cam is not None
    idx = cam.select(end_s=end_s)
    t0 = time.perf_counter()
    for k in idx:
        cam.image(int(k))
    return idx.size / (time.perf_counter() - t0)


SPEED_VARIANTS = {  # what issue 20's item 4 changed, one step at a time
    "in line, reference matching": dict(prefetch=0, matching="reference", process=False),
    "reader thread": dict(prefetch=4, matching="reference", process=False),
    "reader thread, compiled matching": dict(prefetch=4, matching="compiled", process=False),
    "+ back end in its own process (default)": dict(prefetch=4, matching="compiled", process=True),
}


def speed_steps(seq: Path, out: Path, label: str, end_s: float | None = None, repeats: int = 2) -> None:
    """End-to-end frames/s (everything on: rotation prior, back end) of each variant, best of
    ``repeats`` alternated so that the machine's load changes all alike, against decoding alone."""
    from mono_slam.frontend.sources import FrontendConfig, run_source

    seq_ = open_sequence(seq)
    best = dict.fromkeys(SPEED_VARIANTS, 0.0)
    floor = 0.0
    for k in range(repeats):
        floor = max(floor, decode_fps(seq, end_s))
        for name, v in SPEED_VARIANTS.items():
            cfg = FrontendConfig(end_s=end_s, prefetch=v["prefetch"],
                                 tracker=replace(TrackerConfig(), matching=v["matching"]),
                                 backend=BackendConfig(process=v["process"]))  # fmt: skip
            r = run_source(seq_, out / f"steps-{k}", cfg)
            best[name] = max(best[name], len(r.frames.rows) / r.runtime_s)
    print(f"speed, {label} (best of {repeats}; decoding alone {floor:.0f} frames/s):")
    for name, f in best.items():
        print(f"  {name:<44} {f:>6.1f} frames/s end to end, {floor / f:>4.1f}x decoding's time")


def ping_pong(clip: Path, out: Path, laps: int = 5) -> Path:
    """A longer sequence of a short real clip: its frames forth and back ``laps`` times (a
    camera that drives forward and reverses), at the clip's rate, in the EuRoC layout."""
    import shutil

    src = open_sequence(clip).camera
    assert src is not None
    order = [*range(src.frames), *range(src.frames - 2, 0, -1)] * laps
    dt = int(np.median(np.diff(src.timestamps)))
    cam0 = out / "mav0" / "cam0"
    (cam0 / "data").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src.folder / "sensor.yaml", cam0 / "sensor.yaml")
    rows = []
    for n, k in enumerate(order):
        t = int(src.timestamps[0]) + n * dt
        shutil.copyfile(src.image_path(k), cam0 / "data" / f"{t}.png")
        rows.append(f"{t},{t}.png")
    (cam0 / "data.csv").write_text("#timestamp [ns],filename\n" + "\n".join(rows) + "\n")
    return out


def recording_cost(seq: Path, out: Path, repeats: int = 3) -> None:
    """frames/s of the front end with and without a Rerun recording (first 30 s), best of
    ``repeats`` each, alternated so that the machine's load changes both alike."""
    from mono_slam.eval.recording import RerunRecorder

    best = {"without": 0.0, "with --rerun": 0.0}
    for k in range(repeats):
        for name in best:
            recorder = RerunRecorder(out / f"rec{k}.rrd") if name != "without" else None
            r = run_slam(seq, out / f"rec{k}", end_s=30.0, observers=[recorder] if recorder else [])
            if recorder is not None:
                recorder.close()
            best[name] = max(best[name], fps(r))
    ratio = best["with --rerun"] / best["without"]
    print(
        f"recording cost (first 30 s, best of {repeats}): {best['without']:.1f} frames/s without, "
        f"{best['with --rerun']:.1f} with a Rerun recording: {100 * (1 - ratio):.1f} % slower (target < 10 %)"
    )


def cost_vs_features(seq: Path, out: Path) -> None:
    print("cost vs features (first 20 s):")
    print(f"  {'wanted':>6} {'visible':>7} {'state':>5} {'frames/s':>8}  ms per frame")
    for target in (25, 50, 100):
        cfg = replace(TrackerConfig(), target_features=target, max_features=2 * target)
        r = run_slam(seq, out / f"n{target}", end_s=20.0, cfg=cfg)
        vis = np.mean([s.visible for s in r.stats])
        n = np.mean([s.state_size for s in r.stats])
        print(f"  {target:>6} {vis:>7.0f} {n:>5.0f} {fps(r):>8.1f}  {breakdown(r)}")


BACKENDS = {  # the EKF alone, the bundle adjustment alone, the default, it without loop closure or the join
    "none": BackendConfig(kind="none"),
    "window-only": BackendConfig(redetect=RedetectConfig(enabled=False), loop=LoopConfig(enabled=False)),
    "window": BackendConfig(),
    "no-loop": BackendConfig(loop=LoopConfig(enabled=False)),  # the default without loop closure
    "no-join": BackendConfig(early_map_parallax=0.0),  # the default without joining the early map
}


def loops(r: SlamResult) -> str:
    """Loops closed / candidates rejected, from the front end's health ("-" without a back end)."""
    h = r.health
    return "-" if h is None else f"{h['loops_closed']}/{h['loop_candidates_rejected']}"


def accuracy(data: Path, out: Path, builtin: Path) -> None:
    from mono_slam.datasets.synthetic.generate import SynthConfig, generate_sequence

    print("accuracy on rendered replays of the real flights and the built-in sequence (Sim(3) ATE), the EKF "
          "alone (--backend none), the keyframe bundle adjustment without re-detection or loop closure (window-only), "
          "the default (window), the default without loop closure (no-loop) and without joining the early map "
          "(no-join); loops: closed / candidates rejected:")  # fmt: skip
    print(f"  {'sequence':<16} {'back end':<11} {'poses':>6} {'tracked':>8} {'path (m)':>8} {'ATE (m)':>8} "
          f"{'ATE %':>6} {'drift':>6} {'p5-p95':>6} {'first':>6} {'loops':>6} {'frames/s':>8}  "
          "anchors ORB-SLAM3 / DSO (m)")  # fmt: skip
    for name, (orb, dso) in {**ANCHORS, "built-in": (None, None)}.items():
        seq = builtin if name == "built-in" else cache_dir() / f"replay-{name}"
        if not (seq / "synthetic.yaml").is_file():
            print(f"  rendering {seq} (first use)", flush=True)
            generate_sequence(
                seq, SynthConfig(trajectory=str(data / name), duration_s=None, imu="real", workers=2), overwrite=True
            )  # the whole flight
        for kind, backend in BACKENDS.items():
            r = run_slam(seq, out / name / kind, backend=backend)
            gt = open_sequence(seq).groundtruth_cam0()
            assert gt is not None
            ref = reference_from_groundtruth(r.trajectory, gt, EvaluationConfig())
            a = frontend_accuracy(r.trajectory, gt, r.tracked_fraction, reference=ref)
            drift = "-" if a.scale_drift is None else f"{100 * a.scale_drift:.1f} %"
            p5, p95 = np.percentile(ref.windowed[1], [5, 95]) if ref.windowed is not None else (np.nan, np.nan)
            spread = f"{100 * (p95 / p5 - 1):.1f} %"
            w = ref.windowed[1] if ref.windowed is not None else np.array([np.nan])
            first = f"{100 * (w[0] / np.median(w) - 1):+.1f} %"
            anchors = f"{orb:.3f} / {dso:.3f}" if orb is not None else ""
            print(f"  {name:<16} {kind:<11} {a.frames:>6} {100 * a.tracked_fraction:>7.1f}% {a.path_m:>8.1f} "
                  f"{a.ate_rmse_m:>8.3f} {a.ate_percent:>5.2f}% {drift:>6} {spread:>6} {first:>6} {loops(r):>6} "
                  f"{fps(r):>8.1f}  "
                  f"{anchors}",
                  flush=True)  # fmt: skip
    print(
        "  drift: max / min of the 10 s windowed Sim(3) scale - 1 (windows every 1 s with >= 1 m of motion; the "
        "definition of eval.scale_results, which mono-slam run reports); p5-p95: its 95th / 5th percentile - 1 "
        "(what most of the flight sees, where the drift figure is set by its worst window); first: the first window's "
        "scale against their median - 1 (the early map)"
    )


def real(data: Path, out: Path, seeds: int = 6) -> None:
    """Each real clip over ``seeds`` RANSAC seeds, with the back end (the default) and the EKF
    alone: the back end must make no seed worse (issue 20)."""
    realseq = data.parent / "realseq"
    print(f"real footage ({realseq}), RANSAC seeds 0-{seeds - 1}: ATE after Sim(3) in % of the path, "
          "default (back end) / EKF alone (--backend none)")  # fmt: skip
    for name in ("TUM_fr2_desk", "KITTI_00_f100"):
        seq = realseq / name
        ref = open_sequence(seq).groundtruth_cam0()
        ate: dict[str, list[float]] = {"window": [], "none": []}
        tracked = []
        for seed in range(seeds):
            for kind in ate:
                r = run_slam(seq, out / f"{name}-{seed}-{kind}", cfg=replace(TrackerConfig(), seed=seed),
                             backend=replace(BackendConfig(), kind=kind))  # fmt: skip
                a = frontend_accuracy(r.trajectory, ref, r.tracked_fraction)
                ate[kind].append(a.ate_percent)
                tracked.append(a.tracked_fraction)
        on, off = np.array(ate["window"]), np.array(ate["none"])
        worse = int(np.sum(on > off * (1 + 1e-9)))
        print(f"  {name:<14} path {a.path_m:.2f} m: ATE median {np.median(on):.2f} / {np.median(off):.2f} % "
              f"(range {on.min():.2f}-{on.max():.2f} / {off.min():.2f}-{off.max():.2f} %, seed 0 {on[0]:.2f} %), "
              f"worse with the back end on {worse} of {seeds} seeds, tracked >= {100 * min(tracked):.0f} %  "
              "(aim < 3 %)")  # fmt: skip
        print("    per seed, m:", "  ".join(f"{x * a.path_m / 100:.4f}/{y * a.path_m / 100:.4f}"
                                          for x, y in zip(on, off, strict=True)))  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--accuracy", action="store_true", help="also the MH_01/03/05 replays")
    ap.add_argument("--real", action="store_true", help="also TUM fr2_desk and KITTI 00 over six seeds")
    ap.add_argument("--no-speed", action="store_true", help="skip the speed measurements (with --real, --accuracy)")
    ap.add_argument("--rerun", action="store_true", help="also the cost of a Rerun recording (needs the viz extra)")
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("MONO_SLAM_DATA", "../shared/data/euroc")))
    args = ap.parse_args()
    cv2.setNumThreads(1)
    seq = ensure_default_sequence(log=print)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        kitti = args.data.parent / "realseq" / "KITTI_00_f100"
        if not args.no_speed:
            speed(seq, out)
            speed_steps(seq, out, "EuRoC-size frames (752x480), the built-in 60 s sequence")
            if kitti.is_dir():
                speed_steps(ping_pong(kitti, out / "kitti-ping-pong"), out,
                            "KITTI-size frames (1241x376), the real KITTI 00 clip forth and back 5 times")  # fmt: skip
            cost_vs_features(seq, out)
        if args.rerun:
            recording_cost(seq, out)
        if args.real:
            real(args.data, out)
        if args.accuracy:
            accuracy(args.data, out, seq)


if __name__ == "__main__":
    main()
