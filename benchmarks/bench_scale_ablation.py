"""Why the filters' scale is worse than the smoother's on the MH replays: ablations.

For each rendered replay of a real flight (MH_01 / MH_03 / MH_05 with its real imu0;
rendered into the cache on first use, as ``bench_frontend.py --accuracy`` does), our front
end's trajectory (the default: rotation prior, back end with re-detection), then the scale
step on it with one thing changed at a time (docs/scale.md, "Why the filters were worse"):

- ``today``: the default scale step (the input checks on: gyro bias and clock offset from
  the rotation rates, gravity from the first seconds of motion where the rest disagrees);
- ``before``: the checks off (the rest alone aligns the frames and gives the gyro bias:
  the scale step as it was before issue 19);
- ``GT poses``: the ground truth's camera poses in our poses' SLAM frame and scale (the
  Sim(3) of our poses on it), at our poses' times;
- ``GT rotations``, ``GT positions``: one half of our poses replaced by the ground truth's;
- ``smoother's biases``: the IMU corrected by the offline smoother's accelerometer and gyro
  biases (estimated on the same poses);
- ``IMU low-passed``: the IMU through the smoother's 10 Hz zero-phase low-pass;
- ``front end's sigma``: the vision position sigma of every pose from the EKF's own
  covariance (``frames.csv``'s ``sigma_position``) instead of one constant;
- ``paper-like Q``: the filters' process noise as it was (velocity 1e-4, acceleration 4, for
  all four, nothing raised from the data; docs/scale.md, "The process noise");
- ``no jerk from data``: today's process noise without the acceleration's raise to the
  jerk measured in the IMU.

Then the same on renders of V1_01's real path (``bench_frontend_health.py``'s, cached there)
at half, twice and four times its speed: a Vicon-room flight the defaults were not tuned on;
at half speed the accelerations are a quarter of the flight's and the IMU's accelerometer bias
(0.05-0.11 m/s^2, outside the paper's model) is as large as the manoeuvres (docs/scale.md, "The
accelerometer bias on a slow flight").

Printed per flight and estimator: the scale RMSE against the global Sim(3) scale and
against the 10 s windowed one (``global / local``), t >= 10 s, and the vision NIS median.
Then the targets of issue 19 on the replays and the built-in sequence (``today``): per
estimator the scale RMSE, the time from which it stays within 1 % of the reference, the
metric ATE SE(3) of the trajectory handed out (every pose with the last scale of its map)
against the bound ``1.5 x the front end's Sim(3) ATE + 1 cm`` and of the live one (each pose as
placed while running), how many times faster than the flight it ran, and whether it is trusted;
which the product hands out; and what the data so far allows: the offline smoother on the poses
up to t, every 2.5 s, against the fixed-lag smoother at t (the time from which it stays within
1 % bounds any online estimator's).

Run: ``.venv/bin/python benchmarks/bench_scale_ablation.py [--data ../shared/data/euroc]``
(about 11 minutes, most of it the front end on the three replays and the three renders; 4 more
to render the replays the first time, and as many for the renders).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from mono_slam.app.config import application_scale
from mono_slam.datasets.sequence import ImuData, open_sequence
from mono_slam.datasets.synthetic.default import cache_dir, ensure_default_sequence
from mono_slam.datasets.trajectory import Trajectory, associate
from mono_slam.eval.align import umeyama
from mono_slam.eval.frontend import frontend_accuracy
from mono_slam.eval.scale_results import EvaluationConfig, estimator_rows, reference_from_groundtruth
from mono_slam.frontend.slam import run_slam
from mono_slam.scale.config import ProcessNoise
from mono_slam.scale.estimate import estimate_scale
from mono_slam.scale.history import within_from
from mono_slam.scale.noise import measured_jerk_density
from mono_slam.scale.smoother import lowpass_imu, smooth_scale

FLIGHTS = ("MH_01_easy", "MH_03_medium", "MH_05_difficult")
RENDERS = {"V1_01 at 0.5x": ("V1_01-x0.5", 0.5, 90.0), "V1_01 at 2x": ("V1_01-x2", 2.0, None),
           "V1_01 at 4x": ("V1_01-x4", 4.0, None)}  # fmt: skip
ORB_SLAM3_VI = {"MH_01_easy": 0.032, "MH_03_medium": 0.033, "MH_05_difficult": 0.071}  # mono-inertial, real images
ESTIMATORS = ["ekf", "svsf", "svsf-ekf", "asvsf", "fixed-lag"]


def replay(data: Path, name: str) -> Path:
    from mono_slam.datasets.synthetic.generate import SynthConfig, generate_sequence

    seq = cache_dir() / f"replay-{name}"
    if not (seq / "synthetic.yaml").is_file():
        print(f"  rendering {seq} (first use)", flush=True)
        generate_sequence(seq, SynthConfig(trajectory=str(data / name), duration_s=None, imu="real", workers=2),
                          overwrite=True)  # fmt: skip
    return seq


def in_slam_frame(poses: Trajectory, gt: Trajectory) -> tuple[np.ndarray, Rotation]:
    """The ground truth's camera poses at ``poses``' times, in their SLAM frame and scale."""
    i, j = associate(poses, gt, 0.02)
    R, t, s = umeyama(poses.positions[i], gt.positions[j], True)
    g = gt.interpolate(poses.timestamps_ns)
    return (g.positions - t) @ R / s, Rotation.from_matrix(R.T) * g.rotations


def cells(poses: Trajectory, imu: ImuData, bTc: np.ndarray, seg: np.ndarray | None, ref, **kw) -> str:  # type: ignore[no-untyped-def]
    cfg = kw.pop("cfg", application_scale())
    run = estimate_scale(poses, imu, bTc, ESTIMATORS, cfg, seg, kw.pop("position_sigma", None))
    out = []
    for r in estimator_rows(run, ref):
        loc = r.get("scale_rmse_local")
        out.append(f"{100 * r['scale_rmse']:5.1f}/{100 * (loc if loc is not None else np.nan):4.1f} "
                   f"({r.get('nis_vision_median', np.nan):4.1f})")  # fmt: skip
    return " | ".join(out)


def targets(name: str, poses: Trajectory, imu: ImuData, bTc: np.ndarray, seg: np.ndarray | None, ref,  # type: ignore[no-untyped-def]
            frontend_ate: float) -> None:  # fmt: skip
    run = estimate_scale(poses, imu, bTc, ESTIMATORS, application_scale(), seg)
    bound = 1.5 * frontend_ate + 0.01
    anchor = ORB_SLAM3_VI.get(name)
    print(f"  targets ({name}; front end Sim(3) ATE {frontend_ate:.3f} m, so ATE SE(3) <= {bound:.3f} m"
          + (f"; ORB-SLAM3 mono-inertial {anchor:.3f} m" if anchor else "") + "):")  # fmt: skip
    for r in estimator_rows(run, ref):
        h = run.histories[r["filter"]]
        within = h.converged_s(ref.scale, 0.01)
        print(f"    {r['filter']:<10} scale RMSE {100 * r['scale_rmse']:5.2f} %, within 1 % from "
              f"{'never' if within is None else f'{within:5.1f} s'}, ATE SE(3) {r['ate_se3']:.3f} m "
              f"({'<=' if r['ate_se3'] <= bound else '>'} bound; live {r['ate_se3_live']:.3f} m), "
              f"{r['realtime_factor']:6.0f} x real time, vision NIS median {r.get('nis_vision_median', np.nan):.2f}, "
              f"trusted {r['trusted']}")  # fmt: skip
    p, trusted, why = run.product()
    print(f"    the product: {p} ({'trusted' if trusted else 'not trusted: ' + why})")
    so_far(run, ref)


def so_far(run, ref, step_s: float = 2.5, marks: tuple[float, ...] = (10.0, 30.0, 60.0)) -> None:  # type: ignore[no-untyped-def]
    """What the data up to t allows: the offline smoother on the first map's poses up to t (the
    same IMU, clock and frames as the online estimators), every ``step_s`` seconds, against the
    fixed-lag smoother's estimate at t. Its 'within 1 % from' bounds any online estimator's."""
    assert run.poses is not None and run.imu is not None and run.bTc is not None
    poses = run.poses if run.segments is None else run.poses.subset(np.asarray(run.segments) == run.segments[0])
    h = run.histories["fixed-lag"]
    t_rel = (poses.timestamps_ns - run.origin_ns) * 1e-9
    grid = np.arange(step_s * np.ceil(max(5.0, t_rel[0] + 5.0) / step_s), t_rel[-1] + 1e-9, step_s)
    offline, online = [], []
    for T in grid:
        sub = poses.subset(t_rel <= T)
        try:
            offline.append(smooth_scale(sub, run.imu, run.bTc, alignment=run.alignment).scale)
        except (RuntimeError, ValueError):  # an ill-posed start: no optimum there
            offline.append(np.inf)  # outside any tolerance
        k = np.searchsorted(h.times_s, T, side="right") - 1
        online.append(h.scale[k] if k >= 0 else np.nan)
    off, on = np.asarray(offline) / ref.scale - 1.0, np.asarray(online) / ref.scale - 1.0
    off[~np.isfinite(off)] = np.nan  # printed as no optimum
    off_a, on_a = np.abs(off), np.abs(on)
    t_within = within_from(grid, np.asarray(offline), ref.scale, 0.01)
    within = "never" if t_within is None else f"{t_within:.1f} s"
    at = ", ".join(f"{m:g} s {100 * off[i]:+.2f} / {100 * on[i]:+.2f} %" for m in marks
                   if (i := int(np.searchsorted(grid, m))) < grid.size)  # fmt: skip
    late = grid >= 10.0
    rms_off, rms_on = (100 * np.sqrt(np.nanmean(a[late] ** 2)) for a in (off_a, on_a))
    print(
        f"    the data so far (the offline smoother on the poses up to t, every {step_s:g} s): within 1 % from "
        f"{within}; error offline / fixed-lag at {at}; RMS over t >= 10 s {rms_off:.2f} / {rms_on:.2f} %"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("MONO_SLAM_DATA", "../shared/data/euroc")))
    args = ap.parse_args()
    print("scale RMSE global / local in %, t >= 10 s (vision NIS median), per estimator: " + " | ".join(ESTIMATORS))
    os.environ["MONO_SLAM_DATA"] = str(args.data.resolve())  # where bench_frontend_health finds V1_01's ground truth
    with tempfile.TemporaryDirectory() as tmp:
        from bench_frontend_health import rendered

        flights = {name: replay(args.data, name) for name in FLIGHTS}
        flights.update({name: rendered(*how) for name, how in RENDERS.items()})
        for name, seq_path in flights.items():
            fe = run_slam(seq_path, Path(tmp) / name.replace(" ", "_"))
            seq = open_sequence(seq_path)
            gt, imu, bTc = seq.groundtruth_cam0(), seq.imu, seq.bTc
            assert gt is not None and imu is not None
            poses, seg = fe.trajectory, fe.scale_segments
            ref = reference_from_groundtruth(poses, gt, EvaluationConfig())
            p_gt, r_gt = in_slam_frame(poses, gt)
            sm = smooth_scale(poses, imu, bTc)
            assert sm.keyframe_t_ns is not None and sm.accel_bias is not None and sm.gyro_bias is not None
            ba = np.stack([np.interp(imu.timestamps_ns, sm.keyframe_t_ns, sm.accel_bias[:, k]) for k in range(3)], 1)
            bg = np.stack([np.interp(imu.timestamps_ns, sm.keyframe_t_ns, sm.gyro_bias[:, k]) for k in range(3)], 1)
            sigma = np.array([s.sigma_position for s in fe.stats if s.tracked])
            own_sigma = sigma if sigma.size == len(poses) else None
            unbiased = ImuData(imu.timestamps_ns, imu.gyro - bg, imu.accel - ba)
            before = application_scale()
            before.checks = dataclasses.replace(before.checks, enabled=False)
            paper_q = application_scale()
            paper_q.process = ProcessNoise(acceleration_from_data=False)
            paper_q.svsf_process = ProcessNoise(acceleration_from_data=False)
            no_jerk = application_scale()
            no_jerk.process.acceleration_from_data = no_jerk.svsf_process.acceleration_from_data = False
            t = poses.timestamps_ns
            rows = {
                "today": cells(poses, imu, bTc, seg, ref),
                "before (checks off)": cells(poses, imu, bTc, seg, ref, cfg=before),
                "GT poses": cells(Trajectory(t, p_gt, r_gt.as_quat(), "slam"), imu, bTc, None, ref),
                "GT rotations": cells(Trajectory(t, poses.positions, r_gt.as_quat(), "slam"), imu, bTc, seg, ref),
                "GT positions": cells(Trajectory(t, p_gt, poses.quaternions, "slam"), imu, bTc, seg, ref),
                "smoother's biases": cells(poses, unbiased, bTc, seg, ref),
                "IMU low-passed 10 Hz": cells(poses, lowpass_imu(imu, 10.0), bTc, seg, ref),
                "front end's sigma": cells(poses, imu, bTc, seg, ref, position_sigma=own_sigma),
                "paper-like Q": cells(poses, imu, bTc, seg, ref, cfg=paper_q),
                "no jerk from data": cells(poses, imu, bTc, seg, ref, cfg=no_jerk),
            }
            print(f"{name} (front end: Sim(3) scale {ref.scale:.4f}, windowed drift {100 * (ref.drift or 0):.1f} %; "
                  f"offline smoother {100 * (sm.scale / ref.scale - 1):+.2f} %; the IMU's jerk density "
                  f"{measured_jerk_density(imu):.3g} (m/s^2)^2/s)", flush=True)  # fmt: skip
            for k, v in rows.items():
                print(f"  {k:<22} {v}", flush=True)
            fe_ate = frontend_accuracy(poses, gt, fe.tracked_fraction, reference=ref).ate_rmse_m
            targets(name, poses, imu, bTc, seg, ref, fe_ate)
        builtin = ensure_default_sequence()
        fe = run_slam(builtin, Path(tmp) / "builtin")
        seq = open_sequence(builtin)
        gt = seq.groundtruth_cam0()
        assert gt is not None and seq.imu is not None
        ref = reference_from_groundtruth(fe.trajectory, gt, EvaluationConfig())
        fe_ate = frontend_accuracy(fe.trajectory, gt, fe.tracked_fraction, reference=ref).ate_rmse_m
        targets("built-in", fe.trajectory, seq.imu, seq.bTc, fe.scale_segments, ref, fe_ate)


if __name__ == "__main__":
    main()
