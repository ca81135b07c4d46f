"""The decoding thread (issue 20, item 4): every selected frame once and in order, a bad one
as its error in its place, a bounded lead, a clean stop on Ctrl-C, and a bug in reading
raised where the frames are used; on Linux the reader gives way to its consumer."""

from __future__ import annotations

import os
import shutil
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mono_slam.datasets import cancel
from mono_slam.datasets.prefetch import READER_NICENESS, Prefetcher
from mono_slam.datasets.sequence import open_sequence


@pytest.fixture()
def camera(short_synth: Path, tmp_path: Path):  # type: ignore[no-untyped-def]
    seq = tmp_path / "seq"
    shutil.copytree(short_synth, seq)
    cam = open_sequence(seq).camera
    assert cam is not None
    cam.image_path(5).write_bytes(b"not a png")  # frame 5 does not decode
    return cam


@pytest.mark.parametrize("depth", [0, 1, 4])
def test_every_frame_once_in_order_with_a_bad_one_in_its_place(camera, depth: int) -> None:  # type: ignore[no-untyped-def]
    idx = np.arange(0, camera.frames, 3)
    with Prefetcher(camera, idx, depth) as frames:
        got = list(frames)
    assert [f.index for f in got] == list(idx)
    for f in got:  # every third frame: the bad frame 5 is not among them
        assert f.image is not None and f.error is None
        np.testing.assert_array_equal(f.image, camera.image(f.index))
    with Prefetcher(camera, np.arange(8), depth) as frames:
        bad = [f for f in frames if f.image is None]
    assert [f.index for f in bad] == [5] and "does not decode" in str(bad[0].error)


def test_the_reader_stays_at_most_depth_frames_ahead(camera) -> None:  # type: ignore[no-untyped-def]
    seen: list[int] = []
    original = camera.image

    def counted(k: int) -> np.ndarray:
        seen.append(k)
        return original(k)

    camera.image = counted
    with Prefetcher(camera, np.arange(camera.frames), depth=3) as frames:
        it = iter(frames)
        next(it)
        time.sleep(0.5)  # ample time to read them all, were it unbounded
        assert len(seen) <= 1 + 3 + 1  # the one taken, the queue's three, one in the reader's hands


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a thread's own priority is Linux's")
def test_the_reader_thread_runs_below_its_consumer_s_priority_and_the_consumer_keeps_its_own(camera) -> None:  # type: ignore[no-untyped-def]
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    seen: list[int] = []
    original = camera.image

    def noted(k: int) -> np.ndarray:
        seen.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))  # in the reader
        return original(k)

    camera.image = noted
    with Prefetcher(camera, np.arange(4), depth=2) as frames:
        assert len(list(frames)) == 4
    assert seen == [min(19, mine + READER_NICENESS)] * 4
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine


def test_ctrl_c_stops_the_reader_cleanly(camera) -> None:  # type: ignore[no-untyped-def]
    original = camera.image
    camera.image = lambda k: (time.sleep(0.05), original(k))[1]  # a slow disk
    before = threading.active_count()
    frames = Prefetcher(camera, np.arange(camera.frames), depth=2).start()
    taken = []
    try:
        with pytest.raises(KeyboardInterrupt):
            for f in frames:
                taken.append(f.index)
                if len(taken) == 3:
                    cancel._requested.set()  # what the SIGINT handler does
                cancel.check()
    finally:
        cancel.clear()
        t0 = time.perf_counter()
        frames.close()
        stopped_in = time.perf_counter() - t0
    assert taken == [0, 1, 2] and stopped_in < 1.0
    assert threading.active_count() == before  # the reader is gone


def test_a_bug_in_reading_is_raised_in_the_consumer(camera) -> None:  # type: ignore[no-untyped-def]
    original = camera.image

    def broken(k: int) -> np.ndarray:
        if k == 4:
            raise RuntimeError("a decoder's bug")
        return original(k)

    camera.image = broken
    taken = []
    with Prefetcher(camera, np.arange(10), depth=4) as frames, pytest.raises(RuntimeError, match="decoder's bug"):
        taken.extend(f.index for f in frames)
    assert taken == [0, 1, 2, 3]  # the frames before the bug, then the bug itself


def test_the_front_end_tracks_alike_with_and_without_the_reader_thread(short_synth: Path, tmp_path: Path) -> None:
    from mono_slam.frontend.sources import FrontendConfig, run_source

    seq = open_sequence(short_synth)
    runs = [run_source(seq, tmp_path / str(depth), FrontendConfig(prefetch=depth)) for depth in (0, 4)]
    a, b = (r.trajectory for r in runs)
    np.testing.assert_array_equal(a.timestamps_ns, b.timestamps_ns)
    np.testing.assert_array_equal(a.positions, b.positions)
