"""Strict, fast readers for the numeric text tables of EuRoC and TUM files.

Real copies of EuRoC files differ in small ways that must just work: CRLF line
endings, a UTF-8 byte-order mark, ``#`` comment lines, a header line without ``#``,
blank lines, spaces after commas. Everything else is an error that names the file
and the 1-based line: a row with the wrong number of columns (a truncated or
garbled line), text where a number belongs, NaN or inf, duplicate or decreasing
timestamps. Nothing is dropped silently: the :class:`LineStats` of every read
count the comment, header and blank lines that were skipped.

Timestamps are parsed as exact int64 nanoseconds (a float64 cannot hold the 19
digits of an EuRoC timestamp).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mono_slam.datasets.errors import MissingPathError, NonFiniteError, ParseError, TimestampError


@dataclass(frozen=True)
class LineStats:
    """What a reader skipped, so that a report can say so."""

    comment_lines: int = 0
    header_lines: int = 0
    blank_lines: int = 0


@dataclass(frozen=True)
class DataLines:
    """The data rows of a text table with the 1-based file line number of each."""

    path: Path
    lines: list[str]
    line_numbers: np.ndarray
    stats: LineStats
    header: tuple[str, int] | None = None  # the last comment or header line before the data, and its row


INT64_MAX = 2**63 - 1  # the largest timestamp an int64 nanosecond clock holds (year 2262)


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def read_data_lines(path: str | Path, delimiter: str | None = ",") -> DataLines:
    """Read a text table and return its data rows, skipping comments, a header and blanks.

    A header is accepted only before the first data row; a non-numeric row after data
    has started is garbled input and is kept, so that parsing reports it.
    """
    path = Path(path)
    if not path.exists():
        raise MissingPathError(path, "file not found")
    if not path.is_file():
        raise MissingPathError(path, "is not a regular file")
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        bad_row = raw[: e.start].count(b"\n") + 1
        raise ParseError(path, "not UTF-8 text (binary or corrupt file?)", row=bad_row) from None
    if "\x00" in text:
        nul_row = text[: text.index("\x00")].count("\n") + 1
        raise ParseError(path, "contains NUL bytes (binary or corrupt file?)", row=nul_row)
    lines: list[str] = []
    numbers: list[int] = []
    comments = headers = blanks = 0
    header: tuple[str, int] | None = None
    for i, line in enumerate(text.split("\n"), start=1):
        s = line.strip()  # also removes the \r of CRLF files
        if not s:
            blanks += 1
            continue
        if s[0] == "#" or s[0] == "%":
            comments += 1
            if not lines:
                header = (s, i)
            continue
        if not lines:
            first = s.split(delimiter, 1)[0].strip() if delimiter else s.split(None, 1)[0]
            if not _is_number(first):
                headers += 1
                if headers > 1:
                    raise ParseError(path, f"unexpected text before the first data row: {s[:40]!r}", row=i)
                header = (s, i)
                continue
        lines.append(s)
        numbers.append(i)
    # a final newline makes one empty trailing "line": it is not a blank line of the file
    if text.endswith("\n"):
        blanks -= 1
    return DataLines(path, lines, np.asarray(numbers, dtype=np.int64), LineStats(comments, headers, blanks), header)


def _split(line: str, delimiter: str | None) -> list[str]:
    return [t.strip() for t in line.split(delimiter)] if delimiter else line.split()


def check_column_count(data: DataLines, n_columns: int | Sequence[int], delimiter: str | None) -> int:
    """Check that every row has one of the allowed column counts (the first row's)."""
    allowed = (n_columns,) if isinstance(n_columns, int) else tuple(n_columns)
    if not data.lines:
        return allowed[0]
    if delimiter:
        counts = np.fromiter((ln.count(delimiter) + 1 for ln in data.lines), np.int64, len(data.lines))
    else:
        counts = np.fromiter((len(ln.split()) for ln in data.lines), np.int64, len(data.lines))
    n = int(counts[0])
    if n not in allowed:
        want = " or ".join(str(a) for a in allowed)
        raise ParseError(data.path, f"expected {want} columns, found {n}", row=int(data.line_numbers[0]))
    bad = np.flatnonzero(counts != n)
    if bad.size:
        i = int(bad[0])
        hint = " (truncated row?)" if counts[i] < n else " (garbled row?)"
        raise ParseError(data.path, f"expected {n} columns, found {counts[i]}{hint}", row=int(data.line_numbers[i]))
    return n


def _locate_bad_token(data: DataLines, delimiter: str | None, first_is_int: bool, names: Sequence[str]) -> None:
    for line, row in zip(data.lines, data.line_numbers, strict=True):
        for j, tok in enumerate(_split(line, delimiter)):
            name = names[j] if j < len(names) else f"column {j + 1}"
            if j == 0 and first_is_int:
                if not (tok.isdigit() or (tok[:1] in "+-" and tok[1:].isdigit())):
                    raise ParseError(data.path, f"{name}: {tok[:30]!r} is not an integer timestamp", row=int(row))
                if abs(int(tok)) > INT64_MAX:
                    raise ParseError(data.path, f"{name}: {tok[:30]} does not fit int64 nanoseconds", row=int(row))
            elif not _is_number(tok):
                raise ParseError(data.path, f"{name}: {tok[:30]!r} is not a number", row=int(row))


def parse_numeric(
    data: DataLines,
    n_columns: int,
    delimiter: str | None = ",",
    names: Sequence[str] = (),
    first_is_int: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Parse rows of ``n_columns`` numbers: (int64 first column, float64 (N, n-1) others).

    The column count must already have been checked. Values must be finite.
    """
    n = len(data.lines)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros((0, n_columns - 1))
    try:
        if first_is_int:
            first = np.loadtxt(data.lines, delimiter=delimiter, usecols=0, dtype=np.int64, ndmin=1)
        else:
            first = np.loadtxt(data.lines, delimiter=delimiter, usecols=0, dtype=np.float64, ndmin=1)
        values = np.loadtxt(data.lines, delimiter=delimiter, usecols=range(1, n_columns), dtype=np.float64, ndmin=2)
    except ValueError:
        _locate_bad_token(data, delimiter, first_is_int, names)
        raise ParseError(data.path, "unreadable table") from None  # pragma: no cover
    bad = ~np.isfinite(values)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        name = names[j + 1] if j + 1 < len(names) else f"column {j + 2}"
        raise NonFiniteError(data.path, f"{name} is {values[i, j]} (must be finite)", row=int(data.line_numbers[i]))
    return first, values


def check_timestamps(path: Path, timestamps: np.ndarray, line_numbers: np.ndarray, what: str = "timestamp") -> None:
    """Strictly increasing timestamps, or a TimestampError naming the first bad row."""
    if timestamps.size < 2:
        return
    d = np.diff(timestamps)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        if d[i - 1] == 0:
            msg = f"duplicate {what} {timestamps[i]} (same as the previous row)"
        else:
            msg = f"non-monotonic {what}: {timestamps[i]} is {-d[i - 1] / 1e6:.3f} ms before the previous row"
        raise TimestampError(path, msg, row=int(line_numbers[i]))


@dataclass(frozen=True)
class Table:
    """A numeric table keyed by int64 ns timestamps."""

    path: Path
    timestamps: np.ndarray
    values: np.ndarray
    line_numbers: np.ndarray
    stats: LineStats
    n_columns: int


def read_timestamped_table(
    path: str | Path,
    n_columns: int | Sequence[int],
    names: Sequence[str] = (),
    allow_empty: bool = False,
) -> Table:
    """Read a comma-separated table whose first column is int64 ns timestamps.

    ``n_columns`` may list several allowed counts (ground truth has 17 or 8).
    """
    data = read_data_lines(path, ",")
    if not data.lines and not allow_empty:
        raise ParseError(data.path, "no data rows")
    n = check_column_count(data, n_columns, ",")
    ts, values = parse_numeric(data, n, ",", names)
    check_timestamps(data.path, ts, data.line_numbers)
    order = column_order(data, n, names) if names else None
    if order is not None:
        values = values[:, order]
    return Table(data.path, ts, values, data.line_numbers, data.stats, n)


def _column_name(token: str) -> str:
    """A header token as compared: no leading '#', single spaces, lower case, and the
    timestamp's unit optional (EuRoC writes both ``#timestamp`` and ``#timestamp [ns]``)."""
    name = " ".join(token.strip().lstrip("#%").split()).lower()
    return "timestamp" if name in ("timestamp", "timestamp [ns]") else name


def column_order(data: DataLines, n: int, names: Sequence[str]) -> np.ndarray | None:
    """Where each expected value column (``names[1:n]``) stands in the file, read from its
    header; None when the file has no column header (the columns are then positional).

    A header is a line before the data with ``n`` comma-separated names, the first a
    timestamp. One whose names are not the expected ones (another unit, another quantity)
    is refused with a ParseError naming the header's row, never read by position.
    """
    if data.header is None:
        return None
    text, row = data.header
    tokens = [_column_name(t) for t in text.split(",")]
    if len(tokens) != n or tokens[0] != "timestamp":
        return None  # a comment, not a column header
    expected = [_column_name(t) for t in names[:n]]
    unknown = [t for t in tokens if t not in expected]
    if unknown or len(set(tokens)) != n:
        what = f"column {unknown[0]!r}" if unknown else "a repeated column"
        raise ParseError(data.path, f"header has {what}; expected the columns {', '.join(names[:n])} "
                         "(in any order, with these units)", row=row)  # fmt: skip
    order = np.array([tokens.index(name) for name in expected[1:]]) - 1
    return None if np.array_equal(order, np.arange(n - 1)) else order
