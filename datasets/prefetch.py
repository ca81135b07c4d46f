"""Frames read and decoded ahead of their consumer, on a thread of its own.

Reading a frame (the file, or a bag's or a video's next message) and decoding it happen in
OpenCV and the operating system, which release Python's lock, so a reader thread runs them
on the second core while the tracker works on the frame before. The reader keeps at most
``depth`` frames ahead (memory stays bounded), delivers every selected frame once and in
order, a frame that does not decode as its :class:`~datasets.errors.ImageError` in its place
(the consumer skips and counts it, as it does without the thread), and stops within a tenth
of a second when the consumer stops, Ctrl-C included (:mod:`datasets.cancel`).

The reader gives way to its consumer: on Linux it lowers its own thread's priority by
``READER_NICENESS``. At the same priority, on a 2-core machine whose second core the back
end's process kept busy, the reader woke on the tracker's core and took it for a PNG's
decoding, about 4 ms, in a fifth of the frames (seen as the tracker's large numpy copies
taking 4 ms of wall time for 0.06 ms of its own; with the reader lowered, in 0-6 frames of
1,201 instead of 148-278); the default front end on the built-in sequence, seven alternated
pairs: 63.3 -> 65.8 frames/s on average, 5 of 7 faster, a gain within the machine's noise
from one pair to the next (``benchmarks/bench_reader_priority.py`` measures both). A lowered reader still gets the idle
time of any core, and all of a core whenever the consumer waits for a frame.
"""

from __future__ import annotations

import contextlib
import os
import queue
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from mono_slam.datasets import cancel
from mono_slam.datasets.errors import ImageError
from mono_slam.datasets.sequence import CameraStream

POLL_S = 0.1  # how often a blocked reader or consumer looks whether it should stop
READER_NICENESS = 10  # how far the reader thread lowers its priority below its consumer's (Linux)


def _give_way() -> None:
    """Lower the calling thread's priority by READER_NICENESS (Linux, where a thread has a
    niceness of its own; elsewhere, or where the system refuses, nothing changes)."""
    if not sys.platform.startswith("linux"):
        return
    tid = threading.get_native_id()
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + READER_NICENESS))


@dataclass(frozen=True)
class Frame:
    """One selected frame: its index in the stream, the image or why there is none, and the
    seconds its reading and decoding took."""

    index: int
    image: np.ndarray | None
    error: ImageError | None
    read_s: float


@dataclass(frozen=True)
class _Failed:
    error: BaseException  # a bug in the reader: raised again in the consumer


_END = object()


class Prefetcher:
    """``with Prefetcher(camera, indices) as frames: for frame in frames: ...``; with
    ``depth`` 0 the frames are read in the consumer's thread, one by one, as without it."""

    def __init__(self, camera: CameraStream, indices: np.ndarray, depth: int = 4) -> None:
        self.camera, self.indices, self.depth = camera, [int(k) for k in indices], depth
        self.wait_s = 0.0  # seconds the consumer waited for a frame
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> Prefetcher:
        """Start the reader (``with`` does it); :meth:`close` stops it."""
        if self.depth > 0 and self._thread is None:
            self._thread = threading.Thread(target=self._read_all, name="frame-reader", daemon=True)
            self._thread.start()
        return self

    def __enter__(self) -> Prefetcher:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _read(self, k: int) -> Frame:
        t0 = time.perf_counter()
        try:
            image, error = self.camera.image(k), None
        except ImageError as e:
            image, error = None, e
        return Frame(k, image, error, time.perf_counter() - t0)

    def _read_all(self) -> None:
        _give_way()
        try:
            for k in self.indices:
                if self._stop.is_set() or not self._put(self._read(k)):
                    return
        except BaseException as e:  # a bug of ours, or of a decoder: the consumer raises it
            self._put(_Failed(e))
            return
        self._put(_END)

    def _put(self, item: object) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def __iter__(self) -> Iterator[Frame]:
        if self._thread is None:  # depth 0: in line
            for k in self.indices:
                t0 = time.perf_counter()
                frame = self._read(k)
                self.wait_s += time.perf_counter() - t0
                yield frame
            return
        while True:
            t0 = time.perf_counter()
            try:
                item = self._queue.get(timeout=POLL_S)
            except queue.Empty:
                cancel.check()  # a safe point while the reader is slow
                continue
            finally:
                self.wait_s += time.perf_counter() - t0
            if item is _END:
                return
            if isinstance(item, _Failed):
                raise item.error
            yield item

    def close(self) -> None:
        """Stop the reader and wait for it (it is polling, or reading one frame)."""
        self._stop.set()
        if self._thread is not None:
            while self._thread.is_alive():
                with contextlib.suppress(queue.Empty):  # room: a reader blocked on a full queue sees the stop
                    self._queue.get_nowait()
                self._thread.join(POLL_S)
            self._thread = None
