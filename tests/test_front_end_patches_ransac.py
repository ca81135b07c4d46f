"""Patch warping and 1-point RANSAC, on constructed cases with a known answer."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mono_slam.datasets.camera import PinholeRadtan
from mono_slam.frontend.geometry import matrix_to_quat, quat_to_matrix
from mono_slam.frontend.patches import CORNERS, Patch, homographies, warp_many
from mono_slam.frontend.state import MonoSlamState
from mono_slam.frontend.tracker import FeatureInfo, Tracker, TrackerConfig, Visible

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


def test_the_batched_homographies_map_each_set_of_corners_onto_its_image() -> None:
    """Closed form: random homographies (h33 = 1) applied to four points each are recovered
    from the correspondences, all at once, and equal OpenCV's one at a time."""
    rng = np.random.default_rng(3)
    k = 20
    spread = [[0.1, 0.1, 2.0], [0.1, 0.1, 2.0], [1e-3, 1e-3, 0.0]]
    H = np.tile(np.eye(3), (k, 1, 1)) + rng.normal(0.0, spread, (k, 3, 3))
    src = 6.0 * CORNERS + rng.normal(0.0, 0.5, (k, 4, 2))
    h = np.einsum("kij,knj->kni", H, np.concatenate([src, np.ones((k, 4, 1))], axis=2))
    dst = h[..., :2] / h[..., 2:]
    np.testing.assert_allclose(homographies(src, dst), H, atol=1e-9)
    for i in range(3):
        cv = cv2.getPerspectiveTransform(src[i].astype(np.float32), dst[i].astype(np.float32))
        np.testing.assert_allclose(homographies(src[i : i + 1].astype(np.float32).astype(np.float64),
                                                dst[i : i + 1].astype(np.float32).astype(np.float64))[0], cv,
                                   atol=1e-6)  # fmt: skip


