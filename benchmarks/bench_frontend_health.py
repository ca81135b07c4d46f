"""The front end's own check of its scale (docs/frontend.md) on flights that keep it and one that loses it.

Renders of V1_01's real path (its whole-flight ground truth in ``../shared``) at half, twice
and four times its speed, and the twice-speed one with bursts of dropped frames (4 % of the
frames start a burst of 2-6, two seeds); the built-in sequence and the MH replays of
``bench_frontend.py`` where they are cached.
For each: ``mono-slam slam``'s trajectory, its ATE after Sim(3) and windowed scale drift
against the ground truth, and what the front end says without one: the span of the back
end's scale against the EKF's over the run and within 24 consecutive bundle adjustments
(the verdict's rule, ``frontend.backend.disagreement_solves``), its largest
change between two frames, the solves rejected,
the times the map lost its scale, and the verdict.

The whole run's drift mixes maps once the front end re-initialises (each map has a scale of
its own): the first map's span and its own drift are printed beside it.

``--long-gaps`` runs instead the V1_01 renders at 2x and 4x with longer or denser gaps
(:data:`LONG_GAPS`: bursts of 8-16 frames starting at 1 % of the frames, and of 2-6 at 4 % on
the 4x render where every gap is a fast one; seeds 1-5), where the map is lost and started
anew: the ``maps`` column counts the maps and those that joined the map before by its places
(``--no-join`` turns the join off). ``--scale`` adds, under each flight, the scale step on its
trajectory (the application's settings, the four filters and the fixed-lag smoother, each
segment its own scale): each estimator's metric SE(3) ATE of the trajectory handed out, whether
it is trusted, and the product's choice.

``--unseen`` runs instead seven 60 s renders of V1_01's path at other speeds and generator seeds
(:data:`UNSEEN`), which no default was tuned on (each rendered into the cache on first use,
about 2 minutes each).
``--long-gaps --unseen`` puts the long gaps (8-16 frames at 1 %, seeds 1 and 2; 2-6 at 4 %) on
four of those (:data:`UNSEEN_LONG_GAPS`): twelve runs no default was tuned on.

Run: ``.venv/bin/python benchmarks/bench_frontend_health.py [--unseen] [--long-gaps] [--no-join] [--scale] [--no-p3p]
[--no-gyro] [--no-widen] [--ekf] [NAME ...]``
(about 17 minutes here; renders are cached in ``~/.cache/mono-slam``; names pick flights by a
part of their name, ``--no-p3p`` turns the tracker's P3P hypothesis off, ``--no-gyro`` the
gyroscope (its rate at every frame and its rotation over gaps of frames), ``--gyro-gaps-only``
its rate at every frame, ``--no-widen`` the wider try on a frame the prediction
missed, ``--ekf`` the back end). ``MONO_SLAM_DATA`` points at
the EuRoC excerpts.
"""

from __future__ import annotations

import os
import random
import re
import shutil
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from mono_slam.app.config import application_scale
from mono_slam.datasets.poses import PoseSourceResult
from mono_slam.datasets.sequence import Sequence, open_sequence
from mono_slam.datasets.synthetic.default import cache_dir, ensure_default_sequence
from mono_slam.datasets.synthetic.generate import SynthConfig, generate_sequence
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.eval.frontend import frontend_accuracy
from mono_slam.eval.scale_results import EvaluationConfig, estimator_rows, reference_from_groundtruth
from mono_slam.frontend.sources import FrontendConfig, run_source
from mono_slam.scale.estimate import estimate_scale

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "euroc"
EUROC = Path(os.environ.get("MONO_SLAM_DATA") or SHARED)
V1_01_GT = EUROC / "V1_01_easy_micro" / "groundtruth_full_flight" / "data.csv"
# ``--unseen``: renders of V1_01's path at speeds and with generator seeds (textures, IMU noise
# and bias) that no default was tuned on, 60 s each (speed, seed)
UNSEEN = ((1.0, 11), (1.25, 9), (1.5, 3), (1.5, 11), (2.5, 4), (3.0, 5), (3.5, 6))
DROP_START = 0.04  # a frame starts a dropped burst with this probability
DROP_BURST = (2, 6)  # frames
# ``--long-gaps --unseen``: the long gaps (bursts of 8-16 frames at 1 %, seeds 1 and 2, and of 2-6
# at 4 %, seed 1) on four of the unseen renders (speed, seed)
UNSEEN_LONG_GAPS = ((1.5, 3), (2.5, 4), (3.0, 5), (1.25, 9))
UNSEEN_BURSTS = ((8, 16, 0.01, 1), (8, 16, 0.01, 2), (2, 6, 0.04, 1))  # (shortest, longest, probability, seed)
# ``--long-gaps``: (render, burst's shortest and longest, probability a frame starts one, seed);
# no burst in the first 100 frames (the map's take-off)
LONG_GAPS = tuple(("V1_01-x2", 8, 16, 0.01, n) for n in range(1, 6)) + tuple(("V1_01-x4", 2, 6, 0.04, n)
                                                                              for n in range(1, 6))  # fmt: skip


