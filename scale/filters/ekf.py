"""The extended Kalman filter correction, eqs. (14)-(19)."""

from __future__ import annotations

import numpy as np

from mono_slam.scale.filters.base import Estimator, Kernel, Measurement, Prior, kalman_step


class EKF(Estimator):
    name = "ekf"
    paper = True
    label = "EKF"
    kernel = Kernel.EKF
    uses_posterior_error = False

    def gain_step(self, P: np.ndarray, m: Measurement, prior: Prior):  # type: ignore[no-untyped-def]
        # eq. (14)/(17): K = P H^T (H P H^T + R)^-1
        return (*kalman_step(prior), None, np.zeros(prior.e.size, bool))