def test_warping_patches_together_is_warping_each_alone_and_the_single_homography_s_warp() -> None:
    """The batch re-samples each patch as a warp of it alone does, and as OpenCV's warp
    through the homography of the whole images' corners (how it was computed before) to a
    hundredth of a grey level (that one is ill-conditioned in pixels of a few hundred)."""
    img = texture(2)
    rng = np.random.default_rng(4)
    patches, dst = [], []
    for _ in range(8):
        u, v = int(rng.integers(60, 580)), int(rng.integers(60, 420))
        p = Patch.cut(img, u, v, 5, CAM, np.zeros(3), np.array([1.0, 0, 0, 0]))
        assert p is not None
        patches.append(p)
        A = np.array([[1.1, 0.15], [-0.1, 0.95]]) + rng.normal(0.0, 0.03, (2, 2))
        centre = p.centre + rng.normal(0.0, 3.0, 2)
        dst.append(np.vstack([centre + p.half * CORNERS @ A.T, centre]))
    together = warp_many(patches, np.array(dst))
    for p, d, t in zip(patches, dst, together, strict=True):
        np.testing.assert_array_equal(t, warp_many([p], d[None])[0])
        corners = (p.centre + p.half * CORNERS).astype(np.float32)
        to_big = np.array([[1.0, 0.0, p.margin - p.centre[0]], [0.0, 1.0, p.margin - p.centre[1]], [0.0, 0.0, 1.0]])
        to_pred = np.array([[1.0, 0.0, d[4, 0] - p.half], [0.0, 1.0, d[4, 1] - p.half], [0.0, 0.0, 1.0]])
        M = to_big @ np.linalg.inv(cv2.getPerspectiveTransform(corners, d[:4].astype(np.float32))) @ to_pred
        size = 2 * p.half + 1
        ref = cv2.warpPerspective(p.big, M, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
        np.testing.assert_allclose(t, ref, atol=0.01)
    assert warp_many([], np.zeros((0, 5, 2))) == []


OUTLIER_PX = 12.0


def known_map(seed: int, pnp: bool = True) -> tuple[Tracker, list[np.ndarray], np.random.Generator]:
    """A tracker whose map holds 30 features of well-estimated depth (2-5 m) seen from the
    origin, and their points."""
    rng = np.random.default_rng(seed)
    tracker = Tracker(CAM, TrackerConfig(seed=0, pnp_hypothesis=pnp))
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
    return tracker, points, rng


def matches_from(tracker: Tracker, points: list[np.ndarray], rng: np.random.Generator, wRc: np.ndarray,
                 r: np.ndarray) -> tuple[Visible, dict[int, np.ndarray], list[int]]:  # fmt: skip
    """The visible features' pixels seen from pose (``wRc``, ``r``) with 0.3 px of noise, every
    sixth moved OUTLIER_PX away; and those outliers."""
    visible = tracker.predict_visible()
    matches = {}
    for fid, p in zip(visible.ids, points, strict=True):
        matches[fid] = CAM.project(((p - r) @ wRc)[None])[0] + rng.normal(0.0, 0.3, 2)
    outliers = visible.ids[::6]
    for fid in outliers:
        matches[fid] = matches[fid] + OUTLIER_PX * np.array([np.cos(fid), np.sin(fid)])
    return visible, matches, outliers


def test_one_point_ransac_rejects_injected_outliers_and_recovers_the_pose() -> None:
    tracker, points, rng = known_map(1)
    # a known map, the camera then displaced: its position is uncertain by 2 cm (the
    # features' anchors were fixed before, so they do not move with it)
    tracker.state.P[0:3, 0:3] = np.eye(3) * 0.02**2
    true_r = np.array([0.02, -0.015, 0.01])
    visible, matches, outliers = matches_from(tracker, points, rng, np.eye(3), true_r)
    n_in, n_resc = tracker.one_point_ransac(matches, visible)
    accepted = tracker._inliers | tracker._rescued
    assert not accepted & set(outliers)
    assert n_in + n_resc >= len(matches) - len(outliers) - 2
    np.testing.assert_allclose(tracker.state.r, true_r, atol=0.01)
    assert tracker.pnp_used == 0  # the 1-point hypotheses explain the matches: no P3P


# after a gap of frames the prediction is off by 12 deg and 15 cm (its covariance says so):
# a 1-point hypothesis corrects two of the six degrees of freedom
GAP_DEG, GAP_M = 12.0, 0.15
GAP_POSE_TOL_M, GAP_POSE_TOL_DEG = 0.01, 0.2


@pytest.mark.parametrize("pnp", [True, False])
def test_after_a_gap_the_p3p_hypothesis_keeps_the_map_s_inliers_and_finds_the_pose(pnp: bool) -> None:
    tracker, points, rng = known_map(1, pnp)
    tracker.state.P[0:3, 0:3] = np.eye(3) * 0.1**2
    tracker.state.P[3:7, 3:7] = np.eye(4) * 0.03**2
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    wRc = Rotation.from_rotvec(np.radians(GAP_DEG) * axis).as_matrix()
    true_r = GAP_M * np.array([0.6, -0.4, 0.3]) / np.linalg.norm([0.6, -0.4, 0.3])
    visible, matches, outliers = matches_from(tracker, points, rng, wRc, true_r)
    n_in, n_resc = tracker.one_point_ransac(matches, visible)
    accepted = tracker._inliers | tracker._rescued
    position_error = np.linalg.norm(tracker.state.r - true_r)
    angle_error = np.degrees(Rotation.from_matrix(quat_to_matrix(tracker.state.q).T @ wRc).magnitude())
    if not pnp:  # what it mends: the 1-point hypotheses alone keep few, and a wrong pose
        assert n_in < 0.5 * len(matches)
        assert position_error > 5 * GAP_POSE_TOL_M
        return
    assert tracker.pnp_used == 1
    assert not accepted & set(outliers)
    assert n_in + n_resc == len(matches) - len(outliers)
    assert position_error < GAP_POSE_TOL_M
    assert angle_error < GAP_POSE_TOL_DEG


def test_the_iterated_update_is_the_plain_one_in_one_step_and_forgets_where_it_started() -> None:
    """One step from the prediction is the plain update (the same linearisation); with more
    steps, Gauss-Newton from the prediction and from the true pose reach the same state."""
    tracker, points, rng = known_map(3)
    tracker.state.P[0:3, 0:3] = np.eye(3) * 0.05**2
    tracker.state.P[3:7, 3:7] = np.eye(4) * 0.02**2
    wRc = Rotation.from_rotvec(np.radians([1.0, -2.0, 1.5])).as_matrix()
    true_r = np.array([0.03, 0.0, -0.04])
    visible, matches, _ = matches_from(tracker, points, rng, wRc, true_r)
    rows = visible.rows[1:13]  # none of the outliers (every sixth from the first)
    z = np.array([matches[fid] for fid in visible.ids[1:13]])
    R = np.eye(2 * rows.size)

    def copy() -> MonoSlamState:
        return replace(tracker.state, x=tracker.state.x.copy(), P=tracker.state.P.copy())

    plain, one = copy(), copy()
    plain.update_features((z - visible.proj.uv[rows]).ravel(), visible.proj, rows, R)
    one.update_features_iterated(z, CAM, rows, R, one.x.copy(), iterations=1)
    np.testing.assert_allclose(one.x, plain.x, atol=1e-12)
    np.testing.assert_allclose(one.P, plain.P, atol=1e-12)
    from_prediction, from_truth = copy(), copy()
    start = from_truth.x.copy()
    start[0:3], start[3:7] = true_r, matrix_to_quat(wRc)
    from_prediction.update_features_iterated(z, CAM, rows, R, from_prediction.x.copy(), iterations=20)
    from_truth.update_features_iterated(z, CAM, rows, R, start, iterations=20)
    np.testing.assert_allclose(from_prediction.x, from_truth.x, atol=1e-8)
    assert np.linalg.norm(from_prediction.x - plain.x) > 1e-4  # and the iterations did move it
