"""Reading EuRoC ASL folders (``<sequence>/mav0/<sensor>/data.csv`` + ``sensor.yaml``).

Accepted paths: the sequence root (``MH_01_easy/``), its ``mav0/``, or any path
inside it. Timestamps are int64 nanoseconds throughout. Images are loaded lazily,
one frame at a time; the frames listed in ``cam0/data.csv`` but absent from
``cam0/data/`` are counted (``CameraStream.missing``), never hidden.

Frames: the EuRoC world frame ``R`` (gravity along -z) is our ``world``; the body
frame ``B`` is the IMU's (``imu0`` has ``T_BS`` = identity); ``cam0``'s ``T_BS`` is
``bTc`` (it maps camera coordinates into the body frame). Ground truth is ``wTb``.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from mono_slam.datasets.camera import PinholeRadtan, read_calibration, read_camera_yaml
from mono_slam.datasets.csvio import (
    INT64_MAX,
    LineStats,
    check_column_count,
    check_timestamps,
    read_data_lines,
    read_timestamped_table,
)
from mono_slam.datasets.errors import MissingPathError, ParseError
from mono_slam.datasets.sequence import CameraStream, ImuData, Sequence, SequenceOptions
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.datasets.yamlio import get_float, get_transform, read_yaml

IMU_COLUMNS = (
    "#timestamp [ns]",
    "w_RS_S_x [rad s^-1]", "w_RS_S_y [rad s^-1]", "w_RS_S_z [rad s^-1]",
    "a_RS_S_x [m s^-2]", "a_RS_S_y [m s^-2]", "a_RS_S_z [m s^-2]",
)  # fmt: skip
GT_COLUMNS = (
    "#timestamp", "p_RS_R_x [m]", "p_RS_R_y [m]", "p_RS_R_z [m]",
    "q_RS_w []", "q_RS_x []", "q_RS_y []", "q_RS_z []",
    "v_RS_R_x [m s^-1]", "v_RS_R_y [m s^-1]", "v_RS_R_z [m s^-1]",
    "b_w_RS_S_x [rad s^-1]", "b_w_RS_S_y [rad s^-1]", "b_w_RS_S_z [rad s^-1]",
    "b_a_RS_S_x [m s^-2]", "b_a_RS_S_y [m s^-2]", "b_a_RS_S_z [m s^-2]",
)  # fmt: skip
LEICA_COLUMNS = ("#timestamp [ns]", "p_RS_R_x [m]", "p_RS_R_y [m]", "p_RS_R_z [m]")

# Ground-truth sources in order of preference.
GROUNDTRUTH_FOLDERS = ("state_groundtruth_estimate0", "vicon0", "leica0")


# --------------------------------------------------------------------------- streams
@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time noise densities of imu0/sensor.yaml (ADIS16448 for EuRoC)."""

    gyroscope_noise_density: float  # rad / s / sqrt(Hz)
    gyroscope_random_walk: float  # rad / s^2 / sqrt(Hz)
    accelerometer_noise_density: float  # m / s^2 / sqrt(Hz)
    accelerometer_random_walk: float  # m / s^3 / sqrt(Hz)


@dataclass
class ImuStream:
    """imu0: angular rate ``gyro`` (rad/s) and specific force ``accel`` (m/s^2), body frame."""

    folder: Path
    timestamps: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    noise: ImuNoise
    rate_hz: float
    bTs: np.ndarray = field(repr=False)
    stats: LineStats = field(default_factory=LineStats)


@dataclass
class GroundTruth:
    """Body poses ``wTb`` (and, with 17 columns, velocity and IMU biases)."""

    kind: str  # folder name: state_groundtruth_estimate0, vicon0 or leica0
    path: Path
    columns: int
    timestamps: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray | None  # (x, y, z, w); None for leica0 (positions only)
    velocities: np.ndarray | None = None
    gyro_bias: np.ndarray | None = None
    accel_bias: np.ndarray | None = None
    stats: LineStats = field(default_factory=LineStats)

    @property
    def has_orientation(self) -> bool:
        return self.quaternions is not None

    @property
    def trajectory(self) -> Trajectory:
        if self.quaternions is None:
            raise MissingPathError(self.path, f"{self.kind} holds positions only, no orientation")
        return Trajectory(self.timestamps, self.positions, self.quaternions, "world", "body")


