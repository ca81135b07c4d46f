"""The combined SVSF-EKF correction (Habibi 2008), eqs. (30)-(33) as we read them
(docs/scale.md 6).

The printed gain (30) is not dimensionally consistent. Per measurement component j:

- inside the boundary layer (|e_j| <= psi_j) the correction is the EKF's, exactly:
  ``delta_j = (H K_kf e)_j``;
- outside it, the EKF action weighted by Pi (paper: 0.9) plus the SVSF's for the rest,
  ``delta_j = Pi (H K_kf e)_j + (1 - Pi) A_j sgn(e_j)``, clipped to the SVSF bound A_j.

The state correction is ``H+ delta`` (weighted pseudo-inverse). When every component is
inside the layer this is ``H+ H K_kf e = K_kf e``: the filter *is* the EKF.
"""

from __future__ import annotations

import numpy as np

from scale.filters.base import Estimator, Kernel, Measurement, Prior, kalman_step, through_pseudo_inverse
from scale.filters.svsf import svsf_correction


class SVSFEKF(Estimator):
    name = "svsf-ekf"
    label = "Combined SVSF-EKF"
    kernel = Kernel.SVSF_EKF

    def gain_step(self, P: np.ndarray, m: Measurement, prior: Prior):  # type: ignore[no-untyped-def]
        psi = self.psi(m)
        outside = np.abs(prior.e) > psi
        if not outside.any():
            return (*kalman_step(prior), psi, outside)
        d_kf = prior.HPHt @ prior.S_inv_e  # H K_kf e
        d_svsf, A = svsf_correction(prior.e, self.previous_posterior_error(m), psi, self.params.gamma)
        mixed = np.clip(self.params.pi * d_kf + (1.0 - self.params.pi) * d_svsf, -A, A)
        delta = np.where(outside, mixed, d_kf)
        return (*through_pseudo_inverse(prior, delta, np.diag(m.H @ prior.K_kf)), psi, outside)