def rendered(name: str, speed: float, duration_s: float | None, seed: int = 1) -> Path:
    out = cache_dir() / f"health-{name}"
    if not (out / "synthetic.yaml").is_file():
        print(f"rendering {out} ...", flush=True)
        generate_sequence(out, SynthConfig(trajectory=str(V1_01_GT), speed=speed, duration_s=duration_s, seed=seed,
                                           workers=2, png_compression=0), overwrite=True)  # fmt: skip
    return out


def with_drops(src: Path, dst: Path, seed: int = 1, burst: tuple[int, int] = DROP_BURST, start: float = DROP_START,
               after: int = 0) -> Path:  # fmt: skip
    """``src`` with bursts of ``burst`` frames left out of cam0/data.csv (a frame after the first
    ``after`` starts one with probability ``start``; the images linked, not copied)."""
    if dst.exists():
        shutil.rmtree(dst)
    (dst / "mav0" / "cam0").mkdir(parents=True)
    for item in (src / "mav0").iterdir():
        if item.name != "cam0":
            (dst / "mav0" / item.name).symlink_to(item)
    for item in ("sensor.yaml", "data"):
        (dst / "mav0" / "cam0" / item).symlink_to(src / "mav0" / "cam0" / item)
    lines = (src / "mav0" / "cam0" / "data.csv").read_text().splitlines()
    rng, kept, k = random.Random(seed), [lines[0]], 1
    while k < len(lines):
        if k > after and rng.random() < start:
            k += rng.randint(*burst)
            continue
        kept.append(lines[k])
        k += 1
    (dst / "mav0" / "cam0" / "data.csv").write_text("\n".join(kept) + "\n")
    return dst


