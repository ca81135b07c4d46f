"""The combined SVSF-EKF correction (Habibi 2008), eqs. (30)-(33), in the two readings
the paper's text allows (docs/scale.md 6).

The printed gain (30) is not dimensionally consistent. Per measurement component j, with
``d_kf = H K_kf e`` the EKF's correction in measurement space and psi the layer:

- ``ekf-inside`` (the default): inside the layer (|e_j| <= psi_j) the EKF's correction,
  exactly; outside it the EKF action weighted by Pi plus the SVSF's for the rest,
  ``delta_j = Pi d_kf_j + (1 - Pi) A_j sgn(e_j)``, clipped to the SVSF bound A_j. When
  every component is inside, ``H+ H K_kf e = K_kf e``: the filter *is* the EKF.
- ``pi-weighted`` (lines 52 and 217: "the SVSF force outside the smoothing boundary layer,
  ... the accuracy of EKF inside", Pi "the magnitude of EKF dominating inside"): inside,
  the EKF weighted by Pi and the SVSF's smooth action for the rest,
  ``delta_j = Pi d_kf_j + (1 - Pi) A_j e_j / psi_j``; outside, the SVSF force
  ``A_j sgn(e_j)`` alone (eq. 22).

The state correction is ``H+ delta`` (weighted pseudo-inverse).
"""

from __future__ import annotations

import numpy as np

from mono_slam.scale.filters.base import Estimator, Kernel, Measurement, Prior, kalman_step
from mono_slam.scale.filters.svsf import svsf_correction


class SVSFEKF(Estimator):
    name = "svsf-ekf"
    paper = True
    label = "Combined SVSF-EKF"
    kernel = Kernel.SVSF_EKF

    def gain_step(self, P: np.ndarray, m: Measurement, prior: Prior):  # type: ignore[no-untyped-def]
        psi, pi = self.psi(m), self.params.pi
        outside = np.abs(prior.e) > psi
        reading_a = self.params.combined == "ekf-inside"
        if reading_a and not outside.any() and self.kalman_shortcut():
            return (*kalman_step(prior), psi, outside)
        d_kf = prior.HPHt @ prior.S_inv_e  # H K_kf e
        d_svsf, A = svsf_correction(prior.e, self.previous_posterior_error(m), psi, self.params.gamma)
        k_kf = np.diag(m.H @ prior.K_kf)  # d_kf_j / e_j as e -> 0
        if reading_a:
            mixed = np.clip(pi * d_kf + (1.0 - pi) * d_svsf, -A, A)
            delta = np.where(outside, mixed, d_kf)
            limit = k_kf
        else:
            delta = np.where(outside, d_svsf, pi * d_kf + (1.0 - pi) * d_svsf)
            limit = np.where(outside, A / psi, pi * k_kf + (1.0 - pi) * A / psi)
        return (*self.to_state(m, prior, delta, limit), psi, outside)
