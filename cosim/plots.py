"""Figures 4 and 5 of the paper from a co-simulation results CSV.

The results file has one row per communication point k T and a header naming its columns
(SI units: m, rad, N for the throttle u; ``tau_psi``, ``tau_theta``, ``tau_phi`` are the new
inputs tau~ of (16) in rad/s^2).  Columns other than :data:`REQUIRED_COLUMNS` are read but
not plotted.

- :func:`figure4`: position (x, y, z) and orientation (psi, theta, phi), measured solid and
  desired dotted, as the paper's figure 4;
- :func:`figure5`: the control inputs u, tau~_psi, tau~_theta, tau~_phi, as its figure 5;
- :func:`write_figures`: both, from a CSV, into a folder.

matplotlib is imported inside the functions only (it is a heavy import and the command line
must start fast), and figures are drawn on the non-interactive Agg canvas without touching
pyplot's global state, so this works headless and inside other matplotlib programs.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .figure_job import REQUIRED_COLUMNS  # the columns plotted

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: figure sizes [in] and resolution [dpi]: figure 4 is 800 x 1000 px, figure 5 800 x 800 px
FIG4_SIZE = (8.0, 10.0)
FIG5_SIZE = (8.0, 8.0)
DPI = 100

# (column, reference column or None for a zero reference, y label)
_FIG4_ROWS: tuple[tuple[str, str | None, str], ...] = (
    ("x", "x_ref", "x [m]"),
    ("y", "y_ref", "y [m]"),
    ("z", "z_ref", "z [m]"),
    ("psi", "psi_ref", "ψ [rad]"),
    ("theta", None, "θ [rad]"),
    ("phi", None, "φ [rad]"),
)

# (column, saturation key or None, y label, panel name)
_FIG5_ROWS: tuple[tuple[str, str | None, str, str], ...] = (
    ("u", None, "u [N]", "throttle"),
    ("tau_psi", "psi", "τ\u0303ψ [rad/s²]", "yaw"),
    ("tau_theta", "theta", "τ\u0303θ [rad/s²]", "pitch"),
    ("tau_phi", "phi", "τ\u0303φ [rad/s²]", "roll"),
)

_FIG4_CAPTION = "Position and orientation (dotted: desired)"
_FIG5_CAPTION = "Control inputs (throttle, yaw, pitch, roll)"

Results = Mapping[str, np.ndarray]


# --------------------------------------------------------------------------- reading


def _parse(text: str, column: str, line: int) -> float:
    text = text.strip()
    if text == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"line {line}, column {column!r}: not a number: {text!r}") from None


def read_results(path: str | Path,
                 required: tuple[str, ...] = REQUIRED_COLUMNS) -> dict[str, np.ndarray]:
    """Read a results CSV into ``{column: float array}``, one entry per header column.

    Raises ValueError if the file has no header, if a column of ``required`` is missing (the
    message names it), if a header name repeats or if a value is not a number.  Empty cells
    read as NaN.  A last row cut short (a run killed while writing) is dropped; a short row
    anywhere else is an error.  A file with only a header gives empty arrays.
    """
    path = Path(path)
    with path.open(newline="") as f:
        rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"{path}: empty results file, no header")
    header = [h.strip() for h in rows[0]]
    seen: set[str] = set()
    for name in header:
        if name in seen:
            raise ValueError(f"{path}: column {name!r} appears twice in the header")
        seen.add(name)
    missing = [c for c in required if c not in seen]
    if missing:
        raise ValueError(f"{path}: missing required column(s): {', '.join(missing)}")

    body = rows[1:]
    if body and len(body[-1]) < len(header):
        body = body[:-1]                      # the last line of an interrupted run
    data = np.empty((len(body), len(header)))
    for i, row in enumerate(body):
        if len(row) != len(header):
            raise ValueError(f"{path}, line {i + 2}: {len(row)} fields, "
                             f"the header has {len(header)}")
        data[i] = [_parse(v, header[j], i + 2) for j, v in enumerate(row)]
    return {name: data[:, j].copy() for j, name in enumerate(header)}


def _check(results: Results, columns: list[str]) -> int:
    """Check that ``results`` has ``columns`` of one common length; return that length."""
    missing = [c for c in columns if c not in results]
    if missing:
        raise ValueError(f"missing required column(s): {', '.join(missing)}")
    lengths = {c: np.shape(results[c]) for c in columns}
    n = lengths[columns[0]]
    if len(n) != 1 or any(s != n for s in lengths.values()):
        raise ValueError(f"columns must be 1-D arrays of one length, got {lengths}")
    return n[0]


# --------------------------------------------------------------------------- drawing

#: fixed layouts (fractions of the figure): no layout engine runs at save time, so a figure
#: costs one draw; the margins fit the labels below (tick labels of up to 6 characters)
_FIG4_LAYOUT = {"left": 0.13, "right": 0.97, "top": 0.94, "bottom": 0.09, "hspace": 0.12}
_FIG5_LAYOUT = {"left": 0.13, "right": 0.97, "top": 0.92, "bottom": 0.11, "hspace": 0.28}
_YLABEL_X = -0.11  # y labels aligned at this x (axes fraction) in every panel
#: PNG compression: zlib level 1 writes a plot's flat colours at about the size of the
#: default level 6, several times faster
_PNG = {"compress_level": 1}

#: fig. 5: a stripe per saturation level at the bottom of the pitch and roll panels,
#: drawn over the intervals [t_k, t_k+1) in which that level is active (sat{i}_{axis} = 1)
_SAT_STRIPE = 0.045  # height of a stripe (axes fraction)
_SAT_COLORS = ("#b2182b", "#ef8a62", "#67a9cf", "#2166ac")


def preload() -> None:
    """Import what drawing needs and load the text font (a process that draws later does
    this while it waits for its data)."""
    from matplotlib import font_manager
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: F401
    from matplotlib.figure import Figure  # noqa: F401
    from matplotlib.ticker import MaxNLocator  # noqa: F401

    font_manager.get_font(font_manager.findfont(font_manager.FontProperties()))


def _agg_figure(size: tuple[float, float]) -> Figure:
    """A figure on its own Agg canvas (no pyplot state, no layout engine)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


