"""Trajectory files: TUM (``t x y z qx qy qz qw``, seconds) and EuRoC-style CSV.

EuRoC CSV: ``#timestamp [ns], p_x, p_y, p_z, q_w, q_x, q_y, q_z`` (the first 8 columns
of ``state_groundtruth_estimate0/data.csv``; extra columns are ignored on read).
TUM seconds are parsed and written as exact decimal strings, so a nanosecond
timestamp survives a round trip. Writes are atomic.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import numpy as np

from mono_slam.datasets.atomic import atomic_open
from mono_slam.datasets.csvio import check_column_count, check_timestamps, parse_numeric, read_data_lines
from mono_slam.datasets.errors import MissingPathError, ParseError
from mono_slam.datasets.trajectory import Trajectory

TUM_COLUMNS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
EUROC_COLUMNS = ("#timestamp [ns]", "p_x [m]", "p_y [m]", "p_z [m]", "q_w []", "q_x []", "q_y []", "q_z []")
# our trajectory CSVs may carry a 9th column: the map (segment) each pose belongs to; a
# re-initialised front end starts a new map with a scale of its own
SEGMENT_COLUMN = "segment []"


# int64 nanoseconds end at 9.22e9 s (the year 2262): a time in seconds beyond that is no time
# in seconds (nanoseconds written as seconds: 1.4e18 for a 2014 clock, 1e10 for 10 s after a
# start) and cannot be held. (It was 1e11, which let 1e10-1e11 through to overflow int64.)
MAX_TUM_SECONDS = (2**63 - 1) / 1e9


def seconds_to_ns(token: str) -> int:
    """Parse a decimal seconds string exactly into integer nanoseconds."""
    s = token.strip()
    if "e" in s or "E" in s:
        seconds = float(s)
        if not math.isfinite(seconds) or abs(seconds) > MAX_TUM_SECONDS:
            raise ValueError(token)  # inf, or beyond any int64 ns clock
        return round(seconds * 1e9)
    neg = s.startswith("-")
    s = s.lstrip("+-")
    whole, _, frac = s.partition(".")
    if not (whole or frac) or not (whole.isdigit() or whole == "") or not (frac.isdigit() or frac == ""):
        raise ValueError(token)
    frac9 = (frac + "000000000")[:9]
    ns = int(whole or "0") * 1_000_000_000 + int(frac9)
    if len(frac) > 9 and frac[9] >= "5":
        ns += 1
    return -ns if neg else ns


def parse_seconds(token: str, path: Path, row: int, what: str = "timestamp", file_kind: str = "this file") -> int:
    """A time in seconds as int64 ns, or one line naming the file and row: not a number, or
    not a plausible time in seconds (nanoseconds written where seconds belong overflow)."""
    try:
        ns = seconds_to_ns(token)
    except ValueError:
        raise ParseError(path, f"{what} {token[:30]!r} is not a number of seconds", row=row) from None
    if abs(ns) > 2**63 - 1:
        raise ParseError(path, f"{what} {token[:30]} s is not a plausible time in seconds (nanoseconds? {file_kind} "
                         "holds seconds)", row=row)  # fmt: skip
    return ns


def ns_to_seconds_str(ns: int) -> str:
    sign = "-" if ns < 0 else ""
    ns = abs(int(ns))
    return f"{sign}{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def read_tum(path: str | Path, frame: str = "world", child: str = "cam0") -> Trajectory:
    data = read_data_lines(path, None)
    if not data.lines:
        raise ParseError(data.path, "no poses in TUM file")
    check_column_count(data, 8, None)
    _, values = parse_numeric(data, 8, None, TUM_COLUMNS, first_is_int=False)
    ts = np.empty(len(data.lines), np.int64)
    for k, (line, row) in enumerate(zip(data.lines, data.line_numbers, strict=True)):
        ts[k] = parse_seconds(line.split(None, 1)[0], data.path, int(row), file_kind="a TUM file")
    check_timestamps(data.path, ts, data.line_numbers)
    _check_quaternions(data.path, values[:, 3:7], data.line_numbers)
    return Trajectory(ts, values[:, 0:3], values[:, 3:7], frame, child)


def read_kitti_times(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A KITTI ``times.txt``: int64 ns per frame, and the rows they came from."""
    data = read_data_lines(path, None)
    if not data.lines:
        raise ParseError(path, "no frame times")
    check_column_count(data, 1, None)
    stamps = np.empty(len(data.lines), np.int64)
    for k, (line, row) in enumerate(zip(data.lines, data.line_numbers, strict=True)):
        stamps[k] = parse_seconds(line.strip(), path, int(row), "time", "a KITTI times.txt")
    bad = np.flatnonzero(np.diff(stamps) <= 0)
    if bad.size:
        raise ParseError(path, "times must increase", row=int(data.line_numbers[bad[0] + 1]))
    return stamps, data.line_numbers


