"""Writing EuRoC ASL files: data.csv tables and sensor.yaml / body.yaml in EuRoC's own layout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mono_slam.datasets.atomic import atomic_write_text
from mono_slam.datasets.camera import PinholeRadtan
from mono_slam.datasets.formats.euroc import GT_COLUMNS, IMU_COLUMNS, ImuNoise


def _quoted(text: str) -> str:
    """A YAML double-quoted scalar (a comment with a colon in it stays a string): a JSON
    string is one, and OpenCV's FileStorage reads it too."""
    return json.dumps(text)


def _matrix_yaml(T: np.ndarray, indent: str = "  ") -> str:
    rows = [", ".join(f"{x:.12g}" for x in r) for r in T]
    body = (",\n" + indent + "       ").join(rows)
    return f"{indent}cols: 4\n{indent}rows: 4\n{indent}data: [{body}]\n"


def camera_yaml(cam: PinholeRadtan, rate_hz: float, bTc: np.ndarray, comment: str) -> str:
    d = cam.distortion if cam.distortion[4] != 0.0 else cam.distortion[:4]
    return (
        "# General sensor definitions.\n"
        "sensor_type: camera\n"
        f"comment: {_quoted(comment)}\n\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        f"T_BS:\n{_matrix_yaml(bTc)}\n"
        "# Camera specific definitions.\n"
        f"rate_hz: {rate_hz:g}\n"
        f"resolution: [{cam.width}, {cam.height}]\n"
        "camera_model: pinhole\n"
        f"intrinsics: [{cam.fx:.12g}, {cam.fy:.12g}, {cam.cx:.12g}, {cam.cy:.12g}] #fu, fv, cu, cv\n"
        "distortion_model: radial-tangential\n"
        f"distortion_coefficients: [{', '.join(f'{c:.12g}' for c in d)}]\n"
    )


def imu_yaml(noise: ImuNoise, rate_hz: float, comment: str) -> str:
    return (
        "#Default imu sensor yaml file\n"
        "sensor_type: imu\n"
        f"comment: {_quoted(comment)}\n\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        f"T_BS:\n{_matrix_yaml(np.eye(4))}"
        f"rate_hz: {rate_hz:g}\n\n"
        "# inertial sensor noise model parameters (static)\n"
        f"gyroscope_noise_density: {noise.gyroscope_noise_density:.4e}  # [ rad / s / sqrt(Hz) ] (gyro white noise)\n"
        f"gyroscope_random_walk: {noise.gyroscope_random_walk:.4e}  # [ rad / s^2 / sqrt(Hz) ] (gyro bias diffusion)\n"
        f"accelerometer_noise_density: {noise.accelerometer_noise_density:.4e}  # [ m / s^2 / sqrt(Hz) ] (white)\n"
        f"accelerometer_random_walk: {noise.accelerometer_random_walk:.4e}  # [ m / s^3 / sqrt(Hz) ] (bias diffusion)\n"
    )


def groundtruth_yaml(comment: str) -> str:
    return (
        "# General sensor definitions.\n"
        "sensor_type: visual-inertial\n"
        f"comment: {_quoted(comment)}\n\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        f"T_BS:\n{_matrix_yaml(np.eye(4))}"
    )


def body_yaml(comment: str) -> str:
    return f"comment: {_quoted(comment)}\n"


def write_table(
    path: Path, header: tuple[str, ...], timestamps: np.ndarray, values: np.ndarray, fmt: str = "%.9f"
) -> None:
    """``#header`` then ``ts,v1,v2,...`` rows; ``values`` (N, k)."""
    lines = [",".join(header)]
    row_fmt = "%d" + ("," + fmt) * values.shape[1]
    lines += [row_fmt % (int(t), *v) for t, v in zip(timestamps, values, strict=True)]
    atomic_write_text(path, "\n".join(lines) + "\n")


def write_imu_csv(path: Path, timestamps: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> None:
    write_table(path, IMU_COLUMNS, timestamps, np.hstack([gyro, accel]), "%.10f")


def write_groundtruth_csv(
    path: Path,
    timestamps: np.ndarray,
    positions: np.ndarray,
    quat_xyzw: np.ndarray,
    velocities: np.ndarray,
    gyro_bias: np.ndarray,
    accel_bias: np.ndarray,
) -> None:
    q_wxyz = quat_xyzw[:, [3, 0, 1, 2]]
    # EuRoC's convention: a quaternion with non-negative w
    q_wxyz = np.where(q_wxyz[:, :1] < 0, -q_wxyz, q_wxyz)
    values = np.hstack([positions, q_wxyz, velocities, gyro_bias, accel_bias])
    write_table(path, GT_COLUMNS, timestamps, values, "%.9f")


def write_camera_csv(path: Path, timestamps: np.ndarray) -> None:
    lines = ["#timestamp [ns],filename"] + [f"{int(t)},{int(t)}.png" for t in timestamps]
    atomic_write_text(path, "\n".join(lines) + "\n")
