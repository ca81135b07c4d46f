"""Cooperative cancellation: Ctrl-C and SIGTERM set a flag; the work stops at its next safe point.

A ``KeyboardInterrupt`` raised by the signal itself lands wherever the interpreter happens
to be, including inside the import of a C extension, which then fails with
"ImportError: initialization failed" and is not an interrupt any more. So the command line
installs :func:`install`: the first SIGINT or SIGTERM only sets a flag, and the long loops
(the front end between frames, the scale step between estimators and keyframes, the run's
recipe between steps, the renderer between frames) call :func:`check`, which raises
``KeyboardInterrupt`` there, where every layer already knows how to stop and keep what
finished. A second signal raises at once (the user insists).

A library user who never calls :func:`install` keeps Python's own behaviour: :func:`check`
is then a no-op.
"""

from __future__ import annotations

import signal
import threading
from typing import Any

_requested = threading.Event()


def _handler(signum: int, frame: Any) -> None:
    if _requested.is_set():
        raise KeyboardInterrupt  # the second signal: now
    _requested.set()


def install() -> None:
    """SIGINT and SIGTERM set the flag (the main thread only: where Python runs handlers)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _handler)
        signal.signal(signal.SIGTERM, _handler)


def settle() -> None:
    """The work is over: SIGINT and SIGTERM are ignored from here to the process's end.

    At its very end the interpreter puts SIG_DFL back for every signal that has a Python
    handler (but leaves an ignored one ignored), so a signal landing in those last moments
    killed a run that had finished and said so (exit -2 or -15 instead of 0: one of the
    interrupt tests caught it on a loaded machine). Nothing is left to stop by then."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


def requested() -> bool:
    return _requested.is_set()


def check() -> None:
    """A safe point: raise ``KeyboardInterrupt`` if a signal asked the work to stop."""
    if _requested.is_set():
        raise KeyboardInterrupt


def clear() -> None:
    """Forget a request (tests; a command that handled it and goes on)."""
    _requested.clear()