def measure(name: str, path: Path, work: Path, cfg: FrontendConfig) -> None:
    seq = open_sequence(path)
    gt = seq.groundtruth_cam0()
    res = run_source(seq, work / name, cfg)
    acc = frontend_accuracy(res.trajectory, gt, res.tracked_fraction)
    # the first map alone, up to the first re-initialisation or lost scale: a later map has a
    # scale of its own, so the whole run's drift mixes maps once there is more than one
    traj = res.trajectory
    end = min(res.map_starts) if res.map_starts else int(traj.timestamps_ns[-1]) + 1
    first = traj.between(int(traj.timestamps_ns[0]), end - 1)
    first_acc = frontend_accuracy(first, gt, res.tracked_fraction)
    first_s = (int(first.timestamps_ns[-1]) - int(first.timestamps_ns[0])) * 1e-9
    first_drift = f"{100 * first_acc.scale_drift:.0f} %" if first_acc.scale_drift is not None else "-"
    ratio = np.array([row[res.frames.columns.index("backend_scale")] for row in res.frames.rows], float)
    ratio = ratio[np.isfinite(ratio)]
    jump = float(np.exp(np.abs(np.diff(np.log(ratio))).max())) if ratio.size > 1 else float("nan")
    h = res.health or {}
    lost = res.summary().get("scale_lost_s", [])
    verdict = {True: "trusted", False: "NOT TO BE TRUSTED", None: "unchecked"}[h.get("trusted")]
    drift = f"{100 * acc.scale_drift:.0f} %" if acc.scale_drift is not None else "-"
    print(f"{name:<30} {acc.ate_rmse_m:>8.3f} {drift:>8} {first_s:>7.1f} {first_drift:>7} "
          f"{h.get('ratio_span') or float('nan'):>6.2f} {h.get('ratio_change') or float('nan'):>6.2f} {jump:>7.2f} "
          f"{h.get('rejected', 0):>4}/{h.get('solves', 0):<4} {len(res.reinitialised):>6} "
          f"{','.join(f'{t:.1f}' for t in lost) or '-':<16} {len(res.map_starts) + 1:>2}/{h.get('maps_joined', 0):<2} "
          f"{verdict}", flush=True)  # fmt: skip
    for line in res.log:  # gaps the gyroscope bridged (its bias), frames tracked again, frames of a mirrored map
        if line.startswith(("gyroscope:", "wider prediction:", "mirrored map:")):
            print(f"{'':<30} {line}", flush=True)
        elif line.startswith("back end:") and "bundle adjustments" in line:  # its solves that met a degenerate point
            near = re.search(r"(\d+) points left out at a keyframe centre", line)
            once = re.search(r"(\d+) points found again left out of a window that saw them once", line)
            stalled = re.search(r"(\d+) solves took no step", line)
            print(f"{'':<30} back end: {near[1] if near else 0} points left out at a keyframe centre or behind it, "
                  f"{once[1] if once else 0} found again but seen once, {stalled[1] if stalled else 0} solves took "
                  "no step", flush=True)  # fmt: skip
    if "--scale" in sys.argv and gt is not None and seq.imu is not None:
        scale_step(res, seq, gt)


def scale_step(res: PoseSourceResult, seq: Sequence, gt: Trajectory) -> None:
    """The scale step on the front end's trajectory, as ``run`` makes it: a line per estimator."""
    run = estimate_scale(res.trajectory, seq.imu, seq.bTc, ["ekf", "svsf", "svsf-ekf", "asvsf", "fixed-lag"],
                         application_scale(), res.scale_segments)  # fmt: skip
    rows = estimator_rows(run, reference_from_groundtruth(res.trajectory, gt, EvaluationConfig()))
    name, trusted, _ = run.product()
    cells = ", ".join(f"{r['filter']} {r['ate_se3']:.3f} m{'' if r['trusted'] else ' (untrusted)'}" for r in rows)
    print(f"{'':<30} scale step, metric ATE SE(3): {cells}; the product: {name}, "
          f"{'trusted' if trusted else 'NOT TRUSTED'}", flush=True)  # fmt: skip


