"""A summary of a EuRoC sequence: what `mono-slam dataset info` prints.

Pure function of an opened :class:`~datasets.euroc.EurocSequence`; the CLI renders it
as a table or as JSON (keys such as ``cam0.frames``, ``imu0.samples``,
``groundtruth.columns``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from datasets.euroc import EurocSequence
from datasets.trajectory import path_length


def stream_timing(timestamps: np.ndarray, gap_factor: float = 1.5) -> dict[str, Any]:
    """Start, end, duration, measured rate and gaps (intervals > gap_factor x median)."""
    n = int(timestamps.size)
    out: dict[str, Any] = {"start_ns": int(timestamps[0]) if n else None, "end_ns": int(timestamps[-1]) if n else None}
    if n < 2:
        out.update(duration_s=0.0, rate_hz=None, gaps=0, max_gap_s=None)
        return out
    d = np.diff(timestamps)
    median = float(np.median(d))
    gaps = np.flatnonzero(d > gap_factor * median)
    out.update(
        duration_s=round(float(timestamps[-1] - timestamps[0]) * 1e-9, 6),
        rate_hz=round(1e9 / median, 3),
        gaps=int(gaps.size),
        max_gap_s=round(float(d.max()) * 1e-9, 6),
    )
    if gaps.size:
        out["first_gap_at_ns"] = int(timestamps[gaps[0]])
    return out


def sequence_info(seq: EurocSequence) -> dict[str, Any]:
    info: dict[str, Any] = {"name": seq.name, "path": str(seq.root), "mav0": str(seq.mav0)}
    sensors = []
    if seq.cam0 is not None:
        c = seq.cam0
        m = c.sensor.model
        sensors.append("cam0")
        info["cam0"] = {
            "frames": c.frames,
            "frames_on_disk": c.frames_on_disk,
            "missing_images": c.missing,
            **stream_timing(c.timestamps),
            "nominal_rate_hz": c.sensor.rate_hz,
            "resolution": [m.width, m.height],
            "intrinsics": [m.fx, m.fy, m.cx, m.cy],
            "distortion": list(m.distortion),
            "skipped_lines": vars(c.stats),
        }
    if seq.imu0 is not None:
        s = seq.imu0
        sensors.append("imu0")
        info["imu0"] = {
            "samples": s.samples,
            **stream_timing(s.timestamps),
            "nominal_rate_hz": s.rate_hz,
            "noise": vars(s.noise),
            "skipped_lines": vars(s.stats),
        }
    if seq.groundtruth is not None:
        g = seq.groundtruth
        sensors.append(g.kind)
        info["groundtruth"] = _gt_info(seq, g)
    for k, g in seq.extra_groundtruth.items():
        sensors.append(k)
        info[k] = _gt_info(seq, g)
    if "groundtruth" not in info:
        info["groundtruth"] = {"kind": None, "samples": 0, "columns": 0}
    info["sensors"] = sensors
    info["body"] = seq.body
    return info


def _gt_info(seq: EurocSequence, g: Any) -> dict[str, Any]:
    out = {
        "kind": g.kind,
        "samples": g.samples,
        "columns": g.columns,
        "has_orientation": g.has_orientation,
        **stream_timing(g.timestamps),
        "path_length_m": round(path_length(g.positions), 3),
        "skipped_lines": vars(g.stats),
    }
    if seq.cam0 is not None and seq.cam0.frames and g.samples:
        t0 = seq.cam0.timestamps[0]
        out["starts_after_first_frame_s"] = round(max(0.0, float(g.timestamps[0] - t0) * 1e-9), 6)
        out["frames_before_groundtruth"] = int(np.sum(seq.cam0.timestamps < g.timestamps[0]))
    return out
