"""Reusable plot functions: each draws on a given matplotlib Axes; ``save`` writes a PNG atomically."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from mono_slam.datasets.atomic import follow_umask

COLORS = {
    "ekf": "tab:blue",
    "svsf": "tab:orange",
    "svsf-ekf": "tab:green",
    "asvsf": "tab:red",
    "fixed-lag": "tab:purple",
    "truth": "black",
}


def scale_vs_time(
    ax: Axes,
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    labels: Mapping[str, str],
    truth: tuple[np.ndarray, np.ndarray] | None = None,
    truth_label: str = "true scale",
    zoom_after_s: float | None = None,
) -> None:
    """Scale histories (and the reference); ``zoom_after_s`` fits the y axis to what the
    curves do after that time, so an initial transient does not flatten the rest."""
    for name, (t, lam) in curves.items():
        ax.plot(t, lam, color=COLORS.get(name), lw=1.2, label=labels.get(name, name))
    if zoom_after_s is not None:
        late = [lam[t >= zoom_after_s] for t, lam in curves.values()]
        if truth is not None:
            late.append(np.asarray(truth[1]))
        vals = np.concatenate([v for v in late if v.size]) if any(v.size for v in late) else np.zeros(0)
        if vals.size:
            lo, hi = float(vals.min()), float(vals.max())
            pad = 0.15 * max(hi - lo, 0.02 * abs(hi))
            ax.set_ylim(lo - pad, hi + pad)
    if truth is not None:
        ax.plot(truth[0], truth[1], color="black", lw=1.0, ls="--", label=truth_label)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("scale $\\lambda$")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


READING_STYLE = {"": "-", "literal": "--", "pi-weighted": ":"}  # line style per reading of a filter


def curves_vs_x(
    ax: Axes,
    x: np.ndarray,
    ys: Mapping[str, np.ndarray],
    labels: Mapping[str, str],
    xlabel: str,
    ylabel: str,
    hline: float | None = None,
) -> None:
    for name, y in ys.items():  # a second reading of a filter ("svsf:literal") in its filter's colour
        base, reading = name.partition(":")[::2]
        ax.plot(x, y, marker="x" if reading else "o", ms=3, ls=READING_STYLE.get(reading, "--"),
                color=COLORS.get(base), label=labels.get(name, name))  # fmt: skip
    if hline is not None:
        ax.axhline(hline, color="grey", ls=":", lw=1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def top_view(ax: Axes, trajectories: Mapping[str, np.ndarray], labels: Mapping[str, str]) -> None:
    for name, p in trajectories.items():
        ax.plot(
            p[:, 0], p[:, 1], color=COLORS.get(name), lw=1.0 if name != "truth" else 1.6, label=labels.get(name, name)
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def trajectories_3d(ax: Axes, trajectories: Mapping[str, np.ndarray], labels: Mapping[str, str]) -> None:
    """On an Axes created with ``projection="3d"``."""
    for name, p in trajectories.items():
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=COLORS.get(name), lw=1.0 if name != "truth" else 1.6,
                label=labels.get(name, name))  # fmt: skip
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")  # type: ignore[attr-defined]
    ax.legend(fontsize=8)


def figure(width: float = 7.0, height: float = 4.0, projection: str | None = None) -> tuple[Figure, Axes]:
    if projection:
        fig = plt.figure(figsize=(width, height), dpi=110)
        return fig, fig.add_subplot(projection=projection)
    fig, ax = plt.subplots(figsize=(width, height), dpi=110)
    return fig, ax


def save(fig: Figure, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        fig.tight_layout()
        fig.savefig(tmp, format="png")
        follow_umask(tmp)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)


def ate_figures(ev: Any, folder: Path) -> list[Path]:
    """An :class:`eval.metrics.Evaluation`'s top view and position error over time."""
    fig, ax = figure(6, 6)
    top_view(ax, {"truth": ev.ref[:, :3, 3], "est": ev.est_aligned[:, :3, 3]},
             {"truth": "reference", "est": f"estimate ({ev.alignment})"})  # fmt: skip
    save(fig, folder / "top_view.png")
    fig, ax = figure()
    ax.plot((ev.t_ns - ev.t_ns[0]) * 1e-9, ev.errors, lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"position error after {ev.alignment} (m)")
    ax.grid(alpha=0.3)
    save(fig, folder / "error_over_time.png")
    return [folder / "top_view.png", folder / "error_over_time.png"]