@dataclass
class EurocSequence(Sequence):
    """A EuRoC ASL sequence. ``groundtruth`` is the preferred ground-truth source with
    orientation (``state_groundtruth_estimate0``, then ``vicon0``); the others, and a
    positions-only ``leica0``, are in ``extra_groundtruth``."""

    format = "euroc"
    label = "EuRoC ASL"
    expects = "not a EuRoC sequence (no mav0/ folder in or above it)"

    root: Path  # the sequence folder (parent of mav0)
    mav0: Path
    cam0: CameraStream | None
    imu0: ImuStream | None
    groundtruth: GroundTruth | None
    extra_groundtruth: dict[str, GroundTruth]
    body: dict[str, Any] | None

    @classmethod
    def detect(cls, path: Path) -> bool:
        try:
            find_mav0(path)
        except MissingPathError:
            return False
        return True

    @classmethod
    def locate(cls, path: Path) -> Path:
        mav0 = find_mav0(path)
        return mav0.parent if mav0.name == "mav0" else mav0

    @classmethod
    def open(cls, path: Path, options: SequenceOptions) -> EurocSequence:
        if options.groundtruth:
            raise MissingPathError(path, "a EuRoC folder carries its own ground truth (no --gt)")
        return open_euroc(path, options.calib)

    @property
    def camera(self) -> CameraStream | None:
        return self.cam0

    @cached_property
    def imu(self) -> ImuData | None:  # type: ignore[override]  # a cached property is a property
        if self.imu0 is None:
            return None
        return ImuData(self.imu0.timestamps, self.imu0.gyro, self.imu0.accel)

    @property
    def bTc(self) -> np.ndarray:
        """cam0's ``T_BS``; EuRoC's published one when the folder has no cam0."""
        return self.cam0.sensor.bTc if self.cam0 is not None else EUROC_bTc0

    @property
    def bTc_from(self) -> str:
        if self.cam0 is not None:
            return str(self.cam0.folder / "sensor.yaml")
        return "EuRoC's published cam0 calibration (no cam0/ in this sequence)"

    def groundtruth_cam0(self) -> Trajectory | None:
        """The body ground truth ``wTb`` moved to cam0 through its ``T_BS``: ``wTc = wTb bTc``."""
        return self._groundtruth_cam0

    @cached_property
    def _groundtruth_cam0(self) -> Trajectory | None:  # computed once: describe, evaluate and record all ask
        if self.groundtruth is None:
            return None
        return self.groundtruth.trajectory.transformed(xTy=self.bTc, child="cam0")

    def groundtruth_body(self) -> Trajectory | None:
        return None if self.groundtruth is None else self.groundtruth.trajectory

    def describe(self) -> dict[str, Any]:
        """The generic summary, with EuRoC's own: ground-truth kinds and columns, noise
        densities, skipped lines, body.yaml."""
        info = super().describe()
        info["mav0"] = str(self.mav0)
        if self.imu0 is not None:
            info["imu0"].update(nominal_rate_hz=self.imu0.rate_hz, noise=vars(self.imu0.noise),
                                skipped_lines=vars(self.imu0.stats))  # fmt: skip
        sensors: list[str] = [k for k in ("cam0", "imu0") if k in info]
        for key, g in (("groundtruth", self.groundtruth), *self.extra_groundtruth.items()):
            if g is None:
                continue
            info[key] = {"kind": g.kind, "samples": int(g.timestamps.size), "columns": g.columns,
                         "has_orientation": g.has_orientation, **self.groundtruth_timing(g.timestamps, g.positions),
                         "skipped_lines": vars(g.stats)}  # fmt: skip
            sensors.append(g.kind)
        info["sensors"] = sensors
        info["body"] = self.body
        return info


# --------------------------------------------------------------------------- locating
SENSOR_FOLDERS = ("cam0", "cam1", "imu0", *GROUNDTRUTH_FOLDERS)


def find_mav0(path: str | Path) -> Path:
    """The ``mav0`` folder for a sequence root, a ``mav0`` folder, or a path inside one."""
    path = Path(path)
    if not path.exists():
        raise MissingPathError(path, "no such file or folder")
    p = path.resolve()
    if p.is_file():
        p = p.parent
    for candidate in (p, *p.parents):
        if candidate.name == "mav0" and candidate.is_dir():
            return candidate
        if (candidate / "mav0").is_dir():
            return candidate / "mav0"
    if any((p / s).is_dir() for s in SENSOR_FOLDERS):
        return p  # a flattened copy without the mav0 level
    if path.is_file():
        raise MissingPathError(path, "is a file, not a EuRoC sequence folder (no mav0/ in or above it)")
    raise MissingPathError(path, "not a EuRoC sequence: no mav0/ folder in or above it")


# --------------------------------------------------------------------------- readers
def read_camera(folder: Path) -> CameraStream:
    sensor = read_camera_yaml(folder / "sensor.yaml")
    data = read_data_lines(folder / "data.csv", ",")
    check_column_count(data, 2, ",")
    ts = np.empty(len(data.lines), np.int64)
    names: list[str] = []
    for k, (line, row) in enumerate(zip(data.lines, data.line_numbers, strict=True)):
        t, name = (s.strip() for s in line.split(",", 1))
        if not t.isdigit():
            raise ParseError(data.path, f"timestamp {t[:30]!r} is not an integer", row=int(row))
        if int(t) > INT64_MAX:
            raise ParseError(data.path, f"timestamp {t[:30]} does not fit int64 nanoseconds", row=int(row))
        if not name or "/" in name or "\\" in name:
            raise ParseError(data.path, f"bad image file name {name[:40]!r}", row=int(row))
        ts[k] = int(t)
        names.append(name)
    check_timestamps(data.path, ts, data.line_numbers)
    image_dir = folder / "data"
    present = set(os.listdir(image_dir)) if image_dir.is_dir() else set()
    on_disk = np.fromiter((n in present for n in names), bool, len(names))
    return CameraStream(folder, image_dir, sensor, ts, names, on_disk, data.stats)


