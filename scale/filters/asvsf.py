"""The adaptive SVSF correction (Gadsden & Habibi 2010/2011), eqs. (34)-(43), as we read
them (docs/scale.md 7).

The optimal boundary layer, from d trace(P) / d Psi = 0 (eq. 34), is the full matrix

    Psi_opt = S (H P H^T)^-1 diag(A),   S = H P H^T + R,   A = |e| + gamma |e_post,prev|

with P the *prior* covariance of this step: eq. (36) writes ``P_k``, which the paper defines
as the posterior, but the layer must be known before the update that makes the posterior;
we follow Gadsden and Habibi's derivation, which uses the prior. The correction is
``H+ (A o sat(Psi_opt^-1 e))``. Inside the layer
(``|Psi_opt^-1 e| <= 1``) it equals ``H+ H P H^T S^-1 e = K_kf e``: the Kalman gain; outside,
the saturated components are bounded by ``A``. The covariance uses the Joseph form
(eqs. 42-43 print ``(I - K H) P (I - K H) + K R K^T``: the transpose of the second factor
is restored, docs/scale.md 3).
"""

from __future__ import annotations

import numpy as np

from scale.filters.base import Estimator, Kernel, Measurement, Prior, kalman_step, through_pseudo_inverse
from scale.kalman import sat, solve_spd


class ASVSF(Estimator):
    name = "asvsf"
    label = "ASVSF"
    kernel = Kernel.ASVSF

    def gain_step(self, P: np.ndarray, m: Measurement, prior: Prior):  # type: ignore[no-untyped-def]
        e = prior.e
        A = np.maximum(np.abs(e) + self.params.gamma * np.abs(self.previous_posterior_error(m)), 1e-15)
        psi_opt = prior.S @ solve_spd(prior.HPHt, np.diag(A))  # eqs. (36)/(37)
        # Psi_opt^-1 e = diag(A)^-1 (H P H^T) S^-1 e: no further factorisation needed
        y = (prior.HPHt @ prior.S_inv_e) / A
        saturated = np.abs(y) > 1.0
        if not saturated.any():
            return (*kalman_step(prior), psi_opt, saturated)  # inside: the Kalman gain
        return (*through_pseudo_inverse(prior, A * sat(y), np.diag(m.H @ prior.K_kf)), psi_opt, saturated)
