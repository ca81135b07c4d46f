"""TUM RGB-D and KITTI odometry folders, as downloaded: the shared real clips rewritten into
their original layouts (in a temporary folder) give the same trajectory as their EuRoC
copies; bad input is one line naming the file and row."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mono_slam.app.cli import app
from mono_slam.datasets.errors import ConfigError, ParseError
from mono_slam.datasets.sequence import SequenceOptions, open_sequence
from mono_slam.datasets.trajio import ns_to_seconds_str, read_trajectory, read_tum, write_tum

runner = CliRunner()
pytestmark = pytest.mark.realdata


def as_tum(euroc: Path, root: Path) -> Path:
    """A TUM RGB-D folder (rgb.txt, rgb/, groundtruth.txt, accelerometer.txt) from a EuRoC copy."""
    seq = open_sequence(euroc)
    cam, gt = seq.camera, seq.groundtruth_cam0()
    assert cam is not None and gt is not None
    root.mkdir(parents=True)
    (root / "rgb").mkdir()
    lines = ["# color images", "# file: 'rgbd_dataset_freiburg2_desk.bag'", "# timestamp filename"]
    for k, t in enumerate(cam.timestamps):
        s = ns_to_seconds_str(int(t))
        shutil.copy(cam.image_path(k), root / "rgb" / f"{s}.png")
        lines.append(f"{s} rgb/{s}.png")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    write_tum(root / "groundtruth.txt", gt)
    (root / "accelerometer.txt").write_text("# accelerometer data\n" + "".join(
        f"{ns_to_seconds_str(int(t))} 0.0 -9.8 0.1\n" for t in cam.timestamps))  # fmt: skip
    return root


def as_kitti(euroc: Path, dataset: Path) -> Path:
    """``dataset/sequences/00`` (image_0/, times.txt, calib.txt) and ``dataset/poses/00.txt``."""
    seq = open_sequence(euroc)
    cam, gt = seq.camera, seq.groundtruth_cam0()
    assert cam is not None and gt is not None
    root = dataset / "sequences" / "00"
    (root / "image_0").mkdir(parents=True)
    for k in range(cam.frames):
        shutil.copy(cam.image_path(k), root / "image_0" / f"{k:06d}.png")
    (root / "times.txt").write_text("".join(f"{ns_to_seconds_str(int(t))}\n" for t in cam.timestamps))
    m = cam.sensor.model
    P = f"{m.fx:.6e} 0 {m.cx:.6e} 0 0 {m.fy:.6e} {m.cy:.6e} 0 0 0 1 0"
    (root / "calib.txt").write_text("".join(f"P{i}: {P}\n" for i in range(4)))
    T = gt.interpolate(cam.timestamps).matrices()[:, :3, :]
    (dataset / "poses").mkdir()
    (dataset / "poses" / "00.txt").write_text("".join(" ".join(f"{v:.12e}" for v in t.ravel()) + "\n" for t in T))
    return root


def same_trajectory(a: Path, b: Path) -> None:
    ta, tb = read_tum(a), read_tum(b)
    np.testing.assert_array_equal(ta.timestamps_ns, tb.timestamps_ns)
    np.testing.assert_allclose(ta.positions, tb.positions, atol=1e-9)


def test_tum_rgbd_as_downloaded(realseq_root: Path, tmp_path: Path) -> None:
    euroc = realseq_root / "TUM_fr2_desk"
    tum = as_tum(euroc, tmp_path / "rgbd_dataset_freiburg2_desk")
    seq = open_sequence(tum)
    assert seq.format == "tum" and seq.camera is not None and seq.camera.frames == 20
    assert seq.camera.sensor.model == open_sequence(euroc).camera.sensor.model  # the published fr2 calibration
    info = seq.describe()
    assert "imu" in info["missing"] and info["groundtruth"]["samples"] > 0
    for src, out in ((tum, "t"), (euroc, "e")):
        r = runner.invoke(app, ["slam", str(src), "--out", str(tmp_path / out)])
        assert r.exit_code == 0, r.output
    same_trajectory(tmp_path / "t" / "trajectory.tum", tmp_path / "e" / "trajectory.tum")
    r = runner.invoke(app, ["run", str(tum), "--out", str(tmp_path / "runs"), "--no-smoother"])
    assert r.exit_code == 1 and "accelerometer.txt has no gyroscope" in r.stderr  # the scale step, in one line
    m = json.loads((tmp_path / "runs" / "latest" / "metrics.json").read_text())
    assert m["frontend_ate_sim3"] < 0.05  # evaluated against groundtruth.txt
    ev = runner.invoke(app, ["evaluate", "--est", str(tmp_path / "t" / "trajectory.tum"), "--gt",
                             str(tum / "groundtruth.txt"), "--max-diff", "0.02", "--json"])  # fmt: skip
    assert ev.exit_code == 0 and json.loads(ev.stdout)["matched"] >= 19


def test_tum_needs_to_know_its_camera(realseq_root: Path, tmp_path: Path) -> None:
    tum = as_tum(realseq_root / "TUM_fr2_desk", tmp_path / "my_desk")
    with pytest.raises(ConfigError, match="cannot tell the Kinect"):
        open_sequence(tum)
    r = runner.invoke(app, ["dataset", "info", str(tum), "--calib",
                            str(realseq_root / "TUM_fr2_desk" / "mav0" / "cam0" / "sensor.yaml")])  # fmt: skip
    assert r.exit_code == 0, r.output
    lines = (tum / "rgb.txt").read_text().splitlines()
    lines[5] = "12x.5 rgb/nothing.png"
    (tum / "rgb.txt").write_text("\n".join(lines) + "\n")
    r = runner.invoke(app, ["dataset", "info", str(tum), "--calib",
                            str(realseq_root / "TUM_fr2_desk" / "mav0" / "cam0" / "sensor.yaml")])  # fmt: skip
    assert r.exit_code == 1 and f"{tum.resolve() / 'rgb.txt'}:6:" in r.stderr


def test_kitti_odometry_as_downloaded(realseq_root: Path, tmp_path: Path) -> None:
    euroc = realseq_root / "KITTI_00_f100"
    kitti = as_kitti(euroc, tmp_path / "dataset")
    seq = open_sequence(kitti)
    assert seq.format == "kitti" and seq.camera is not None and seq.camera.frames == 20
    m, e = seq.camera.sensor.model, open_sequence(euroc).camera.sensor.model
    assert (m.width, m.height) == (e.width, e.height) and m.fx == pytest.approx(e.fx)
    gt, gt_euroc = seq.groundtruth_cam0(), open_sequence(euroc).groundtruth_cam0()
    assert gt is not None and gt_euroc is not None
    np.testing.assert_allclose(gt.positions, gt_euroc.interpolate(gt.timestamps_ns).positions, atol=1e-9)
    for src, out in ((kitti, "k"), (euroc, "e")):
        r = runner.invoke(app, ["slam", str(src), "--out", str(tmp_path / out)])
        assert r.exit_code == 0, r.output
    same_trajectory(tmp_path / "k" / "trajectory.tum", tmp_path / "e" / "trajectory.tum")
    poses = tmp_path / "dataset" / "poses" / "00.txt"
    ref = read_trajectory(poses)  # a KITTI poses file finds its times beside it
    np.testing.assert_array_equal(ref.timestamps_ns, seq.camera.timestamps)
    ev = runner.invoke(app, ["evaluate", "--est", str(tmp_path / "k" / "trajectory.tum"), "--gt", str(poses),
                             "--json"])  # fmt: skip
    assert ev.exit_code == 0 and json.loads(ev.stdout)["matched"] == 20
    batch = runner.invoke(app, ["batch", str(tmp_path / "dataset" / "sequences"), "--out", str(tmp_path / "b"),
                                "--workers", "1", "--retries", "0"])  # fmt: skip
    assert "00" in batch.output  # found as a sequence; it has no IMU, so its task fails in one line
    assert "no IMU in this KITTI odometry sequence" in batch.stderr


def test_kitti_bad_input_names_file_and_row(realseq_root: Path, tmp_path: Path) -> None:
    kitti = as_kitti(realseq_root / "KITTI_00_f100", tmp_path / "dataset")
    calib = kitti / "calib.txt"
    lines = calib.read_text().splitlines()
    calib.write_text("\n".join([lines[0].rsplit(" ", 2)[0], *lines[1:]]) + "\n")
    with pytest.raises(ParseError, match=r"calib.txt:1: P0: expected 12 finite numbers, found 10"):
        open_sequence(kitti)
    calib.write_text("\n".join(lines) + "\n")
    poses = tmp_path / "dataset" / "poses" / "00.txt"
    rows = poses.read_text().splitlines()
    poses.write_text("\n".join(rows[:-1]) + "\n")
    with pytest.raises(ParseError, match="19 poses for 20 frame times"):
        open_sequence(kitti)


# ----------------------------------------------------------------------------- the readers as strict as EuRoC's
def test_tum_times_in_nanoseconds_and_written_names(realseq_root: Path, tmp_path: Path) -> None:
    tum = as_tum(realseq_root / "TUM_fr2_desk", tmp_path / "rgbd_dataset_freiburg2_desk")
    rgb = tum / "rgb.txt"
    lines = rgb.read_text().splitlines()
    t, name = lines[4].split()
    ns_line = f"{round(float(t) * 1e9)} {name}"
    rgb.write_text("\n".join([*lines[:4], ns_line, *lines[5:]]) + "\n")
    r = runner.invoke(app, ["dataset", "info", str(tum)])
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1 and len(err) == 1 and "rgb.txt:5:" in err[0] and "nanoseconds?" in err[0], r.output
    # ./rgb/x.png and rgb//x.png name the files that are there
    written = [ln if ln.startswith("#") else ln.replace(" rgb/", " ./rgb/" if k % 2 else " rgb//")
               for k, ln in enumerate(lines)]  # fmt: skip
    rgb.write_text("\n".join(written) + "\n")
    seq = open_sequence(tum)
    assert seq.camera is not None and bool(seq.camera.on_disk.all())


def test_slam_with_no_frame_tracked_fails(realseq_root: Path, tmp_path: Path) -> None:
    """Every listed image 16-bit (depth images listed as colour, say): each is skipped and
    counted, and slam says it tracked nothing, exit 1, instead of 'wrote trajectory.tum'."""
    import cv2

    tum = as_tum(realseq_root / "TUM_fr2_desk", tmp_path / "rgbd_dataset_freiburg2_desk")
    for f in (tum / "rgb").iterdir():
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(f), img.astype(np.uint16) * 256)
    r = runner.invoke(app, ["slam", str(tum), "--out", str(tmp_path / "o")])
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert r.exit_code == 1 and len(err) == 1 and "no frame was tracked (20 of 20 skipped" in err[0], r.output
    assert "uint16 pixels" in err[0] and "wrote" not in r.stdout


def test_kitti_calib_and_times_are_checked(realseq_root: Path, tmp_path: Path) -> None:
    kitti = as_kitti(realseq_root / "KITTI_00_f100", tmp_path / "dataset")
    calib = kitti / "calib.txt"
    good = calib.read_text().splitlines()
    p0 = np.array([float(v) for v in good[0].split(":")[1].split()])
    cases = [
        (np.r_[0.0, p0[1:]], "P0's focal lengths must be positive"),
        (p0 * 0.001, "less than 0.05 times its size"),
    ]
    for values, words in cases:
        calib.write_text("\n".join([f"P0: {' '.join(f'{v:.6e}' for v in values)}", *good[1:]]) + "\n")
        with pytest.raises(ConfigError, match=words):
            open_sequence(kitti)
    calib.write_text("\n".join([*good, good[0]]) + "\n")  # a second P0 line
    with pytest.raises(ParseError, match=r"calib.txt:5: P0: given twice"):
        open_sequence(kitti)
    calib.write_text("\n".join(good) + "\n")
    times = kitti / "times.txt"
    rows = times.read_text().splitlines()
    times.write_text("\n".join([str(int(float(r) * 1e9)) for r in rows]) + "\n")
    with pytest.raises(ParseError, match=r"times.txt:1: time \d+ s is not a plausible time in seconds \(nanoseconds"):
        open_sequence(kitti)


def test_kitti_image_size_is_not_taken_from_one_odd_first_frame(realseq_root: Path, tmp_path: Path) -> None:
    import cv2

    kitti = as_kitti(realseq_root / "KITTI_00_f100", tmp_path / "dataset")
    size = open_sequence(kitti).camera.sensor.model  # type: ignore[union-attr]
    first = kitti / "image_0" / "000000.png"
    img = cv2.imread(str(first), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(first), cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2)))  # another size
    m = open_sequence(kitti).camera.sensor.model  # type: ignore[union-attr]
    assert (m.width, m.height) == (size.width, size.height)
    first.write_bytes(b"not a png")  # corrupt: the size still comes from the others
    m = open_sequence(kitti).camera.sensor.model  # type: ignore[union-attr]
    assert (m.width, m.height) == (size.width, size.height)
    r = runner.invoke(app, ["slam", str(kitti), "--out", str(tmp_path / "o")])
    assert r.exit_code == 0 and "95 %" in r.stdout, r.output  # 19 of 20 tracked: the corrupt one counts as not tracked


# ----------------------------------------------------------------------------- --format: trajectories out
def test_a_trajectory_written_as_kitti_and_euroc_reads_back_as_the_tum(tmp_path: Path) -> None:
    from mono_slam.datasets.trajectory import Trajectory
    from mono_slam.datasets.trajio import read_euroc_csv, read_kitti_poses, read_kitti_times, write_formats, write_tum

    rng = np.random.default_rng(0)
    q = rng.normal(size=(30, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    t = np.int64(1_403_636_579_763_555_584) + np.arange(30, dtype=np.int64) * 50_000_000
    traj = Trajectory(t, rng.normal(size=(30, 3)) * 5, q, "slam", "cam0")
    write_tum(tmp_path / "trajectory.tum", traj)
    written = write_formats(tmp_path / "trajectory.tum", traj, ("kitti", "euroc"))
    assert sorted(p.name for p in written) == ["trajectory.csv", "trajectory.kitti", "trajectory.kitti.times"]
    stamps, _ = read_kitti_times(tmp_path / "trajectory.kitti.times")
    np.testing.assert_array_equal(stamps, t)
    for back in (read_kitti_poses(tmp_path / "trajectory.kitti", stamps), read_euroc_csv(tmp_path / "trajectory.csv")):
        np.testing.assert_array_equal(back.timestamps_ns, t)
        np.testing.assert_allclose(back.matrices(), traj.matrices(), atol=1e-8)


def test_slam_and_scale_write_the_formats_asked_for_and_refuse_others(short_synth: Path, tmp_path: Path) -> None:
    from mono_slam.datasets.trajio import read_kitti_poses, read_kitti_times

    runner = CliRunner()
    bad = runner.invoke(app, ["slam", str(short_synth), "--out", str(tmp_path / "bad"), "--format", "kitti,g2o"])
    assert bad.exit_code != 0 and "--format: unknown g2o" in bad.output and not (tmp_path / "bad").exists()
    out = tmp_path / "slam"
    r = runner.invoke(app, ["slam", str(short_synth), "--out", str(out), "--format", "kitti"])
    assert r.exit_code == 0, r.output
    tum = read_tum(out / "trajectory.tum")
    kitti = read_kitti_poses(out / "trajectory.kitti", read_kitti_times(out / "trajectory.kitti.times")[0])
    np.testing.assert_allclose(kitti.positions, tum.positions, atol=1e-8)
    s = runner.invoke(app, ["scale", "--poses", str(out / "trajectory.tum"), "--imu", str(short_synth), "--out",
                            str(tmp_path / "scale"), "--filters", "ekf", "--format", "euroc,kitti"])  # fmt: skip
    assert s.exit_code == 0, s.output
    assert {p.name for p in (tmp_path / "scale" / "ekf").iterdir()} >= {
        "trajectory.tum",
        "trajectory.csv",
        "trajectory.kitti",
        "trajectory.kitti.times",
    }


# ----------------------------------------------------------------------------- Kalibr calibrations
def _kalibr_from_sensor_yaml(seq: Path, out: Path, shift_s: float = 0.0, model: str = "radtan") -> Path:
    """A Kalibr camchain-imucam.yaml holding the values of the sequence's cam0/sensor.yaml."""
    from mono_slam.datasets.camera import read_camera_yaml

    s = read_camera_yaml(seq / "mav0" / "cam0" / "sensor.yaml")
    m = s.model
    T_cam_imu = np.linalg.inv(s.bTc)
    rows = "\n".join(f"    - [{', '.join(repr(float(v)) for v in r)}]" for r in T_cam_imu)
    out.write_text(f"""cam0:
  T_cam_imu:
{rows}
  camera_model: pinhole
  distortion_coeffs: [{", ".join(repr(float(v)) for v in m.distortion[:4])}]
  distortion_model: {model}
  intrinsics: [{m.fx!r}, {m.fy!r}, {m.cx!r}, {m.cy!r}]
  resolution: [{m.width}, {m.height}]
  rostopic: /cam0/image_raw
  timeshift_cam_imu: {shift_s!r}
""")
    return out


