"""Generate a complete synthetic EuRoC ASL sequence (cam0 images, imu0, ground truth).

The recipe, in :func:`generate_sequence`:

1. the body trajectory ``wTb(t)``: generated (:func:`generate_flight`) or a spline
   fitted to a real ground-truth file (``SynthConfig.trajectory``);
2. timestamps: the source's own cam0 / ground-truth / imu0 timestamps when replaying a
   EuRoC folder, regular ones (20 Hz camera, 200 Hz IMU) otherwise;
3. the world: a machine hall placed around the camera path;
4. images: each frame rendered at ``wTc = wTb(t) bTc`` (in parallel if ``workers > 1``);
5. imu0: synthesised from the same spline, or the real imu0 rows copied verbatim;
6. ground truth (17 columns) from the spline; sensor.yaml files; ``synthetic.yaml``
   with the configuration, so that a sequence can be regenerated exactly.

The folder is built under a temporary name and renamed into place when complete,
so an interrupted run never leaves a half-written sequence behind.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from mono_slam.datasets import cancel
from mono_slam.datasets.atomic import atomic_directory, atomic_write_text, check_output_folder
from mono_slam.datasets.camera import PinholeRadtan
from mono_slam.datasets.csvio import read_data_lines
from mono_slam.datasets.errors import DatasetError, MissingPathError, MonoSlamError, ParseError
from mono_slam.datasets.formats.euroc import EUROC_CAM0, EUROC_bTc0, find_mav0, read_camera, read_groundtruth, read_imu
from mono_slam.datasets.synthetic import ImuKind
from mono_slam.datasets.synthetic.imu import ADIS16448, synthesize_imu
from mono_slam.datasets.synthetic.motion import SplineTrajectory, generate_flight
from mono_slam.datasets.synthetic.render import Renderer, SensorModel
from mono_slam.datasets.synthetic.textures import make_textures
from mono_slam.datasets.synthetic.world import World, build_hall
from mono_slam.datasets.synthetic.writer import (
    body_yaml,
    camera_yaml,
    groundtruth_yaml,
    imu_yaml,
    write_camera_csv,
    write_groundtruth_csv,
    write_imu_csv,
)
from mono_slam.datasets.yamlio import dump_yaml_text

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation

Progress = Callable[[int, int], None]


@dataclass
class SynthConfig:
    """What to generate. Times are seconds; windows are relative to the trajectory's start."""

    seed: int = 0
    duration_s: float | None = 60.0  # generated flights: length; replay: window length (None = all)
    start_s: float = 0.0  # window start (replay) - ignored for generated flights
    end_s: float | None = None  # window end (replay); overrides duration_s
    camera_rate_hz: float = 20.0  # used when the source has no cam0 timestamps
    imu_rate_hz: float = 200.0
    trajectory: str | None = None  # ground-truth CSV (or EuRoC folder) to replay
    speed: float = 1.0  # replay: the flight flown this many times faster (0.5: at half speed)
    imu: ImuKind = "synthetic"
    image_noise: bool = True
    imu_noise: bool = True
    exposure_changes: bool = False
    render_images: bool = True
    workers: int = 1
    png_compression: int = 1  # 0 stores (fastest, largest); 1-9 deflate (lossless either way)
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class SynthResult:
    path: Path
    frames: int
    imu_samples: int
    groundtruth_samples: int
    duration_s: float
    path_length_m: float
    world: World


# ------------------------------------------------------------------------ trajectory source
@dataclass
class _Source:
    spline: SplineTrajectory
    gt_timestamps: np.ndarray
    cam_timestamps: np.ndarray | None  # the source's own cam0 timestamps, if any
    imu_folder: Path | None  # the source's imu0, if any
    gt_biases: tuple[np.ndarray, np.ndarray] | None  # (gyro, accel) at gt_timestamps


