"""The smooth variable structure filter correction, eqs. (21)-(29), as we read
them (docs/scale.md 5).

    K = H+ diag(A o sat(Psi^-1 e)) diag(e)^-1,   A = |e| + gamma |e_post,prev|

with ``H+ = P H^T (H P H^T)^-1`` (the covariance-weighted pseudo-inverse, so that the
unmeasured velocity and scale are corrected through their correlation with the
measured states) and ``Psi = diag(psi)``. The state correction is ``H+ (A o sat(e/psi))``:
in measurement space it never exceeds ``A`` (the SVSF bound).
"""

from __future__ import annotations

import numpy as np

from mono_slam.scale.filters.base import Estimator, Kernel, Measurement, Prior
from mono_slam.scale.kalman import sat


def svsf_correction(
    e: np.ndarray, e_post_prev: np.ndarray, psi: np.ndarray, gamma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Measurement-space correction A o sat(e / psi) and the bound A (eq. 22)."""
    A = np.abs(e) + gamma * np.abs(e_post_prev)
    return A * sat(e / psi), A


class SVSF(Estimator):
    name = "svsf"
    paper = True
    label = "SVSF"
    kernel = Kernel.SVSF

    def gain_step(self, P: np.ndarray, m: Measurement, prior: Prior):  # type: ignore[no-untyped-def]
        e, psi = prior.e, self.psi(m)
        delta, A = svsf_correction(e, self.previous_posterior_error(m), psi, self.params.gamma)  # eq. (22)
        return (*self.to_state(m, prior, delta, A / psi), psi, np.abs(e) > psi)
