"""The back end in a process of its own (mono_slam.frontend.backend_worker): the same result
to the bit as in the tracker's thread, a failure said in one line, no child left behind; the
outbox that feeds it delivers every message in order and waits only above its bound."""

from __future__ import annotations

import os
import re
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mono_slam.datasets.formats.euroc import EUROC_CAM0
from mono_slam.frontend import backend_worker
from mono_slam.frontend.backend import BackendConfig, KeyframeBackend
from mono_slam.frontend.backend_worker import BackendProcessError, InlineBackend, ProcessBackend, start_backend
from mono_slam.frontend.sources import FrontendConfig, run_source


def _track(seq: Path, out: Path, process: bool):  # type: ignore[no-untyped-def]
    fe = replace(FrontendConfig(), backend=BackendConfig(process=process))
    return run_source(seq, out, fe)


def test_a_back_end_in_its_own_process_gives_the_tracker_s_thread_s_result_to_the_bit(
    flight8: Path, tmp_path: Path
) -> None:
    apart = _track(flight8, tmp_path / "process", process=True)
    inline = _track(flight8, tmp_path / "inline", process=False)
    said = next(ln for ln in inline.log if ln.startswith("back end:"))  # the case solves and finds retired points
    assert re.search(r" [1-9]\d* bundle adjustments", said) and re.search(r" [1-9]\d* observations of retired", said)
    a, b = apart.trajectory, inline.trajectory
    assert np.array_equal(a.timestamps_ns, b.timestamps_ns)
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.quaternions, b.quaternions)
    health = [tuple(row[-2:]) for row in apart.frames.rows]
    assert np.array_equal(np.array(health, float), np.array([tuple(row[-2:]) for row in inline.frames.rows], float),
                          equal_nan=True)  # fmt: skip
    assert np.isfinite(np.array(health, float)).any()  # the child's marks reached frames.csv
    assert apart.health == inline.health
    assert (out := tmp_path / "process" / "trajectory.tum").exists() and out.read_text() == (
        tmp_path / "inline" / "trajectory.tum"
    ).read_text()


