"""Thesis-style figures: vertically stacked time plots and magnified windows, written as image files.

Drawing uses matplotlib's non-interactive Agg backend through :class:`matplotlib.figure.Figure` objects
(never ``pyplot``'s global figure manager), so no window is ever opened and nothing accumulates in memory
over many figures.  Series longer than :data:`MAX_POINTS` are reduced for drawing only with a min/max
envelope per bucket, so spikes stay visible.

``panels`` for :func:`stacked` is a list of dicts::

    {"ylabel": "position [rad]",                   # units in the label
     "series": [("slave", x_s, None),              # (legend label, y array, style dict or None)
                ("master", x_m, {"linestyle": "--", "color": "k"})],
     "title": "position tracking"}                 # optional

The style dict is passed to ``Axes.plot`` (``color``, ``linestyle``, ``linewidth``, ``alpha``, ...).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, Sequence

import matplotlib

if "matplotlib.pyplot" not in sys.modules:
    matplotlib.use("Agg")  # before pyplot is ever imported: never a window

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["stacked", "magnified", "envelope", "MAX_POINTS", "DPI"]

#: Longest series drawn point by point; longer ones are min/max-decimated for drawing.
MAX_POINTS = 20_000
#: Resolution of written figures.
DPI = 110

_WIDTH_IN = 7.0
_PANEL_HEIGHT_IN = 2.1


def envelope(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Min/max envelope decimation: at most ``max_points`` points, keeping each bucket's extremes in
    time order (so single-sample spikes survive).  Shorter series are returned unchanged."""
    t = np.asarray(t)
    y = np.asarray(y)
    n = y.shape[0]
    if n <= max_points or max_points < 4:
        return t, y
    nb = max_points // 2
    b = -(-n // nb)  # bucket length (ceil)
    nb = -(-n // b)
    pad = nb * b - n
    yy = y.astype(float, copy=False)
    if pad:
        yy = np.concatenate([yy, np.full(pad, yy[-1])])
    blocks = yy.reshape(nb, b)
    with np.errstate(invalid="ignore"):
        imin = blocks.argmin(axis=1)
        imax = blocks.argmax(axis=1)
    base = np.arange(nb) * b
    lo = np.minimum(imin, imax) + base
    hi = np.maximum(imin, imax) + base
    idx = np.empty(2 * nb, dtype=np.int64)
    idx[0::2] = lo
    idx[1::2] = hi
    idx = np.minimum(idx, n - 1)
    return t[idx], y[idx]


def _window(t: np.ndarray, y: np.ndarray, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples inside [t0, t1] plus one on each side (so lines reach the axes' edges)."""
    i0 = max(int(np.searchsorted(t, t0, side="left")) - 1, 0)
    i1 = min(int(np.searchsorted(t, t1, side="right")) + 1, len(t))
    return t[i0:i1], y[i0:i1]


def _check_series(t: np.ndarray, label: Any, y: Any, where: str) -> np.ndarray:
    y = np.asarray(y, dtype=float)
    if y.ndim != 1 or y.shape[0] != t.shape[0]:
        raise ValueError(f"{where}: series {label!r} has shape {y.shape}, expected ({t.shape[0]},) like t")
    return y


def stacked(path: str | os.PathLike, t: Sequence[float] | np.ndarray, panels: list[dict],
            title: str | None = None, magnify: tuple[float, float] | None = None) -> Path:
    """Write vertically stacked panels sharing the time axis (time in seconds) and return the path.

    ``magnify=(t0, t1)`` restricts every panel to that time window (drawn at full resolution inside the
    window, y limits fitted to the data shown).  The file type follows the suffix (``.png``, ``.svg``,
    ``.pdf``); missing parent folders are created.
    """
    path = Path(path)
    t = np.asarray(t, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"{path.name}: t must be one-dimensional, got shape {t.shape}")
    if not panels:
        raise ValueError(f"{path.name}: no panels to draw")
    if magnify is not None:
        t0, t1 = float(magnify[0]), float(magnify[1])
        if not t1 > t0:
            raise ValueError(f"{path.name}: magnify window must have t1 > t0, got ({t0}, {t1})")

    fig = Figure(figsize=(_WIDTH_IN, _PANEL_HEIGHT_IN * len(panels) + 0.7), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for k, (ax, panel) in enumerate(zip(axes, panels)):
        where = f"{path.name} panel {k}"
        labelled = False
        for entry in panel.get("series", ()):
            if len(entry) == 2:
                label, y = entry
                style = None
            else:
                label, y, style = entry
            y = _check_series(t, label, y, where)
            tt, yy = (t, y) if magnify is None else _window(t, y, t0, t1)
            tt, yy = envelope(tt, yy)
            kw = {"linewidth": 1.0}
            kw.update(style or {})
            if label:
                kw.setdefault("label", str(label))
                labelled = True
            ax.plot(tt, yy, **kw)
        ax.set_ylabel(panel.get("ylabel", ""))
        if panel.get("title"):
            ax.set_title(panel["title"], fontsize="medium")
        ax.grid(True, linewidth=0.4, alpha=0.6)
        if labelled:
            ax.legend(loc="best", fontsize="small", framealpha=0.8)
    axes[-1].set_xlabel("time [s]")
    if magnify is not None:
        axes[-1].set_xlim(t0, t1)
        for ax in axes:
            ax.relim(visible_only=True)
            ax.autoscale(axis="y")
    elif t.size:
        axes[-1].set_xlim(float(t[0]), float(t[-1]))
    if title:
        fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(path, dpi=DPI)
    finally:
        fig.clear()
    return path


def magnified(path: str | os.PathLike, t: Sequence[float] | np.ndarray, series: list, t0: float, t1: float,
              ylabel: str, title: str | None = None) -> Path:
    """One panel of ``series`` (``(label, y, style)`` tuples) over the window ``[t0, t1]`` seconds."""
    return stacked(path, t, [{"ylabel": ylabel, "series": series}], title=title, magnify=(t0, t1))