#: the grid lines (both axes, every panel)
_GRID = {"linewidth": 0.5, "alpha": 0.4}


def _new_figure(size: tuple[float, float], nrows: int, layout: Mapping[str, float]):
    """Stacked panels sharing the time axis. Only the bottom panel's time axis has ticks
    (a tick is five artists, and a figure's ticks were most of its drawing): the panels
    above it get the same time grid and tick marks as one line each, in :func:`_finish`."""
    from matplotlib.axis import Ticker
    from matplotlib.ticker import MaxNLocator, NullFormatter, NullLocator

    fig = _agg_figure(size)
    axes = fig.subplots(nrows, 1, sharex=True, squeeze=False, gridspec_kw=layout)[:, 0]
    for ax in axes:
        ax.grid(True, **_GRID)
        ax.yaxis.set_major_locator(MaxNLocator(4))  # few ticks: each is five artists
        ax.yaxis.set_label_coords(_YLABEL_X, 0.5)
    for ax in axes[:-1]:  # a ticker of its own (sharex shares one), without ticks
        ax.xaxis.major = Ticker()
        ax.xaxis.set_major_locator(NullLocator())
        ax.xaxis.set_major_formatter(NullFormatter())
    axes[-1].xaxis.set_major_locator(MaxNLocator(8))
    axes[-1].set_xlabel("t [s]")
    return fig, axes


def _in_view(locs, lim) -> list[float]:
    """The tick locations within the axis's limits (to a 1e-10 of their span)."""
    lo, hi = sorted(lim)
    eps = 1e-10 * (hi - lo)
    return [v for v in locs if lo - eps <= v <= hi + eps]


