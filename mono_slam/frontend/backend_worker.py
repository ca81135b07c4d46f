"""Where the keyframe back end runs: in the tracker's thread, or in a process of its own.

The back end (:class:`~mono_slam.frontend.backend.KeyframeBackend`) only listens: the tracker
hands it every frame and never reads anything back until the run ends. So it can run on the
machine's second core while the tracker runs on the first. A thread would not do: GTSAM's
optimiser holds Python's lock while it solves (a solve in a thread beside a Python loop took
1.85 s against 2.01 s one after the other), so :class:`ProcessBackend` starts a child Python
that runs the same :class:`InlineBackend` on the same calls in the same order, which gives the
same result to the bit (``tests/test_backend_worker.py``).

The calls go down a pipe as they come, written by the tracker's own thread without ever
waiting for the child (:class:`Outbox`): a call is pickled when it is made (the tracker reuses
its arrays), an image goes as its raw bytes from the frame's own memory (pickling a 752x480
array took 0.47 ms), and what the pipe cannot take yet waits in order, pushed on at the next
call; only more than ``OUTBOX_BYTES`` waiting holds the tracker back, so memory stays bounded.
A sender thread did this before; without it the default front end went from 55.6 to 61.1
frames/s on average over six alternated pairs on this 2-core machine (5 of 6 faster). The
child ignores Ctrl-C and runs in a session of its own, so an interrupt reaches the tracker's
process only, which stops at its next safe point and asks the child for what it has; the
child ends when its pipe closes, so a run that dies does not leave it behind.

What the tracker used to ask the back end after each frame (its scale against the EKF's and
its window's parallax, for ``frames.csv``) is recorded by the child at that moment
(:meth:`InlineBackend.mark`) and handed back with the trajectory (:class:`BackendReport`).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import traceback
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any, Protocol

import numpy as np

try:
    import fcntl  # the pipe's size (Linux)
except ImportError:  # not POSIX: the back end runs in the tracker's thread there (start_backend)
    fcntl = None  # type: ignore[assignment]

from mono_slam.datasets.camera import Pinhole
from mono_slam.datasets.errors import MonoSlamError
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.frontend.backend import BackendConfig, KeyframeBackend, KeyframeRule
from mono_slam.frontend.tracker import Retired

OUTBOX_BYTES = 24 << 20  # calls waiting for the child: about 64 frames of 752x480
PIPE_BYTES = 1 << 20  # the pipe's own buffer where the system lets it grow (Linux): ~3 such frames
_HEADER = struct.Struct("!Q")  # each message on the pipe: its length, then its bytes


class BackendProcessError(MonoSlamError):
    """The back end's process failed or ended without its result; ``detail``: the child's traceback."""

    def __init__(self, message: str, detail: str = "") -> None:
        super().__init__(message)
        self.detail = detail


@dataclass
class BackendReport:
    """What the back end hands on when the run ends."""

    trajectory: Trajectory
    marks: list[tuple[float, float]]  # after each frame: the back end's scale against the EKF's, its parallax
    log: list[str]
    health: dict[str, Any]
    notes: list[str] = field(default_factory=list)  # how it ran (a fallback to the tracker's thread)
    joined: list[int] = field(default_factory=list)  # maps (1 = the second) that joined the map before: one segment
    unverified: list[int] = field(default_factory=list)  # of those, the ones whose join did not know their scale


class BackendRunner(Protocol):
    """The calls the tracker makes, in the order it makes them."""

    def new_map(self) -> None: ...
    def add_frame(self, t_ns: int, r: np.ndarray, q_wxyz: np.ndarray, observations: dict[int, np.ndarray],
                  points: dict[int, np.ndarray], image: np.ndarray | None = None) -> None: ...  # fmt: skip
    def retire(self, retired: list[Retired]) -> None: ...
    def mark(self) -> None: ...
    def finish(self, origin_ns: int, final: bool = True) -> BackendReport: ...
    def close(self) -> None: ...


class InlineBackend:
    """The back end in the caller's thread."""

    def __init__(self, camera: Pinhole, cfg: BackendConfig) -> None:
        self.backend = KeyframeBackend(camera, cfg)
        self.marks: list[tuple[float, float]] = []
        self.notes: list[str] = []

    def new_map(self) -> None:
        self.backend.new_map()

    def add_frame(self, t_ns: int, r: np.ndarray, q_wxyz: np.ndarray, observations: dict[int, np.ndarray],
                  points: dict[int, np.ndarray], image: np.ndarray | None = None) -> None:  # fmt: skip
        self.backend.add_frame(t_ns, r, q_wxyz, observations, points, image=image)

    def retire(self, retired: list[Retired]) -> None:
        self.backend.retire(retired)

    def mark(self) -> None:
        self.marks.append(self.backend.latest())

    def finish(self, origin_ns: int, final: bool = True) -> BackendReport:
        """The report; ``final``: with the final bundle adjustment (not after a Ctrl-C: the
        run ends with what was done)."""
        be = self.backend
        if final:
            be.adjust_all()
        elif be.cfg.final_iterations > 0:
            be.final_log.append("back end: no final bundle adjustment (the run was interrupted)")
        be.join_early_map()
        joined = be.join_maps(origin_ns)
        return BackendReport(be.trajectory(), self.marks, be.log_lines(origin_ns), be.health(origin_ns).summary(),
                             list(self.notes), joined, [m for m, *_ in be.unverified_joins])  # fmt: skip

    def close(self) -> None:
        pass


