"""Typed errors of the dataset layer.

Every error names the file and, where it applies, the 1-based line number in that
file, so that ``str(err)`` is one line a user can act on::

    MH_01_easy/mav0/imu0/data.csv:1203: expected 7 columns, found 6 (truncated row?)

The CLI prints exactly that line and exits with status 1.

Every error the project raises on purpose derives from :class:`MonoSlamError`, and the
handlers (the CLI, the pipeline's steps, the results rows, the readers) catch that root
and nothing wider: an exception of any other type is a bug of ours, and shows as one
(a traceback under ``-v``, an ``internal error`` line otherwise, exit status 1).
"""

from __future__ import annotations

from pathlib import Path


class MonoSlamError(Exception):
    """The root of the project's errors: input that cannot be used, or data that cannot
    give the answer asked for. ``str(err)`` is the one line the user reads."""


class InputError(MonoSlamError):
    """A value given by the user (an option, a config value, the poses handed to a
    library call) that cannot be used, where there is no file and row to name."""


class DatasetError(MonoSlamError):
    """A problem with input data, located by file and row."""

    def __init__(self, path: str | Path, message: str, row: int | None = None) -> None:
        self.path = Path(path)
        self.row = row
        self.message = message
        super().__init__(str(self))

    def __str__(self) -> str:
        where = f"{self.path}:{self.row}" if self.row is not None else f"{self.path}"
        return f"{where}: {self.message}"


class MissingPathError(DatasetError):
    """A folder or file that must exist does not (or is of the wrong kind)."""


class ParseError(DatasetError):
    """A row that cannot be read: garbled text, wrong column count, truncated line, bad YAML."""


class NonFiniteError(DatasetError):
    """A NaN or infinite value where a finite number is required."""


class TimestampError(DatasetError):
    """Duplicate or non-monotonic timestamps."""


class ImageError(DatasetError):
    """An image that does not decode, or whose size or depth is not the camera's."""


class ConfigError(DatasetError):
    """A sensor.yaml / body.yaml that parses but lacks a key or holds a bad value."""
