"""The console script ``mono-slam`` (and ``python -m mono_slam``): Ctrl-C and SIGTERM are
handled from the first instant (:mod:`datasets.cancel`: a flag the work checks at safe
points), before the command line's own imports (typer, rich, numpy) start."""

from __future__ import annotations


def main() -> None:
    from mono_slam.datasets import cancel

    cancel.install()
    try:
        from mono_slam.app.cli import main as command_line

        command_line()
    finally:
        cancel.settle()  # a signal after the work cannot change its outcome, nor kill the exit
