"""The range of a configuration value, declared beside its field.

A number in a configuration is finite and greater than zero unless its field says
otherwise with :func:`bounded` (``field(default=..., metadata=...)`` underneath); the
YAML reader (``mono_slam.app.config``) checks every value it reads against its field's
range and names the dotted key when one is out of it.
"""

from __future__ import annotations

import math
from dataclasses import Field, field
from typing import Any

DEFAULT = (0.0, math.inf, True)  # (low, high, low excluded): positive and finite


def bounded(default: Any, low: float = 0.0, high: float = math.inf, low_open: bool = False) -> Any:
    """A dataclass field with ``default`` whose values lie in [low, high] (``(low, high]``
    with ``low_open``); None, where the type allows it, is always accepted."""
    return field(default=default, metadata={"range": (low, high, low_open)})


def out_of_range(value: Any, f: Field[Any] | None) -> str | None:
    """Why ``value`` is outside the range of field ``f`` (None: inside, or not a number)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        if isinstance(value, list | tuple):
            return next((why for v in value if (why := out_of_range(v, f))), None)
        return None
    low, high, low_open = f.metadata.get("range", DEFAULT) if f is not None else DEFAULT
    return range_error(value, low, high, low_open)


def range_error(value: float, low: float = 0.0, high: float = math.inf, low_open: bool = True) -> str | None:
    """Why the number ``value`` is not finite and in its range (None: it is)."""
    if not math.isfinite(value):
        return f"must be finite, got {value!r}"
    if value < low or (low_open and value == low) or value > high:
        lo = f"({low:g}" if low_open else f"[{low:g}"
        return f"must be in {lo}, {high:g}], got {value!r}"
    return None