def test_a_kalibr_camchain_gives_the_trajectory_of_the_euroc_folder(short_synth: Path, tmp_path: Path) -> None:
    from mono_slam.datasets.camera import read_camera_yaml

    kalibr = _kalibr_from_sensor_yaml(short_synth, tmp_path / "camchain-imucam.yaml")
    seq = open_sequence(short_synth, SequenceOptions(calib=str(kalibr)))
    own = read_camera_yaml(short_synth / "mav0" / "cam0" / "sensor.yaml")
    assert seq.camera is not None and seq.camera.sensor.model == own.model
    np.testing.assert_allclose(seq.bTc, own.bTc, atol=1e-12)
    runner = CliRunner()
    for name, extra in (("folder", []), ("kalibr", ["--calib", str(kalibr)])):
        r = runner.invoke(app, ["slam", str(short_synth), "--out", str(tmp_path / name), "--backend", "none", *extra])
        assert r.exit_code == 0, r.output
    a, b = read_tum(tmp_path / "folder" / "trajectory.tum"), read_tum(tmp_path / "kalibr" / "trajectory.tum")
    np.testing.assert_array_equal(a.timestamps_ns, b.timestamps_ns)
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-9, rtol=0)


def test_kalibr_s_time_shift_moves_the_frames_onto_the_imu_clock_and_an_unknown_lens_is_one_line(
    short_synth: Path, tmp_path: Path
) -> None:
    plain = open_sequence(short_synth)
    shifted = open_sequence(short_synth, SequenceOptions(calib=str(
        _kalibr_from_sensor_yaml(short_synth, tmp_path / "a.yaml", shift_s=0.0125))))  # fmt: skip
    assert plain.camera is not None and shifted.camera is not None
    np.testing.assert_array_equal(shifted.camera.timestamps - plain.camera.timestamps, 12_500_000)
    fov = _kalibr_from_sensor_yaml(short_synth, tmp_path / "b.yaml", model="fov")
    r = CliRunner().invoke(app, ["slam", str(short_synth), "--out", str(tmp_path / "o"), "--calib", str(fov)])
    assert r.exit_code != 0 and "b.yaml" in r.output and "'fov'" in r.output and "not supported" in r.output


