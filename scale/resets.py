"""Why an estimator restarted: one code per reason, shared by the numpy loop, its compiled
twin and the fixed-lag smoother (the twin test compares codes, not texts)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class Reset(IntEnum):
    NAN_STATE = 1
    DIVERGENT = 2
    NONPOSITIVE_VARIANCE = 3
    NAN_COVARIANCE = 4
    CHOLESKY = 5
    REANCHORED = 6
    NEW_SEGMENT = 7
    SINGULAR_INNOVATION = 8
    SMOOTHER_RESTARTED = 9

    @property
    def text(self) -> str:
        return _TEXT[self]


_TEXT = {
    Reset.NAN_STATE: "NaN or inf in the state",
    Reset.DIVERGENT: "divergent scale",
    Reset.NONPOSITIVE_VARIANCE: "covariance lost positive definiteness (non-positive scale variance)",
    Reset.NAN_COVARIANCE: "NaN or inf in the covariance",
    Reset.CHOLESKY: "covariance lost positive definiteness (Cholesky failed)",
    Reset.REANCHORED: "re-anchored on the vision pose after a run of gated poses",
    Reset.NEW_SEGMENT: "a new segment (map): re-anchored on its first pose, lambda re-initialised",
    Reset.SINGULAR_INNOVATION: "innovation covariance not positive definite",
    Reset.SMOOTHER_RESTARTED: "the fixed-lag smoother's window was ill-conditioned: restarted there",
}


@dataclass(frozen=True)
class FilterReset:
    t_ns: int
    filter: str
    code: Reset
    detail: str = ""  # e.g. the divergent scale's value

    @property
    def reason(self) -> str:
        return f"{self.code.text} {self.detail}".strip()
