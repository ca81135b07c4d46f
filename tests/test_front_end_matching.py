"""Active search by NCC inside the innovation ellipse."""

from __future__ import annotations

import cv2
import numpy as np

from mono_slam.frontend.matching import search

SUBPIXEL_TOL = 0.15  # px, on a smooth, shifted texture


def textured(seed: int = 0, shape: tuple[int, int] = (200, 300)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.random(shape).astype(np.float32)
    return cv2.GaussianBlur(img, (0, 0), 2.0)


def shifted(img: np.ndarray, du: float, dv: float) -> np.ndarray:
    M = np.array([[1.0, 0.0, du], [0.0, 1.0, dv]])
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def test_finds_the_patch_with_subpixel_accuracy() -> None:
    img = textured()
    template = img[90:101, 140:151].copy()  # centred on (145, 95)
    moved = shifted(img, 3.3, -2.6)  # the feature is now at (148.3, 92.4)
    m = search(moved, template, np.array([146.0, 94.0]), np.diag([9.0, 9.0]))
    assert m is not None and m.score > 0.95
    np.testing.assert_allclose(m.uv, [148.3, 92.4], atol=SUBPIXEL_TOL)


def test_never_looks_outside_the_ellipse() -> None:
    img = textured(1)
    template = img[90:101, 140:151].copy()
    # the true position (145, 95) is 15 px left of the prediction, the ellipse is 2 px wide
    m = search(img, template, np.array([160.0, 95.0]), np.diag([1.0, 1.0]), min_score=-1.0)
    assert m is not None and abs(m.uv[0] - 160.0) <= np.sqrt(5.991) + 1
    assert search(img, template, np.array([160.0, 95.0]), np.diag([1.0, 1.0]), min_score=0.9) is None


def test_a_wide_ellipse_finds_it_again_and_borders_are_safe() -> None:
    img = textured(2)
    template = img[90:101, 140:151].copy()
    m = search(img, template, np.array([160.0, 95.0]), np.diag([100.0, 25.0]))
    assert m is not None and np.allclose(m.uv, [145.0, 95.0], atol=SUBPIXEL_TOL)
    assert search(img, template, np.array([-50.0, -50.0]), np.diag([1.0, 1.0])) is None