def _tick_lines(ax, locs, which: str, name: str) -> None:
    """Ticks at ``locs`` on ax's x or y axis (``which``) as two artists: one grid line
    through them all (the grid's style) and one line of their tick marks along the
    axes' bottom or left edge, both in the axes where the axis would draw them (zorder
    1.5: above the axes' face, under the data's lines, the spines and the titles), the
    marks outside the axes and not clipped; gids "<name> grid", "<name> ticks"."""
    import matplotlib as mpl
    from matplotlib.lines import TICKDOWN, TICKLEFT, Line2D

    rc = mpl.rcParams
    locs = np.asarray(locs, dtype=float)
    along, across = np.repeat(locs, 3), np.tile([0.0, 1.0, np.nan], locs.size)
    edge = np.zeros_like(locs)
    if which == "x":
        tr, grid, marks, marker = ax.get_xaxis_transform(), (along, across), (locs, edge), \
            TICKDOWN
    else:
        tr, grid, marks, marker = ax.get_yaxis_transform(), (across, along), (edge, locs), \
            TICKLEFT
    ax.add_artist(Line2D(*grid, transform=tr, color=rc["grid.color"],
                         linestyle=rc["grid.linestyle"], zorder=1.5, gid=f"{name} grid",
                         **_GRID))
    ax.add_artist(Line2D(*marks, transform=tr, linestyle="None", marker=marker,
                         markersize=rc[f"{which}tick.major.size"],
                         markeredgewidth=rc[f"{which}tick.major.width"],
                         color=rc[f"{which}tick.color"], gid=f"{name} ticks", zorder=1.5,
                         clip_on=False))


def _time_grid(axes) -> None:
    """The bottom panel's time ticks as a grid line and tick marks in the panels above it
    (:func:`_tick_lines`). The PNGs are pixel for pixel those of matplotlib's own shared
    time axis, which the tests check."""
    bottom = axes[-1]
    locs = _in_view(bottom.xaxis.get_majorticklocs(), bottom.get_xlim())
    if not locs:
        return
    for ax in axes[:-1]:
        _tick_lines(ax, locs, "x", "time")


def _value_ticks(fig, ax) -> None:
    """The y axis's ticks, as matplotlib would draw them, made of one grid line, one line
    of tick marks (:func:`_tick_lines`) and a text per label, instead of five artists per
    tick (matplotlib builds a tick of two marks, a grid line and two labels; the y ticks
    were about a third of a figure's drawing). The ticks are those of the axis's locator
    and formatter at the axes' final limits, placed as matplotlib places them (the labels
    ``size + pad`` points left of the axes, the formatter's offset, if any, above the
    axes' top left); the PNGs are pixel for pixel those that matplotlib's own ticks draw,
    which the tests check. Called once the axes' data and limits are final."""
    import matplotlib as mpl
    from matplotlib.text import Text
    from matplotlib.ticker import NullFormatter, NullLocator
    from matplotlib.transforms import offset_copy

    yaxis = ax.yaxis
    locs = _in_view(yaxis.get_majorticklocs(), ax.get_ylim())
    formatter = yaxis.get_major_formatter()
    labels = formatter.format_ticks(locs)
    offset = formatter.get_offset() if locs else ""
    yaxis.set_major_locator(NullLocator())
    yaxis.set_major_formatter(NullFormatter())
    if not locs:
        return
    _tick_lines(ax, locs, "y", "value")
    rc = mpl.rcParams
    # drawn as the tick marks are (zorder 1.5, not clipped)
    text = {"fontsize": rc["ytick.labelsize"], "color": rc["ytick.color"], "zorder": 1.5,
            "clip_on": False}
    at = offset_copy(ax.get_yaxis_transform(), fig=fig,
                     x=-(rc["ytick.major.size"] + rc["ytick.major.pad"]), units="points")
    for y, label in zip(locs, labels, strict=True):
        ax.add_artist(Text(0.0, y, label, transform=at, ha="right", va="center_baseline",
                           gid="tick label", **text))
    if offset:
        ax.add_artist(Text(0.0, 1.0, offset, ha="left", va="baseline",
                           transform=offset_copy(ax.transAxes, fig=fig, y=3, units="points"),
                           gid="offset", **text))


