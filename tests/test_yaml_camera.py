"""sensor.yaml parsing and the radial-tangential camera model."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mono_slam.datasets.camera import Pinhole, PinholeEquidistant, PinholeRadtan, read_camera_yaml
from mono_slam.datasets.errors import ConfigError, DatasetError, ParseError
from mono_slam.datasets.formats.euroc import EUROC_CAM0, EUROC_bTc0
from mono_slam.datasets.synthetic.writer import camera_yaml
from mono_slam.datasets.yamlio import read_yaml

CAM_YAML = camera_yaml(EUROC_CAM0, 20.0, EUROC_bTc0, "test")


def test_opencv_header_and_crlf(tmp_path: Path) -> None:
    p = tmp_path / "sensor.yaml"
    p.write_bytes(("%YAML:1.0\n" + CAM_YAML).replace("\n", "\r\n").encode())
    sensor = read_camera_yaml(p)
    assert sensor.model == EUROC_CAM0
    np.testing.assert_allclose(sensor.bTc, EUROC_bTc0, atol=1e-9)
    assert sensor.rate_hz == 20.0


def test_opencv_matrix_tag(tmp_path: Path) -> None:
    p = tmp_path / "s.yaml"
    p.write_text("%YAML:1.0\nK: !!opencv-matrix\n  rows: 1\n  cols: 2\n  dt: d\n  data: [1, 2]\n")
    assert read_yaml(p)["K"]["data"] == [1, 2]


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda s: s.replace("intrinsics:", "intrinsix:"), "missing key 'intrinsics'"),
        (lambda s: s.replace("rate_hz: 20", "rate_hz: fast"), "'rate_hz' must be a number"),
        (lambda s: s.replace("resolution: [752, 480]", "resolution: [752]"), "'resolution' must have 2 numbers"),
        (lambda s: s.replace("camera_model: pinhole", "camera_model: omni"), "not supported"),
        (lambda s: s.replace("0.0148655429818", "0.5"), "not orthonormal"),
        (lambda s: s.replace("rows: 4", "rows: 3", 1), "must be 4x4"),
        (lambda s: s.replace("458.654", ".nan"), "NaN or inf"),
    ],
)
def test_bad_keys_name_the_file_and_key(tmp_path: Path, edit, needle: str) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path / "sensor.yaml"
    p.write_text(edit(CAM_YAML))
    with pytest.raises(ConfigError) as e:
        read_camera_yaml(p)
    assert str(e.value).startswith(str(p)) and needle in str(e.value)


def test_invalid_yaml_gives_the_line(tmp_path: Path) -> None:
    p = tmp_path / "sensor.yaml"
    p.write_text("a: 1\nb: [1, 2\nc: 3\n")
    with pytest.raises(ParseError) as e:
        read_yaml(p)
    assert e.value.row is not None and e.value.row >= 2


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.text(max_size=200))
def test_fuzz_yaml_only_typed_errors(tmp_path: Path, text: str) -> None:
    p = tmp_path / "fuzz.yaml"
    p.write_text(text, encoding="utf-8", errors="surrogatepass") if "\ud800" not in text else p.write_bytes(b"\xff")
    try:
        read_camera_yaml(p)
    except DatasetError as e:
        assert str(e).startswith(str(p)) and "\n" not in str(e)


# --------------------------------------------------------------------------- camera model
TUM = PinholeRadtan(
    520.90862, 521.007327, 325.141442, 249.701764, 640, 480, (0.231222, -0.784899, -0.003257, -0.000105, 0.917205)
)


@pytest.mark.parametrize("cam", [EUROC_CAM0, TUM], ids=["euroc", "tum-5-coeffs"])
def test_projection_matches_opencv(cam: PinholeRadtan) -> None:
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.6, 0.6, (200, 2)), np.ones(200)] * rng.uniform(0.5, 20, (200, 1))
    ours = cam.project(pts)
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, np.array(cam.distortion))
    np.testing.assert_allclose(ours, ref[:, 0], atol=1e-9)


@pytest.mark.parametrize("cam", [EUROC_CAM0, TUM], ids=["euroc", "tum-5-coeffs"])
def test_unproject_inverts_project_over_the_whole_image(cam: PinholeRadtan) -> None:
    uu, vv = np.meshgrid(np.linspace(0, cam.width - 1, 40), np.linspace(0, cam.height - 1, 30))
    uv = np.c_[uu.ravel(), vv.ravel()]
    rays = cam.unproject(uv)
    np.testing.assert_allclose(cam.project(rays * 3.7), uv, atol=1e-8)


def _reference_undistort(cam: PinholeRadtan, xyd: np.ndarray, iterations: int = 20, tol: float = 1e-12) -> np.ndarray:
    """Newton's method written plainly: distort, its Jacobian, numpy's (LAPACK's) solve."""
    xy = xyd.copy()
    for _ in range(iterations):
        step = np.linalg.solve(cam.distort_jacobian(xy), (cam.distort(xy) - xyd)[..., None])[..., 0]
        xy -= step
        if np.max(np.abs(step), initial=0.0) < tol:
            break
    return xy


@pytest.mark.parametrize("cam", [EUROC_CAM0, TUM], ids=["euroc", "tum-5-coeffs"])
def test_undistortion_equals_the_plain_newton_method_one_point_or_many(cam: PinholeRadtan) -> None:
    """The written-out Newton step (its 2x2 solve in closed form, a float path for one point)
    against the plain one: the same points to 1e-15 (to the bit with this machine's LAPACK,
    whose pivoting and reciprocal the closed form repeats), and one point alone as in a batch."""
    rng = np.random.default_rng(3)
    uv = np.c_[rng.uniform(0, cam.width - 1, 500), rng.uniform(0, cam.height - 1, 500)]
    xyd = cam.pixels_to_normalized(uv)
    many = cam.undistort(xyd)
    np.testing.assert_allclose(many, _reference_undistort(cam, xyd), atol=1e-15, rtol=0)
    alone = np.array([cam.undistort(p) for p in xyd])
    np.testing.assert_allclose(alone, [_reference_undistort(cam, p[None])[0] for p in xyd], atol=1e-15, rtol=0)
    assert cam.undistort(xyd[0]).shape == (2,) and cam.undistort(xyd[:1]).shape == (1, 2)


def test_undistortion_pivots_where_the_jacobian_needs_it() -> None:
    """Far out on a strong lens the distortion's Jacobian has its larger entry off the diagonal
    (its rows swap in the LU); the closed form there, one point or many, still solves it."""
    lens = PinholeRadtan(400.0, 400.0, 320.0, 240.0, 640, 480, (-0.2, 0.0, 0.3, 0.3, 0.0))
    xy = np.array([[-0.3, -0.2], [-0.4, 0.0], [0.1, 0.05]])
    J = lens.distort_jacobian(xy)
    assert np.any(np.abs(J[:, 0, 1]) > np.abs(J[:, 0, 0]))  # the case is there
    xyd = lens.distort(xy)
    np.testing.assert_allclose(lens.undistort(xyd), _reference_undistort(lens, xyd), atol=1e-12, rtol=0)
    np.testing.assert_allclose(lens.undistort(xyd[0]), _reference_undistort(lens, xyd[:1])[0], atol=1e-12, rtol=0)


def _check_distortion_jacobian(cam: Pinhole, xy: np.ndarray) -> np.ndarray:
    """``cam``'s distortion Jacobian at ``xy`` against central differences (1e-7); returns it."""
    J = cam.distort_jacobian(xy)
    h = 1e-6
    for k in range(2):
        d = np.zeros(2)
        d[k] = h
        num = (cam.distort(xy + d) - cam.distort(xy - d)) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], num, atol=1e-7)
    return J


