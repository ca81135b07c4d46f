"""The adaptive SVSF correction (Gadsden & Habibi 2010/2011/2013), eqs. (34)-(43), with
the bound on its layer that the paper names but never prints (docs/scale.md 7).

The optimal boundary layer, from d trace(P) / d Psi = 0 (eq. 34), is the full matrix

    Psi_opt = S (H P H^T)^-1 diag(A),   S = H P H^T + R,   A = |e| + gamma |e_post,prev|

with P the *prior* covariance of this step: eq. (36) writes ``P_k``, which the paper defines
as the posterior, but the layer must be known before the update that makes the posterior;
we follow Gadsden and Habibi's derivation, which uses the prior.

Taken alone, eqs. (38)-(39) are the Kalman gain: ``A o (Psi_opt^-1 e) = H P H^T S^-1 e``,
and component j of ``Psi_opt^-1 e`` is about ``(H P H^T S^-1)_jj e_j / A_j < 1`` because
``A_j >= |e_j|``, so the saturation never acts. The filter differs from the EKF once its
layer is held against a bound ``psi_max`` on the modelling uncertainty (the paper's
"superior limit of incertitude", Sect. 3.3; Gadsden & Habibi, ASME JDSMC 135(1), 2013),
per measurement component j:

- ``(Psi_opt)_jj <= psi_max_j``: eq. (38), ``A_j sat((Psi_opt^-1 e)_j)`` (the Kalman
  correction);
- ``(Psi_opt)_jj >  psi_max_j``: the SVSF correction of eq. (22) with the bound as its
  layer, ``A_j sat(e_j / psi_max_j)``.

Both mapped into the state by the same H+. With a diagonal S the two agree at the switch
(``(Psi_opt)_jj = psi_max_j`` makes ``A_j e_j / psi_max_j`` both), so the correction is
continuous. The switch is per component, as the bound is (a vector of limits, one per
measurement component); a whole-vector switch would hand every component to the SVSF
because one of them left its bound. The covariance uses the Joseph form (eqs. 42-43 print
``(I - K H) P (I - K H) + K R K^T``: the transpose of the second factor is restored,
docs/scale.md 3).
"""

from __future__ import annotations

import numpy as np

from mono_slam.scale.filters.base import Estimator, Kernel, Measurement, Prior, kalman_step
from mono_slam.scale.kalman import sat, solve_spd


class ASVSF(Estimator):
    name = "asvsf"
    paper = True
    label = "ASVSF"
    kernel = Kernel.ASVSF

    def psi_max(self, m: Measurement) -> np.ndarray:
        """The bound on the optimal layer, per measurement component."""
        return self.params.psi_max_sigmas * np.sqrt(np.diag(m.R))

    def gain_step(self, P: np.ndarray, m: Measurement, prior: Prior):  # type: ignore[no-untyped-def]
        e = prior.e
        A = np.maximum(np.abs(e) + self.params.gamma * np.abs(self.previous_posterior_error(m)), 1e-15)
        psi_opt = prior.S @ solve_spd(prior.HPHt, np.diag(A))  # eqs. (36)/(37)
        # Psi_opt^-1 e = diag(A)^-1 (H P H^T) S^-1 e: no further factorisation needed
        y = (prior.HPHt @ prior.S_inv_e) / A
        psi_max = self.psi_max(m)
        beyond = np.diag(psi_opt) > psi_max
        saturated = beyond | (np.abs(y) > 1.0)
        if not saturated.any() and self.kalman_shortcut():
            return (*kalman_step(prior), psi_opt, saturated)  # inside: the Kalman gain
        delta = np.where(beyond, A * sat(e / psi_max), A * sat(y))
        limit = np.where(beyond, A / psi_max, np.diag(m.H @ prior.K_kf))
        return (*self.to_state(m, prior, delta, limit), psi_opt, saturated)
