"""Loop closure for the keyframe back end: a place seen again, verified, and the chain bent to it.

The map of retired points (:mod:`mono_slam.frontend.pointmap`) ties a revisit to its first
visit only while drift keeps the old points inside a 20 px box around their projection. A
longer loop drifts further; this module finds the place by appearance instead:

1. **Description**: each keyframe's features get an ORB descriptor at their pixels
   (OpenCV's; upright, 31 px), kept per feature id, from the first keyframe that saw it.
2. **Place recognition** (:meth:`LoopDetector.candidates`): the new keyframe's features are
   matched to the features of the chain that no keyframe of the last ``min_gap_keyframes``
   saw (exact nearest neighbours in Hamming distance, OpenCV's brute-force matcher, with
   Lowe's ratio test among distinct features, as a vocabulary would approximate; nothing is
   downloaded or trained). Each match votes for the old keyframes that saw its feature; the
   keyframe with most votes is the candidate if it has ``min_votes``.
3. **Geometric verification** (:func:`verify`): the matched pairs are two estimates of the
   same points, one in the drifted chain of today and one where the first visit left them;
   a similarity ``S`` (Umeyama, 3-point RANSAC) maps the first onto the second, and a pair is
   an inlier when the old point, mapped back by ``S``, projects within ``inlier_px`` of the
   new keyframe's pixel and the new point, mapped by ``S``, within ``inlier_px`` of the old
   keyframe's pixel (ORB-SLAM's two-way check of its Sim(3)). A hypothesis needs
   ``min_inliers`` inliers, at least ``min_inlier_fraction`` of the matches, and a scale
   within a factor ``max_scale`` of 1. It is then confirmed by a guided search (ORB-SLAM's
   search by projection): the old visit's retired points are looked for in the new image
   where ``S`` puts the camera (the retired map's patch search), and the loop is accepted
   when the inliers and the points found are ``min_confirmed`` or more; everything else is
   counted as rejected. Our features are sparse (30-40 a keyframe, picked anew on a second
   visit), so descriptor matches alone are few; the patches found at the predicted places
   are the evidence.
4. **Correction** (:func:`bend_chain`): a Sim(3) pose graph (GTSAM's ``Similarity3``) over the
   chain's keyframes from the candidate to the new one: the candidate held, an edge between
   consecutive keyframes at their current relative pose, and the loop edge ``S``; each
   keyframe then moves by its own similarity, and its points (by the last keyframe that saw
   them) with it. The back end then adds the old points to the new keyframe's observations
   as points found again, so its bundle adjustment holds the first visit's keyframes and
   ties the two visits' points (the retired points' mechanism).
5. **Maps joined** (:func:`join_maps`): a map the tracker started anew after it lost the last
   one (a re-initialisation, or a scale lost) has a scale of its own. Each keyframe of such a
   map keeps ``join_keypoints`` ORB keypoints of its own (our 30-40 features a keyframe, picked
   anew on a second visit, match the old ones too rarely: 4-7 pairs on the renders tried). When
   the run ends, each keyframe's keypoints are matched to the map before's refined points by
   their features' descriptors (Lowe's test) and the keyframe placed in that map's frame by PnP
   in RANSAC (:func:`resect`, ``join_min_inliers``), as ORB-SLAM relocalises. Its pose in its
   own map and its pose there are one similarity apart: a RANSAC over pairs of placed keyframes
   finds the similarity most of them agree with (centre within ``join_centre_tol`` of their
   points' depth, orientation within ``join_angle_deg``), refitted on those (:func:`_similarity`).
   The map joins when ``join_min_keyframes`` agree, and ``join_min_agreeing`` of those placed,
   and span ``join_min_baseline`` of their points' depth (the scale is a ratio of baselines).
   The fit's standard error of the scale (:func:`scale_sigma`) goes with it: beyond
   ``join_max_scale_sigma`` the join is made but does not verify the later map's scale (the
   back end's health says so, :meth:`~mono_slam.frontend.backend.KeyframeBackend.health`).
   Its frames are then mapped into the old map's frame and scale, and the two are one segment
   downstream (one scale). A map also starts, with a back end, at a gap of frames the map went
   on across on few inliers (:class:`~mono_slam.frontend.health.GapWatch`): joined, the join
   has measured the scale across that gap. No pose graph: each map stays as its own bundle
   adjustment left it, so a map that drifts by itself keeps its drift.

Convention: a similarity ``(R, t, s)`` maps ``x`` to ``s R x + t``; a camera's pose in the
chain is the similarity from its frame (at the chain's scale over the EKF's) to the SLAM frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mono_slam.datasets.camera import Pinhole
from mono_slam.datasets.ranges import bounded
from mono_slam.datasets.sim3 import DegenerateAlignmentError, apply, umeyama

DESCRIPTOR_PX = 31  # ORB's patch, and the border it needs


@dataclass
class LoopConfig:
    enabled: bool = True
    min_gap_keyframes: int = bounded(20, 2)  # a candidate and its points: none seen by the last this many keyframes
    max_hamming: int = bounded(64, 1, 256)  # of 256 bits: a descriptor match farther than this is no match
    ratio: float = bounded(0.8, 0.0, 1.0, low_open=True)  # Lowe's test: nearest over second nearest feature
    min_votes: int = bounded(6, 3)  # matched features a candidate keyframe saw
    min_inliers: int = bounded(5, 3)  # pairs the similarity explains (the hypothesis)
    min_inlier_fraction: float = bounded(0.3, 0.0, 1.0)  # of the matches
    min_confirmed: int = bounded(15, 3)  # the hypothesis's inliers and the old points found where it puts them
    inlier_px: float = bounded(3.0, 0.0, low_open=True)  # reprojection, both ways
    max_scale: float = bounded(2.0, 1.0, low_open=True)  # the loop's scale within this factor of 1
    iterations: int = bounded(300, 1)  # RANSAC's 3-point samples
    seed: int = bounded(0, 0)  # the verification RANSAC's random stream
    join_maps: bool = True  # a map started anew joins the map before it where it recognises its places (step 5)
    join_keypoints: int = bounded(500, 10)  # ORB keypoints a keyframe of a later map keeps for the join
    join_min_inliers: int = bounded(10, 4)  # PnP inliers that place a new keyframe in the map before
    join_min_keyframes: int = bounded(3, 2)  # placed keyframes that agree on one similarity, for a join
    # and at least this fraction of the placed ones: a map that one similarity does not explain
    # (it drifts by itself, or its placements are wrong) is not joined by one
    join_min_agreeing: float = bounded(0.75, 0.0, 1.0)
    join_centre_tol: float = bounded(0.05, 0.0, low_open=True)  # agree: centre within this of its points' depth
    join_angle_deg: float = bounded(3.0, 0.0, low_open=True)  # and orientation within this
    join_min_baseline: float = bounded(0.2, 0.0)  # the agreeing keyframes' span over their points' depth
    # the join's scale, relative standard error of its fit (:func:`scale_sigma`): a join known
    # to worse than this is made (its place is the best there is) but its scale is not verified
    join_max_scale_sigma: float = bounded(0.02, 0.0, low_open=True)
    # a new map's scale is its depth prior's, not the old map's: any factor up to this one
    join_max_scale: float = bounded(20.0, 1.0, low_open=True)


@dataclass(frozen=True)
class Sim3:
    """``x -> s R x + t``."""

    R: np.ndarray
    t: np.ndarray
    s: float

    @staticmethod
    def identity() -> Sim3:
        return Sim3(np.eye(3), np.zeros(3), 1.0)

    @staticmethod
    def from_pose(T: np.ndarray, s: float = 1.0) -> Sim3:
        return Sim3(T[:3, :3].copy(), T[:3, 3].copy(), s)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return apply(self.R, self.t, self.s, np.atleast_2d(x)).reshape(np.shape(x))

    def __matmul__(self, other: Sim3) -> Sim3:
        return Sim3(self.R @ other.R, self.s * self.R @ other.t + self.t, self.s * other.s)

    def inverse(self) -> Sim3:
        Ri = self.R.T
        return Sim3(Ri, -(Ri @ self.t) / self.s, 1.0 / self.s)

    def pose(self) -> np.ndarray:
        """The rigid part as a 4x4 pose (the scale is kept apart)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T


