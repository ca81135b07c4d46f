"""The built-in default sequence: a 60 s generated flight (seed 0), made once and cached.

It lives in ``$MONO_SLAM_CACHE`` (default ``$XDG_CACHE_HOME/mono-slam`` or
``~/.cache/mono-slam``) under a name carrying the generator version, so a change to the
generator that alters its output makes a new one instead of reusing a stale one.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from mono_slam.datasets.synthetic.generate import SynthConfig, generate_sequence

GENERATOR_VERSION = 1
DEFAULT_CONFIG = SynthConfig(seed=0, duration_s=60.0)


def cache_dir() -> Path:
    return Path(
        os.environ.get("MONO_SLAM_CACHE")
        or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mono-slam"
    )


def default_sequence_path() -> Path:
    return cache_dir() / f"synthetic-default-v{GENERATOR_VERSION}"


def ensure_default_sequence(
    progress: Callable[[int, int], None] | None = None, log: Callable[[str], None] | None = None
) -> Path:
    """The default sequence's folder, generated first if it is not there (or incomplete)."""
    path = default_sequence_path()
    if (path / "synthetic.yaml").is_file():
        return path
    if log:
        log(f"generating the built-in default sequence in {path} (first use only)")
    cfg = replace(DEFAULT_CONFIG, workers=max(1, min(2, os.cpu_count() or 1)))
    generate_sequence(path, cfg, progress, overwrite=path.exists())
    return path
