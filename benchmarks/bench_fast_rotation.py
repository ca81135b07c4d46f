"""Fast rotation: where the front end stops holding, on renders of a turning camera.

A camera turning about the vertical (after 2 s at rest and a 1 s ramp) at 2.4, 5 and 8 deg
a frame at 20 Hz, the 2.4 deg turn also with motion blur (30 ms exposure) and rolling
shutter (30 ms readout), both made from a 100 Hz render, and the turn with a jerk (a
1.3 Hz yaw and 2 Hz roll oscillation of amplitude A rad on top). For each: frames tracked,
the orientation drift at the end (deg), and the frame-to-frame rotation error as a fraction
of the motion, and how many frames the rotation prior corrected; three settings: the
constant-velocity prediction alone (the 2008 front end), the same with a larger
angular-acceleration noise (15 rad/s^2, the first fix tried), and the rotation prior
(:mod:`mono_slam.frontend.rotation_prior`, the default). Then the same settings on the real
clips of ``../shared/data/realseq`` (TUM fr2_desk, KITTI 00) and, with ``--replays``, on
the MH_01 and MH_05 replays of ``benchmarks/bench_frontend.py --accuracy`` (what each costs
where the motion is smooth). Last, on the TUM clip, the EKF's frame-to-frame rotations and
those the prior measures, against the ground truth and each other (what limits that figure).

Run: ``.venv/bin/python benchmarks/bench_fast_rotation.py [--replays]`` (renders in a
temporary folder, about 6 minutes on 2 cores; 6 more with the replays).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from mono_slam.datasets.sequence import open_sequence  # noqa: E402
from mono_slam.datasets.synthetic.default import cache_dir  # noqa: E402
from mono_slam.datasets.synthetic.generate import render_motion  # noqa: E402
from mono_slam.datasets.synthetic.motion import hand_turn  # noqa: E402
from mono_slam.eval.frontend import orientation_drift_deg  # noqa: E402
from mono_slam.frontend.backend import BackendConfig  # noqa: E402
from mono_slam.frontend.sources import FrontendConfig, run_source  # noqa: E402
from mono_slam.frontend.tracker import Tracker, TrackerConfig, Visible  # noqa: E402

RATE_HZ = 20.0


def render(folder: Path, rate_hz: float, deg_per_frame: float, jerk_rad: float = 0.0, duration_s: float = 12.0) -> Path:
    """A render of :func:`datasets.synthetic.motion.hand_turn` (its turn per frame at this benchmark's rate)."""
    return render_motion(folder, *hand_turn(deg_per_frame, RATE_HZ, jerk_rad, duration_s), camera_rate_hz=rate_hz)


def degrade(fast: Path, out: Path, exposure: int, readout: int) -> Path:
    """A 20 Hz sequence from a 100 Hz render: each frame the mean of ``exposure`` sub-frames,
    its rows read out over ``readout`` sub-frames (a band each)."""
    shutil.copytree(fast, out, ignore=shutil.ignore_patterns("*.png"))
    lines = (fast / "mav0/cam0/data.csv").read_text().splitlines()
    rows = [ln.split(",") for ln in lines[1:]]

    def sub(k: int) -> np.ndarray:
        return cv2.imread(str(fast / "mav0/cam0/data" / rows[k][1]), cv2.IMREAD_GRAYSCALE).astype(np.float32)

    kept = [lines[0]]
    for k in range(0, len(rows) - exposure - readout, 5):
        bands = [np.mean([sub(k + b + j) for j in range(exposure)], axis=0) for b in range(readout)]
        img = np.empty_like(bands[0])
        h = img.shape[0]
        for b, band in enumerate(bands):
            img[b * h // readout : (b + 1) * h // readout] = band[b * h // readout : (b + 1) * h // readout]
        cv2.imwrite(str(out / "mav0/cam0/data" / rows[k][1]), np.clip(img + 0.5, 0, 255).astype(np.uint8))
        kept.append(",".join(rows[k]))
    (out / "mav0/cam0/data.csv").write_text("\n".join(kept) + "\n")
    return out


SETTINGS = {  # the tracker without the rotation prior, with a larger sigma_alpha, with the prior
    "no prior": replace(TrackerConfig(), rotation_prior=False),
    "no prior, sigma_alpha 15": replace(TrackerConfig(), rotation_prior=False, sigma_alpha=15.0),
    "rotation prior (default)": TrackerConfig(),
}


def measure(seq_path: Path, out: Path, tracker: TrackerConfig) -> str:
    seq = open_sequence(seq_path)
    gt = seq.groundtruth_cam0()
    assert gt is not None
    r = run_source(seq, out, FrontendConfig(tracker=tracker, backend=BackendConfig(kind="none")))
    tr = r.trajectory
    drift = orientation_drift_deg(tr, gt)
    Re, Rg = tr.rotations, gt.interpolate(tr.timestamps_ns).rotations
    d_est, d_gt = Re[:-1].inv() * Re[1:], Rg[:-1].inv() * Rg[1:]
    err, motion = np.degrees((d_gt.inv() * d_est).magnitude()), np.degrees(d_gt.magnitude())
    moving = motion > 1.0
    rel = 100 * np.median(err[moving] / motion[moving]) if moving.any() else float("nan")
    fired = next((ln.split(" of ")[-1] for ln in r.log if ln.startswith("rotation prior")), "-")
    return f"{100 * r.tracked_fraction:5.1f} %, {drift[-1]:6.1f} deg, {rel:6.1f} %, prior {fired:>10}"


class _Recording(Tracker):
    """The default tracker, recording the orientation the rotation prior measures each frame."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.measured: dict[int, np.ndarray] = {}

    def measure_orientation(self, small: np.ndarray, visible: Visible) -> np.ndarray | None:
        q = super().measure_orientation(small, visible)
        if q is not None and self.t_last is not None:
            self.measured[self.t_last] = q
        return q


def agreement(clip: Path, skip: int = 10) -> str:
    """Two image estimates of each frame-to-frame rotation against the ground truth and each
    other, from frame ``skip`` on (after the start from rest): the EKF's, and the one the
    rotation prior measures (LK + Wahba, from the EKF's last pose). When they agree with each
    other far better than with the ground truth, the ground truth limits the figure."""
    seq = open_sequence(clip)
    cam, gt = seq.camera, seq.groundtruth_cam0()
    assert cam is not None and gt is not None
    tr = _Recording(cam.sensor.model, TrackerConfig())
    ts = [int(t) for t in cam.timestamps]
    est = []
    for k, t in enumerate(ts):
        tr.process(t, cam.image(k))
        est.append(Rotation.from_quat(tr.state.q[[1, 2, 3, 0]]))
    g = gt.interpolate(np.array(ts, np.int64)).rotations
    e_gt, m_gt, e_m = [], [], []
    for k in range(max(skip, 1), len(ts)):
        if ts[k] not in tr.measured:
            continue
        d_gt, d_e = g[k - 1].inv() * g[k], est[k - 1].inv() * est[k]
        d_m = est[k - 1].inv() * Rotation.from_quat(tr.measured[ts[k]][[1, 2, 3, 0]])
        e_gt.append((d_gt.inv() * d_e).magnitude())
        m_gt.append((d_gt.inv() * d_m).magnitude())
        e_m.append((d_e.inv() * d_m).magnitude())
    med = [float(np.degrees(np.median(x))) for x in (e_gt, m_gt, e_m)]
    return (f"frames {skip}-{len(ts) - 1}, median deg a frame: EKF vs ground truth {med[0]:.2f}, measured vs "
            f"ground truth {med[1]:.2f}, EKF vs measured {med[2]:.2f}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--replays", action="store_true", help="also the cached MH_01 / MH_05 replays")
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("MONO_SLAM_DATA", "../shared/data/euroc")))
    args = ap.parse_args()
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        cases: list[tuple[str, Path]] = []
        for deg in (2.4, 5.0, 8.0):
            cases.append((f"turn {deg} deg/frame", render(root / f"turn{deg}", RATE_HZ, deg)))
        fast = render(root / "turn2.4_100hz", 5 * RATE_HZ, 2.4)
        cases.append(("turn 2.4, 30 ms blur", degrade(fast, root / "blur", 3, 1)))
        cases.append(("turn 2.4, 30 ms rolling shutter", degrade(fast, root / "rs", 1, 3)))
        cases.append(("turn 2.4, blur and rolling shutter", degrade(fast, root / "blur_rs", 3, 3)))
        for a in (0.1, 0.2):
            cases.append((f"turn 2.4 with a jerk of {a} rad", render(root / f"jerk{a}", RATE_HZ, 2.4, a)))
        print("fast rotation (the EKF alone): tracked, orientation drift at the end, frame-to-frame error")
        print(f"  {'':<36} " + " | ".join(SETTINGS))
        cases += [(f"real: {n}", args.data.parent / "realseq" / n) for n in ("TUM_fr2_desk", "KITTI_00_f100")]
        if args.replays:
            for n in ("MH_01_easy", "MH_05_difficult"):
                replay = cache_dir() / f"replay-{n}"
                if (replay / "synthetic.yaml").is_file():
                    cases.append((f"replay: {n}", replay))
                else:
                    print(f"  {replay} not rendered: run benchmarks/bench_frontend.py --accuracy first")
        for name, path in cases:
            cells = [measure(path, root / f"out{k}", tracker) for k, tracker in enumerate(SETTINGS.values())]
            print(f"  {name:<36} " + " | ".join(cells), flush=True)
        tum = args.data.parent / "realseq" / "TUM_fr2_desk"
        print(f"the TUM clip's frame-to-frame error: {agreement(tum)}")


if __name__ == "__main__":
    main()
