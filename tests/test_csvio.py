"""The strict CSV readers: quirks that must just work, bad input that must fail clearly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mono_slam.datasets.csvio import read_timestamped_table
from mono_slam.datasets.errors import DatasetError, MissingPathError, NonFiniteError, ParseError, TimestampError
from mono_slam.datasets.synthetic.writer import write_table

HEADER = "#timestamp [ns],a,b,c\n"
ROWS = ["1403636579758555392,1.5,-2.25,3e-3", "1403636579763555392,4.0,5.0,6.0", "1403636579768555392,7,8,9"]


def write(tmp_path: Path, text: str | bytes, name: str = "data.csv") -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    return p


def test_reads_exact_int64_nanoseconds(tmp_path: Path) -> None:
    t = read_timestamped_table(write(tmp_path, HEADER + "\n".join(ROWS) + "\n"), 4)
    assert t.timestamps.dtype == np.int64
    assert t.timestamps[0] == 1403636579758555392  # 19 digits: a float64 would round this
    np.testing.assert_array_equal(t.values[0], [1.5, -2.25, 3e-3])
    assert t.stats.comment_lines == 1 and t.stats.blank_lines == 0


@pytest.mark.parametrize(
    "text",
    [
        HEADER + "\r\n".join(ROWS) + "\r\n",  # CRLF
        "\ufeff" + HEADER + "\n".join(ROWS),  # BOM, no final newline
        "timestamp,a,b,c\n" + "\n".join(ROWS) + "\n",  # header without '#'
        HEADER + "# a comment\n\n" + "\n\n".join(ROWS) + "\n\n",  # comments and blank lines
        HEADER + "\n".join(r.replace(",", ", ") for r in ROWS) + "\n",  # spaces after commas
    ],
    ids=["crlf", "bom", "bare-header", "comments-blanks", "spaces"],
)
def test_real_world_quirks_read_the_same(tmp_path: Path, text: str) -> None:
    ref = read_timestamped_table(write(tmp_path, HEADER + "\n".join(ROWS) + "\n", "ref.csv"), 4)
    t = read_timestamped_table(write(tmp_path, text), 4)
    np.testing.assert_array_equal(t.timestamps, ref.timestamps)
    np.testing.assert_array_equal(t.values, ref.values)


@pytest.mark.parametrize(
    ("rows", "error", "row", "needle"),
    [
        ([ROWS[0], "1403636579763555392,4.0,5.0", ROWS[2]], ParseError, 3, "expected 4 columns, found 3"),
        ([ROWS[0], ROWS[1], "14036365797685"], ParseError, 4, "found 1 (truncated row?)"),
        ([ROWS[0], "1403636579763555392,4.0,5.0,6.0,7.0", ROWS[2]], ParseError, 3, "found 5"),
        ([ROWS[0], "1403636579763555392,4.0,x5,6.0", ROWS[2]], ParseError, 3, "'x5' is not a number"),
        ([ROWS[0], "14036365797635.5,4.0,5,6.0", ROWS[2]], ParseError, 3, "not an integer timestamp"),
        ([ROWS[0], "1403636579763555392,4.0,nan,6.0", ROWS[2]], NonFiniteError, 3, "b is nan"),
        ([ROWS[0], "1403636579763555392,inf,1,6.0", ROWS[2]], NonFiniteError, 3, "a is inf"),
        ([ROWS[0], ROWS[0], ROWS[2]], TimestampError, 3, "duplicate timestamp"),
        ([ROWS[1], ROWS[0], ROWS[2]], TimestampError, 3, "non-monotonic"),
        ([ROWS[0], "garbage here", ROWS[2]], ParseError, 3, "expected 4 columns"),
    ],
    ids=["short-row", "truncated-end", "long-row", "garbled", "float-ts", "nan", "inf", "dup", "backwards", "text"],
)
def test_bad_rows_name_file_and_line(tmp_path: Path, rows: list[str], error: type, row: int, needle: str) -> None:
    p = write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(error) as e:
        read_timestamped_table(p, 4, ("#timestamp", "a", "b", "c"))
    assert e.value.row == row
    msg = str(e.value)
    assert msg.startswith(f"{p}:{row}: ") and needle in msg
    assert "\n" not in msg


def test_missing_empty_binary_and_folder(tmp_path: Path) -> None:
    with pytest.raises(MissingPathError, match="file not found"):
        read_timestamped_table(tmp_path / "nope.csv", 4)
    with pytest.raises(MissingPathError, match="not a regular file"):
        read_timestamped_table(tmp_path, 4)
    with pytest.raises(ParseError, match="no data rows"):
        read_timestamped_table(write(tmp_path, HEADER), 4)
    with pytest.raises(ParseError, match=r"not UTF-8|NUL"):
        read_timestamped_table(write(tmp_path, b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe"), 4)


def test_allowed_column_counts(tmp_path: Path) -> None:
    p = write(tmp_path, "\n".join(ROWS) + "\n")
    assert read_timestamped_table(p, (7, 4)).n_columns == 4
    with pytest.raises(ParseError, match="expected 17 or 8 columns, found 4"):
        read_timestamped_table(p, (17, 8))


finite = st.floats(allow_nan=False, allow_infinity=False, width=64, min_value=-1e12, max_value=1e12)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    start=st.integers(0, 2**62),
    steps=st.lists(st.integers(1, 10**12), min_size=1, max_size=30),
    data=st.data(),
)
def test_property_round_trip(tmp_path: Path, start: int, steps: list[int], data: st.DataObject) -> None:
    ts = np.array([start, *list(start + np.cumsum(steps))], dtype=np.int64)
    if ts[-1] > 2**63 - 1 or np.any(ts < 0):
        return
    values = np.array(data.draw(st.lists(st.lists(finite, min_size=3, max_size=3), min_size=len(ts), max_size=len(ts))))
    p = tmp_path / "rt.csv"
    write_table(p, ("#t", "a", "b", "c"), ts, values, "%.17g")
    t = read_timestamped_table(p, 4)
    np.testing.assert_array_equal(t.timestamps, ts)
    np.testing.assert_array_equal(t.values, values)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.text(alphabet=st.sampled_from("0123456789,.-+eE#nai \t\r\x00x"), max_size=40), max_size=12))
def test_fuzz_only_typed_errors(tmp_path: Path, lines: list[str]) -> None:
    p = tmp_path / "fuzz.csv"
    p.write_text("\n".join(lines), encoding="utf-8")
    try:
        t = read_timestamped_table(p, 4)
    except DatasetError as e:
        assert str(e).startswith(str(p)) and "\n" not in str(e)
    else:
        assert t.values.shape == (t.timestamps.size, 3)
        assert np.all(np.isfinite(t.values)) and np.all(np.diff(t.timestamps) > 0)