def read_kitti_poses(path: str | Path, timestamps_ns: np.ndarray, frame: str = "world") -> Trajectory:
    """A KITTI odometry ground truth: one 3x4 row-major pose of camera 0 per frame, on
    the frames' ``timestamps_ns`` (the file has no times of its own)."""
    data = read_data_lines(path, None)
    check_column_count(data, 12, None)
    first, rest = parse_numeric(data, 12, None, first_is_int=False)
    if len(data.lines) != timestamps_ns.size:
        raise ParseError(data.path, f"{len(data.lines)} poses for {timestamps_ns.size} frame times")
    T = np.tile(np.eye(4), (len(data.lines), 1, 1))
    T[:, :3, :] = np.hstack([first[:, None], rest]).reshape(-1, 3, 4)
    det = np.linalg.det(T[:, :3, :3])
    bad = np.flatnonzero(np.abs(det - 1.0) > 1e-3)
    if bad.size:
        raise ParseError(data.path, f"rotation with determinant {det[bad[0]]:.4f} is not a rotation",
                         row=int(data.line_numbers[bad[0]]))  # fmt: skip
    return Trajectory.from_matrices(timestamps_ns, T, frame, "cam0")


def read_euroc_csv(path: str | Path, frame: str = "world", child: str = "body") -> Trajectory:
    return _read_euroc(path, frame, child, segments=False)[0]


def _read_euroc(path: str | Path, frame: str, child: str, segments: bool) -> tuple[Trajectory, np.ndarray | None]:
    """The poses, and (with ``segments``) the 9th column's segment ids when the file has it."""
    data = read_data_lines(path, ",")
    if not data.lines:
        raise ParseError(data.path, "no poses in EuRoC CSV")
    n = check_column_count(data, (8, 9, 17), ",")
    ts, values = parse_numeric(data, n, ",", (*EUROC_COLUMNS, SEGMENT_COLUMN))
    check_timestamps(data.path, ts, data.line_numbers)
    q_wxyz = values[:, 3:7]
    _check_quaternions(data.path, q_wxyz, data.line_numbers)
    seg = None
    if segments and n == 9:
        seg = values[:, 7]
        bad = np.flatnonzero((seg != np.round(seg)) | (seg < 0) | (np.diff(seg, prepend=seg[0]) < 0))
        if bad.size:
            i = int(bad[0])
            raise ParseError(data.path, f"{SEGMENT_COLUMN} {seg[i]:g} is not a non-decreasing whole number",
                             row=int(data.line_numbers[i]))  # fmt: skip
        seg = seg.astype(np.int64)
    return Trajectory(ts, values[:, 0:3], q_wxyz[:, [1, 2, 3, 0]], frame, child), seg


def _check_quaternions(path: Path, q: np.ndarray, rows: np.ndarray) -> None:
    norms = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-2)
    if bad.size:
        i = int(bad[0])
        raise ParseError(path, f"quaternion norm {norms[i]:.4f} is not 1", row=int(rows[i]))


def write_tum(path: str | Path, traj: Trajectory) -> None:
    with atomic_open(path) as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, p, q in zip(traj.timestamps_ns, traj.positions, traj.quaternions, strict=True):
            f.write(
                f"{ns_to_seconds_str(t)} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n"
            )


def write_euroc_csv(path: str | Path, traj: Trajectory, segments: np.ndarray | None = None) -> None:
    """EuRoC's 8 columns; with ``segments`` (one id per pose) a 9th, :data:`SEGMENT_COLUMN`."""
    if segments is not None and len(segments) != len(traj):
        raise ValueError(f"{len(segments)} segment ids for {len(traj)} poses")
    with atomic_open(path) as f:
        f.write(",".join((*EUROC_COLUMNS, SEGMENT_COLUMN) if segments is not None else EUROC_COLUMNS) + "\n")
        for k, (t, p, q) in enumerate(zip(traj.timestamps_ns, traj.positions, traj.quaternions, strict=True)):
            tail = f",{int(segments[k])}" if segments is not None else ""
            f.write(f"{int(t)},{p[0]:.9f},{p[1]:.9f},{p[2]:.9f},{q[3]:.9f},{q[0]:.9f},{q[1]:.9f},{q[2]:.9f}{tail}\n")