def _load_replay(cfg: SynthConfig) -> _Source:
    assert cfg.trajectory is not None
    src = Path(cfg.trajectory)
    if not src.exists():
        raise MissingPathError(src, "trajectory to replay not found")
    gt_folder = src.parent if src.is_file() else None
    if src.is_dir():
        mav0 = find_mav0(src)
        gt_folder = next((mav0 / k for k in ("state_groundtruth_estimate0", "vicon0") if (mav0 / k).is_dir()), None)
        if gt_folder is None:
            raise MissingPathError(mav0, "no state_groundtruth_estimate0/ or vicon0/ pose ground truth to replay")
    assert gt_folder is not None
    gt = read_groundtruth(gt_folder) if gt_folder.name in ("state_groundtruth_estimate0", "vicon0") else None
    if gt is None:
        from mono_slam.datasets.trajio import read_trajectory

        traj = read_trajectory(src)
        ts, pos, quat, biases = traj.timestamps_ns, traj.positions, traj.quaternions, None
    else:
        assert gt.quaternions is not None
        ts, pos, quat = gt.timestamps, gt.positions, gt.quaternions
        biases = (gt.gyro_bias, gt.accel_bias) if gt.gyro_bias is not None and gt.accel_bias is not None else None
    if cfg.speed != 1.0:  # the same path in another time: its own camera times and a synthetic IMU
        ts = int(ts[0]) + np.round((ts - ts[0]) / cfg.speed).astype(np.int64)
        kept = np.concatenate([[True], np.diff(ts) > 0])  # a sped-up 200 Hz clock may repeat a stamp
        ts, pos, quat = ts[kept], pos[kept], quat[kept]
        biases = (biases[0][kept], biases[1][kept]) if biases is not None else None
    t0 = int(ts[0])
    start = t0 + round(cfg.start_s * 1e9)
    if cfg.end_s is not None:
        end = t0 + round(cfg.end_s * 1e9)
    elif cfg.duration_s is not None:
        end = start + round(cfg.duration_s * 1e9)
    else:
        end = int(ts[-1])
    keep = (ts >= start) & (ts <= end)
    if keep.sum() < 50:
        raise DatasetError(
            src, f"the window {cfg.start_s}-{(end - t0) * 1e-9:.2f} s holds {int(keep.sum())} poses; need 50"
        )
    from scipy.spatial.transform import Rotation

    try:
        spline = SplineTrajectory.fit(ts[keep], pos[keep], Rotation.from_quat(quat[keep]))
    except MonoSlamError as e:
        raise DatasetError(src, str(e)) from None
    mav0 = gt_folder.parent
    same_time = cfg.speed == 1.0
    cam_ts = read_camera(mav0 / "cam0").timestamps if same_time and (mav0 / "cam0" / "data.csv").is_file() else None
    imu_folder = mav0 / "imu0" if same_time and (mav0 / "imu0" / "data.csv").is_file() else None
    b = (biases[0][keep], biases[1][keep]) if biases is not None else None
    return _Source(spline, ts[keep], cam_ts, imu_folder, b)


def _regular(start_ns: int, end_ns: int, rate_hz: float) -> np.ndarray:
    step = round(1e9 / rate_hz)
    return np.arange(start_ns, end_ns + 1, step, dtype=np.int64)


# ------------------------------------------------------------------------ rendering workers
_WORKER: dict[str, Any] = {}


def _init_worker(camera: PinholeRadtan, world: World, texture_seed: int, sensor: SensorModel) -> None:
    cv2.setNumThreads(1)
    _WORKER["renderer"] = Renderer(camera, world, make_textures(texture_seed), sensor)


def _render_one(job: tuple[int, int, np.ndarray, float, int | None, str, int]) -> int:
    index, ts, wTc, gain, noise_seed, folder, compression = job
    renderer: Renderer = _WORKER["renderer"]
    seed = None if noise_seed is None else (noise_seed * 1_000_003 + index) & 0x7FFFFFFF
    img = renderer.render(wTc, seed, gain)
    ok, buf = cv2.imencode(".png", img, png_params(compression))
    if not ok:  # pragma: no cover - encoder failure
        raise RuntimeError(f"PNG encoding failed for frame {index}")
    path = Path(folder) / f"{ts}.png"
    tmp = path.with_suffix(".png.tmp")
    tmp.write_bytes(buf.tobytes())
    tmp.replace(path)
    return index


