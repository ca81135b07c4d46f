"""The pinhole camera and its lenses: EuRoC's radial-tangential model and Kalibr's
equidistant (fisheye) one.

Conventions (written once, used throughout):
- camera frame ``c``: x right, y down, z forward (optical axis);
- pixel coordinates ``(u, v)``: the centre of the top-left pixel is (0, 0)
  (OpenCV's convention, which EuRoC's calibration uses);
- normalised coordinates ``(x, y) = (X/Z, Y/Z)``; "distorted" ones are what the lens
  makes of them, and the intrinsics map those to pixels.

Radial-tangential (OpenCV's Brown-Conrady model; EuRoC's and Kalibr's ``radtan``), with
coefficients ``k1, k2, p1, p2[, k3]``::

    r2 = x^2 + y^2,  radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3
    xd = x radial + 2 p1 x y + p2 (r2 + 2 x^2)
    yd = y radial + p1 (r2 + 2 y^2) + 2 p2 x y

Equidistant (Kannala-Brandt as OpenCV's ``cv2.fisheye`` and Kalibr's ``equidistant``), with
coefficients ``k1, k2, k3, k4``::

    r = |(x, y)|,  theta = atan(r),  theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
    (xd, yd) = (theta_d / r) (x, y)

The front end works in distorted pixels, so each lens gives ``distort``, its Jacobian and
``undistort``; everything else (intrinsics, projection, rays) is the pinhole's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mono_slam.datasets.errors import ConfigError
from mono_slam.datasets.yamlio import get_float, get_transform, get_vector, read_yaml, require


@dataclass(frozen=True)
class Pinhole:
    """Intrinsics ``fx, fy, cx, cy``, the image size and the lens's coefficients; a subclass
    gives the lens (``distort``, ``distort_jacobian``, ``undistort``)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()

    lens = "none"  # the model's name, as Kalibr writes it
    colmap_model = "OPENCV"  # pycolmap's camera model of the same lens

    @property
    def colmap_params(self) -> tuple[float, ...]:
        return (self.fx, self.fy, self.cx, self.cy, *self.distortion[:4])

    def distort(self, xy: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def distort_jacobian(self, xy: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def undistort(self, xyd: np.ndarray, iterations: int = 20, tol: float = 1e-12) -> np.ndarray:
        raise NotImplementedError

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    # -- pixels ------------------------------------------------------------------------
    def normalized_to_pixels(self, xyd: np.ndarray) -> np.ndarray:
        return np.stack([self.fx * xyd[..., 0] + self.cx, self.fy * xyd[..., 1] + self.cy], axis=-1)

    def pixels_to_normalized(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, dtype=np.float64)
        return np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy], axis=-1)

    def project(self, points_c: np.ndarray) -> np.ndarray:
        """3D points in the camera frame (N, 3), z > 0 -> distorted pixels (N, 2)."""
        p = np.asarray(points_c, dtype=np.float64)
        xy = p[..., :2] / p[..., 2:3]
        return self.normalized_to_pixels(self.distort(xy))

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) -> rays (x, y, 1) in the camera frame (N, 3)."""
        xy = self.undistort(self.pixels_to_normalized(uv))
        return np.concatenate([xy, np.ones((*xy.shape[:-1], 1))], axis=-1)

    def in_image(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether pixels lie inside the image (``margin`` pixels in). Used by the tests."""
        u, v = uv[..., 0], uv[..., 1]
        return (
            (u >= -0.5 + margin)
            & (v >= -0.5 + margin)
            & (u <= self.width - 0.5 - margin)
            & (v <= self.height - 0.5 - margin)
        )