def test_distortion_jacobian_against_finite_differences() -> None:
    rng = np.random.default_rng(1)
    _check_distortion_jacobian(TUM, rng.uniform(-0.7, 0.7, (50, 2)))


# ------------------------------------------------------------------ the equidistant (fisheye) lens
# TUM-VI's published cam0 calibration (Kalibr, equidistant): a 195-degree lens on 512x512 images
FISHEYE = PinholeEquidistant(190.97847715128717, 190.9733070521226, 254.93170605935475, 256.8974428996504, 512, 512,
                             (0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202,
                              0.00020293673591811182))  # fmt: skip


def test_fisheye_projection_matches_opencv_s_fisheye_model() -> None:
    rng = np.random.default_rng(2)
    pts = np.c_[rng.uniform(-1.5, 1.5, (300, 2)), np.ones(300)] * rng.uniform(0.5, 20, (300, 1))  # up to 65 deg
    ours = FISHEYE.project(pts)
    ref, _ = cv2.fisheye.projectPoints(pts[:, None], np.zeros(3), np.zeros(3), FISHEYE.K, np.array(FISHEYE.distortion))
    np.testing.assert_allclose(ours, ref[:, 0], atol=1e-9)


def test_fisheye_undistortion_matches_opencv_and_inverts_projection_over_the_image() -> None:
    uu, vv = np.meshgrid(np.linspace(40, 470, 25), np.linspace(40, 470, 25))
    uv = np.c_[uu.ravel(), vv.ravel()]
    uv = uv[np.hypot(*(uv - [FISHEYE.cx, FISHEYE.cy]).T) < 1.35 * FISHEYE.fx]  # inside 77 degrees off axis
    ours = FISHEYE.undistort(FISHEYE.pixels_to_normalized(uv))
    ref = cv2.fisheye.undistortPoints(
        uv[:, None],
        FISHEYE.K,
        np.array(FISHEYE.distortion),
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14),
    )
    np.testing.assert_allclose(ours, ref[:, 0], rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(FISHEYE.project(FISHEYE.unproject(uv) * 2.3), uv, atol=1e-8)


def test_fisheye_jacobian_against_finite_differences_and_at_the_centre() -> None:
    rng = np.random.default_rng(3)
    xy = np.r_[rng.uniform(-1.5, 1.5, (50, 2)), [[0.0, 0.0], [1e-14, 0.0]]]
    J = _check_distortion_jacobian(FISHEYE, xy)
    np.testing.assert_allclose(J[-2], np.eye(2), atol=1e-12)