def png_params(compression: int) -> list[int]:
    """Lossless PNG; level 0 stores (fastest, ~360 kB a frame), 1-9 deflate (~230 kB)."""
    if compression == 0:
        return [cv2.IMWRITE_PNG_COMPRESSION, 0, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    return [cv2.IMWRITE_PNG_COMPRESSION, compression, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]


def exposure_gain(t_s: np.ndarray) -> np.ndarray:
    """A slow, auto-exposure-like brightness change (about -40 % .. +50 %)."""
    return np.exp(0.3 * np.sin(2 * np.pi * t_s / 9.0) + 0.12 * np.sin(2 * np.pi * t_s / 3.1 + 0.7))


# ------------------------------------------------------------------------ the recipe
def generate_sequence(
    out: str | Path, cfg: SynthConfig, progress: Progress | None = None, overwrite: bool = False
) -> SynthResult:
    out = Path(out)
    if cfg.imu == "real" and cfg.trajectory is None:
        raise DatasetError(out, "--imu real needs --trajectory (a real sequence to take imu0 from)")
    if cfg.speed != 1.0 and (cfg.imu == "real" or cfg.trajectory is None):
        what = "a replay (--trajectory)" if cfg.trajectory is None else "a synthetic IMU: the real one was at 1x"
        raise DatasetError(out, f"--speed {cfg.speed:g} needs {what}")
    check_output_folder(out, overwrite)

    # 1-2. trajectory and timestamps
    if cfg.trajectory is None:
        spline = generate_flight(cfg.duration_s or 60.0, cfg.seed)
        imu_ts = _regular(spline.start_ns, spline.end_ns, cfg.imu_rate_hz)
        source = _Source(spline, imu_ts, None, None, None)
    else:
        source = _load_replay(cfg)
        spline = source.spline
    lo, hi = spline.start_ns, spline.end_ns
    if source.cam_timestamps is not None:
        cam_ts = source.cam_timestamps[(source.cam_timestamps >= lo) & (source.cam_timestamps <= hi)]
    else:
        cam_ts = _regular(lo, hi, cfg.camera_rate_hz)
    gt_ts = source.gt_timestamps

    # 3. world around the camera path
    bTc = EUROC_bTc0
    cam_motion = spline.sample(cam_ts)
    wRb = cam_motion.rotation.as_matrix()
    cam_centres = cam_motion.position + wRb @ bTc[:3, 3]
    world = build_hall(cam_centres, np.random.default_rng([cfg.seed, 31]))

    with atomic_directory(out, overwrite=overwrite) as tmp:
        mav0 = tmp / "mav0"
        for d in ("cam0/data", "imu0", "state_groundtruth_estimate0"):
            (mav0 / d).mkdir(parents=True, exist_ok=True)

        # 4. images
        write_camera_csv(mav0 / "cam0" / "data.csv", cam_ts)
        atomic_write_text(
            mav0 / "cam0" / "sensor.yaml",
            camera_yaml(EUROC_CAM0, cfg.camera_rate_hz, bTc, "synthetic cam0 (EuRoC VI-Sensor MT9V034 calibration)"),
        )
        if cfg.render_images:
            _render_frames(mav0 / "cam0" / "data", cam_ts, spline, bTc, world, cfg, progress)

        # 5. imu0
        if cfg.imu == "real":
            assert source.imu_folder is not None, "checked above"
            _copy_imu_rows(
                source.imu_folder,
                mav0 / "imu0",
                lo,
                hi,
                whole=cfg.start_s == 0 and cfg.end_s is None and cfg.duration_s is None,
            )
            imu_n = read_imu(mav0 / "imu0").timestamps.size
            gt_gyro_bias = source.gt_biases[0] if source.gt_biases else np.zeros((gt_ts.size, 3))
            gt_accel_bias = source.gt_biases[1] if source.gt_biases else np.zeros((gt_ts.size, 3))
        else:
            imu_ts = _regular(lo, hi, cfg.imu_rate_hz)
            rng = np.random.default_rng([cfg.seed, 577])
            bias_g = rng.normal(0.0, 0.01, 3) if cfg.imu_noise else None
            bias_a = rng.normal(0.0, 0.05, 3) if cfg.imu_noise else None
            imu = synthesize_imu(spline, imu_ts, ADIS16448 if cfg.imu_noise else None, rng, bias_g, bias_a)
            write_imu_csv(mav0 / "imu0" / "data.csv", imu.timestamps, imu.gyro, imu.accel)
            atomic_write_text(
                mav0 / "imu0" / "sensor.yaml",
                imu_yaml(ADIS16448, cfg.imu_rate_hz, "synthetic imu0 (ADIS16448 noise model)"),
            )
            imu_n = imu.timestamps.size
            gt_gyro_bias = np.stack([np.interp(gt_ts, imu_ts, imu.gyro_bias[:, k]) for k in range(3)], axis=1)
            gt_accel_bias = np.stack([np.interp(gt_ts, imu_ts, imu.accel_bias[:, k]) for k in range(3)], axis=1)

        # 6. ground truth and metadata
        gt = spline.sample(gt_ts)
        write_groundtruth_csv(
            mav0 / "state_groundtruth_estimate0" / "data.csv",
            gt_ts, gt.position, gt.rotation.as_quat(), gt.velocity, gt_gyro_bias, gt_accel_bias,
        )  # fmt: skip
        atomic_write_text(
            mav0 / "state_groundtruth_estimate0" / "sensor.yaml",
            groundtruth_yaml("synthetic ground truth: the spline the images and IMU come from"),
        )
        atomic_write_text(mav0 / "body.yaml", body_yaml("synthetic MAV (mono-slam generator)"))
        meta = {
            "generator": "mono-slam datasets.synthetic",
            "config": asdict(cfg),
            "hall_min": world.hall_min.tolist(),
            "hall_max": world.hall_max.tolist(),
            "boxes": [[b[0].tolist(), b[1].tolist()] for b in world.boxes],
            "faces": len(world.faces),
        }
        atomic_write_text(tmp / "synthetic.yaml", dump_yaml_text(meta))

    length = float(np.linalg.norm(np.diff(gt.position, axis=0), axis=1).sum())
    return SynthResult(out, int(cam_ts.size), int(imu_n), int(gt_ts.size), (hi - lo) * 1e-9, length, world)


def _render_frames(
    folder: Path,
    cam_ts: np.ndarray,
    spline: SplineTrajectory,
    bTc: np.ndarray,
    world: World,
    cfg: SynthConfig,
    progress: Progress | None,
) -> None:
    m = spline.sample(cam_ts)
    wTb = np.tile(np.eye(4), (cam_ts.size, 1, 1))
    wTb[:, :3, :3] = m.rotation.as_matrix()
    wTb[:, :3, 3] = m.position
    wTc = wTb @ bTc
    t_s = spline.seconds(cam_ts)
    gains = exposure_gain(t_s) if cfg.exposure_changes else np.ones(cam_ts.size)
    noise_seed = cfg.seed if cfg.image_noise else None
    jobs = [
        (i, int(cam_ts[i]), wTc[i], float(gains[i]), noise_seed, str(folder), cfg.png_compression)
        for i in range(cam_ts.size)
    ]
    init_args = (EUROC_CAM0, world, cfg.seed, SensorModel())
    total = len(jobs)
    if cfg.workers <= 1:
        threads = cv2.getNumThreads()
        _init_worker(*init_args)
        try:
            for done, job in enumerate(jobs, start=1):
                _render_one(job)
                if progress:
                    progress(done, total)
                cancel.check()
        finally:
            cv2.setNumThreads(threads)
        return
    # spawn, not fork: a parent that has used OpenCV (or numba) holds thread pools whose
    # locks a forked child inherits in a locked state and then deadlocks on
    ctx = mp.get_context("spawn")
    with ctx.Pool(cfg.workers, initializer=_init_worker, initargs=init_args) as pool:
        for done, _ in enumerate(pool.imap_unordered(_render_one, jobs, chunksize=8), start=1):
            if progress:
                progress(done, total)
            cancel.check()


def _copy_imu_rows(src: Path, dst: Path, lo: int, hi: int, whole: bool) -> None:
    """Copy the real imu0 verbatim: the whole file, or its rows inside [lo, hi] (bytes kept)."""
    (dst / "sensor.yaml").write_bytes((src / "sensor.yaml").read_bytes())
    raw = (src / "data.csv").read_bytes()
    if whole:
        (dst / "data.csv").write_bytes(raw)
        return
    table = read_imu(src)  # validates the file
    keep_rows = set(table_lines(src / "data.csv", table.timestamps, lo, hi))
    out = []
    for i, line in enumerate(raw.split(b"\n"), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith(b"#") or i in keep_rows:
            out.append(line + b"\n")
    (dst / "data.csv").write_bytes(b"".join(out))


def table_lines(path: Path, timestamps: np.ndarray, lo: int, hi: int) -> np.ndarray:
    data = read_data_lines(path, ",")
    if len(data.lines) != timestamps.size:
        raise ParseError(path, "row count changed while reading")
    keep = (timestamps >= lo) & (timestamps <= hi)
    return data.line_numbers[keep]


def render_motion(folder: str | Path, t: np.ndarray, wpb: np.ndarray, wRb: Rotation, camera_rate_hz: float = 20.0,
                  workers: int = 2, overwrite: bool = False) -> Path:  # fmt: skip
    """A sequence rendered along a body motion of :mod:`~mono_slam.datasets.synthetic.motion`
    (``t`` in seconds from 1 s, ``wpb``, ``wRb``): the poses are written beside ``folder`` as
    ``<name>.tum`` and replayed with a synthetic IMU. Returns ``folder``."""
    from mono_slam.datasets.trajectory import Trajectory
    from mono_slam.datasets.trajio import write_tum

    folder = Path(folder)
    src = folder.parent / f"{folder.name}.tum"
    write_tum(src, Trajectory(1_000_000_000 + (np.asarray(t) * 1e9).astype(np.int64), wpb, wRb.as_quat()))
    cfg = SynthConfig(trajectory=str(src), duration_s=None, camera_rate_hz=camera_rate_hz, workers=workers)
    generate_sequence(folder, cfg, overwrite=overwrite)
    return folder
