"""The paper's published numbers, for comparison beside ours only (never an output).

Keyed by filter name; a filter the paper does not have gets None (a '-' in the tables).
"""

from __future__ import annotations

TABLE1_MEAN_RMSE = {"ekf": 0.084, "svsf": 0.086, "svsf-ekf": 0.085, "asvsf": 0.086}
TABLE2_SCALE_RMSE = {  # MH_01, MH_03, MH_05
    "ekf": (0.0857, 0.0987, 0.0997),
    "svsf": (0.0590, 0.0773, 0.0882),
    "svsf-ekf": (0.0319, 0.0468, 0.0643),
    "asvsf": (0.0425, 0.0564, 0.0725),
}
TABLE2_LENGTH_M = (80.6, 130.9, 97.6)
TABLE2_DURATION_S = (182, 132, 111)
TABLE3_RATE_HZ = {"ekf": 93, "svsf": 105, "svsf-ekf": 88, "asvsf": 97}
FIG6_BREAK_POINT = {"ekf": "< 10 %", "svsf": "~10 %", "svsf-ekf": "~30 %", "asvsf": "~15 %"}
REAL_SEQUENCES = ("MH_01_easy", "MH_03_medium", "MH_05_difficult")
