"""The synthetic EuRoC generator: geometry, occlusion, IMU consistency, replay, files."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from testkit import look_at

from mono_slam.datasets.errors import DatasetError
from mono_slam.datasets.formats.euroc import EUROC_CAM0, EUROC_bTc0
from mono_slam.datasets.sequence import open_sequence
from mono_slam.datasets.synthetic.generate import SynthConfig, generate_sequence
from mono_slam.datasets.synthetic.motion import GRAVITY
from mono_slam.datasets.synthetic.render import Renderer, SensorModel
from mono_slam.datasets.synthetic.textures import mip_pyramid
from mono_slam.datasets.synthetic.world import Face, World, box_faces

# named tolerances
CORNER_TOL_MEAN_PX = 0.1  # rendered checker corners vs the camera model
CORNER_TOL_MAX_PX = 0.3
IMU_DEAD_RECKONING_TOL_M = 0.02  # 20 s of noise-free IMU integration vs ground truth
IMU_ATTITUDE_TOL_DEG = 0.05
REPLAY_POSITION_RMS_TOL_M = 0.003  # spline fit of real ground truth vs the original
REPLAY_ROTATION_MAX_TOL_DEG = 0.5


def checker(size: int = 256, square: int = 16) -> np.ndarray:
    i, j = np.indices((size, size))
    return (0.15 + 0.7 * (((i // square) + (j // square)) % 2)).astype(np.float32)


def wall_world(texel: float = 0.01) -> tuple[World, Face]:
    ey, ez = np.eye(3)[1], np.eye(3)[2]
    # a wall at x = 3 facing -x, 20 m wide and high: it fills the whole view
    face = Face(np.array([3.0, 10.0, -10.0]), -ey, ez, 20.0, 20.0, 0, texel, (0.0, 0.0), 1.0)
    return World([face], np.array([-5.0, -5, -5]), np.array([5.0, 5, 5]), []), face


def test_rendered_corners_project_where_the_camera_model_says() -> None:
    world, face = wall_world()
    r = Renderer(EUROC_CAM0, world, [mip_pyramid(checker(square=32))], SensorModel(vignetting=0.0))
    wTc = look_at(np.array([0.2, -0.3, 0.1]), np.array([3.0, 0.4, -0.2]))
    img = r.render(wTc, noise_seed=None)
    # checker corners sit between texels 32k-1 and 32k: texel coordinate 32k - 0.5
    a = np.arange(32, 2000, 32) - 0.5
    A, B = np.meshgrid(a, a)
    X = face.origin + face.texel * (A.reshape(-1, 1) * face.u + B.reshape(-1, 1) * face.v)
    cTw = np.linalg.inv(wTc)
    pc = X @ cTw[:3, :3].T + cTw[:3, 3]
    uv = EUROC_CAM0.project(pc)
    ok = EUROC_CAM0.in_image(uv, margin=20)
    expected = uv[ok]
    found = cv2.cornerSubPix(
        img, expected.astype(np.float32).reshape(-1, 1, 2).copy(), (7, 7), (-1, -1),
        (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4),
    ).reshape(-1, 2)  # fmt: skip
    err = np.linalg.norm(found - expected, axis=1)
    assert expected.shape[0] > 150  # corners over the whole image, distorted periphery included
    assert err.mean() < CORNER_TOL_MEAN_PX and err.max() < CORNER_TOL_MAX_PX, (err.mean(), err.max())


def test_depth_and_occlusion() -> None:
    world, _ = wall_world()
    rng = np.random.default_rng(0)
    box_lo, box_hi = np.array([1.5, -0.4, -0.5]), np.array([2.0, 0.4, 0.3])
    faces = world.faces + box_faces(box_lo, box_hi, 0, 0.01, rng, 3.0)
    world = World(faces, world.hall_min, world.hall_max, [(box_lo, box_hi)])
    r = Renderer(EUROC_CAM0, world, [mip_pyramid(checker())])
    wTc = look_at(np.zeros(3), np.array([3.0, 0.0, 0.0]))
    depth = r.depth(wTc)
    rays = EUROC_CAM0.unproject(np.array([[367.0, 248.0], [30.0, 30.0], [700.0, 450.0]]))
    world_rays = rays @ wTc[:3, :3].T
    # the centre pixel sees the box's near face at x = 1.5, the corners see the wall at x = 3
    z_box = 1.5 / world_rays[0, 0]
    z_wall = 3.0 / world_rays[1:, 0]
    assert depth[248, 367] == pytest.approx(z_box, rel=1e-3)
    assert depth[30, 30] == pytest.approx(z_wall[0], rel=1e-3)
    assert depth[450, 700] == pytest.approx(z_wall[1], rel=1e-3)
    assert np.isfinite(depth).all()


def integrate_imu(seq_path: Path, seconds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Dead-reckon the written imu0 from the ground truth's first state (trapezoidal)."""
    seq = open_sequence(seq_path)
    gt, imu = seq.groundtruth, seq.imu0
    assert gt is not None and imu is not None and gt.velocities is not None
    n = int(seconds * 200) + 1
    assert np.array_equal(imu.timestamps[:n], gt.timestamps[:n])
    dt = np.diff(imu.timestamps[:n]) * 1e-9
    R = Rotation.from_quat(gt.quaternions[0])
    p, v = gt.positions[0].copy(), gt.velocities[0].copy()
    ps, Rs = [p.copy()], [R]
    for k in range(n - 1):
        w = 0.5 * (imu.gyro[k] + imu.gyro[k + 1])
        R1 = R * Rotation.from_rotvec(w * dt[k])
        a0 = R.apply(imu.accel[k]) + GRAVITY
        a1 = R1.apply(imu.accel[k + 1]) + GRAVITY
        p = p + v * dt[k] + (2 * a0 + a1) / 6 * dt[k] ** 2
        v = v + 0.5 * (a0 + a1) * dt[k]
        R = R1
        ps.append(p.copy())
        Rs.append(R)
    return np.array(ps), gt.positions[:n], Rotation.concatenate(Rs), Rotation.from_quat(gt.quaternions[:n])


