"""The map of retired points (mono_slam.frontend.pointmap): found again by projection, only
where their first-view patch still describes them."""

from __future__ import annotations

import cv2
import numpy as np

from mono_slam.datasets.formats.euroc import EUROC_CAM0
from mono_slam.frontend.patches import Patch
from mono_slam.frontend.pointmap import RedetectConfig, RetiredMap

FOUND_TOL_PX = 0.3  # the same image: sub-pixel NCC peak on the true pixel


def _scene() -> tuple[np.ndarray, RetiredMap, np.ndarray, tuple[int, int]]:
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur((rng.random((480, 752)) * 255).astype(np.uint8), (0, 0), 1.5)
    u, v = 300, 200
    eye = np.eye(4)
    patch = Patch.cut(image, u, v, 5, EUROC_CAM0, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    assert patch is not None
    ray = EUROC_CAM0.unproject(np.array([[u, v]], float))[0]
    p = 3.0 * ray / ray[2]  # 3 m ahead, on the pixel's ray
    m = RetiredMap(EUROC_CAM0, RedetectConfig(max_age=10))
    m.add(7, patch, p, keyframe=0)
    return image, m, eye, (u, v)


def test_a_retired_point_is_found_where_it_is_despite_a_wrong_prediction() -> None:
    image, m, eye, (u, v) = _scene()
    p = m.points[7].p_ekf
    chain = {7: p + np.array([0.04, -0.02, 0.0])}  # the chain's point: projects about 6 px away
    found = m.search(image, eye, eye, chain, keyframe=3)
    assert set(found) == {7}
    assert np.abs(found[7] - [u, v]).max() < FOUND_TOL_PX


def test_a_point_seen_from_too_far_aside_or_too_long_ago_is_not_looked_for() -> None:
    image, m, eye, _ = _scene()
    chain = {7: m.points[7].p_ekf}
    aside = eye.copy()
    aside[:3, 3] = [-2.5, 0.0, 1.5]  # the point about 60 deg off its first view's ray (EKF frame)
    assert m.search(image, eye, aside, chain, keyframe=3) == {}
    assert m.search(image, eye, eye, chain, keyframe=11) == {}  # retired 11 keyframes ago, max_age 10
    assert m.search(image, eye, eye, chain, keyframe=3, exclude={7}) == {}
    assert m.search(np.zeros_like(image), eye, eye, chain, keyframe=3) == {}  # nothing like it there