@dataclass(frozen=True)
class View:
    """A keyframe's view of points: its refined camera pose and the undistorted pixels."""

    sTc: np.ndarray
    uv: np.ndarray  # (n, 2), one per point of the verification


@dataclass(frozen=True)
class Verdict:
    S: Sim3 | None  # maps the new points onto the old ones; None: rejected
    inliers: np.ndarray  # bool per pair
    why: str  # the reason for a rejection ("" when accepted)


def _reprojection_px(camera: Pinhole, sTc: np.ndarray, p: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Pixel distance of the points ``p`` (SLAM frame) projected by ``sTc`` from ``uv``
    (undistorted pixels: the pinhole alone); inf behind the camera."""
    p_c = (p - sTc[:3, 3]) @ sTc[:3, :3]
    z = p_c[:, 2]
    err = np.full(len(p), np.inf)
    ok = z > 1e-6
    err[ok] = np.linalg.norm(camera.normalized_to_pixels(p_c[ok, :2] / z[ok, None]) - uv[ok], axis=1)
    return err


def verify(camera: Pinhole, x_new: np.ndarray, y_old: np.ndarray, new: View, old: View, cfg: LoopConfig,
           rng: np.random.Generator) -> Verdict:  # fmt: skip
    """The similarity ``S`` with ``y_old ~ S(x_new)`` from matched point pairs, by 3-point
    RANSAC on the two-way reprojection test (module docstring, step 3), refitted on its
    inliers; ``new``/``old``: the views the pairs' pixels come from."""
    n = len(x_new)
    none = np.zeros(n, bool)
    if n < cfg.min_inliers:
        return Verdict(None, none, f"{n} matches, fewer than {cfg.min_inliers}")

    def inliers_of(S: Sim3) -> np.ndarray:
        back = _reprojection_px(camera, new.sTc, S.inverse()(y_old), new.uv)
        forth = _reprojection_px(camera, old.sTc, S(x_new), old.uv)
        return (back < cfg.inlier_px) & (forth < cfg.inlier_px)

    def fit(idx: np.ndarray) -> Sim3 | None:
        try:
            R, t, s = umeyama(x_new[idx], y_old[idx])
        except DegenerateAlignmentError:
            return None
        return Sim3(R, t, s) if np.isfinite(s) and s > 0 else None

    best = none
    for _ in range(cfg.iterations):
        S = fit(rng.choice(n, 3, replace=False))
        if S is None:
            continue
        inl = inliers_of(S)
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 3:
        return Verdict(None, best, "no similarity explains three pairs")
    S = fit(np.flatnonzero(best))
    if S is not None:  # refitted on the inliers: keep it if it explains at least as many
        refit = inliers_of(S)
        best = refit if refit.sum() >= best.sum() else best
        S = fit(np.flatnonzero(best)) if best.sum() >= 3 else None
    k = int(best.sum())
    if S is None:
        return Verdict(None, best, "the inliers are degenerate")
    if k < cfg.min_inliers or k < cfg.min_inlier_fraction * n:
        return Verdict(None, best, f"{k} of {n} matches explained (need {cfg.min_inliers} and "
                                   f"{100 * cfg.min_inlier_fraction:.0f} %)")  # fmt: skip
    if max(S.s, 1.0 / S.s) > cfg.max_scale:
        return Verdict(None, best, f"its scale {S.s:.3f} is beyond {cfg.max_scale:g}x")
    return Verdict(S, best, "")


def bend_chain(poses: list[Sim3], loop: Sim3) -> list[Sim3]:
    """The Sim(3) pose graph (module docstring, step 4): ``poses`` are the chain's keyframes
    from the loop's old keyframe (first, held) to its new one (last); ``loop`` maps the new
    keyframe's chain onto the old visit's. Returns each keyframe's correction ``G`` (its new
    pose is ``G @ pose``); the first is the identity."""
    import gtsam

    def to_gtsam(S: Sim3) -> gtsam.Similarity3:  # GTSAM's Similarity3 maps x to s (R x + t)
        return gtsam.Similarity3(gtsam.Rot3(S.R), S.t / S.s, S.s)

    def from_gtsam(G: gtsam.Similarity3) -> Sim3:
        s = float(G.scale())
        return Sim3(G.rotation().matrix(), s * np.asarray(G.translation()), s)

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    edge = gtsam.noiseModel.Isotropic.Sigma(7, 1.0)  # every edge alike, as ORB-SLAM's essential graph
    for k, P in enumerate(poses):
        values.insert(k, to_gtsam(P))
    graph.add(gtsam.PriorFactorSimilarity3(0, to_gtsam(poses[0]), gtsam.noiseModel.Isotropic.Sigma(7, 1e-6)))
    for k in range(1, len(poses)):
        graph.add(gtsam.BetweenFactorSimilarity3(k - 1, k, to_gtsam(poses[k - 1].inverse() @ poses[k]), edge))
    closed = loop @ poses[-1]  # where the old visit puts the new keyframe
    graph.add(gtsam.BetweenFactorSimilarity3(0, len(poses) - 1, to_gtsam(poses[0].inverse() @ closed), edge))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    return [from_gtsam(result.atSimilarity3(k)) @ P.inverse() for k, P in enumerate(poses)]


@dataclass
class Match:
    """A place recognised: the old keyframe and the matched (new id, old id) features."""

    keyframe: int
    pairs: list[tuple[int, int]]


@dataclass
class LoopDetector:
    """Descriptors per feature id and place recognition over them (steps 1-2)."""

    cfg: LoopConfig = field(default_factory=LoopConfig)

    def __post_init__(self) -> None:
        import cv2

        self._orb = cv2.ORB.create(edgeThreshold=DESCRIPTOR_PX // 2, patchSize=DESCRIPTOR_PX)
        # a later map's keyframe corners (step 5): ORB's detector at full resolution only
        self._detector = cv2.ORB.create(nfeatures=self.cfg.join_keypoints, nlevels=1,
                                        edgeThreshold=DESCRIPTOR_PX // 2, patchSize=DESCRIPTOR_PX)  # fmt: skip
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.descriptors: dict[int, np.ndarray] = {}  # feature id -> 32 bytes
        self.found = 0  # loops accepted
        self.rejected = 0  # candidates that failed verification
        self.log: list[str] = []

    def clear(self) -> None:
        self.descriptors.clear()

    def keypoints(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``join_keypoints`` corners of ``image`` (ORB's detector, full resolution only; their
        distorted pixels, (n, 2)) and their descriptors ((n, 32)), described as the features are
        (:meth:`describe`: upright, 31 px), so that the two match: a later map's keyframe, for
        step 5."""
        import cv2

        corners = [cv2.KeyPoint(kp.pt[0], kp.pt[1], DESCRIPTOR_PX) for kp in self._detector.detect(image, None)]
        kept, desc = self._orb.compute(image, corners) if corners else ((), None)
        if desc is None or not kept:
            return np.empty((0, 2)), np.empty((0, 32), np.uint8)
        return np.array([kp.pt for kp in kept], np.float64), desc

    def describe(self, image: np.ndarray, pixels: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        """ORB descriptors at the (distorted) ``pixels`` of ``image``; those too near the border
        for ORB's patch have none."""
        import cv2

        ids = list(pixels)
        kps = []
        for k, i in enumerate(ids):
            kp = cv2.KeyPoint(float(pixels[i][0]), float(pixels[i][1]), DESCRIPTOR_PX)
            kp.class_id = k
            kps.append(kp)
        if not kps:
            return {}
        kept, desc = self._orb.compute(image, kps)
        if desc is None:
            return {}
        return {ids[kp.class_id]: desc[n] for n, kp in enumerate(kept)}

    def remember(self, descriptors: dict[int, np.ndarray]) -> None:
        """A keyframe's descriptors: a feature keeps the one of its first keyframe."""
        for i, d in descriptors.items():
            self.descriptors.setdefault(i, d)

    def candidate(self, query: dict[int, np.ndarray], seen_by: dict[int, list[int]], newest: int) -> Match | None:
        """The old keyframe the ``query`` descriptors (the new keyframe's features) recognise;
        ``seen_by``: feature id -> keyframes that saw it; ``newest``: the new keyframe's index."""
        recent = newest - self.cfg.min_gap_keyframes
        old = [i for i, d in self.descriptors.items()
               if i not in query and seen_by.get(i) and seen_by[i][-1] <= recent]  # fmt: skip
        q = [i for i in query if not seen_by.get(i) or seen_by[i][0] > recent]  # the new visit's own features
        if len(old) < 2 or len(q) < self.cfg.min_votes:
            return None
        db = np.array([self.descriptors[i] for i in old])
        qd = np.array([query[i] for i in q])
        pairs = [(q[a], old[b]) for a, b in ratio_matches(self._matcher, qd, db, self.cfg)]
        votes: dict[int, int] = {}
        for _, j in pairs:
            for k in set(seen_by[j]):
                votes[k] = votes.get(k, 0) + 1
        if not votes:
            return None
        best = max(votes, key=lambda k: (votes[k], k))
        if votes[best] < self.cfg.min_votes:
            return None
        return Match(best, [(i, j) for i, j in pairs if best in seen_by[j]])


def ratio_matches(matcher: Any, qd: np.ndarray, db: np.ndarray, cfg: LoopConfig) -> list[tuple[int, int]]:
    """(query row, database row) of each query descriptor's nearest neighbour, kept when within
    ``max_hamming`` and nearer than ``ratio`` times the second nearest (Lowe's test)."""
    near = [m for m in matcher.knnMatch(qd, db, k=2) if len(m) == 2]
    return [(m[0].queryIdx, m[0].trainIdx) for m in near
            if m[0].distance <= cfg.max_hamming and m[0].distance < cfg.ratio * m[1].distance]  # fmt: skip


@dataclass(frozen=True)
class Keypoints:
    """A keyframe's own ORB keypoints for another map to recognise it by (step 5): undistorted
    pixels and their descriptors."""

    uv: np.ndarray  # (n, 2)
    descriptors: np.ndarray  # (n, 32) uint8


@dataclass(frozen=True)
class MapPlaces:
    """A map as step 5 sees it, in one frame: the refined points and their features'
    descriptors (what a later map's keyframes are matched against), and its keyframes' poses
    and keypoints (what it matches with, when it is the later map)."""

    points: dict[int, np.ndarray]
    descriptors: dict[int, np.ndarray]
    views: dict[int, tuple[np.ndarray, Keypoints]]  # keyframe -> (sTc, its keypoints)

    def mapped(self, S: Sim3) -> MapPlaces:
        """The same map in the frame ``S`` maps it into."""
        points = {i: S(p) for i, p in self.points.items()}
        views = {k: ((S @ Sim3.from_pose(sTc)).pose(), kp) for k, (sTc, kp) in self.views.items()}
        return MapPlaces(points, self.descriptors, views)


@dataclass(frozen=True)
class Resection:
    """A new keyframe placed in the old maps' frame by its keypoints (step 5)."""

    keyframe: int
    sTc_new: np.ndarray  # its pose in its own map
    sTc_old: np.ndarray  # its pose in the old maps' frame, by PnP
    inliers: int
    depth: float  # the median distance of its inlier points from it, in the old frame
    points: frozenset[tuple[int, int]]  # its inliers' points, as (old map, id)


@dataclass(frozen=True)
class MapJoin:
    """The verdict of :func:`join_maps`."""

    S: Sim3 | None  # maps the new map's frame onto the old maps'; None: not joined
    keyframes: list[int]  # the new keyframes whose resections agree with it
    points: int  # the distinct old points their inliers are
    resected: int  # new keyframes placed in the old frame at all
    why: str  # why it did not join ("" when it did)
    scale_sigma: float = float("inf")  # the relative standard error of its scale (:func:`scale_sigma`)

    def verified(self, cfg: LoopConfig) -> bool:
        """Joined, and its scale known to ``join_max_scale_sigma``: a measurement of the
        later map's scale against the map before."""
        return self.S is not None and self.scale_sigma <= cfg.join_max_scale_sigma


def resect(camera: Pinhole, keyframe: int, sTc: np.ndarray, kp: Keypoints, olds: list[MapPlaces], matcher: Any,
           dbs: list[tuple[list[int], np.ndarray]], cfg: LoopConfig) -> Resection | None:  # fmt: skip
    """The new keyframe's pose in the old frame: its keypoints matched to each old map's
    points by descriptor (nearest, Lowe's ratio test), then PnP in RANSAC (OpenCV's AP3P at
    ``inlier_px``); the old map with most inliers, if they are ``join_min_inliers``."""
    import cv2

    best: Resection | None = None
    K = camera.K
    for o, ((ids, db), old) in enumerate(zip(dbs, olds, strict=True)):
        if len(ids) < 4 or len(kp.uv) < 4:
            continue
        pairs = ratio_matches(matcher, kp.descriptors, db, cfg)
        if len(pairs) < cfg.join_min_inliers:
            continue
        X = np.array([old.points[ids[j]] for _, j in pairs], np.float64)
        uv = np.array([kp.uv[i] for i, _ in pairs], np.float64)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(X, uv, K, None, iterationsCount=cfg.iterations,
                                                 reprojectionError=cfg.inlier_px, confidence=0.999,
                                                 flags=cv2.SOLVEPNP_AP3P)  # fmt: skip
        n = 0 if not ok or inl is None else len(inl)
        if n < cfg.join_min_inliers or (best is not None and n <= best.inliers):
            continue
        cRw = cv2.Rodrigues(rvec)[0]
        sTc_old = np.eye(4)
        sTc_old[:3, :3], sTc_old[:3, 3] = cRw.T, -cRw.T @ tvec.ravel()
        kept = np.asarray(inl, np.intp).ravel()
        depth = float(np.median(np.linalg.norm(X[kept] - sTc_old[:3, 3], axis=1)))
        best = Resection(keyframe, sTc, sTc_old, n, depth, frozenset((o, ids[pairs[i][1]]) for i in kept))
    return best


def _similarity(res: list[Resection]) -> Sim3:
    """The similarity that maps the resected keyframes' own poses onto their poses in the old
    frame: its rotation the chordal mean of theirs, its scale and translation the least-squares
    fit of their centres given it (linear: ``c_old = s R c_new + t``)."""
    M = sum(r.sTc_old[:3, :3] @ r.sTc_new[:3, :3].T for r in res)
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    a = np.array([R @ r.sTc_new[:3, 3] for r in res])
    b = np.array([r.sTc_old[:3, 3] for r in res])
    da, db = a - a.mean(axis=0), b - b.mean(axis=0)
    s = float(np.sum(da * db) / max(float(np.sum(da * da)), 1e-300))
    return Sim3(R, b.mean(axis=0) - s * a.mean(axis=0), s)


def scale_sigma(res: list[Resection], S: Sim3) -> float:
    """The relative standard error of the scale of :func:`_similarity`'s fit ``S`` to the
    resections ``res``: the linear least squares ``c_old = s R c_new + t`` given ``R``, whose
    residuals ``e_i`` (3 rows each, 4 unknowns) give the noise of a centre, ``sigma^2 = sum |e_i|^2 /
    (3 n - 4)``, and ``var(s) = sigma^2 / sum |R (c_new_i - mean)|^2``. Inf below two resections.
    What it does not hold: an error the keyframes share (their PnP on one biased set of points)."""
    n = len(res)
    if n < 2:
        return float("inf")
    a = np.array([S.R @ r.sTc_new[:3, 3] for r in res])
    b = np.array([r.sTc_old[:3, 3] for r in res])
    da, db = a - a.mean(axis=0), b - b.mean(axis=0)
    spread = float(np.sum(da * da))
    if spread <= 0.0 or not S.s > 0.0:
        return float("inf")
    sigma2 = float(np.sum((db - S.s * da) ** 2)) / max(3 * n - 4, 1)
    return float(np.sqrt(sigma2 / spread) / S.s)


def _agrees(S: Sim3, r: Resection, cfg: LoopConfig) -> bool:
    """The resection is where ``S`` puts the keyframe: its centre within ``join_centre_tol`` of
    its points' depth, its orientation within ``join_angle_deg``."""
    moved = S @ Sim3.from_pose(r.sTc_new)
    off = float(np.linalg.norm(moved.t - r.sTc_old[:3, 3]))
    turn = np.clip((np.trace(moved.R.T @ r.sTc_old[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return off < cfg.join_centre_tol * r.depth and np.degrees(np.arccos(turn)) < cfg.join_angle_deg


def join_maps(camera: Pinhole, new: MapPlaces, olds: list[MapPlaces], cfg: LoopConfig,
              rng: np.random.Generator) -> MapJoin:  # fmt: skip
    """The similarity that maps the ``new`` map onto the ``olds`` (one frame; module docstring,
    step 5), if enough of its keyframes are resected there where one similarity puts them."""
    import cv2

    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    dbs = []
    for old in olds:
        ids = [j for j in old.descriptors if j in old.points]
        dbs.append((ids, np.array([old.descriptors[j] for j in ids], np.uint8).reshape(-1, 32)))
    res = [r for k, (sTc, kp) in sorted(new.views.items())
           if (r := resect(camera, k, sTc, kp, olds, matcher, dbs, cfg)) is not None]  # fmt: skip
    if len(res) < cfg.join_min_keyframes:
        why = f"{len(res)} of its keyframes placed there by their keypoints (need {cfg.join_min_keyframes})"
        return MapJoin(None, [], 0, len(res), why)
    best: list[Resection] = []
    for _ in range(cfg.iterations):  # RANSAC over the resections: a pair sets rotation, scale, translation
        a, b = rng.choice(len(res), 2, replace=False)
        base = np.linalg.norm(res[a].sTc_new[:3, 3] - res[b].sTc_new[:3, 3])
        if base <= 0.0:
            continue
        S = _similarity([res[a], res[b]])
        if not (np.isfinite(S.s) and S.s > 0):
            continue
        agree = [r for r in res if _agrees(S, r, cfg)]
        if len(agree) > len(best):
            best = agree
    if len(best) >= 2:
        refit = [r for r in res if _agrees(_similarity(best), r, cfg)]
        best = refit if len(refit) >= len(best) else best
    kfs = [r.keyframe for r in best]
    seen = len(frozenset().union(*(r.points for r in best)))
    S = _similarity(best) if len(best) >= 2 else Sim3.identity()
    centres = np.array([r.sTc_old[:3, 3] for r in best]).reshape(-1, 3)
    spread = float(np.linalg.norm(centres.max(axis=0) - centres.min(axis=0))) if best else 0.0
    depth = float(np.median([r.depth for r in best])) if best else 1.0
    why = ""
    if len(best) < cfg.join_min_keyframes:
        why = f"{len(best)} of {len(res)} keyframes placed there agree on a similarity (need {cfg.join_min_keyframes})"
    elif len(best) < cfg.join_min_agreeing * len(res):
        why = (f"{len(best)} of {len(res)} keyframes placed there agree on a similarity (need "
               f"{100 * cfg.join_min_agreeing:g} %)")  # fmt: skip
    elif seen < cfg.min_confirmed:
        why = f"the {len(best)} agreeing keyframes see {seen} of its points (need {cfg.min_confirmed})"
    elif spread < cfg.join_min_baseline * depth:  # the scale is the ratio of their baselines
        why = (f"the {len(best)} agreeing keyframes span {spread / depth:.2f} of their points' depth (need "
               f"{cfg.join_min_baseline:g}): no scale")  # fmt: skip
    elif not (np.isfinite(S.s) and S.s > 0) or max(S.s, 1.0 / S.s) > cfg.join_max_scale:
        why = f"its scale {S.s:.3f} is beyond {cfg.join_max_scale:g}x"
    return MapJoin(None if why else S, kfs, seen, len(res), why, scale_sigma(best, S))