def test_a_kalibr_equidistant_calibration_reads_as_the_fisheye_lens(short_synth: Path, tmp_path: Path) -> None:
    from mono_slam.datasets.camera import PinholeEquidistant, read_calibration

    sensor = read_calibration(_kalibr_from_sensor_yaml(short_synth, tmp_path / "f.yaml", model="equidistant"), 20.0)
    assert isinstance(sensor.model, PinholeEquidistant) and len(sensor.model.distortion) == 4
    assert sensor.model.colmap_model == "OPENCV_FISHEYE" and len(sensor.model.colmap_params) == 8


def test_a_sequence_seen_through_a_fisheye_lens_tracks_as_the_pinhole_one(short_synth: Path, tmp_path: Path) -> None:
    """The synthetic flight's frames re-imaged through an equidistant lens (each fisheye pixel's
    ray looked up in the radtan image), with a Kalibr camchain saying so: the front end must
    undistort through the fisheye model to track it, and its trajectory then matches the
    pinhole folder's up to the codec-free resampling (a named tolerance on the Sim(3) ATE)."""
    import cv2

    from mono_slam.datasets.camera import PinholeEquidistant, read_camera_yaml
    from mono_slam.eval.metrics import evaluate

    src = read_camera_yaml(short_synth / "mav0" / "cam0" / "sensor.yaml").model
    fish = PinholeEquidistant(1.1 * src.fx, 1.1 * src.fy, src.cx, src.cy, src.width, src.height,
                              (-0.02, 0.01, -0.004, 0.001))  # fmt: skip
    uu, vv = np.meshgrid(np.arange(fish.width, dtype=np.float64), np.arange(fish.height, dtype=np.float64))
    rays = fish.unproject(np.stack([uu, vv], axis=-1).reshape(-1, 2))
    map_uv = src.project(rays).reshape(fish.height, fish.width, 2).astype(np.float32)
    assert src.in_image(map_uv.reshape(-1, 2)).mean() > 0.99  # the fisheye sees what the pinhole saw
    seq = tmp_path / "fisheye"
    shutil.copytree(short_synth, seq)
    for png in sorted((seq / "mav0" / "cam0" / "data").glob("*.png")):
        img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(png), cv2.remap(img, map_uv[..., 0], map_uv[..., 1], cv2.INTER_LINEAR))
    calib = _kalibr_from_sensor_yaml(short_synth, tmp_path / "camchain-imucam.yaml", model="equidistant")
    text = calib.read_text().replace(f"[{src.fx!r}, {src.fy!r},", f"[{fish.fx!r}, {fish.fy!r},")
    text = text.replace(calib.read_text().split("distortion_coeffs: ")[1].split("\n")[0],
                        "[" + ", ".join(repr(c) for c in fish.distortion) + "]")  # fmt: skip
    calib.write_text(text)
    runner = CliRunner()
    for name, folder, extra in (("pinhole", short_synth, []), ("fish", seq, ["--calib", str(calib)]),
                                ("fish-as-pinhole", seq, [])):  # fmt: skip
        r = runner.invoke(app, ["slam", str(folder), "--out", str(tmp_path / name), "--backend", "none", *extra])
        assert r.exit_code == 0, r.output
    gt = open_sequence(short_synth).groundtruth_cam0()
    assert gt is not None
    errors = {n: evaluate(read_tum(tmp_path / n / "trajectory.tum"), gt, "sim3").ate["rmse"]
              for n in ("pinhole", "fish", "fish-as-pinhole")}  # fmt: skip
    assert errors["fish"] < 1.5 * errors["pinhole"] + 0.01, errors  # resampling blurs: a named margin
    assert errors["fish"] < errors["fish-as-pinhole"], errors  # the lens model is what makes it track