def read_imu_noise(path: Path, doc: dict[str, Any] | None = None) -> ImuNoise:
    """The four densities of an IMU calibration: EuRoC's imu0/sensor.yaml, or Kalibr's
    imu.yaml (the same keys under ``imu0``), given with ``--imu-calib``."""
    doc = read_yaml(path) if doc is None else doc
    if isinstance(doc.get("imu0"), dict):  # Kalibr's imu.yaml
        doc = doc["imu0"]
    return ImuNoise(
        get_float(doc, "gyroscope_noise_density", path, positive=True),
        get_float(doc, "gyroscope_random_walk", path, positive=True),
        get_float(doc, "accelerometer_noise_density", path, positive=True),
        get_float(doc, "accelerometer_random_walk", path, positive=True),
    )


def read_imu(folder: Path) -> ImuStream:
    yaml_path = folder / "sensor.yaml"
    doc = read_yaml(yaml_path)
    noise = read_imu_noise(yaml_path, doc)
    rate = get_float(doc, "rate_hz", yaml_path, positive=True)
    bTs = get_transform(doc, "T_BS", yaml_path) if "T_BS" in doc else np.eye(4)
    table = read_timestamped_table(folder / "data.csv", 7, IMU_COLUMNS)
    return ImuStream(
        folder, table.timestamps, table.values[:, 0:3], table.values[:, 3:6], noise, rate, bTs, table.stats
    )


def read_groundtruth(folder: Path) -> GroundTruth:
    kind = folder.name
    path = folder / "data.csv"
    if kind == "leica0":
        t = read_timestamped_table(path, 4, LEICA_COLUMNS)
        return GroundTruth(kind, t.path, 4, t.timestamps, t.values[:, 0:3], None, stats=t.stats)
    t = read_timestamped_table(path, (17, 8), GT_COLUMNS)
    q_wxyz = t.values[:, 3:7]
    norms = np.linalg.norm(q_wxyz, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-2)
    if bad.size:
        raise ParseError(t.path, f"quaternion norm {norms[bad[0]]:.4f} is not 1", row=int(t.line_numbers[bad[0]]))
    q_xyzw = q_wxyz[:, [1, 2, 3, 0]] / norms[:, None]
    gt = GroundTruth(kind, t.path, t.n_columns, t.timestamps, t.values[:, 0:3], q_xyzw, stats=t.stats)
    if t.n_columns == 17:
        gt.velocities = t.values[:, 7:10]
        gt.gyro_bias = t.values[:, 10:13]
        gt.accel_bias = t.values[:, 13:16]
    return gt


def open_euroc(path: str | Path, calib: str | Path | None = None) -> EurocSequence:
    """Open a EuRoC ASL sequence; sensors that are absent are ``None``. ``calib`` (a Kalibr
    camchain or a sensor.yaml: :func:`~datasets.camera.read_calibration`) replaces cam0's
    sensor.yaml, its frame times moved onto the IMU's clock by the calibration's time shift.

    Raises a :class:`~datasets.errors.DatasetError` subclass for any bad file.
    """
    mav0 = find_mav0(path)
    root = mav0.parent if mav0.name == "mav0" else mav0
    present = [s for s in SENSOR_FOLDERS if (mav0 / s).is_dir()]
    if not present:
        raise MissingPathError(mav0, f"no sensor folders ({', '.join(SENSOR_FOLDERS)}) in it")
    cam0 = read_camera(mav0 / "cam0") if (mav0 / "cam0").is_dir() else None
    if cam0 is not None and calib is not None:
        sensor = read_calibration(calib, cam0.sensor.rate_hz)
        cam0 = dataclasses.replace(cam0, sensor=sensor, timestamps=sensor.on_imu_clock(cam0.timestamps))
    imu0 = read_imu(mav0 / "imu0") if (mav0 / "imu0").is_dir() else None
    gts = {k: read_groundtruth(mav0 / k) for k in GROUNDTRUTH_FOLDERS if (mav0 / k).is_dir()}
    primary = next((gts[k] for k in GROUNDTRUTH_FOLDERS if k in gts and gts[k].has_orientation), None)
    extra = {k: v for k, v in gts.items() if v is not primary}
    body = read_yaml(mav0 / "body.yaml") if (mav0 / "body.yaml").is_file() else None
    return EurocSequence(root, mav0, cam0, imu0, primary, extra, body)


# --------------------------------------------------------------------------- published calibration
# EuRoC's published cam0 calibration: the values of every EuRoC mav0/cam0/sensor.yaml (the
# same VI-Sensor for all sequences). The synthetic generator renders with it.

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