def main() -> None:
    if not V1_01_GT.is_file():
        sys.exit(f"{V1_01_GT}: not found (set MONO_SLAM_DATA)")
    cfg = FrontendConfig()
    if "--no-p3p" in sys.argv:  # the tracker without its P3P hypothesis, for the comparison
        cfg = replace(cfg, tracker=replace(cfg.tracker, pnp_hypothesis=False))
    if "--no-gyro" in sys.argv:  # no gyroscope: gaps of frames and turns predicted by constant velocity alone
        cfg = replace(cfg, gyro_gaps=False, gyro_frames=False)
    if "--gyro-gaps-only" in sys.argv:  # the gyroscope across gaps of frames only (the default until 2026-12-24)
        cfg = replace(cfg, gyro_frames=False)
    if "--no-widen" in sys.argv:  # a frame the prediction missed is not tracked again, wider
        cfg = replace(cfg, tracker=replace(cfg.tracker, widen_below=0.0))
    if "--ekf" in sys.argv:  # the EKF alone
        cfg = replace(cfg, backend=replace(cfg.backend, kind="none"))
    if "--no-join" in sys.argv:  # a map started anew keeps a scale of its own
        cfg = replace(cfg, backend=replace(cfg.backend, loop=replace(cfg.backend.loop, join_maps=False)))
    only = [a for a in sys.argv[1:] if not a.startswith("--")]
    if "--long-gaps" in sys.argv and "--unseen" in sys.argv:  # long gaps on renders nothing was tuned on
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            gaps = {}
            for v, n in UNSEEN_LONG_GAPS:
                render = rendered(f"V1_01-x{v:g}-s{n}", v, 60.0, seed=n)
                for lo, hi, p, s in UNSEEN_BURSTS:
                    gaps[f"x{v:g} s{n}, {lo}-{hi} at {100 * p:g} %, seed {s}"] = with_drops(
                        render, work / f"{v:g}-{n}-{lo}-{s}", seed=s, burst=(lo, hi), start=p, after=100
                    )
            _table(gaps, only, work, cfg)
        return
    if "--long-gaps" in sys.argv:
        with tempfile.TemporaryDirectory() as tmp:
            work = Path(tmp)
            src = {"V1_01-x2": rendered("V1_01-x2", 2.0, None), "V1_01-x4": rendered("V1_01-x4", 4.0, None)}
            gaps = {f"{r[-3:]}, {lo}-{hi} at {100 * p:g} %, seed {n}":
                    with_drops(src[r], work / f"{r}-{n}", seed=n, burst=(lo, hi), start=p, after=100)
                    for r, lo, hi, p, n in LONG_GAPS}  # fmt: skip
            _table(gaps, only, work, cfg)
        return
    if "--unseen" in sys.argv:  # only the renders nothing was tuned on
        unseen = {f"V1_01 at {v:g}x, seed {n} (60 s)": rendered(f"V1_01-x{v:g}-s{n}", v, 60.0, seed=n)
                  for v, n in UNSEEN}  # fmt: skip
        with tempfile.TemporaryDirectory() as tmp:
            _table(unseen, only, Path(tmp), cfg)
        return
    flights = {
        "V1_01 at 0.5x (45 s)": rendered("V1_01-x0.5", 0.5, 90.0),
        "V1_01 at 2x": rendered("V1_01-x2", 2.0, None),
        # the fast class of issue 20 (a render of a fast, aggressive flight lost its scale): at
        # 4x the EKF alone drifts 91 % and the back end does not hold it
        "V1_01 at 4x": rendered("V1_01-x4", 4.0, None),
        # a render with another seed (its textures, its IMU's noise and bias) at 1.5x: its fast
        # turns at take-off (30-50 deg/s) lost the scale with the gyroscope across gaps only
        "V1_01 at 1.5x, seed 7 (60 s)": rendered("V1_01-x1.5-s7", 1.5, 60.0, seed=7),
    }
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        flights["V1_01 at 2x, dropped"] = with_drops(flights["V1_01 at 2x"], work / "dropped")
        flights["V1_01 at 2x, dropped (seed 2)"] = with_drops(flights["V1_01 at 2x"], work / "dropped2", seed=2)
        flights["built-in sequence"] = ensure_default_sequence(log=print)
        for mh in ("MH_01_easy", "MH_03_medium", "MH_05_difficult"):
            if (cache_dir() / f"replay-{mh}" / "synthetic.yaml").is_file():
                flights[f"{mh} replay"] = cache_dir() / f"replay-{mh}"
        _table(flights, only, work, cfg)


def _table(flights: dict[str, Path], only: list[str], work: Path, cfg: FrontendConfig) -> None:
    print(f"{'flight':<30} {'ATE (m)':>8} {'drift':>8} {'map 1 s':>7} {'drift':>7} {'span':>6} {'24 BA':>6} "
          f"{'jump':>7} {'rejected':>9} {'reinit':>6} {'scale lost (s)':<16} {'maps/joined':<5} verdict")  # fmt: skip
    for name, path in flights.items():
        if not only or any(o in name for o in only):
            measure(name, path, work, cfg)


if __name__ == "__main__":
    main()
