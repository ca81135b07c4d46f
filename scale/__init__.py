"""Metric scale of an up-to-scale trajectory from the IMU: the paper's 16-state multi-rate
fusion with EKF, SVSF, combined SVSF-EKF and ASVSF (see docs/scale.md), and the GTSAM
batch smoother as an offline fifth estimator (``smoother``).

Entry point: :func:`scale.estimate.estimate_scale`; the estimators: :mod:`scale.filters`.
"""
