"""Tables as Markdown, CSV and LaTeX, from one list of rows (strings or numbers)."""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mono_slam.datasets.atomic import atomic_write_text

# one number format per kind of figure, in every table and report
KIND_FORMATS = {
    "rate": "{:,.0f}",  # steps/s, x real time: thousands separated, no decimals
    "fps": "{:,.1f}",  # frames per second
    "seconds": "{:.2f}",
    "metres": "{:.3f}",
    "percent": "{:.1%}",
}


def fmt_kind(x: Any, kind: str | None, digits: int = 4) -> str:
    """A cell of a known kind (:data:`KIND_FORMATS`); anything else as :func:`fmt` writes it."""
    if kind in KIND_FORMATS and isinstance(x, int | float) and not isinstance(x, bool):
        return KIND_FORMATS[kind].format(x)
    return fmt(x, digits)


def fmt(x: Any, digits: int = 4) -> str:
    """A table cell: None as '-', floats with ``digits`` decimals (large ones in %g)."""
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        if abs(x) < 1e5:
            return f"{x:.{digits}f}"
        return f"{x:,.0f}" if abs(x) < 1e9 else f"{x:.3g}"
    return str(x)


def markdown(header: Sequence[str], rows: Sequence[Sequence[Any]], caption: str = "", digits: int = 4) -> str:
    out = [f"**{caption}**", ""] if caption else []
    out.append("| " + " | ".join(header) + " |")
    out.append("|" + "|".join("---" for _ in header) + "|")
    out += ["| " + " | ".join(fmt(c, digits) for c in r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def latex(header: Sequence[str], rows: Sequence[Sequence[Any]], caption: str = "", digits: int = 4) -> str:
    def esc(s: str) -> str:
        return (
            s.replace("\\", "\\textbackslash{}")
            .replace("&", "\\&")
            .replace("%", "\\%")
            .replace("_", "\\_")
            .replace("#", "\\#")
        )

    lines = [
        "\\begin{table}[ht]",
        "\\centering",
        f"\\caption{{{esc(caption)}}}",
        "\\begin{tabular}{" + "l" + "r" * (len(header) - 1) + "}",
        "\\hline",
    ]
    lines.append(" & ".join(esc(h) for h in header) + " \\\\ \\hline")
    lines += [" & ".join(esc(fmt(c, digits)) for c in r) + " \\\\" for r in rows]
    lines += ["\\hline", "\\end{tabular}", "\\end{table}"]
    return "\n".join(lines) + "\n"


def csv_text(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows([[("" if c is None else c) for c in r] for r in rows])
    return buf.getvalue()


def write_table(
    folder: Path, name: str, header: Sequence[str], rows: Sequence[Sequence[Any]], caption: str, digits: int = 4
) -> str:
    """Write ``name``.md / .csv / .tex atomically; return the Markdown."""
    md = markdown(header, rows, caption, digits)
    atomic_write_text(folder / f"{name}.md", md)
    atomic_write_text(folder / f"{name}.csv", csv_text(header, rows))
    atomic_write_text(folder / f"{name}.tex", latex(header, rows, caption, digits))
    return md