@pytest.fixture(scope="module")
def ideal_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ideal") / "seq"
    generate_sequence(
        out, SynthConfig(seed=5, duration_s=20.0, imu_noise=False, image_noise=False, render_images=False)
    )
    return out


def test_noise_free_imu_reproduces_the_ground_truth(ideal_flight: Path) -> None:
    p_imu, p_gt, R_imu, R_gt = integrate_imu(ideal_flight, 20.0)
    assert np.linalg.norm(p_gt[-1] - p_gt[0]) > 1.0  # it really flew
    assert np.abs(p_imu - p_gt).max() < IMU_DEAD_RECKONING_TOL_M
    assert np.rad2deg((R_imu.inv() * R_gt).magnitude().max()) < IMU_ATTITUDE_TOL_DEG


def test_generated_flight_starts_at_rest_and_excites_the_scale(ideal_flight: Path) -> None:
    seq = open_sequence(ideal_flight)
    gt, imu = seq.groundtruth, seq.imu0
    t = (gt.timestamps - gt.timestamps[0]) * 1e-9
    assert np.abs(gt.velocities[t < 2.9]).max() < 1e-6
    # at rest the accelerometer reads gravity, mostly along body x (EuRoC's mounting)
    f0 = imu.accel[0]
    assert np.linalg.norm(f0) == pytest.approx(9.81, abs=1e-6) and f0[0] > 8.5
    acc = np.linalg.norm(np.gradient(gt.velocities, t, axis=0), axis=1)
    assert acc[t > 6].max() > 1.0  # enough acceleration for the scale to be observable