def write_kitti(path: str | Path, traj: Trajectory) -> Path:
    """KITTI odometry's poses (the format evo's ``kitti`` commands read): per pose, the 3x4
    matrix ``[R | t]`` row by row, 12 numbers; KITTI has no stamps in that file, so they go
    beside it (``<path>.times``, returned), in seconds one per line as KITTI's ``times.txt``."""
    path = Path(path)
    with atomic_open(path) as f:
        for T in traj.matrices():
            f.write(" ".join(f"{v:.9e}" for v in T[:3, :].ravel()) + "\n")
    times = path.with_name(path.name + ".times")
    with atomic_open(times) as f:  # the stamps themselves (KITTI's start at 0: ours keep the sequence's clock)
        f.write("".join(f"{ns_to_seconds_str(int(t))}\n" for t in traj.timestamps_ns))
    return times


# the formats a trajectory can also be written in (TUM always is): evo reads each
EXTRA_FORMATS = ("euroc", "kitti")
SUFFIX = {"euroc": ".csv", "kitti": ".kitti"}


def write_formats(tum: str | Path, traj: Trajectory, formats: tuple[str, ...] | list[str]) -> list[Path]:
    """Beside the TUM file ``tum``, the same trajectory in each of ``formats`` (``euroc``:
    EuRoC's CSV, ``kitti``: :func:`write_kitti` and its times), named as ``tum`` with the
    format's suffix; the paths written."""
    written = []
    for fmt in formats:
        path = Path(tum).with_suffix(SUFFIX[fmt])
        if fmt == "euroc":
            write_euroc_csv(path, traj)
            written.append(path)
        else:
            written += [path, write_kitti(path, traj)]
    return written


def format_names(stem: str, formats: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The file names :func:`write_formats` writes for ``<stem>.tum`` (for the aliasing check)."""
    names: list[str] = []
    for fmt in formats:
        names.append(stem + SUFFIX[fmt])
        if fmt == "kitti":
            names.append(stem + SUFFIX[fmt] + ".times")
    return tuple(names)


def read_trajectory(path: str | Path, frame: Literal["body", "cam0"] = "body") -> Trajectory:
    """Read a TUM file or a EuRoC CSV (by content), or a sequence folder's (or ROS bag's)
    ground truth as the poses of ``frame`` (a file is read as it is)."""
    return read_poses(path, frame)[0]


def read_poses(path: str | Path, frame: Literal["body", "cam0"] = "body") -> tuple[Trajectory, np.ndarray | None]:
    """:func:`read_trajectory`, and the segment id of each pose when the file is one of our
    trajectory CSVs with the :data:`SEGMENT_COLUMN` (None: one map); the file is read once."""
    path = Path(path)
    if not path.exists():
        raise MissingPathError(path, "not found")
    if path.is_dir() or path.suffix == ".bag":  # a sequence: a folder, a ROS 2 bag's folder or a ROS 1 bag
        from mono_slam.datasets.sequence import open_sequence

        seq = open_sequence(path)
        gt = seq.groundtruth_cam0() if frame == "cam0" else seq.groundtruth_body()
        if gt is None:
            raise MissingPathError(seq.root, f"this {seq.label} sequence has no pose ground truth")
        return gt, None
    with path.open("rb") as f:
        head = f.read(4096).decode("utf-8", errors="replace")
    first = next((ln for ln in head.splitlines() if ln.strip() and not ln.lstrip().startswith("#")), "")
    if "," not in first and len(first.split()) == 12:  # KITTI poses: the times are the sequence's
        times = path.parent.parent / "sequences" / path.stem / "times.txt"
        if not times.is_file():
            raise MissingPathError(path, f"a KITTI poses file has no times of its own, and {times} is not there")
        return read_kitti_poses(path, read_kitti_times(times)[0]), None
    return _read_euroc(path, "world", "body", segments=True) if "," in first else (read_tum(path), None)
