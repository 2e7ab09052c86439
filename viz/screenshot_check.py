"""Does a screenshot of the viewer show data? Pixel analysis of the plot areas (pure: an RGB array in, figures out).

Why pixels: the web viewer draws everything on one canvas (no DOM to query), and a picture of the welcome page,
of the layout without data, or of a stalled viewer must fail. The layout is ours (``magrehab.viz.blueprint``),
so the plots' places follow from its shares: the plots take the left ``PLOTS_COLUMN_SHARE`` of the viewport
(below the viewer's top bar, above its collapsed time panel), stacked by ``PLOT_ROW_SHARES``. Inside each
plot, away from its title bar, axis labels and legend, a column of pixels "has curve" when it holds a pixel
of one of the plot's series colours. With the plots' ``WINDOW_S``-second time window, the fraction of the
plot's width that has curve (a series colour, or any ink standing out from the plot's background: overlapping
lines blend) × ``WINDOW_S`` is how many seconds of curve are on screen; a box counts only if
it holds our legend (the three filters' coloured dots), so text or another page cannot pass for a plot.

Seconds are measured on the plot's own time axis: its frame's top line (one light grey across the plot, from
the y-axis labels to the time cursor) spans the window, so ``window_s`` / its length in pixels is the scale.
The curve's first and last columns then give how much device time is on screen (``PlotCheck.span_s``): with a
window wider than the session so far, the first sample is still in view, and the session's span at the
capture minus this is how far behind the picture is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from magrehab.viz.blueprint import PLOT_ROW_SHARES, PLOTS_COLUMN_SHARE, WINDOW_S

TOP_BAR_PX = 36
"""The viewer's top bar (CSS px at device scale 1)."""
TIME_PANEL_PX = 28
"""The collapsed time panel at the bottom."""
TITLE_PX = 28
"""A view's title bar."""
AXIS_LEFT_PX = 70
"""Room for the y-axis labels (and the legend's left edge is inside it: the legend is masked separately)."""
AXIS_BOTTOM_PX = 22
RIGHT_PX = 8
LEGEND_FRACTION = 0.28
"""The legend box sits in the top-left of a plot: the left 28 % of the plot's height band below the title
is skipped for the first third of its height."""
COLOR_TOLERANCE = 40
"""Max |channel difference| for a pixel to count as a series colour (anti-aliased lines are blended)."""

_FILTERS = ((30, 120, 220), (160, 60, 200), (20, 160, 80))
_TRUTH = ((0, 0, 0),)
_ENCODER = ((90, 90, 90),)
PLOT_COLORS: dict[str, tuple[tuple[int, int, int], ...]] = {
    "x1": _FILTERS + _ENCODER + _TRUTH, "x2": _FILTERS + _TRUTH, "offset": _FILTERS + _TRUTH}
"""The series colours of each checked plot (magrehab.viz.logger): the three filters (sensor, sensorless,
fused), the truth (black: drawn last, it hides the filters where they agree with it) and x1's encoder (grey).
Inside a plot area, away from its legend, nothing else is that dark: grid lines are light, labels outside."""
PLOT_ROWS = {"x1": 0, "x2": 1, "offset": 2}


@dataclass(frozen=True)
class PlotCheck:
    name: str
    box: tuple[int, int, int, int]
    """(x0, y0, x1, y1) of the inner plot area checked, in pixels."""
    covered_fraction: float
    seconds: float
    span_s: float = 0.0
    """Device time from the first column of the curve's last unbroken run to its last column (0 without a curve;
    NaN when that run reaches the legend: the window is full, the first sample out of view)."""
    axis_px: tuple[int, int] | None = None
    """(left, right) columns of the plot's time axis, found from its frame (None: not found; the box is used)."""


def plot_boxes(width: int, height: int, row_shares: tuple[float, ...] = PLOT_ROW_SHARES,
               column_share: float = PLOTS_COLUMN_SHARE, time_panel_px: int = TIME_PANEL_PX
               ) -> dict[str, tuple[int, int, int, int]]:
    """Inner plot areas (x0, y0, x1, y1) of the x1, x2 and offset plots in a ``width`` × ``height`` screenshot
    of the session layout (or of another: its plots' ``row_shares``, the width share they take, the height of
    its time panel)."""
    top, bottom = TOP_BAR_PX, height - time_panel_px
    right = int(width * column_share)
    total = sum(row_shares)
    out = {}
    y = float(top)
    for i, share in enumerate(row_shares):
        h = (bottom - top) * share / total
        for name, row in PLOT_ROWS.items():
            if row == i:
                out[name] = (AXIS_LEFT_PX, int(y) + TITLE_PX, right - RIGHT_PX, int(y + h) - AXIS_BOTTOM_PX)
        y += h
    return out


DARK_NEUTRAL_MAX = 150
"""Thin black/grey lines (truth, encoder) are anti-aliased to any grey up to about this (grid lines are > 220)."""


def curve_mask(rgb: np.ndarray, colors: tuple[tuple[int, int, int], ...], tol: int = COLOR_TOLERANCE) -> np.ndarray:
    """Pixels (H × W bool) within ``tol`` of any of ``colors``; a black or grey colour among them stands for any
    dark neutral pixel (its anti-aliased shades)."""
    px = rgb[..., :3].astype(np.int16)
    mask = np.zeros(px.shape[:2], dtype=bool)
    for c in colors:
        if max(c) - min(c) <= 10 and max(c) <= DARK_NEUTRAL_MAX:
            mask |= (px.max(-1) - px.min(-1) <= 20) & (px.max(-1) <= DARK_NEUTRAL_MAX)
        else:
            mask |= (np.abs(px - np.asarray(c, dtype=np.int16)) <= tol).all(axis=-1)
    return mask


