"""mono-slam: the front end (``mono_slam.frontend``: images to up-to-scale camera poses,
the inverse-depth EKF MonoSLAM among the pose sources) and the application on top of
everything (``mono_slam.app``: the command line, the pipeline recipe, batch, config).

The library's public names (``mono_slam.app.api``: ``open_sequence``, ``track``,
``recover_scale``, ``ate``, ...) are importable from here; they load when first used, so
importing the front end does not import the application (typer, rich, ray)."""

from __future__ import annotations

from typing import Any

__all__ = [
    "Config",
    "Evaluation",
    "PoseSourceResult",
    "ScaleRun",
    "Sequence",
    "Trajectory",
    "ate",
    "evaluate",
    "load_config",
    "open_sequence",
    "recover_scale",
    "track",
]


def __getattr__(name: str) -> Any:  # PEP 562: the public API, imported on first use
    if name in __all__:
        from mono_slam.app import api

        return getattr(api, name)
    raise AttributeError(f"module 'mono_slam' has no attribute {name!r}")
