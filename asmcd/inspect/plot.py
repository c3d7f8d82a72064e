"""``asmcd plot``: one picture of a run, like the paper's figures 5-10.

Panels, sharing the time axis (seconds since the run's first cycle):

1. reference x_d and measured position x (mm), each move's start marked ``#n``;
2. their difference, the tracking error e = x - x_d in micrometres (the paper plots
   it the same way), with each move's max |e| written above it;
3. the valve command u and the spool position the valve reported (% of stroke);
4. one small panel per adaptive estimate (``p_m_hat``..., eq. 9), in its unit;

and a histogram of the loop's wake-up lateness. ``--move N`` and a time window zoom
in. matplotlib is an optional extra (``pip install 'asmcd[plot]'``); without it the
command says so. The figure is built on :class:`matplotlib.figure.Figure` directly
(no pyplot state, no display needed) and returned, so tests read its axes.

Long runs are drawn from a min/max envelope per horizontal pixel column (an hour at
1 kHz is 3.6 M points; the envelope keeps every peak and draws in a second).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from asmcd.inspect.errors import InspectError
from asmcd.inspect.summary import MoveSummary
from asmcd.telemetry.fileformat import TelemetryData

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

FloatArray = npt.NDArray[np.float64]

ENVELOPE_POINTS = 2000
"""Buckets of the min/max envelope a long series is drawn from."""

_MISSING = ("asmcd plot needs matplotlib, an optional extra: pip install 'asmcd[plot]' "
            "(or pip install matplotlib)")


def _figure_class() -> type[Figure]:
    try:
        from matplotlib.figure import Figure
    except ImportError as err:
        raise InspectError(_MISSING) from err
    return Figure


def envelope(t: FloatArray, y: FloatArray, points: int = ENVELOPE_POINTS
             ) -> tuple[FloatArray, FloatArray]:
    """Each of ``points`` equal time bins as its min and max (at most ``2 * points`` samples).

    Bins without rows (dropped rows, a gap in the files) break the line: a NaN is put
    where consecutive non-empty bins are not neighbours. ``t`` must be sorted.
    """
    span = float(t[-1] - t[0])
    if not span > 0.0:
        return t, y
    bins = np.minimum(((t - t[0]) * (points / span)).astype(np.int64), points - 1)
    starts = np.flatnonzero(np.diff(bins, prepend=-1))
    low = np.fmin.reduceat(y, starts)
    high = np.fmax.reduceat(y, starts)
    centre = t[0] + (bins[starts] + 0.5) * (span / points)
    t_out = np.repeat(centre, 2)
    y_out = np.empty(2 * len(starts))
    y_out[0::2] = low
    y_out[1::2] = high
    jumps = np.flatnonzero(np.diff(bins[starts]) > 1) + 1
    if jumps.size:
        t_out = np.insert(t_out, 2 * jumps, np.nan)
        y_out = np.insert(y_out, 2 * jumps, np.nan)
    return t_out, y_out


def _gaps_as_nan(t: FloatArray, y: FloatArray, rows: npt.NDArray[np.int64]
                 ) -> tuple[FloatArray, FloatArray]:
    """Break the line where rows are missing (dropped): a NaN before each gap's first row."""
    gaps = np.flatnonzero(np.diff(rows) > 1) + 1
    if not gaps.size:
        return t, y
    return np.insert(t, gaps, np.nan), np.insert(y, gaps, np.nan)


def _series(t: FloatArray, y: FloatArray, rows: npt.NDArray[np.int64]
            ) -> tuple[FloatArray, FloatArray]:
    if len(t) > 2 * ENVELOPE_POINTS:
        return envelope(t, y)
    return _gaps_as_nan(t, y, rows)