def _pack(points: dict[int, np.ndarray], width: int) -> tuple[np.ndarray, np.ndarray]:
    """A dict of feature id -> vector as two arrays (one pickle instead of one per feature)."""
    ids = np.fromiter(points, np.int64, len(points))
    return ids, np.array(list(points.values()), float).reshape(len(points), width)


def _unpack(ids: np.ndarray, values: np.ndarray) -> dict[int, np.ndarray]:
    return {int(i): v.copy() for i, v in zip(ids, values, strict=True)}


class Outbox:
    """Messages written to a pipe from the caller's thread, never waiting for the reader while
    fewer than ``limit`` bytes are pending: each :meth:`send` writes what the pipe takes now
    (the pipe is non-blocking) and keeps the rest, in order, for the next call. The parts are
    held as views, not copies: the caller must not change them until they are written.

    ``broken``: the reader has gone (the pipe closed under a write); what was pending is dropped."""

    def __init__(self, fd: int, limit: int = OUTBOX_BYTES) -> None:
        os.set_blocking(fd, False)
        self.fd, self.limit = fd, limit
        self.pending = 0  # bytes not written yet
        self.broken = False
        self.closed = False
        self._parts: deque[memoryview] = deque()

    def send(self, *messages: bytes | memoryview) -> None:
        """Frame each message (its length, then its bytes) and write what the pipe takes; once
        broken, drop it (nobody will read it, and keeping it would hold the frames' memory)."""
        if self.broken:
            return
        for message in messages:
            view = memoryview(message).cast("B")
            for part in (memoryview(_HEADER.pack(view.nbytes)), view):
                self._parts.append(part)
                self.pending += part.nbytes
        self._push()
        while self.pending > self.limit and not self.broken:
            self._wait_and_push()

    def flush(self) -> None:
        """Write everything pending, waiting for the reader as long as it takes."""
        while self._parts and not self.broken:
            self._wait_and_push()

    def close(self) -> None:
        """Close the pipe (the reader sees its end); nothing more is written."""
        if not self.closed:
            self.closed = self.broken = True
            os.close(self.fd)

    def _wait_and_push(self) -> None:
        select.select([], [self.fd], [])
        self._push()

    def _push(self) -> None:
        while self._parts and not self.broken:
            part = self._parts[0]
            try:
                n = os.write(self.fd, part)
            except BlockingIOError:  # the pipe is full: the rest waits
                return
            except OSError:  # BrokenPipeError: finish() reports what the child said, or that it died
                self.broken = True
                self._parts.clear()
                self.pending = 0
                return
            self.pending -= n
            if n < part.nbytes:
                self._parts[0] = part[n:]
                return
            self._parts.popleft()


def _grow_pipe(fd: int) -> None:
    """Let the pipe hold a few frames (Linux only; elsewhere it keeps its size, and the child
    is fed in smaller pieces at the tracker's calls, which is slower but the same)."""
    grow = getattr(fcntl, "F_SETPIPE_SZ", None)  # None where there is no fcntl or no such call
    if grow is not None:
        with contextlib.suppress(OSError):  # above the system's limit for this user: it keeps its size
            fcntl.fcntl(fd, grow, PIPE_BYTES)


def _read_exact(fd: int, n: int) -> bytearray:
    """``n`` bytes from ``fd``, or EOFError if the writer has gone first."""
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        k = os.readv(fd, [view[got:]])
        if k == 0:
            raise EOFError
        got += k
    return buf


def receive(fd: int) -> bytearray:
    """One message an :class:`Outbox` sent."""
    (n,) = _HEADER.unpack(_read_exact(fd, _HEADER.size))
    return _read_exact(fd, n)


# the child's first line: the parent's import path, then the serving loop
_BOOT = "from mono_slam.frontend.backend_worker import serve; import sys; serve(int(sys.argv[1]), int(sys.argv[2]))"


