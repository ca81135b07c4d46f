"""pycolmap on a short rendered sequence (the real MH_01 flight replayed in a synthetic hall)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mono_slam.app.cli import app
from mono_slam.datasets.synthetic.generate import SynthConfig, generate_sequence

pytestmark = [pytest.mark.realdata, pytest.mark.slow]

REGISTERED_MIN = 0.9  # fraction of the frames in the largest reconstruction
ATE_SIM3_MAX_M = 0.01  # on a 2.4 m path of noiseless renders


@pytest.fixture(scope="module")
def mh01_window(euroc_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    seq = tmp_path_factory.mktemp("colmap") / "mh01"
    generate_sequence(seq, SynthConfig(trajectory=str(euroc_root / "MH_01_easy"), start_s=100.0, duration_s=3.0,
                                       render_images=True, image_noise=False, imu_noise=False))  # fmt: skip
    return seq


def test_colmap_registers_most_frames_and_is_accurate(mh01_window: Path, tmp_path: Path) -> None:
    seq = mh01_window
    r = CliRunner().invoke(app, ["colmap", str(seq), "--out", str(tmp_path / "out"), "--every", "2", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["source"] == "colmap" and out["tracked_fraction"] >= REGISTERED_MIN  # registered: the tracked frames
    assert "feature_extraction.cc" not in r.stderr and not r.stderr.strip()  # COLMAP's log is quiet by default
    assert list((tmp_path / "out" / "colmap").glob("colmap.log.*"))  # and kept
    assert out["ate_sim3_rmse"] < ATE_SIM3_MAX_M
    assert (tmp_path / "out" / "trajectory.tum").is_file()


def test_run_with_the_colmap_front_end(mh01_window: Path, tmp_path: Path) -> None:
    """`run --frontend colmap`: pycolmap's trajectory goes through the rest of the recipe."""
    r = CliRunner().invoke(app, ["run", str(mh01_window), "--out", str(tmp_path / "runs"), "--frontend", "colmap",
                                 "--every", "2", "--no-smoother"])  # fmt: skip
    latest = tmp_path / "runs" / "latest"
    steps = {s["name"]: s for s in json.loads((latest / "steps.json").read_text())}
    assert steps["frontend"]["status"] == "ok", r.output
    assert (latest / "frontend" / "trajectory.tum").is_file()
    # 3 s in flight, no rest to align the IMU on: the scale step may refuse; if so, in one line
    assert steps["scale"]["status"] in ("ok", "failed") and "\n" not in steps["scale"]["message"]
    assert "source: colmap" in (latest / "config.yaml").read_text()
    assert steps["report"]["status"] == "ok" and "Front end (colmap)" in (latest / "report.md").read_text()
    log = (latest / "run.log").read_text()
    assert "colmap: COLMAP mapper: defaults" in log and "feature_extraction.cc" in log  # COLMAP's lines, in run.log


def test_a_mapper_that_fails_is_tried_again_and_the_attempts_are_named(
    mh01_window: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import pycolmap

    from mono_slam.datasets.errors import DatasetError
    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.frontend.colmap import MAPPER_ATTEMPTS, Colmap
    from mono_slam.frontend.sources import FrontendConfig

    seen: list[float] = []

    def nothing(db, images, out, options):  # type: ignore[no-untyped-def]
        seen.append(options.mapper.init_min_tri_angle)
        return {}

    monkeypatch.setattr(pycolmap, "incremental_mapping", nothing)
    with pytest.raises(DatasetError, match=r"tried the mapper defaults; then for forward motion .*; then relaxed"):
        Colmap(FrontendConfig(source="colmap", every=4), tmp_path).run(open_sequence(mh01_window))
    assert seen == [16.0, 4.0, 1.5] and len(seen) == len(MAPPER_ATTEMPTS)


def test_the_report_line_of_a_source_without_a_rate() -> None:
    """A pose source that cannot time itself (frames_per_s None) once crashed the report."""
    from mono_slam.eval.run_report import frontend_line

    line = frontend_line({"source": "colmap", "frames": 40, "tracked_fraction": 1.0, "reinitialised": 0,
                          "frames_per_s": None})  # fmt: skip
    assert "- frames/s" in line