def plot_run(data: TelemetryData, *, rows: slice = slice(None), t0_s: float = 0.0,
             moves: Sequence[MoveSummary] = (), faults: Sequence[Mapping[str, Any]] = (),
             title: str = "") -> Figure:
    """The figure of ``rows`` of ``data`` (see the module docstring).

    ``moves`` (from the run's summary) are marked with their number and max |e|;
    ``faults`` (dicts with ``t_s`` and ``code``) with a red line.
    """
    figure_class = _figure_class()
    t_all = data.column("t_s")[rows]
    if not len(t_all):
        raise InspectError("no telemetry rows to plot")
    t = t_all - t0_s
    index = data.row_index[rows]
    params = [n for n in data.names if n.startswith("p_")]
    units = {c.name: c.unit for c in data.schema.columns}
    estimate_rows = math.ceil(len(params) / 3)
    heights = [2.2, 1.6, 1.3] + [0.9] * estimate_rows
    fig = figure_class(figsize=(12.0, 2.2 * sum(heights) / 1.6 + 1.0), layout="constrained")
    grid = fig.add_gridspec(len(heights), 12, height_ratios=heights)
    ax_pos = fig.add_subplot(grid[0, :])
    ax_err = fig.add_subplot(grid[1, :], sharex=ax_pos)
    ax_u = fig.add_subplot(grid[2, :9], sharex=ax_pos)
    ax_late = fig.add_subplot(grid[2, 9:])

    x_d = data.column("x_d_m")[rows] * 1e3
    x = data.column("x_m")[rows] * 1e3
    e = data.column("e_m")[rows] * 1e6
    ax_pos.plot(*_series(t, x_d, index), color="tab:blue", lw=1.2, label="reference x_d")
    ax_pos.plot(*_series(t, x, index), color="tab:red", lw=0.9, ls="--",
                label="measured x (position estimate)")
    ax_pos.set_ylabel("position (mm)")
    ax_pos.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncols=2, fontsize="small",
                  frameon=False)
    ax_pos.grid(True, alpha=0.3)

    ax_err.plot(*_series(t, e, index), color="tab:red", lw=0.8)
    ax_err.axhline(0.0, color="black", lw=0.5)
    ax_err.set_ylabel("error e = x - x_d (µm)")
    ax_err.grid(True, alpha=0.3)
    _mark_moves(ax_pos, ax_err, moves, t0_s, float(t[0]), float(t[-1]))
    _mark_faults((ax_pos, ax_err), faults, t0_s, float(t[0]), float(t[-1]))

    u = data.column("u")[rows] * 100.0
    spool = data.column("spool_actual")[rows] * 100.0
    ax_u.plot(*_series(t, u, index), color="tab:green", lw=0.8, label="command u")
    if np.isfinite(spool).any():
        ax_u.plot(*_series(t, spool, index), color="tab:gray", lw=0.8, alpha=0.8,
                  label="spool actual (valve)")
    ax_u.set_ylabel("valve (% stroke)")
    ax_u.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncols=2, fontsize="small",
                frameon=False)
    ax_u.grid(True, alpha=0.3)

    _lateness(ax_late, data.column("lateness_s")[rows])

    ax_u.set_xlabel("time since t0 (s)")
    for k, name in enumerate(params):
        ax = fig.add_subplot(grid[3 + k // 3, (k % 3) * 4:(k % 3) * 4 + 4], sharex=ax_pos)
        ax.plot(*_series(t, data.column(name)[rows], index), color="tab:purple", lw=0.9)
        unit = units.get(name, "")
        ax.set_ylabel(name[2:] + (f" ({unit})" if unit and unit != "1" else ""))
        ax.grid(True, alpha=0.3)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4), useOffset=False)
        if k // 3 == estimate_rows - 1:
            ax.set_xlabel("time since t0 (s)")
    fig.suptitle(title or f"run {data.header.get('run_id', '?')}")
    return fig


def _mark_faults(axes: Sequence[Axes], faults: Sequence[Mapping[str, Any]], t0_s: float,
                 t_lo: float, t_hi: float) -> None:
    for fault in faults:
        t_s = fault.get("t_s")
        if not isinstance(t_s, float) or not t_lo <= t_s - t0_s <= t_hi:
            continue
        for ax in axes:
            ax.axvline(t_s - t0_s, color="red", lw=1.2)
        axes[0].annotate(f"FAULT {fault.get('code', '')}", (t_s - t0_s, 0.5), color="red",
                         xycoords=("data", "axes fraction"), rotation=90, ha="right",
                         va="center", fontsize="small")


def _mark_moves(ax_pos: Axes, ax_err: Axes, moves: Sequence[MoveSummary], t0_s: float,
                t_lo: float, t_hi: float) -> None:
    width = max(t_hi - t_lo, 1e-9)
    for move in moves:
        start = move.t_start_s - t0_s
        end = move.t_end_s - t0_s
        if not (math.isfinite(start) and end >= t_lo and start <= t_hi):
            continue
        for ax in (ax_pos, ax_err):
            ax.axvline(max(start, t_lo), color="black", lw=0.5, alpha=0.4)
        shown = min(end, t_hi) - max(start, t_lo)
        if shown < 0.04 * width:
            continue  # too narrow to label readably
        middle = 0.5 * (max(start, t_lo) + min(end, t_hi))
        ax_pos.annotate(f"#{move.number}", (max(start, t_lo), 1.0),
                        xycoords=("data", "axes fraction"), fontsize="small",
                        xytext=(2, -10), textcoords="offset points")
        figures = move.figures
        ax_err.annotate(f"max {figures.max_abs_error_m * 1e6:.0f} µm", (middle, 1.0),
                        xycoords=("data", "axes fraction"), fontsize="x-small",
                        ha="center", va="bottom")


def _lateness(ax: Axes, lateness_s: FloatArray) -> None:
    late_us = lateness_s[np.isfinite(lateness_s)] * 1e6
    if late_us.size:
        high = float(late_us.max())
        counts, edges = np.histogram(late_us, bins=50,
                                     range=(min(0.0, float(late_us.min())), max(high, 1.0)))
        ax.stairs(counts, edges, fill=True, color="tab:orange")
        ax.set_yscale("log")
        p99 = float(np.percentile(late_us, 99))
        ax.set_title(f"lateness p99 {p99:.0f} µs, max {high:.0f} µs", fontsize="small")
        ax.locator_params(axis="x", nbins=4)
    ax.set_xlabel("loop lateness (µs)")
    ax.set_ylabel("cycles")
    ax.grid(True, alpha=0.3)


def save_figure(fig: Figure, path: str | Path, *, dpi: int = 110) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix: .png, .svg, .pdf)."""
    path = Path(path)
    try:
        fig.savefig(path, dpi=dpi)
    except (OSError, ValueError) as err:
        raise InspectError(f"{path}: cannot write the figure: {err}") from err
    return path


def axis_labels(fig: Figure) -> list[dict[str, Any]]:
    """Each axis's x and y labels and title (what a test or a reader checks)."""
    return [{"xlabel": ax.get_xlabel(), "ylabel": ax.get_ylabel(), "title": ax.get_title()}
            for ax in fig.axes]