def _finish(fig, axes, t, n: int, title: str) -> None:
    """Title and time range; "no data" for an empty run; the y ticks (_value_ticks)."""
    if n == 0:
        _no_data(fig, axes)
        title += " - no data"
    elif n > 1 and t[-1] > t[0]:
        axes[0].set_xlim(t[0], t[-1])
    _time_grid(axes)
    for ax in axes:
        _value_ticks(fig, ax)
    fig.suptitle(title, y=0.985)


def _no_data(fig, axes) -> None:
    for ax in axes:
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center",
                fontsize=14, color="0.5")
        ax.set_xlim(0.0, 1.0)
        ax.set_yticks([])


def _title(title: str | None, caption: str) -> str:
    return caption if not title else f"{title}: {caption[0].lower()}{caption[1:]}"


def build_figure4(results: Results, title: str | None = None) -> Figure:
    """The paper's figure 4 as a matplotlib Figure (on an Agg canvas), not saved.

    Six stacked axes sharing the time axis: x, y, z [m], psi, theta, phi [rad]; in each the
    measured value is the solid line labelled "measured" and the reference the dotted line
    labelled "reference" (x_ref, y_ref, z_ref, psi_ref; zero for theta and phi).
    """
    columns = ["time"] + [c for c, _, _ in _FIG4_ROWS] + [r for _, r, _ in _FIG4_ROWS if r]
    n = _check(results, columns)
    fig, axes = _new_figure(FIG4_SIZE, len(_FIG4_ROWS), _FIG4_LAYOUT)
    t = np.asarray(results["time"], dtype=float)
    marker = "." if n == 1 else None
    for ax, (col, ref, label) in zip(axes, _FIG4_ROWS, strict=True):
        ax.set_label(col)
        ax.set_ylabel(label)
        if n == 0:
            continue
        ref_data = (np.asarray(results[ref], dtype=float) if ref
                    else np.zeros_like(t))
        ax.plot(t, np.asarray(results[col], dtype=float), "-", color="C0", linewidth=1.2,
                marker=marker, label="measured", gid=f"{col}:measured")
        ax.plot(t, ref_data, ":", color="C3", linewidth=1.5, marker=marker,
                label="reference", gid=f"{col}:reference")
    _finish(fig, axes, t, n, _title(title, _FIG4_CAPTION))
    if n:
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=2, frameon=False,
                   bbox_to_anchor=(0.5, 0.0))
    return fig


def _saturation_levels(saturation: Mapping[str, float] | None) -> dict[str, float]:
    if not saturation:
        return {}
    allowed = {key for _, key, _, _ in _FIG5_ROWS if key}
    unknown = sorted(set(saturation) - allowed)
    if unknown:
        raise ValueError(f"unknown saturation key(s) {unknown}; use {sorted(allowed)}")
    levels = {}
    for key, value in saturation.items():
        level = float(value)
        if not math.isfinite(level) or level <= 0.0:
            raise ValueError(f"saturation level {key!r} must be finite and > 0, got {value!r}")
        levels[key] = level
    return levels


