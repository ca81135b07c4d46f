"""The Rerun recording of `slam` and `run`, read back with Rerun's own reader: entity paths,
counts and values against the run's own files."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from mono_slam.app.cli import app
from mono_slam.datasets.trajio import read_tum

rerun = pytest.importorskip("rerun", reason="the viz extra (rerun-sdk) is not installed")
runner = CliRunner()


def read_rrd(path: Path) -> dict[str, list[dict[str, Any]]]:
    """entity path -> rows (component name -> value), in the file's order."""
    from rerun.chunk import RrdReader

    rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        columns = {n: batch.column(n).to_pylist() for n in batch.schema.names if n != "rerun.controls.RowId"}
        for k in range(chunk.num_rows):
            rows[chunk.entity_path].append({n: v[k] for n, v in columns.items()})
    return rows


def ns(row: dict[str, Any]) -> int:
    return int(np.datetime64(row["sensor_time"], "ns").astype(np.int64))


def test_slam_records_every_frame_and_what_it_saw(short_synth: Path, tmp_path: Path) -> None:
    out = tmp_path / "slam"
    r = runner.invoke(app, ["slam", str(short_synth), "--out", str(out), "--rerun", str(out / "run.rrd")])
    assert r.exit_code == 0, r.output
    rec = read_rrd(out / "run.rrd")
    frames = np.array([[int(v) for v in line.split(",")[:5]]
                       for line in (out / "frames.csv").read_text().splitlines()[1:]], np.int64)  # fmt: skip
    n = len(frames)
    assert len(rec["/world/camera"]) == n and sum("Points3D:positions" in row for row in rec["/world/map"]) == n
    assert sum(1 for row in rec["/world/camera/image"] if "EncodedImage:blob" in row) == n
    assert any("Pinhole:image_from_camera" in row for row in rec["/world/camera/image"])
    inliers = {ns(row): (np.array(row["Points2D:class_ids"]) == 0).sum() for row in rec["/world/camera/image/features"]
               if "Points2D:class_ids" in row}  # fmt: skip
    np.testing.assert_array_equal([inliers[int(t)] for t in frames[:, 0]], frames[:, 4])  # the inliers column
    traj = read_tum(out / "trajectory.tum")
    cams = {ns(row): row["Transform3D:translation"][0] for row in rec["/world/camera"]}
    np.testing.assert_allclose([cams[int(t)] for t in traj.timestamps_ns], traj.positions, atol=1e-5)  # float32
    strip = rec["/world/trajectory"][0]["LineStrips3D:strips"][0]
    assert len(strip) == len(traj) and len(rec["/world/groundtruth"]) == 1
    assert not list(out.glob(".*"))  # the temporary is renamed


def test_run_records_the_scale_of_each_filter(flight8: Path, tmp_path: Path) -> None:
    r = runner.invoke(app, ["run", str(flight8), "--out", str(tmp_path / "runs"), "--no-smoother", "--rerun",
                            str(tmp_path / "run.rrd")])  # fmt: skip
    assert r.exit_code == 0, r.output
    rec = read_rrd(tmp_path / "run.rrd")
    latest = tmp_path / "runs" / "latest"
    for name in ("ekf", "svsf", "svsf-ekf", "asvsf"):
        csv = np.loadtxt(latest / "scale" / name / "scale.csv", delimiter=",", comments="#")
        values = [row["Scalars:scalars"][0] for row in rec[f"/scale/{name}"]]
        np.testing.assert_allclose(values, csv[:, 1], rtol=1e-8)  # scale.csv holds 9 digits
        assert f"/metric/{name}" in rec
    assert len(rec["/scale/reference"]) == 0 or rec["/scale/reference"]  # 8 s: shorter than two windows
    assert "/metric/groundtruth" in rec and "/world/groundtruth" in rec


def test_a_failed_recording_leaves_nothing(tmp_path: Path) -> None:
    r = runner.invoke(app, ["slam", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o"), "--rerun",
                            str(tmp_path / "r.rrd")])  # fmt: skip
    assert r.exit_code == 1 and not list(tmp_path.glob("*.rrd")) and not list(tmp_path.glob(".*"))