@dataclass(frozen=True)
class PinholeRadtan(Pinhole):
    """The radial-tangential lens: ``distortion = (k1, k2, p1, p2, k3)``."""

    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    lens = "radtan"

    # -- distortion in normalised coordinates -------------------------------------------
    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalised (N, 2) -> distorted normalised (N, 2)."""
        k1, k2, p1, p2, k3 = self.distortion
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def distort_jacobian(self, xy: np.ndarray) -> np.ndarray:
        """d(distorted)/d(undistorted), shape (N, 2, 2)."""
        k1, k2, p1, p2, k3 = self.distortion
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        J = np.empty((*x.shape, 2, 2))
        J[..., 0, 0] = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        J[..., 0, 1] = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        J[..., 1, 0] = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        J[..., 1, 1] = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        return J

    def undistort(self, xyd: np.ndarray, iterations: int = 20, tol: float = 1e-12) -> np.ndarray:
        """Distorted normalised -> undistorted normalised, by Newton's method.

        Starts from the distorted point and converges quadratically inside the
        calibrated field of view (EuRoC's corners converge in < 8 steps).
        """
        xyd = np.asarray(xyd, dtype=np.float64)
        if xyd.size == 2:  # one point (a new feature): the same arithmetic on Python floats
            xd, yd = xyd.ravel().tolist()
            x, y = xd, yd
            for _ in range(iterations):
                sx, sy = self._newton_step(x, y, xd, yd)
                x, y = x - sx, y - sy
                if max(abs(sx), abs(sy)) < tol:
                    break
            return np.array([x, y]).reshape(xyd.shape)
        xa, ya = xyd[..., 0].copy(), xyd[..., 1].copy()
        for _ in range(iterations):
            sxa, sya = self._newton_step(xa, ya, xyd[..., 0], xyd[..., 1])
            xa -= sxa
            ya -= sya
            if max(np.max(np.abs(sxa), initial=0.0), np.max(np.abs(sya), initial=0.0)) < tol:
                break
        return np.stack([xa, ya], axis=-1)

    def _newton_step(self, x: Any, y: Any, xd: Any, yd: Any) -> tuple[Any, Any]:
        """One Newton step of :meth:`undistort` at (x, y) towards the distorted (xd, yd),
        floats or arrays alike: :meth:`distort` and :meth:`distort_jacobian` written out, and
        the 2x2 system solved as LAPACK's LU does it (partial pivoting, the multiplier by the
        pivot's reciprocal), which gives what ``np.linalg.solve`` gave here, to the bit, at a
        fraction of its cost on the few points a frame undistorts."""
        k1, k2, p1, p2, k3 = self.distortion
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        ex = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
        ey = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
        j00 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        j01 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y  # the Jacobian is symmetric
        j11 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        swap = abs(j01) > abs(j00)  # the pivot row: in the field of view, never (j00 is near 1)
        if not (swap.any() if isinstance(swap, np.ndarray) else swap):
            a00, a01, a10, a11, b0, b1 = j00, j01, j01, j11, ex, ey
        elif not isinstance(swap, np.ndarray):
            a00, a01, a10, a11, b0, b1 = j01, j11, j00, j01, ey, ex
        else:
            a00, a01, a11 = np.where(swap, j01, j00), np.where(swap, j11, j01), np.where(swap, j01, j11)
            a10, b0, b1 = np.where(swap, j00, j01), np.where(swap, ey, ex), np.where(swap, ex, ey)
        low = a10 * (1.0 / a00)
        sy = (b1 - low * b0) / (a11 - low * a01)
        return (b0 - a01 * sy) / a00, sy


@dataclass(frozen=True)
class PinholeEquidistant(Pinhole):
    """The equidistant (fisheye) lens: ``distortion = (k1, k2, k3, k4)`` (module docstring)."""

    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)

    lens = "equidistant"
    colmap_model = "OPENCV_FISHEYE"

    def _theta_d(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """theta_d(theta) and its derivative."""
        k1, k2, k3, k4 = self.distortion
        t2 = theta * theta
        poly = 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
        dpoly = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
        return theta * poly, dpoly

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalised (N, 2) -> distorted normalised (N, 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        r = np.linalg.norm(xy, axis=-1)
        theta_d, _ = self._theta_d(np.arctan(r))
        g = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)  # theta_d / r -> 1 at the centre
        return xy * g[..., None]

    def distort_jacobian(self, xy: np.ndarray) -> np.ndarray:
        """d(distorted)/d(undistorted), shape (N, 2, 2): ``g I + g'(r) x x^T / r`` with
        ``g = theta_d / r``."""
        xy = np.asarray(xy, dtype=np.float64)
        r = np.linalg.norm(xy, axis=-1)
        safe = np.maximum(r, 1e-12)
        theta = np.arctan(r)
        theta_d, dtheta_d = self._theta_d(theta)
        g = np.where(r > 1e-12, theta_d / safe, 1.0)
        dg = np.where(r > 1e-12, (dtheta_d / (1.0 + r * r) * safe - theta_d) / (safe * safe), 0.0)
        J = g[..., None, None] * np.eye(2) + (dg / safe)[..., None, None] * (xy[..., :, None] * xy[..., None, :])
        return J

    def undistort(self, xyd: np.ndarray, iterations: int = 20, tol: float = 1e-12) -> np.ndarray:
        """Distorted normalised -> undistorted normalised: theta from theta_d by Newton's
        method (monotone inside the calibrated field of view), then r = tan(theta)."""
        xyd = np.asarray(xyd, dtype=np.float64)
        rd = np.linalg.norm(xyd, axis=-1)
        theta = rd.copy()
        for _ in range(iterations):
            f, df = self._theta_d(theta)
            step = (f - rd) / df
            theta -= step
            if np.max(np.abs(step), initial=0.0) < tol:
                break
        theta = np.clip(theta, 0.0, np.pi / 2 - 1e-9)
        scale = np.where(rd > 1e-12, np.tan(theta) / np.maximum(rd, 1e-12), 1.0)
        return xyd * scale[..., None]


@dataclass(frozen=True)
class CameraSensor:
    """cam0/sensor.yaml: the camera model, its nominal rate and ``T_BS`` (body <- camera)."""

    model: Pinhole
    rate_hz: float
    bTc: np.ndarray = field(repr=False)
    path: Path | None = None
    # the camera's clock against the IMU's (Kalibr's timeshift_cam_imu): t_imu = t_cam + time_shift_s
    time_shift_s: float = 0.0

    def on_imu_clock(self, stamps_ns: np.ndarray) -> np.ndarray:
        """Frame times of the camera's clock moved onto the IMU's (``time_shift_s``)."""
        return stamps_ns + round(self.time_shift_s * 1e9)


def frame_rate_hz(stamps_ns: np.ndarray, single: float) -> float:
    """The rate of frames at ``stamps_ns`` (their median spacing); ``single`` for one frame."""
    return 1e9 / float(np.median(np.diff(stamps_ns))) if stamps_ns.size > 1 else single


def check_intrinsics(path: Path, what: str, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                     low: float = 0.05) -> None:  # fmt: skip
    """One line naming ``path`` and ``what`` if a pinhole's intrinsics cannot be a real camera's
    for a ``width`` x ``height`` image: a focal length not positive, below ``low`` times the
    image (a matrix in other units: KITTI's P scaled by 0.001 read as 0.72 px) or beyond 100
    times it (a 100x telephoto), or a principal point outside the image."""
    if not (fx > 0 and fy > 0):
        raise ConfigError(path, f"{what} focal lengths must be positive, got {fx:g} and {fy:g}")
    if max(fx, fy) > 100 * max(width, height):  # a unit or typing error, never a real camera here
        raise ConfigError(path, f"{what} focal length {max(fx, fy):g} px is implausible for a {width}x{height} image "
                          "(more than 100 times its size)")  # fmt: skip
    if min(fx, fy) < low * max(width, height):
        raise ConfigError(path, f"{what} focal length {min(fx, fy):g} px is implausible for a {width}x{height} image "
                          f"(less than {low:g} times its size: another unit?)")  # fmt: skip
    if not (0 <= cx <= width and 0 <= cy <= height):
        raise ConfigError(path, f"{what} principal point ({cx:g}, {cy:g}) lies outside the {width}x{height} image")


def read_calibration(path: str | Path, rate_hz: float | None = None) -> CameraSensor:
    """A camera calibration given with ``--calib``: a Kalibr camchain (``camchain.yaml`` or
    ``camchain-imucam.yaml``: a ``cam0`` entry) or a EuRoC ``sensor.yaml``. ``rate_hz``: the
    frame rate where the file has none (Kalibr's never has)."""
    path = Path(path)
    doc = read_yaml(path)
    if isinstance(doc.get("cam0"), dict):
        return read_kalibr_camchain(path, doc, rate_hz)
    return read_camera_yaml(path)


KALIBR_LENSES: dict[str, type[Pinhole]] = {"radtan": PinholeRadtan, "equidistant": PinholeEquidistant}


def read_kalibr_camchain(path: Path, doc: dict[str, object], rate_hz: float | None) -> CameraSensor:
    """Kalibr's ``cam0``: ``camera_model: pinhole``, ``intrinsics: [fu, fv, pu, pv]``,
    ``distortion_model: radtan`` with ``distortion_coeffs: [k1, k2, p1, p2]`` or
    ``equidistant`` with ``[k1, k2, k3, k4]`` (or ``none``), ``resolution:
    [w, h]``, and from a camera-IMU calibration ``T_cam_imu`` (the IMU's frame to the camera's:
    ``bTc`` is its inverse, the body being the IMU as in EuRoC) and ``timeshift_cam_imu``."""
    cam = doc["cam0"]
    assert isinstance(cam, dict)
    model_name = str(cam.get("camera_model", ""))
    if model_name != "pinhole":
        raise ConfigError(path, f"cam0.camera_model '{model_name}' is not supported (only 'pinhole')")
    dist_model = str(cam.get("distortion_model", "none"))
    if dist_model not in (*KALIBR_LENSES, "none"):
        raise ConfigError(path, f"cam0.distortion_model '{dist_model}' is not supported (only "
                          f"{', '.join(KALIBR_LENSES)} or none)")  # fmt: skip
    fx, fy, cx, cy = get_vector(cam, "intrinsics", path, (4,))
    res = get_vector(cam, "resolution", path, (2,))
    if np.any(res <= 0) or np.any(res != np.round(res)):
        raise ConfigError(path, f"'cam0.resolution' must be two positive integers, got {list(res)}")
    check_intrinsics(path, "'cam0.intrinsics'", float(fx), float(fy), float(cx), float(cy), int(res[0]), int(res[1]))
    d = get_vector(cam, "distortion_coeffs", path, (4,)) if dist_model != "none" else np.zeros(4)
    lens = KALIBR_LENSES.get(dist_model, PinholeRadtan)
    coefficients = tuple(float(x) for x in d) + ((0.0,) if lens is PinholeRadtan else ())  # radtan's k3 = 0
    if "T_cam_imu" in cam:
        bTc = np.linalg.inv(get_transform(cam, "T_cam_imu", path))
    else:  # a camera-only calibration (camchain.yaml): no camera-IMU transform
        bTc = np.eye(4)
    shift = get_float(cam, "timeshift_cam_imu", path) if "timeshift_cam_imu" in cam else 0.0
    if rate_hz is None:
        raise ConfigError(path, "a Kalibr calibration has no frame rate, and this sequence gives none")
    model = lens(float(fx), float(fy), float(cx), float(cy), int(res[0]), int(res[1]), coefficients)
    return CameraSensor(model, rate_hz, bTc, path, shift)


def read_camera_yaml(path: str | Path) -> CameraSensor:
    path = Path(path)
    doc = read_yaml(path)
    model_name = str(doc.get("camera_model", "pinhole"))
    if model_name != "pinhole":
        raise ConfigError(path, f"camera_model '{model_name}' is not supported (only 'pinhole')")
    dist_model = str(doc.get("distortion_model", "radial-tangential"))
    if dist_model not in ("radial-tangential", "radtan", "plumb_bob"):
        raise ConfigError(path, f"distortion_model '{dist_model}' is not supported (only radial-tangential)")
    fx, fy, cx, cy = get_vector(doc, "intrinsics", path, (4,))
    if fx <= 0 or fy <= 0:
        raise ConfigError(path, "'intrinsics' focal lengths must be positive")
    res = get_vector(doc, "resolution", path, (2,))
    if np.any(res <= 0) or np.any(res != np.round(res)):
        raise ConfigError(path, f"'resolution' must be two positive integers, got {list(res)}")
    check_intrinsics(path, "'intrinsics'", float(fx), float(fy), float(cx), float(cy), int(res[0]), int(res[1]))
    d = get_vector(doc, "distortion_coefficients", path, (4, 5)) if "distortion_coefficients" in doc else np.zeros(4)
    d5 = tuple(float(x) for x in np.concatenate([d, np.zeros(5 - d.size)]))
    rate = get_float(doc, "rate_hz", path, positive=True)
    bTc = get_transform(doc, "T_BS", path)
    require(doc, "T_BS", path)
    model = PinholeRadtan(float(fx), float(fy), float(cx), float(cy), int(res[0]), int(res[1]), d5)  # type: ignore[arg-type]
    return CameraSensor(model, rate, bTc, path)
