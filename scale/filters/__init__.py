"""The four estimators behind one interface, in a plain registry.

>>> from scale.filters import make_filter
>>> make_filter("asvsf").name
'asvsf'
"""

from __future__ import annotations

from scale.filters.asvsf import ASVSF
from scale.filters.base import Estimator, Measurement, StepResult, SVSFParams
from scale.filters.ekf import EKF
from scale.filters.svsf import SVSF
from scale.filters.svsf_ekf import SVSFEKF

FILTERS: dict[str, type[Estimator]] = {"ekf": EKF, "svsf": SVSF, "svsf-ekf": SVSFEKF, "asvsf": ASVSF}
LABELS = {"ekf": "EKF", "svsf": "SVSF", "svsf-ekf": "Combined SVSF-EKF", "asvsf": "ASVSF"}


def make_filter(name: str, params: SVSFParams | None = None) -> Estimator:
    try:
        return FILTERS[name](params)
    except KeyError:
        raise ValueError(f"unknown filter {name!r}; choose from {', '.join(FILTERS)}") from None


__all__ = ["FILTERS", "LABELS", "Estimator", "Measurement", "SVSFParams", "StepResult", "make_filter"]