def test_serving_finds_free_ports_when_rerun_s_are_taken(tmp_path: Path) -> None:
    """Rerun's own ports (9876 for the gRPC server, 9090 for the viewer) taken: the recorder
    serves on free ones and says which (it used to raise, or print 9090 regardless). In a
    child process: the servers it starts live as long as their process."""
    import subprocess
    import sys
    import textwrap

    # the child holds both ports itself: one another process holds may be let go of before the
    # recorder looks (two runs of this test at once on one machine failed so), so it waits for them
    script = textwrap.dedent("""
        import socket, time
        held = []
        for port in (9876, 9090):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            for _ in range(600):
                try:
                    s.bind(("127.0.0.1", port)); s.listen(1); held.append(s)
                    break
                except OSError:
                    time.sleep(0.1)
            else:
                raise SystemExit(f"port {port} stayed taken for 60 s")
        from mono_slam.eval.recording import RerunRecorder
        rec = RerunRecorder(None, serve=True)
        print(rec.viewer_url, rec.url)
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    viewer, grpc = r.stdout.split()
    assert viewer.startswith("http://localhost:") and not viewer.endswith(":9090")
    assert ":9876" not in grpc


QUARTER = 0.25  # a recording with JPEG frames against the same with the PNG files' bytes (issue 22: at most)
MIN_PSNR_DB = 33.0  # a decoded frame against its PNG (JPEG at quality 75: 36-37 dB on renders, 39 on EuRoC's)


def _recorded(seq: Path, out: Path, *extra: str) -> tuple[int, list[dict[str, Any]]]:
    r = runner.invoke(app, ["slam", str(seq), "--out", str(out), "--rerun", str(out / "run.rrd"), *extra])
    assert r.exit_code == 0, r.output
    rows = [row for row in read_rrd(out / "run.rrd")["/world/camera/image"] if "EncodedImage:blob" in row]
    return (out / "run.rrd").stat().st_size, rows


def test_frames_are_recorded_as_jpeg_that_decodes_close_to_the_png(short_synth: Path, tmp_path: Path) -> None:
    """The viewer's frames are JPEG by default (decoded back here, close to the PNG they came
    from) and the files' own bytes with --rerun-raw."""
    import cv2

    pngs = sorted((short_synth / "mav0" / "cam0" / "data").glob("*.png"))
    _, jpeg_rows = _recorded(short_synth, tmp_path / "jpeg")
    _, raw_rows = _recorded(short_synth, tmp_path / "raw", "--rerun-raw")
    assert len(jpeg_rows) == len(raw_rows) == len(pngs)
    for n in range(0, len(pngs), max(1, len(pngs) // 6)):
        assert raw_rows[n]["EncodedImage:media_type"][0] == "image/png"
        assert bytes(raw_rows[n]["EncodedImage:blob"][0]) == pngs[n].read_bytes()
        assert jpeg_rows[n]["EncodedImage:media_type"][0] == "image/jpeg"
        blob = np.frombuffer(bytes(jpeg_rows[n]["EncodedImage:blob"][0]), np.uint8)
        decoded = cv2.imdecode(blob, cv2.IMREAD_UNCHANGED)
        original = cv2.imread(str(pngs[n]), cv2.IMREAD_UNCHANGED)
        assert decoded is not None and decoded.shape == original.shape and decoded.dtype == original.dtype
        psnr = 10 * np.log10(255.0**2 / np.mean((decoded.astype(float) - original) ** 2))
        assert psnr >= MIN_PSNR_DB


def test_a_recording_of_real_frames_is_at_most_a_quarter_of_the_raw_one(v101_copy: Path, tmp_path: Path) -> None:
    """EuRoC's own images (V1_01, 95 frames): the whole .rrd with JPEG frames against the same
    run recorded with --rerun-raw."""
    jpeg, rows = _recorded(v101_copy, tmp_path / "jpeg")
    raw, _ = _recorded(v101_copy, tmp_path / "raw", "--rerun-raw")
    assert len(rows) == 95
    assert jpeg <= QUARTER * raw, (jpeg, raw)