class ProcessBackend:
    """The back end in a child process (module docstring)."""

    def __init__(self, camera: Pinhole, cfg: BackendConfig) -> None:
        to_child_r, to_child_w = os.pipe()
        from_child_r, from_child_w = os.pipe()
        path = [p for p in sys.path if p]  # the child imports what this process imports
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(path),
                   OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")  # fmt: skip
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _BOOT, str(to_child_r), str(from_child_w)],
                pass_fds=(to_child_r, from_child_w), start_new_session=True, env=env, stdin=subprocess.DEVNULL,
            )  # fmt: skip
        except OSError:
            for fd in (to_child_w, from_child_r):
                os.close(fd)
            raise
        finally:
            for fd in (to_child_r, from_child_w):
                os.close(fd)
        _grow_pipe(to_child_w)
        self._to = Outbox(to_child_w)
        # the back end's keyframe decision, twinned here on the same inputs: only a keyframe's
        # image crosses the pipe (every frame's was 0.36 MB at 752x480, 1.9 ms a frame of the
        # tracker's time and as much of the child's; docs/frontend.md, "The tracker's own time")
        self._keyframes = KeyframeRule(cfg)
        self._from = Connection(from_child_r, writable=False)
        self._call("start", camera, cfg)

    def _call(self, method: str, *args: Any, image: np.ndarray | None = None) -> None:
        call = pickle.dumps((method, args, None if image is None else (image.shape, image.dtype.str)),
                            protocol=pickle.HIGHEST_PROTOCOL)  # fmt: skip
        if image is None:
            self._to.send(call)
        else:  # the image from its own memory (the tracker only reads its frames): a copy of
            # its bytes per frame cost 0.3 ms, most of it in writing memory not touched before
            self._to.send(call, np.ascontiguousarray(image).reshape(-1).view(np.uint8).data)

    def new_map(self) -> None:
        self._keyframes.new_map()
        self._call("new_map")

    def add_frame(self, t_ns: int, r: np.ndarray, q_wxyz: np.ndarray, observations: dict[int, np.ndarray],
                  points: dict[int, np.ndarray], image: np.ndarray | None = None) -> None:  # fmt: skip
        r = np.array(r, float)
        obs, pts = _pack(observations, 2), _pack(points, 3)
        kept = self._keyframes.keep(r, _unpack(*obs), _unpack(*pts))  # what the child will decide
        self._call("add_frame", int(t_ns), r, np.array(q_wxyz, float), *obs, *pts, image=image if kept else None)

    def retire(self, retired: list[Retired]) -> None:
        if retired:
            self._call("retire", list(retired))

    def mark(self) -> None:
        self._call("mark")

    def finish(self, origin_ns: int, final: bool = True) -> BackendReport:
        self._call("finish", int(origin_ns), bool(final))
        self._to.flush()
        try:
            kind, value = self._from.recv()
        except EOFError:
            code = self._proc.wait()
            raise BackendProcessError(f"the back end's process ended without its result (exit code {code})") from None
        self._proc.wait()
        if kind == "error":  # the child's traceback: its last line here, the whole in .detail
            last = value.strip().splitlines()[-1] if value.strip() else "no message"
            raise BackendProcessError(f"the back end failed in its process: {last}", detail=value)
        report: BackendReport = value
        return report

    def close(self) -> None:
        """Stop the child if it still runs (an interrupted or failed run) and close the pipes."""
        if self._proc.poll() is None:
            self._to.close()  # the child ends at the closed pipe; a busy one is stopped
            try:
                self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._to.close()
        if not self._from.closed:
            self._from.close()


def start_backend(camera: Pinhole, cfg: BackendConfig) -> BackendRunner:
    """The back end where ``cfg.process`` asks for it: a process of its own where the platform
    can start one (POSIX), else the caller's thread (and a note says so)."""
    if cfg.process and os.name == "posix":
        try:
            return ProcessBackend(camera, cfg)
        except OSError as e:
            runner = InlineBackend(camera, cfg)
            runner.notes.append(f"back end: in the tracker's thread (its process did not start: {e})")
            return runner
    return InlineBackend(camera, cfg)


def serve(fd_in: int, fd_out: int) -> None:
    """The child's loop: the parent's calls, one by one, on an :class:`InlineBackend`."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the tracker's process decides when to stop
    out = Connection(fd_out, readable=False)
    runner: InlineBackend | None = None
    try:
        while True:
            try:
                method, args, shape = pickle.loads(receive(fd_in))
            except EOFError:
                return  # the tracker's process has gone: nobody waits for a result
            image = None
            if shape is not None:
                dims, dtype = shape
                image = np.frombuffer(receive(fd_in), np.dtype(dtype)).reshape(dims)  # its own, writable
            if method == "start":
                runner = InlineBackend(*args)
                continue
            assert runner is not None
            if method == "add_frame":
                t_ns, r, q, obs_ids, obs_uv, point_ids, point_xyz = args
                runner.add_frame(t_ns, r, q, _unpack(obs_ids, obs_uv), _unpack(point_ids, point_xyz), image=image)
            elif method == "finish":
                out.send(("report", runner.finish(*args)))
                return
            else:
                getattr(runner, method)(*args)
    except Exception:
        out.send(("error", traceback.format_exc()))
