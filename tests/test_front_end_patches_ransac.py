"""Patch warping and 1-point RANSAC, on constructed cases with a known answer."""

from __future__ import annotations

import cv2
import numpy as np

from mono_slam.datasets.camera import PinholeRadtan
from mono_slam.frontend.patches import Patch
from mono_slam.frontend.state import MonoSlamState
from mono_slam.frontend.tracker import FeatureInfo, Tracker, TrackerConfig

NOISE = TrackerConfig()  # the noise and the inverse-depth prior the tracker gives the state

CAM = PinholeRadtan(400.0, 400.0, 320.0, 240.0, 640, 480)
ROLL_DEG = 30.0


def texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.uniform(0, 255, (60, 80)).astype(np.float32), (640, 480), interpolation=cv2.INTER_CUBIC)
    return np.clip(img, 0, 255).astype(np.uint8)


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_warped_patch_matches_a_rolled_view_and_the_raw_patch_does_not() -> None:
    img0 = texture()
    # rolling the camera about its optical axis rotates the image about the principal point
    # (a pure rotation: the homography does not depend on the depth)
    M = cv2.getRotationMatrix2D((CAM.cx, CAM.cy), ROLL_DEG, 1.0)  # image rotated by +30 deg (counter-clockwise)
    img1 = cv2.warpAffine(img0, M, (640, 480), flags=cv2.INTER_LINEAR)
    u, v = 380, 200
    patch = Patch.cut(img0, u, v, 7, CAM, np.zeros(3), np.array([1.0, 0, 0, 0]))
    assert patch is not None
    # the camera turned about its optical axis by the same angle (checked: the point's
    # projection lands where the image rotation moves it)
    a = np.radians(ROLL_DEG) / 2
    q1 = np.array([np.cos(a), 0.0, 0.0, np.sin(a)])
    p_w = np.array([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, 1.0]) * 3.0
    warped = patch.predict(p_w, np.zeros(3), q1, CAM)
    u1, v1 = M @ np.array([u, v, 1.0])
    h = 7
    seen = img1[round(v1) - h : round(v1) + h + 1, round(u1) - h : round(u1) + h + 1].astype(np.float32)
    assert ncc(warped, seen) > 0.95
    assert ncc(patch.template, seen) < 0.8
    # no motion: the stored patch itself, untouched
    np.testing.assert_array_equal(patch.predict(p_w, np.zeros(3), np.array([1.0, 0, 0, 0]), CAM), patch.template)


OUTLIER_PX = 12.0


def test_one_point_ransac_rejects_injected_outliers_and_recovers_the_pose() -> None:
    rng = np.random.default_rng(1)
    tracker = Tracker(CAM, TrackerConfig(seed=0))
    state = MonoSlamState.at_rest()
    tracker.state = state
    img = texture(2)
    points = []
    for _ in range(30):
        uv = rng.uniform([60, 60], [580, 420])
        depth = rng.uniform(2.0, 5.0)
        fid = state.add_feature(uv, CAM, NOISE.sigma_pixel, NOISE.rho0, NOISE.sigma_rho)
        o = state.feature(fid).offset
        state.x[o + 5] = 1.0 / depth
        state.P[o + 5, :] *= 0.0
        state.P[:, o + 5] *= 0.0
        state.P[o + 5, o + 5] = (0.02 / depth) ** 2  # a well-estimated depth
        ray = CAM.unproject(uv[None])[0]
        points.append(ray / np.linalg.norm(ray) * depth)
        patch = Patch.cut(img, 320, 240, 5, CAM, state.r, state.q)
        assert patch is not None
        tracker.info[fid] = FeatureInfo(patch)
    # a known map, the camera then displaced: its position is uncertain by 2 cm (the
    # features' anchors were fixed before, so they do not move with it)
    state.P[0:3, 0:3] = np.eye(3) * 0.02**2
    true_r = np.array([0.02, -0.015, 0.01])
    visible = tracker.predict_visible()
    matches = {}
    for fid, p in zip(visible.ids, points, strict=True):
        matches[fid] = CAM.project((p - true_r)[None])[0] + rng.normal(0.0, 0.3, 2)
    outliers = visible.ids[::6]
    for fid in outliers:
        matches[fid] = matches[fid] + OUTLIER_PX * np.array([np.cos(fid), np.sin(fid)])
    n_in, n_resc = tracker.one_point_ransac(matches, visible)
    accepted = tracker._inliers | tracker._rescued
    assert not accepted & set(outliers)
    assert n_in + n_resc >= len(matches) - len(outliers) - 2
    np.testing.assert_allclose(tracker.state.r, true_r, atol=0.01)
