"""Shared fixtures.

Real data: tests that need ``../shared/data/euroc`` (or ``$MONO_SLAM_DATA``) skip with
a reason when it is absent, except when ``MONO_SLAM_REQUIRE_DATA=1`` (set by
``.ci/run``), where its absence is a failure.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _data_root(env: str, default: Path) -> Path:
    return Path(os.environ.get(env) or default)


def _require(path: Path, what: str) -> Path:
    if path.is_dir():
        return path
    msg = f"{what} not found at {path} (set MONO_SLAM_DATA to the shared/data/euroc folder)"
    if os.environ.get("MONO_SLAM_REQUIRE_DATA") == "1":
        pytest.fail(msg + "; MONO_SLAM_REQUIRE_DATA=1 makes this a failure")
    pytest.skip(msg)


@pytest.fixture(scope="session")
def euroc_root() -> Path:
    return _require(_data_root("MONO_SLAM_DATA", REPO.parent / "shared" / "data" / "euroc"), "real EuRoC excerpts")


@pytest.fixture(scope="session")
def realseq_root() -> Path:
    default = _data_root("MONO_SLAM_DATA", REPO.parent / "shared" / "data" / "euroc").parent / "realseq"
    return _require(_data_root("MONO_SLAM_REALSEQ", default), "real moving-camera sequences")


@pytest.fixture()
def v101_copy(euroc_root: Path, tmp_path: Path) -> Path:
    """A writable copy of the real V1_01_easy_micro sequence (95 real images)."""
    dst = tmp_path / "V1_01_easy_micro"
    shutil.copytree(euroc_root / "V1_01_easy_micro", dst)
    for p in dst.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    return dst


@pytest.fixture(scope="session")
def short_synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4 s generated synthetic sequence with images (made once per test session)."""
    from mono_slam.datasets.synthetic.generate import SynthConfig, generate_sequence

    out = tmp_path_factory.mktemp("synth") / "seq"
    generate_sequence(out, SynthConfig(seed=3, duration_s=4.0, workers=1))
    return out


@pytest.fixture(scope="session")
def circle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A render of :func:`~mono_slam.datasets.synthetic.motion.circle_flight`: 1.15 turns of a
    1.5 m circle, looking out, in 27 s (the last 4 s come back to the first seconds' view); the
    loop closure's and the maps' join's tests (tests/test_loop.py, tests/test_map_join.py)."""
    from mono_slam.datasets.synthetic.generate import render_motion
    from mono_slam.datasets.synthetic.motion import circle_flight

    return render_motion(tmp_path_factory.mktemp("circle") / "seq", *circle_flight())


@pytest.fixture(scope="session")
def flight8(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An 8 s generated flight (3 s at rest, then 5 s of motion), made once per session."""
    from mono_slam.datasets.synthetic.generate import SynthConfig, generate_sequence

    out = tmp_path_factory.mktemp("flight8") / "seq"
    generate_sequence(out, SynthConfig(seed=3, duration_s=8.0, workers=1))
    return out
