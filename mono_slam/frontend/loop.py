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

Convention: a similarity ``(R, t, s)`` maps ``x`` to ``s R x + t``; a camera's pose in the
chain is the similarity from its frame (at the chain's scale over the EKF's) to the SLAM frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.descriptors: dict[int, np.ndarray] = {}  # feature id -> 32 bytes
        self.found = 0  # loops accepted
        self.rejected = 0  # candidates that failed verification
        self.log: list[str] = []

    def clear(self) -> None:
        self.descriptors.clear()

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
        pairs: list[tuple[int, int]] = []
        for m in self._matcher.knnMatch(qd, db, k=2):
            if len(m) == 2 and m[0].distance <= self.cfg.max_hamming and m[0].distance < self.cfg.ratio * m[1].distance:
                pairs.append((q[m[0].queryIdx], old[m[0].trainIdx]))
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
