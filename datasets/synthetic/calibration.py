"""EuRoC's published cam0 and imu0 calibration, used for synthetic sequences.

The values are those of every EuRoC ``mav0/cam0/sensor.yaml`` and ``imu0/sensor.yaml``
(the same VI-Sensor for all sequences).
"""

from __future__ import annotations

import numpy as np

from datasets.camera import PinholeRadtan

EUROC_CAM0 = PinholeRadtan(
    fx=458.654,
    fy=457.296,
    cx=367.215,
    cy=248.375,
    width=752,
    height=480,
    distortion=(-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0),
)

# body (IMU) <- cam0
EUROC_bTc0 = np.array(
    [
        [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
        [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
        [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
