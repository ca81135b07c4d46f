"""Where the keyframe back end runs: in the tracker's thread, or in a process of its own.

The back end (:class:`~mono_slam.frontend.backend.KeyframeBackend`) only listens: the tracker
hands it every frame and never reads anything back until the run ends. So it can run on the
machine's second core while the tracker runs on the first. A thread would not do: GTSAM's
optimiser holds Python's lock while it solves (a solve in a thread beside a Python loop took
1.85 s against 2.01 s one after the other), so :class:`ProcessBackend` starts a child Python
that runs the same :class:`InlineBackend` on the same calls in the same order, which gives the
same result to the bit (``tests/test_backend_worker.py``).

The calls go down a pipe as they come: a sender thread writes them (the write releases
Python's lock), behind a queue of ``QUEUE_FRAMES`` calls that lets the tracker run ahead
while the child solves; a fuller queue holds the tracker back, so memory stays bounded. Each
call is pickled when it is made (the tracker reuses its arrays); an image goes as its raw
bytes, written from the frame's own memory (pickling a 752x480 array took 0.47 ms; a copy of
its bytes held in the queue 0.3 ms, most of it in writing memory not touched before). The child ignores Ctrl-C
and runs in a session of its own, so an interrupt reaches the tracker's process only, which
stops at its next safe point and asks the child for what it has; the child ends when its pipe
closes, so a run that dies does not leave it behind.

What the tracker used to ask the back end after each frame (its scale against the EKF's and
its window's parallax, for ``frames.csv``) is recorded by the child at that moment
(:meth:`InlineBackend.mark`) and handed back with the trajectory (:class:`BackendReport`).
"""

from __future__ import annotations

import os
import pickle
import queue
import signal
import subprocess
import sys
import threading
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any, Protocol

import numpy as np

from mono_slam.datasets.camera import Pinhole
from mono_slam.datasets.errors import MonoSlamError
from mono_slam.datasets.trajectory import Trajectory
from mono_slam.frontend.backend import BackendConfig, KeyframeBackend
from mono_slam.frontend.tracker import Retired

QUEUE_FRAMES = 64  # calls waiting for the child: about 23 MB of 752x480 frames at most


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


class BackendRunner(Protocol):
    """The calls the tracker makes, in the order it makes them."""

    def new_map(self) -> None: ...
    def add_frame(self, t_ns: int, r: np.ndarray, q_wxyz: np.ndarray, observations: dict[int, np.ndarray],
                  points: dict[int, np.ndarray], image: np.ndarray | None = None) -> None: ...  # fmt: skip
    def retire(self, retired: list[Retired]) -> None: ...
    def mark(self) -> None: ...
    def finish(self, origin_ns: int) -> BackendReport: ...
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

    def finish(self, origin_ns: int) -> BackendReport:
        be = self.backend
        return BackendReport(be.trajectory(), self.marks, be.log_lines(origin_ns), be.health(origin_ns).summary(),
                             list(self.notes))  # fmt: skip

    def close(self) -> None:
        pass


def _pack(points: dict[int, np.ndarray], width: int) -> tuple[np.ndarray, np.ndarray]:
    """A dict of feature id -> vector as two arrays (one pickle instead of one per feature)."""
    ids = np.fromiter(points, np.int64, len(points))
    return ids, np.array(list(points.values()), float).reshape(len(points), width)


def _unpack(ids: np.ndarray, values: np.ndarray) -> dict[int, np.ndarray]:
    return {int(i): v.copy() for i, v in zip(ids, values, strict=True)}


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
        self._to = Connection(to_child_w, readable=False)
        self._from = Connection(from_child_r, writable=False)
        self._queue: queue.Queue[tuple[bytes, np.ndarray | None] | None] = queue.Queue(maxsize=QUEUE_FRAMES)
        self._broken = False  # the pipe closed under the sender: the child is gone
        self._sender = threading.Thread(target=self._send_all, name="backend-sender", daemon=True)
        self._sender.start()
        self._call("start", camera, cfg)

    def _send_all(self) -> None:
        while (item := self._queue.get()) is not None:
            if self._broken:
                continue  # keep taking calls, so that the tracker is never held by a full queue
            payload, image = item
            try:
                self._to.send_bytes(payload)
                if image is not None:
                    self._to.send_bytes(image.data)  # the frame's own memory, as bytes
            except OSError:  # BrokenPipeError: finish() reports what the child said, or that it died
                self._broken = True

    def _call(self, method: str, *args: Any, image: np.ndarray | None = None) -> None:
        shape = None if image is None else (image.shape, image.dtype.str)
        # the image itself, sent from its own memory by the sender (the tracker only reads its
        # frames): a copy of its bytes per frame, held in the queue, cost 0.3 ms of fresh memory
        data = None if image is None else np.ascontiguousarray(image).reshape(-1).view(np.uint8)
        self._queue.put((pickle.dumps((method, args, shape), protocol=pickle.HIGHEST_PROTOCOL), data))

    def new_map(self) -> None:
        self._call("new_map")

    def add_frame(self, t_ns: int, r: np.ndarray, q_wxyz: np.ndarray, observations: dict[int, np.ndarray],
                  points: dict[int, np.ndarray], image: np.ndarray | None = None) -> None:  # fmt: skip
        self._call("add_frame", int(t_ns), np.array(r, float), np.array(q_wxyz, float), *_pack(observations, 2),
                   *_pack(points, 3), image=image)  # fmt: skip

    def retire(self, retired: list[Retired]) -> None:
        if retired:
            self._call("retire", list(retired))

    def mark(self) -> None:
        self._call("mark")

    def finish(self, origin_ns: int) -> BackendReport:
        self._call("finish", int(origin_ns))
        self._queue.put(None)
        self._sender.join()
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
        if self._sender.is_alive():
            self._broken = True
            self._queue.put(None)
        if self._proc.poll() is None:
            self._to.close()  # the child ends at the closed pipe; a busy one is stopped
            try:
                self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        for c in (self._to, self._from):
            if not c.closed:
                c.close()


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
    inp, out = Connection(fd_in, writable=False), Connection(fd_out, readable=False)
    runner: InlineBackend | None = None
    try:
        while True:
            try:
                method, args, shape = pickle.loads(inp.recv_bytes())
            except EOFError:
                return  # the tracker's process has gone: nobody waits for a result
            image = None
            if shape is not None:
                dims, dtype = shape
                image = np.frombuffer(inp.recv_bytes(), np.dtype(dtype)).reshape(dims).copy()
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
