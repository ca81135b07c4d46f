"""A plain folder of images and a video file, each with a Kalibr calibration (issue 22,
items 2-3), on the shared real TUM RGB-D clip: the folder tracks as the EuRoC-layout folder
it came from (the same frames, times and calibration: to 1e-9), and a video of the same
frames (lossy MPEG-4) tracks as the frames do within a named tolerance."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from mono_slam.app.cli import app
from mono_slam.datasets.sequence import SequenceOptions, open_sequence
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.datasets.trajio import read_tum, write_tum

runner = CliRunner()
RATE_HZ = 10.0  # the clip's frame rate (its README)
# the codec (MPEG-4 part 2, OpenCV's mp4v) changes pixels: the video's ATE may exceed the frames'
# by this factor plus this many metres; the fraction tracked by this much
VIDEO_ATE_FACTOR, VIDEO_ATE_SLACK_M, VIDEO_TRACKED_SLACK = 1.5, 0.01, 0.1


def _clip(realseq_root: Path) -> Path:
    return realseq_root / "TUM_fr2_desk"


def _frames(clip: Path, dst: Path, rename: bool = False) -> Path:
    """The clip's images as a plain folder (named as they are: ns; or as 000000.png on)."""
    src = sorted((clip / "mav0" / "cam0" / "data").glob("*.png"))
    dst.mkdir(parents=True)
    for k, p in enumerate(src):
        shutil.copyfile(p, dst / (f"{k:06d}.png" if rename else p.name))
    return dst


def _per_frame_groundtruth(clip: Path, out: Path) -> Path:
    """The camera's ground truth at each frame, restamped onto the k / RATE_HZ clock."""
    seq = open_sequence(clip)
    assert seq.camera is not None
    gt = seq.groundtruth_cam0()
    assert gt is not None
    at = gt.interpolate(seq.camera.timestamps)
    stamps = np.round(np.arange(len(at)) * 1e9 / RATE_HZ).astype(np.int64)
    write_tum(out, Trajectory(stamps, at.positions, at.quaternions, "world", "cam0"))
    return out


def _accuracy(out: Path, gt: Path, frames: int) -> tuple[float, float]:
    """The run's fraction of frames with a pose, and its Sim(3) ATE against ``gt``."""
    from mono_slam.eval.metrics import evaluate

    est = read_tum(out / "trajectory.tum")
    return len(est) / frames, float(evaluate(est, read_tum(gt), "sim3").ate["rmse"])


@pytest.mark.realdata
def test_a_plain_folder_of_images_tracks_as_its_euroc_folder(realseq_root: Path, tmp_path: Path) -> None:
    clip = _clip(realseq_root)
    folder = _frames(clip, tmp_path / "frames")
    calib = str(clip / "mav0" / "cam0" / "sensor.yaml")
    seq = open_sequence(folder, SequenceOptions(calib=calib))
    own = open_sequence(clip)
    assert seq.format == "images" and seq.camera is not None and own.camera is not None
    np.testing.assert_array_equal(seq.camera.timestamps, own.camera.timestamps)  # from the names: ns
    for name, path, extra in (("euroc", clip, []), ("images", folder, ["--calib", calib])):
        r = runner.invoke(app, ["slam", str(path), "--out", str(tmp_path / name), *extra])
        assert r.exit_code == 0, r.output
    a, b = read_tum(tmp_path / "euroc" / "trajectory.tum"), read_tum(tmp_path / "images" / "trajectory.tum")
    np.testing.assert_array_equal(a.timestamps_ns, b.timestamps_ns)
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-9, rtol=0)


@pytest.mark.realdata
def test_frame_numbers_need_a_rate_and_a_folder_needs_a_calibration(realseq_root: Path, tmp_path: Path) -> None:
    clip = _clip(realseq_root)
    folder = _frames(clip, tmp_path / "numbered", rename=True)
    calib = str(clip / "mav0" / "cam0" / "sensor.yaml")
    r = runner.invoke(app, ["slam", str(folder), "--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and "numbered" in r.output and "--calib" in r.output
    r = runner.invoke(app, ["slam", str(folder), "--out", str(tmp_path / "o"), "--calib", calib])
    assert r.exit_code != 0 and "000000.png" in r.output and "--rate" in r.output
    seq = open_sequence(folder, SequenceOptions(calib=calib, rate_hz=RATE_HZ))
    assert seq.camera is not None
    np.testing.assert_array_equal(seq.camera.timestamps, np.arange(20) * 100_000_000)
    assert seq.describe()["times_from"] == "--rate 10 Hz"


@pytest.mark.realdata
def test_a_video_of_a_real_clip_tracks_as_its_frames(realseq_root: Path, tmp_path: Path) -> None:
    clip = _clip(realseq_root)
    frames = _frames(clip, tmp_path / "frames")
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(frames.glob("*.png"))]
    video = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), RATE_HZ,
                             (images[0].shape[1], images[0].shape[0]), False)  # fmt: skip
    for img in images:
        writer.write(img)
    writer.release()
    calib = str(clip / "mav0" / "cam0" / "sensor.yaml")
    gt = _per_frame_groundtruth(clip, tmp_path / "gt.tum")
    seq = open_sequence(video, SequenceOptions(calib=calib))
    assert seq.format == "video" and seq.camera is not None and seq.camera.frames == len(images)
    np.testing.assert_array_equal(seq.camera.timestamps, np.arange(len(images)) * 100_000_000)  # the container's
    decoded = seq.camera.image(3)
    assert decoded.shape == images[3].shape and np.abs(decoded.astype(int) - images[3]).mean() < 4  # lossy, close
    for name, path, extra in (("frames-run", frames, ["--rate", str(RATE_HZ)]), ("video-run", video, [])):
        r = runner.invoke(app, ["slam", str(path), "--out", str(tmp_path / name), "--calib", calib, "--gt", str(gt),
                                *extra])  # fmt: skip
        assert r.exit_code == 0, r.output
        assert "ATE" in r.output, r.output  # evaluated against --gt on the frames' clock
    (f_tracked, f_ate), (v_tracked, v_ate) = (
        _accuracy(tmp_path / n, gt, len(images)) for n in ("frames-run", "video-run")
    )
    assert abs(v_tracked - f_tracked) <= VIDEO_TRACKED_SLACK, (f_tracked, v_tracked)
    assert v_ate <= VIDEO_ATE_FACTOR * f_ate + VIDEO_ATE_SLACK_M, (f_ate, v_ate)
    print(f"frames: {f_tracked:.2f} tracked, ATE {f_ate:.4f} m; video: {v_tracked:.2f}, {v_ate:.4f} m")


def test_a_file_that_is_not_a_video_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "clip.mp4"
    bad.write_bytes(b"\x00\x01 not a video at all" * 100)
    camchain = tmp_path / "camchain.yaml"
    camchain.write_text("cam0:\n  camera_model: pinhole\n  distortion_model: none\n  intrinsics: [300, 300, 160, 120]\n"
                        "  resolution: [320, 240]\n")  # fmt: skip
    r = runner.invoke(app, ["slam", str(bad), "--out", str(tmp_path / "o"), "--calib", str(camchain)])
    assert r.exit_code != 0 and "clip.mp4" in r.output and "video" in r.output and "Traceback" not in r.output
    assert len(r.output.strip().splitlines()) <= 2, r.output
    r = runner.invoke(app, ["slam", str(bad), "--out", str(tmp_path / "o")])
    assert r.exit_code != 0 and "--calib" in r.output