INK_CONTRAST = 60
"""A pixel differing from the plot's background by more than this (any channel) is drawn data: overlapping
series blend into colours of their own (four x1 lines on top of each other are dark teal), grid lines differ by
< 30 and the labels are outside the plot area."""


def ink_mask(box: np.ndarray) -> np.ndarray:
    """Pixels of ``box`` that stand out from its background (its most common colour), in either theme."""
    px = box[..., :3].astype(np.int16)
    flat = px.reshape(-1, 3)
    colors, counts = np.unique(flat, axis=0, return_counts=True)
    bg = colors[np.argmax(counts)]
    return (np.abs(px - bg) > INK_CONTRAST).any(axis=-1)


FRAME_SEARCH_PX = 8
"""The frame's top line is looked for this many rows either side of the box's top (the title bar's bottom)."""
FRAME_MIN_FRACTION = 0.85
FRAME_MAX_CONTRAST = 60
"""The frame line is light: it differs from the background by 6..60 (the time cursor, dark, is not part of it)."""


def time_axis(rgb: np.ndarray, box: tuple[int, int, int, int], right_px: int) -> tuple[int, int] | None:
    """(left, right) columns of a plot's time axis: the first row near the box's top that is one light line
    across at least ``FRAME_MIN_FRACTION`` of the plot (0..``right_px``); None if there is none."""
    x0, y0, x1, _ = box
    band = rgb[max(0, y0 - FRAME_SEARCH_PX):y0 + FRAME_SEARCH_PX, :right_px, :3].astype(np.int16)
    flat = band.reshape(-1, 3)
    colors, counts = np.unique(flat, axis=0, return_counts=True)
    bg = colors[np.argmax(counts)]
    diff = np.abs(band - bg).max(-1)
    line = (diff > 5) & (diff <= FRAME_MAX_CONTRAST)
    for row in line:
        if row.mean() >= FRAME_MIN_FRACTION:
            xs = np.flatnonzero(row)
            if xs[0] < x0 and xs[-1] > x1 - RIGHT_PX:
                return int(xs[0]), int(xs[-1])
    return None


MAX_GAP_PX = 6
"""Columns without ink inside one curve (a steep line is drawn in every column; decimation holds values)."""


def last_run(cols: np.ndarray, max_gap_px: int = MAX_GAP_PX) -> tuple[int, int]:
    """(first, last) index of the last run of True in ``cols`` with gaps ≤ ``max_gap_px`` ((0, 0): none)."""
    xs = np.flatnonzero(cols)
    if not len(xs):
        return 0, 0
    breaks = np.flatnonzero(np.diff(xs) > max_gap_px + 1)
    first = xs[breaks[-1] + 1] if len(breaks) else xs[0]
    return int(first), int(xs[-1])


def check_plots(rgb: np.ndarray, window_s: float = WINDOW_S, row_shares: tuple[float, ...] = PLOT_ROW_SHARES,
                column_share: float = PLOTS_COLUMN_SHARE, time_panel_px: int = TIME_PANEL_PX) -> list[PlotCheck]:
    """Seconds of curve on screen in the x1, x2 and offset plots of a viewer screenshot (``rgb``: H × W × 3, uint8;
    the layout as for ``plot_boxes``)."""
    h, w = rgb.shape[:2]
    out = []
    right_px = int(w * column_share)
    for name, (x0, y0, x1, y1) in plot_boxes(w, h, row_shares, column_share, time_panel_px).items():
        axis = time_axis(rgb, (x0, y0, x1, y1), right_px)
        s_per_px = window_s / (axis[1] - axis[0]) if axis else window_s / (x1 - x0)
        x_end = axis[1] if axis else x1  # the curve's last column may be right of the box, up to the cursor
        box = rgb[y0:y1, x0:x_end]
        legend_w = int((x1 - x0) * LEGEND_FRACTION)
        legend_h = int((y1 - y0) * 0.75)
        legend = rgb[y0:y1, max(0, x0 - AXIS_LEFT_PX):x0 + legend_w]  # it starts left of the axis
        # A plot of ours has its legend with the three filters' dots: without it (the welcome page, whose big
        # black text would pass for a curve, or a layout without data) nothing in the box counts.
        is_plot = all(curve_mask(legend, (c,), tol=25).sum() >= 3 for c in _FILTERS)
        mask = curve_mask(box, PLOT_COLORS[name]) | ink_mask(box)
        mask[:legend_h, :legend_w] = False  # the legend's coloured dots are not a curve
        cols = mask.any(axis=0) if is_plot else np.zeros(mask.shape[1], dtype=bool)
        in_box = cols[:x1 - x0]
        frac = float(in_box.mean()) if in_box.size else 0.0
        first, last = last_run(cols)
        # a run reaching the legend's columns may have merged with the legend: the first sample is not in view
        span = math.nan if first <= legend_w else float(last - first) * s_per_px
        # ink left of that run (the legend's text below its masked band, a stray label) is not curve
        inked = int(in_box.sum()) if math.isnan(span) else int(in_box[first:last + 1].sum())
        out.append(PlotCheck(name, (x0, y0, x1, y1), frac, inked * s_per_px, span, axis))
    return out


__all__ = ["PlotCheck", "check_plots", "curve_mask", "last_run", "plot_boxes", "time_axis"]
