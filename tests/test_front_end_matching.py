"""Active search by NCC inside the innovation ellipse."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mono_slam.frontend.matching import search, search_batch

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


def _recorded_searches(seq_path: Path, seconds: float | None = None) -> list[tuple]:  # type: ignore[type-arg]
    """Every active search of a run of the tracker (reference matching): its inputs and its
    answer, frame by frame: the patches, ellipses and images of real tracking."""
    import mono_slam.frontend.tracker as tracker_module
    from mono_slam.datasets.sequence import open_sequence
    from mono_slam.frontend.tracker import Tracker, TrackerConfig

    seq = open_sequence(seq_path)
    cam = seq.camera
    assert cam is not None
    calls: list[tuple] = []  # type: ignore[type-arg]
    reference = tracker_module.search

    def recording(img, template, uv, S, min_score):  # type: ignore[no-untyped-def]
        m = reference(img, template, uv, S, min_score)
        calls.append((img, template.copy(), uv.copy(), S.copy(), min_score, None if m is None else m.uv))
        return m

    tracker_module.search = recording
    try:
        tracker = Tracker(cam.sensor.model, TrackerConfig(matching="reference"))
        for k in cam.select(end_s=seconds):
            tracker.process(int(cam.timestamps[k]), cam.image(int(k)))
    finally:
        tracker_module.search = reference
    return calls


def _check_batches(calls: list[tuple]) -> int:  # type: ignore[type-arg]
    """search_batch over each frame's searches gives search's answers, to the bit."""
    frames: dict[int, list[tuple]] = {}  # type: ignore[type-arg]
    for c in calls:
        frames.setdefault(id(c[0]), []).append(c)
    for group in frames.values():
        img, min_score = group[0][0], group[0][4]
        got = search_batch(img, [c[1] for c in group], np.array([c[2] for c in group]), np.array([c[3] for c in group]),
                           min_score)  # fmt: skip
        want = np.array([c[5] if c[5] is not None else (np.nan, np.nan) for c in group])
        np.testing.assert_array_equal(got, want)
    return len(frames)


def test_the_compiled_search_equals_the_reference_on_a_rendered_flight(short_synth: Path) -> None:
    calls = _recorded_searches(short_synth)
    assert len(calls) > 1000 and sum(c[5] is None for c in calls) >= 3  # misses are compared too
    assert _check_batches(calls) > 50


@pytest.mark.realdata
def test_the_compiled_search_equals_the_reference_on_real_footage(realseq_root: Path) -> None:
    for clip in ("TUM_fr2_desk", "KITTI_00_f100"):
        calls = _recorded_searches(realseq_root / clip)
        assert len(calls) > 100
        assert _check_batches(calls) >= 15
