"""JSON out, by the standard: NaN and infinities become null, numpy values plain numbers.

Every JSON file and ``--json`` output of the product goes through :func:`json_text`, so
no reader meets a ``NaN`` token (Python's ``json`` writes one by default; the standard,
and most other readers, refuse it).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mono_slam.datasets.atomic import atomic_write_text


def plain(x: Any) -> Any:
    """``x`` with numpy values as Python ones, non-finite floats as None, dataclasses as dicts."""
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return plain(x.tolist())
    if isinstance(x, np.generic):
        return plain(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if is_dataclass(x) and not isinstance(x, type):
        return plain(asdict(x))
    if isinstance(x, Path):
        return str(x)
    return x


def json_text(data: Any) -> str:
    return json.dumps(plain(data), indent=2, allow_nan=False) + "\n"


def write_json(path: str | Path, data: Any) -> None:
    atomic_write_text(path, json_text(data))
