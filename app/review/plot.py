"""The report figure of ``rada compare LOG --plot FILE.png|FILE.svg`` (matplotlib, no display).

The kind of figure of the thesis's model validation (chapters 5.5 and 6.3): one column per
axis, x then y; the top row the velocity and its reference [m/s], the bottom row the mast's
angle on that axis [deg] (pitch theta for x, roll phi for y, ``docs/conventions.md``), the
real run against the shadow simulation (solid orange against dashed blue, the recordings'
colours), every axis labelled with its unit. With several runs each run has its colour (real
solid, simulated dashed). Times are session times ``t - t0`` [s].
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from app.outfiles import replaced
from rada_model.names import AXIS_COLUMNS

FORMATS = (".png", ".svg")
"""The figure formats, by the extension of ``--plot``."""
DEFAULT_SIZE_IN = (10.0, 6.0)
"""Width and height of the figure [in] (``--plot-size``)."""
DEFAULT_DPI = 150
"""Pixels per inch of a PNG (``--plot-dpi``); an SVG is 72 pt per inch whatever the dpi."""
COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2",
          "#17becf")
REF_COLOR = "#555555"
REAL_COLOR, SIM_COLOR = "#ff7f0e", "#1f77b4"
"""One run: the robot orange, the simulation blue (the recordings' colours)."""


def parse_size(text: str) -> tuple[float, float]:
    """``WxH`` in inches (``10x6``, ``7.5x4``) as (width, height).

    Raises
    ------
    ValueError
        Not two positive numbers separated by ``x``, or a side over 100 in.
    """
    m = re.fullmatch(r"\s*(\d+(?:\.\d*)?|\.\d+)\s*[xX]\s*(\d+(?:\.\d*)?|\.\d+)\s*", text)
    if not m:
        raise ValueError(f"--plot-size {text!r}: expected WxH in inches, e.g. 10x6")
    w, h = float(m.group(1)), float(m.group(2))
    if not (0 < w <= 100 and 0 < h <= 100):
        raise ValueError(f"--plot-size {text!r}: each side must be more than 0 and at most "
                         "100 in")
    return w, h


def check_target(path: str | os.PathLike) -> str:
    """The figure's format ('.png' or '.svg') if ``path`` can be written, else ``ValueError``."""
    target = os.fspath(path)
    fmt = Path(target).suffix.lower()
    if fmt not in FORMATS:
        raise ValueError(f"--plot {target}: unknown figure format {fmt or '(no extension)'!r}; "
                         "expected .png or .svg")
    d = os.path.dirname(os.path.abspath(target))
    if not os.path.isdir(d):
        raise ValueError(f"--plot {target}: directory {d} does not exist")
    if os.path.isdir(target):
        raise ValueError(f"--plot {target}: it is a directory")
    return fmt


def plot_comparison(results: Sequence, labels: Sequence[str], path: str | os.PathLike,
                    size_in: tuple[float, float] = DEFAULT_SIZE_IN, dpi: int = DEFAULT_DPI,
                    title: str | None = None) -> str:
    """Draw the real runs of ``results`` against their simulations and write the figure.

    Parameters
    ----------
    results : sequence of app.review.compare.CompareResult
        One per run.
    labels : sequence of str
        The runs' names in the legend (a single run's legend says only real and simulated).
    path : str or PathLike
        ``.png`` or ``.svg``; written to a temporary file beside it, then renamed.
    size_in : (float, float)
        Width and height [in]: a PNG is ``round(w * dpi) x round(h * dpi)`` pixels, an SVG
        ``72 w x 72 h`` pt.
    dpi : int
        PNG pixels per inch.
    title : str, optional
        The figure's title (default: the runs, controller and model).

    Returns
    -------
    str
        The file written.

    Raises
    ------
    ValueError
        Unknown format, a file that cannot be written.
    """
    import matplotlib
    matplotlib.use("Agg", force=True)  # never a window: works without a display
    from matplotlib.figure import Figure

    target = os.fspath(path)
    fmt = check_target(target)
    fig = Figure(figsize=size_in, dpi=dpi, layout="constrained")
    axes = fig.subplots(2, 2, sharex="col", squeeze=False)
    several = len(results) > 1
    for col, axis in enumerate(("x", "y")):
        vcol, acol = AXIS_COLUMNS[axis]
        top, bottom = axes[0][col], axes[1][col]
        for i, (res, label) in enumerate(zip(results, labels, strict=False)):
            color = COLORS[i % len(COLORS)]
            real_c, sim_c = (color, color) if several else (REAL_COLOR, SIM_COLOR)
            t = np.asarray(res.log.sim_time)
            who = f"{label}: " if several else ""
            top.plot(t, res.log.y[:, vcol], color=real_c, lw=1.4, label=f"{who}real")
            top.plot(t, res.sim.y[:, vcol], color=sim_c, lw=1.2, ls="--",
                     label=f"{who}simulated")
            top.step(t, res.log.refs[:, vcol], where="post", color=REF_COLOR, lw=0.9, ls=":",
                     label=f"{who}reference" if several or i == 0 else None)
            bottom.plot(t, np.degrees(res.log.y[:, acol]), color=real_c, lw=1.4,
                        label=f"{who}real")
            bottom.plot(t, np.degrees(res.sim.y[:, acol]), color=sim_c, lw=1.2, ls="--",
                        label=f"{who}simulated")
        angle = "pitch $\\theta$" if axis == "x" else "roll $\\phi$"
        speed = "$\\dot{x}$" if axis == "x" else "$\\dot{y}$"
        top.set_title(f"{axis} axis: velocity {speed} and reference")
        top.set_ylabel(f"{speed} [m/s]")
        bottom.set_title(f"{axis} axis: pendulum angle, {angle}")
        bottom.set_ylabel(f"{angle} [deg]")
        bottom.set_xlabel("time t - t0 [s]")
        for ax in (top, bottom):
            ax.grid(True, lw=0.4, alpha=0.6)
            ax.legend(fontsize="small", loc="best")
    if title is None:
        first = results[0]
        runs = ", ".join(labels) if several else Path(first.log.source).name or "log"
        title = (f"{runs}: real against simulated ({first.controller}, model {first.params}"
                 + (f", plant {first.profile}" if first.profile else "") + ")")
    fig.suptitle(title)
    with replaced(target, suffix=fmt) as tmp, \
            matplotlib.rc_context({"svg.fonttype": "none"}):  # SVG text stays text
        fig.savefig(tmp, format=fmt[1:], dpi=dpi)
    return target


def pixel_size(size_in: tuple[float, float], dpi: int) -> tuple[int, int]:
    """The pixel size of a PNG of ``size_in`` inches at ``dpi``."""
    return (int(math.floor(size_in[0] * dpi + 0.5)), int(math.floor(size_in[1] * dpi + 0.5)))