def test_only_a_keyframe_s_image_crosses_the_pipe(flight8: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """The tracker's side decides as the back end does (KeyframeRule on the same inputs): an
    image goes with exactly the frames the back end keeps, which are a minority."""
    kept: list[bool] = []  # the back end in the tracker's thread: did the frame become a keyframe
    add = KeyframeBackend.add_frame

    def counted(self: KeyframeBackend, *args: object, **kwargs: object) -> None:
        n = len(self.keyframes)
        add(self, *args, **kwargs)  # type: ignore[arg-type]
        kept.append(len(self.keyframes) > n)

    monkeypatch.setattr(KeyframeBackend, "add_frame", counted)
    _track(flight8, tmp_path / "inline", process=False)
    sent: list[bool] = []  # the back end in its process: did the frame's image go with it
    call = ProcessBackend._call

    def spied(self: ProcessBackend, method: str, *args: object, image: np.ndarray | None = None) -> None:
        if method == "add_frame":
            sent.append(image is not None)
        call(self, method, *args, image=image)

    monkeypatch.setattr(ProcessBackend, "_call", spied)
    _track(flight8, tmp_path / "process", process=True)
    assert sent == kept and 0 < sum(sent) < len(sent) / 2, (sum(sent), len(sent))


def test_a_failure_in_the_back_end_s_process_is_one_line_with_the_child_s_traceback_kept() -> None:
    be = ProcessBackend(EUROC_CAM0, BackendConfig())
    try:
        be._call("no_such_call")  # what a bug in the back end looks like from here
        with pytest.raises(BackendProcessError) as err:
            be.finish(0)
    finally:
        be.close()
    assert "\n" not in str(err.value) and "no_such_call" in str(err.value), str(err.value)
    assert "Traceback" in err.value.detail
    assert be._proc.poll() is not None


def test_a_back_end_process_that_dies_is_said_and_its_exit_code_named() -> None:
    be = ProcessBackend(EUROC_CAM0, BackendConfig())
    try:
        be._proc.kill()
        be._proc.wait()
        with pytest.raises(BackendProcessError, match="ended without its result"):
            be.finish(0)
    finally:
        be.close()


def test_closing_before_the_end_leaves_no_child_behind() -> None:
    be = ProcessBackend(EUROC_CAM0, BackendConfig())
    be.new_map()
    be.close()  # what an interrupted or failed run does
    assert be._proc.poll() is not None


def test_where_no_process_starts_the_back_end_runs_in_the_tracker_s_thread_and_says_so(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def refused(*args: object, **kwargs: object) -> None:
        raise OSError("Resource temporarily unavailable")

    monkeypatch.setattr(backend_worker.subprocess, "Popen", refused)
    runner = start_backend(EUROC_CAM0, BackendConfig())
    assert isinstance(runner, InlineBackend)
    report = runner.finish(0)
    assert len(report.notes) == 1 and "did not start" in report.notes[0], report.notes
    assert isinstance(start_backend(EUROC_CAM0, BackendConfig(process=False)), InlineBackend)


# ------------------------------------------------------------------ the outbox and its pipe
def _messages(seed: int) -> list[bytes]:
    """Messages of every size around the pipe's 64 KiB: empty, small, and several pipes' worth."""
    rng = np.random.default_rng(seed)
    sizes = [0, 1, 7, 65536, 65537, 300_000, *rng.integers(0, 200_000, 20)]
    return [rng.integers(0, 256, int(n), dtype=np.uint8).tobytes() for n in sizes]


def test_the_outbox_delivers_every_message_whole_and_in_order_to_a_slow_reader() -> None:
    r, w = os.pipe()  # the system's default size: every large message is written in pieces
    box = backend_worker.Outbox(w, limit=1 << 20)
    sent = _messages(0)
    got: list[bytes] = []

    def read() -> None:
        for _ in sent:
            time.sleep(0.002)  # slower than the writer: its messages wait in the outbox
            got.append(bytes(backend_worker.receive(r)))

    reader = threading.Thread(target=read)
    reader.start()
    for k in range(0, len(sent), 3):  # several messages in one call, as a frame's call and image
        box.send(*sent[k : k + 3])
        assert box.pending <= box.limit  # the bound holds whenever send returns
    box.flush()
    reader.join(timeout=30)
    assert box.pending == 0 and not box.broken
    assert got == sent
    box.close()
    with pytest.raises(EOFError):  # the writer closed: the reader sees the end
        backend_worker.receive(r)
    os.close(r)


def test_the_outbox_never_waits_below_its_bound_and_waits_above_it() -> None:
    r, w = os.pipe()
    box = backend_worker.Outbox(w, limit=1 << 20)
    below = threading.Thread(target=lambda: [box.send(m) for m in _messages(1)[:8]])  # ~0.5 MiB
    below.start()
    below.join(timeout=10)
    assert not below.is_alive(), "send waited with less than its bound pending"
    assert 0 < box.pending <= box.limit  # nobody reads: what the pipe did not take is kept
    reading = threading.Event()
    got: list[bytes] = []

    def read() -> None:
        reading.wait()
        got.extend(bytes(backend_worker.receive(r)) for _ in range(9))

    reader = threading.Thread(target=read)
    reader.start()
    timer = threading.Timer(0.3, reading.set)
    timer.start()
    big = b"x" * (4 << 20)  # far above the bound: send returns only once the reader has read
    box.send(big)
    assert reading.is_set()
    assert box.pending <= box.limit
    box.flush()
    reader.join(timeout=30)
    assert got == [*_messages(1)[:8], big]
    box.close()
    os.close(r)


def test_an_outbox_whose_reader_has_gone_drops_what_is_pending_and_says_so() -> None:
    r, w = os.pipe()
    box = backend_worker.Outbox(w, limit=1 << 20)
    box.send(b"y" * 200_000)  # more than the pipe holds: some of it pending
    os.close(r)
    box.send(b"z")  # the write meets the closed pipe: no exception, the outbox is broken
    box.flush()
    assert box.broken and box.pending == 0
    box.send(b"w" * 300_000)  # a later call: dropped, not kept (it would hold a frame's memory)
    assert box.pending == 0 and not box._parts
    box.close()
