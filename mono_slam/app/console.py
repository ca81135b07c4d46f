"""What the command line shows: progress bars and rich tables, from library results."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from mono_slam.eval.tables import fmt

console = Console()
err_console = Console(stderr=True)


def progress_bar() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeRemainingColumn(),
        console=err_console,
        transient=False,
    )


def frames_task(bar: Progress, description: str) -> Callable[..., None]:
    """A task on ``bar`` and its updater ``(done, total, extra="")`` showing frames/s since
    the task began (and ``extra`` after it)."""
    task = bar.add_task(description, total=None, rate="")
    t0 = time.perf_counter()

    def update(done: int, total: int, extra: str = "") -> None:
        fps = done / max(time.perf_counter() - t0, 1e-9)
        bar.update(task, completed=done, total=total, rate=f"{fps:.1f} frames/s" + (f", {extra}" if extra else ""))

    return update


def rows_table(title: str, header: Sequence[str], rows: Sequence[Sequence[Any]], digits: int = 4) -> Table:
    """A table whose first column is left-aligned and the others right-aligned numbers."""
    t = Table(title=escape(title), title_justify="left")
    for k, col in enumerate(header):
        t.add_column(escape(col), justify="left" if k == 0 else "right", overflow="fold", no_wrap=k == 0)
    for r in rows:
        t.add_row(*(escape(fmt(c, digits)) for c in r))
    return t


def info_table(info: dict[str, Any]) -> Table:
    """One row per sensor of ``Sequence.describe()``: rows, time span, rate, what is unusual."""
    t = Table(title=escape(f"{info['name']}  ({info['format']}: {info['path']})"), title_justify="left")
    for col in ("sensor", "rows", "span", "rate", "notes"):
        t.add_column(col, overflow="fold")

    def gaps(x: dict[str, Any]) -> str:
        return f", {x['gaps']} gaps (max {x['max_gap_s']:.3f} s)" if x.get("gaps") else ""

    def span(x: dict[str, Any]) -> str:
        return f"{fmt(x['duration_s'], 2)} s"

    def rate(x: dict[str, Any]) -> str:
        return f"{fmt(x['rate_hz'], 1)} Hz"

    if "cam0" in info:
        c = info["cam0"]
        notes = f"{c['resolution'][0]}x{c['resolution'][1]}, {c['frames_on_disk']} images on disk"
        if c["missing_images"]:
            notes += f", [yellow]{c['missing_images']} listed but missing[/]"
        t.add_row("cam0", str(c["frames"]), span(c), rate(c), notes + gaps(c))
    else:
        t.add_row("cam0", "-", "-", "-", "[yellow]absent[/]")
    if "imu0" in info:
        s = info["imu0"]
        t.add_row("imu0", str(s["samples"]), span(s), rate(s), gaps(s)[2:])
    else:
        t.add_row("imu0", "-", "-", "-", "[yellow]absent[/]")
    extra = [info[k] for k in ("vicon0", "leica0") if k in info]
    for g in [info["groundtruth"], *extra]:
        if not g.get("kind"):
            t.add_row("ground truth", "-", "-", "-", "[yellow]absent[/]")
            continue
        notes = (f"{g['columns']} columns, " if "columns" in g else "") + f"{g['path_length_m']:.1f} m path"
        if g.get("starts_after_first_frame_s"):
            notes += f", starts {g['starts_after_first_frame_s']:.2f} s after the first frame"
        t.add_row(g["kind"], str(g["samples"]), span(g), rate(g), notes + gaps(g))
    return t