@pytest.fixture(scope="module")
def mh01_replay(euroc_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "mh01"
    cfg = SynthConfig(
        trajectory=str(euroc_root / "MH_01_easy"), start_s=30.0, duration_s=20.0, imu_noise=False, render_images=False
    )
    generate_sequence(out, cfg)
    return out


@pytest.mark.realdata
def test_replay_keeps_timestamps_and_poses(mh01_replay: Path, euroc_root: Path) -> None:
    src = open_sequence(euroc_root / "MH_01_easy")
    out = open_sequence(mh01_replay)
    gt_src, gt_out = src.groundtruth, out.groundtruth
    i = np.searchsorted(gt_src.timestamps, gt_out.timestamps)
    np.testing.assert_array_equal(gt_src.timestamps[i], gt_out.timestamps)  # the source's own timestamps
    assert gt_out.timestamps.size == 4001 and gt_out.columns == 17
    rms = np.sqrt(np.mean(np.sum((gt_src.positions[i] - gt_out.positions) ** 2, axis=1)))
    ang = np.rad2deg(
        (Rotation.from_quat(gt_src.quaternions[i]).inv() * Rotation.from_quat(gt_out.quaternions)).magnitude()
    )
    assert rms < REPLAY_POSITION_RMS_TOL_M, rms
    assert ang.max() < REPLAY_ROTATION_MAX_TOL_DEG, ang.max()
    # camera frames are the real cam0 timestamps inside the window
    cam = src.cam0.timestamps
    inside = cam[(cam >= gt_out.timestamps[0]) & (cam <= gt_out.timestamps[-1])]
    np.testing.assert_array_equal(out.cam0.timestamps, inside)


@pytest.mark.realdata
def test_replayed_imu_is_consistent_with_the_replayed_poses(mh01_replay: Path) -> None:
    p_imu, p_gt, R_imu, R_gt = integrate_imu(mh01_replay, 20.0)
    assert np.abs(p_imu - p_gt).max() < IMU_DEAD_RECKONING_TOL_M
    assert np.rad2deg((R_imu.inv() * R_gt).magnitude().max()) < IMU_ATTITUDE_TOL_DEG


@pytest.mark.realdata
def test_real_imu_is_copied_verbatim(euroc_root: Path, tmp_path: Path) -> None:
    src = euroc_root / "MH_03_medium"  # CRLF imu0
    whole = tmp_path / "whole"
    generate_sequence(whole, SynthConfig(trajectory=str(src), imu="real", duration_s=None, render_images=False))
    assert (whole / "mav0/imu0/data.csv").read_bytes() == (src / "mav0/imu0/data.csv").read_bytes()
    window = tmp_path / "window"
    generate_sequence(
        window, SynthConfig(trajectory=str(src), imu="real", start_s=5.0, duration_s=3.0, render_images=False)
    )
    rows = (window / "mav0/imu0/data.csv").read_bytes().split(b"\n")
    src_rows = set((src / "mav0/imu0/data.csv").read_bytes().split(b"\n"))
    assert rows[0].startswith(b"#timestamp") and all(r in src_rows for r in rows if r)
    seq, src_seq = open_sequence(window), open_sequence(src)
    lo, hi = seq.groundtruth.timestamps[[0, -1]]
    t = src_seq.imu0.timestamps
    np.testing.assert_array_equal(seq.imu0.timestamps, t[(t >= lo) & (t <= hi)])
    assert seq.groundtruth.timestamps.size == 601


def test_generated_sequence_loads_back(short_synth: Path) -> None:
    seq = open_sequence(short_synth)
    info = seq.describe()
    assert info["cam0"]["frames"] == 81 and info["cam0"]["frames_on_disk"] == 81
    assert info["cam0"]["rate_hz"] == 20.0 and info["imu0"]["rate_hz"] == 200.0
    assert info["groundtruth"]["columns"] == 17 and info["imu0"]["samples"] == 801
    np.testing.assert_allclose(seq.cam0.sensor.bTc, EUROC_bTc0, atol=1e-9)
    assert seq.cam0.sensor.model == EUROC_CAM0
    img = seq.cam0.image(40)
    assert img.shape == (480, 752) and img.dtype == np.uint8
    corners = cv2.goodFeaturesToTrack(img, 500, 0.01, 8)
    assert corners is not None and len(corners) > 200  # texture that a tracker can use


def test_textures_give_corners_near_and_far() -> None:
    from mono_slam.datasets.synthetic.textures import make_textures

    world, _ = wall_world(texel=0.004)
    tex = make_textures(0)
    r = Renderer(EUROC_CAM0, world, [tex[1]])
    for distance in (0.5, 2.0, 8.0, 25.0):
        ey, ez = np.eye(3)[1], np.eye(3)[2]
        far = Face(np.array([distance, 50.0, -50.0]), -ey, ez, 100.0, 100.0, 0, 0.006, (0.0, 0.0), 1.0)
        r = Renderer(EUROC_CAM0, World([far], world.hall_min, world.hall_max, []), [tex[1]])
        img = r.render(look_at(np.zeros(3), np.array([distance, 0.0, 0.0])), noise_seed=0)
        n = len(cv2.goodFeaturesToTrack(img, 1000, 0.02, 10))
        assert n > 100, (distance, n)


def digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_deterministic_for_a_seed(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for out, seed in ((a, 1), (b, 1), (c, 2)):
        generate_sequence(out, SynthConfig(seed=seed, duration_s=0.3, exposure_changes=True))
    da, db, dc = digest(a), digest(b), digest(c)
    assert da == db
    pngs = [k for k in da if k.endswith(".png")]
    assert len(pngs) == 7 and all(da[k] != dc[k] for k in pngs)


def test_interrupted_generation_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "seq"

    def stop(done: int, total: int) -> None:
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate_sequence(out, SynthConfig(duration_s=1.0), progress=stop)
    assert not out.exists() and list(tmp_path.iterdir()) == []
    generate_sequence(out, SynthConfig(duration_s=0.2))
    with pytest.raises(Exception, match="already exists"):
        generate_sequence(out, SynthConfig(duration_s=0.2))


@pytest.mark.realdata
def test_a_replay_at_another_speed_flies_the_same_path_in_another_time(euroc_root: Path, tmp_path: Path) -> None:
    """--speed 2 (issue 20's renders of a flight sped up): the source's poses at half their
    times, camera frames at the configured rate (the source's were at 1x), a synthetic IMU; a
    real IMU at 2x is refused."""
    src = euroc_root / "MH_01_easy"
    fast = tmp_path / "x2"
    common = {"trajectory": str(src), "start_s": 30.0, "imu_noise": False, "render_images": False}
    generate_sequence(fast, SynthConfig(**common, duration_s=10.0, speed=2.0))  # type: ignore[arg-type]
    gt_src, gt = open_sequence(src).groundtruth, open_sequence(fast).groundtruth
    t0 = int(gt_src.timestamps[0])
    back = t0 + 2 * (gt.timestamps.astype(np.int64) - t0)  # each pose's time in the real flight
    i = np.clip(np.searchsorted(gt_src.timestamps, back), 0, gt_src.timestamps.size - 1)
    assert np.abs(gt_src.timestamps[i] - back).max() <= 2  # ns: one rounding each way
    assert 59.9 < (back[0] - t0) * 1e-9 < 60.1 and 79.9 < (back[-1] - t0) * 1e-9 < 80.1  # 30-40 s at 2x
    rms = np.sqrt(np.mean(np.sum((gt_src.positions[i] - gt.positions) ** 2, axis=1)))
    assert rms < REPLAY_POSITION_RMS_TOL_M, rms
    cam = open_sequence(fast).cam0.timestamps
    assert np.abs(np.diff(cam) - 50_000_000).max() <= 1  # 20 Hz of its own
    imu = open_sequence(fast).imu0
    assert imu is not None and np.abs(np.diff(imu.timestamps) - 5_000_000).max() <= 1  # synthetic, 200 Hz
    with pytest.raises(DatasetError, match="--speed 2 needs a synthetic IMU"):
        generate_sequence(tmp_path / "bad", SynthConfig(**common, imu="real", speed=2.0))  # type: ignore[arg-type]