def active_intervals(t: np.ndarray, active: np.ndarray) -> list[tuple[float, float]]:
    """(start, width) of each maximal run of samples with ``active`` set (> 0.5), each
    sample k standing for [t_k, t_k+1) (the last one for one median step)."""
    t = np.asarray(t, dtype=float)
    on = np.asarray(active, dtype=float) > 0.5
    if t.size == 0 or not on.any():
        return []
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    edges = np.append(t, t[-1] + dt)
    d = np.diff(np.concatenate(([0], on.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return [(float(edges[s]), float(edges[e] - edges[s])) for s, e in
            zip(starts, ends, strict=True)]


def build_figure5(results: Results, title: str | None = None,
                  saturation: Mapping[str, float] | None = None) -> Figure:
    """The paper's figure 5 as a matplotlib Figure (on an Agg canvas), not saved.

    Four stacked axes sharing the time axis: throttle u [N] and the yaw, pitch and roll
    inputs tau~_psi, tau~_theta, tau~_phi [rad/s^2] of (16), each a solid line labelled
    "input".  ``saturation``, e.g. ``{"theta": M_theta1, "phi": M_phi1}``, draws the bound
    +-M of that input as thin dashed lines labelled "saturation".  Where ``results`` has
    the columns ``sat1_theta`` ... ``sat4_phi`` (1 while that level of (61), (66) is
    active), the pitch and roll panels show, as a stripe per level along their bottom, the
    intervals in which each level is active.
    """
    levels = _saturation_levels(saturation)
    columns = ["time"] + [c for c, _, _, _ in _FIG5_ROWS]
    n = _check(results, columns)
    fig, axes = _new_figure(FIG5_SIZE, len(_FIG5_ROWS), _FIG5_LAYOUT)
    t = np.asarray(results["time"], dtype=float)
    marker = "." if n == 1 else None
    legend: dict[str, object] = {}
    for ax, (col, key, label, name) in zip(axes, _FIG5_ROWS, strict=True):
        ax.set_label(col)
        ax.set_ylabel(label)
        # an explicit y: no search for the axes' extent at draw time
        ax.set_title(name, loc="left", fontsize="medium", y=1.0, pad=3)
        if n == 0:
            continue
        ax.plot(t, np.asarray(results[col], dtype=float), "-", color="C0", linewidth=1.2,
                marker=marker, label="input", gid=f"{col}:input")
        if key in levels:
            m = levels[key]
            for sign in (1.0, -1.0):
                (ln,) = ax.plot((0, 1), (sign * m, sign * m), "--", linewidth=0.8,
                                color="0.35", transform=ax.get_yaxis_transform(),
                                gid=f"{col}:saturation")
            legend.setdefault("saturation ±M1", ln)
        for i in range(1, 5):
            flags = results.get(f"sat{i}_{key}") if key in ("theta", "phi") else None
            if flags is None or len(flags) != n:
                continue
            spans = active_intervals(t, flags)
            if not spans:
                continue
            bars = ax.broken_barh(spans, ((i - 1) * _SAT_STRIPE, 0.8 * _SAT_STRIPE),
                                  transform=ax.get_xaxis_transform(),
                                  facecolors=_SAT_COLORS[i - 1], gid=f"{col}:sat{i}")
            legend.setdefault(f"level {i} active", bars)
    _finish(fig, axes, t, n, _title(title, _FIG5_CAPTION))
    if legend:
        fig.legend(list(legend.values()), list(legend), loc="lower center", frameon=False,
                   ncol=len(legend), fontsize="small", bbox_to_anchor=(0.5, 0.0))
    return fig


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, format="png", pil_kwargs=_PNG)
    return path


def figure4(results: Results, path: str | Path, title: str | None = None) -> Figure:
    """Draw figure 4 (see :func:`build_figure4`), save it as a PNG at ``path``, return it."""
    fig = build_figure4(results, title)
    _save(fig, path)
    return fig


def figure5(results: Results, path: str | Path, title: str | None = None,
            saturation: Mapping[str, float] | None = None) -> Figure:
    """Draw figure 5 (see :func:`build_figure5`), save it as a PNG at ``path``, return it."""
    fig = build_figure5(results, title, saturation)
    _save(fig, path)
    return fig


def write_figures(results_csv: str | Path, out_dir: str | Path, title: str | None = None,
                  saturation: Mapping[str, float] | None = None,
                  results: Results | None = None) -> list[Path]:
    """Read ``results_csv`` and write ``out_dir/fig4.png`` and ``out_dir/fig5.png``.

    ``results``, if given, are the columns of ``results_csv`` already in memory (a run's
    recorder holds them): the file is then not read again.  Returns the two paths.
    ``out_dir`` is created if needed.
    """
    if results is None:
        results = read_results(results_csv)
    out_dir = Path(out_dir)
    paths = [out_dir / "fig4.png", out_dir / "fig5.png"]
    figure4(results, paths[0], title)
    figure5(results, paths[1], title, saturation)
    return paths


# ---- sweeps --------------------------------------------------------------------------

def write_sweep_figures(summary: Mapping, rows: list[Mapping], out_dir: str | Path) -> list[Path]:
    """``success.png`` (the success rate over each swept axis, runs per bar written on it)
    and ``settle_time.png`` (the settle times of the runs that settled), from a sweep's
    summary (``by_axis``) and table rows."""
    out_dir = Path(out_dir)
    by_axis = summary["by_axis"]
    n = max(len(by_axis), 1)
    ncols = min(n, 3)
    nrows = math.ceil(n / ncols)
    w, h = 4.0 * ncols, 3.0 * nrows + 0.6
    # fixed margins in inches: 0.65 left, 0.2 right, 0.55 top (title), 0.8 under each row
    # (rotated tick labels and the axis label)
    fig = _agg_figure((w, h))
    axes = fig.subplots(nrows, ncols, squeeze=False, gridspec_kw={
        "left": 0.65 / w, "right": 1 - 0.2 / w, "top": 1 - 0.55 / h, "bottom": 0.8 / h,
        "wspace": 0.3, "hspace": 0.8 / (3.0 - 0.8 + 0.55 / nrows)}).ravel()
    for ax, (key, bins) in zip(axes, by_axis.items(), strict=False):
        rates = [np.nan if b["success_rate"] is None else 100 * b["success_rate"]
                 for b in bins]
        if bins and "value" in bins[0]:
            pos = np.arange(len(bins))
            ax.bar(pos, rates, color="tab:green", width=0.7)
            ax.set_xticks(pos, [b["value"] for b in bins], rotation=30, fontsize=8)
        else:
            pos = np.array([(b["low"] + b["high"]) / 2 for b in bins])
            width = [0.9 * (b["high"] - b["low"]) for b in bins]
            ax.bar(pos, rates, width=width, color="tab:green")
        for x, r, b in zip(pos, rates, bins, strict=True):
            ax.annotate(str(b["runs"]), (x, 0 if np.isnan(r) else r), ha="center",
                        va="bottom", fontsize=7, xytext=(0, 2), textcoords="offset points")
        ax.set_ylim(0, 110)
        ax.set_xlabel(key)
        ax.set_ylabel("passed [%]")
        ax.grid(True, axis="y", linewidth=0.5, alpha=0.4)
    for ax in axes[len(by_axis):]:
        ax.set_visible(False)
    rate = summary["success_rate"]
    fig.suptitle(f"{summary['sweep']}: {summary['passed']} of {summary['done']} runs passed"
                 + (f" ({100 * rate:.1f} %)" if rate is not None else "")
                 + "; numbers: runs per bar")
    paths = [_save(fig, out_dir / "success.png")]

    fig = _agg_figure((6.0, 4.0))
    ax = fig.subplots(gridspec_kw={"left": 0.11, "right": 0.97, "top": 0.88, "bottom": 0.13})
    settle = [r["settle_time"] for r in rows if r["settle_time"] is not None]
    if settle:
        ax.hist(settle, bins=min(30, max(5, len(settle) // 5)), color="tab:blue")
    else:
        ax.text(0.5, 0.5, "no run settled", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_xlabel("settle time [s]")
    ax.set_ylabel("runs")
    ax.grid(True, linewidth=0.5, alpha=0.4)
    never = len(rows) - len(settle)
    fig.suptitle(f"{summary['sweep']}: settle time of {len(settle)} runs; "
                 f"{never} never settled")
    paths.append(_save(fig, out_dir / "settle_time.png"))
    return paths
