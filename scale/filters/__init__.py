"""The estimators behind one interface, in a registry that fills itself.

Every module of this package is imported here; each :class:`ScaleEstimator` subclass with
a ``name`` that it defines registers itself in :data:`FILTERS` (a new estimator is one new
file). The paper's four filters, in its order: ekf, svsf, svsf-ekf, asvsf; then the online
fixed-lag smoother (fixed-lag).

>>> from mono_slam.scale.filters import make_filter
>>> make_filter("asvsf").name
'asvsf'
"""

from __future__ import annotations

import importlib
import pkgutil

from mono_slam.datasets.errors import InputError
from mono_slam.scale.filters.base import FILTERS, Estimator, Kernel, Measurement, ScaleEstimator, StepResult, SVSFParams

for _module in ("ekf", "svsf", "svsf_ekf", "asvsf", "fixed_lag"):  # the paper's order first
    importlib.import_module(f"{__name__}.{_module}")
for _info in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_info.name}")


def labels() -> dict[str, str]:
    """name -> label of every registered filter."""
    return {name: cls.label or name for name, cls in FILTERS.items()}


def paper_filters() -> list[str]:
    """The names of the paper's four filters (what its experiments run)."""
    return [name for name, cls in FILTERS.items() if cls.paper]


def make_filter(name: str, params: SVSFParams | None = None) -> ScaleEstimator:
    try:
        return FILTERS[name](params)
    except KeyError:
        raise InputError(f"unknown filter {name!r}; choose from {', '.join(FILTERS)}") from None


def parse_filter_names(text: str) -> list[str]:
    """``"ekf, asvsf"`` -> ``["ekf", "asvsf"]``; ValueError naming what is unknown."""
    names = [f.strip() for f in text.split(",") if f.strip()]
    unknown = [n for n in names if n not in FILTERS]
    if unknown or not names:
        raise InputError(f"unknown filter(s) {', '.join(unknown) or '(none)'}; choose from {', '.join(FILTERS)}")
    return names


__all__ = ["FILTERS", "Estimator", "Kernel", "Measurement", "SVSFParams", "ScaleEstimator", "StepResult", "labels",
           "make_filter", "paper_filters", "parse_filter_names"]  # fmt: skip
