"""The explicit Rerun layout of a session: what the operator and the engineer see first, without fiddling.

Why explicit: the viewer's automatic layout puts every entity in its own view and rearranges itself as
entities appear; a fixed layout (as LeRobot does) keeps the plots where people expect them. The plots show
the last ``WINDOW_S`` seconds of device time around the cursor; the recording holds everything. The live
viewer gets one entity per plot (``<plot>/live``, ``magrehab.viz.decimate``), a recording one per source:
the views are subtrees (``origin``), so both show in the same places.
"""

from __future__ import annotations

import rerun.blueprint as rrb
from magrehab.viz.logger import DEVICE_TIMELINE

WINDOW_S = 20.0
"""Width of the scrolling time window of the plots (device time): 20 s, a few repetitions of a movement."""
PLOT_ROW_SHARES = (2.0, 2.0, 2.0, 1.5)
"""Heights of the plot rows (x1, x2, offset, then tabs: forces | state | test ratios | command); the check
(``magrehab.viz.screenshot_check``) finds the plots from these shares."""
PLOTS_COLUMN_SHARE = 3.0 / 5.0
"""The plots take the left 3/5 of the viewport, the rail, event log and session the right 2/5."""


def _window(window_s: float = WINDOW_S) -> rrb.VisibleTimeRange:
    return rrb.VisibleTimeRange(DEVICE_TIMELINE, start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s),
                                end=rrb.TimeRangeBoundary.cursor_relative())


def _plot(origin: str, name: str, window_s: float = WINDOW_S) -> rrb.TimeSeriesView:
    """A scrolling plot: the last ``WINDOW_S`` s before the cursor, always that wide (an axis fitted to the data
    would stretch the first second of a session over the whole plot)."""
    from rerun.encodings import TimeRange

    axis = rrb.TimeAxis(view_range=TimeRange(
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s), end=rrb.TimeRangeBoundary.cursor_relative()))
    return rrb.TimeSeriesView(origin=origin, name=name, time_ranges=[_window(window_s)], axis_x=axis)


def session_blueprint() -> rrb.Blueprint:
    """Plots on the left (positions, offset vs limits, forces, test ratios, commands, state), the rail, the
    event log and the session's metadata on the right; the time panel follows ``device_time``."""
    plots = rrb.Vertical(
        _plot("/position/x1", "x1 bottom magnet (m)"),
        _plot("/position/x2", "x2 top magnet / armrest (m)"),
        _plot("/offset", "offset x1 − x2 (m) vs limits"),
        # One of these at a time (a hidden tab is not drawn: every view drawn costs the viewer frame time)
        rrb.Tabs(_plot("/force", "forces (N)"), _plot("/safety", "safety state"),
                 _plot("/innovation", "innovation test ratios"), _plot("/command", "command (m/s, enable)")),
        row_shares=list(PLOT_ROW_SHARES),
    )
    side = rrb.Vertical(
        rrb.Spatial2DView(origin="/rail", name="rail"),
        rrb.TextLogView(origin="/events", contents="/events", name="events"),
        rrb.Tabs(rrb.TextDocumentView(origin="/meta", name="session"),
                 rrb.TextLogView(origin="/events/status", name="node status")),
        row_shares=[1, 2, 1],
    )
    share = PLOTS_COLUMN_SHARE
    # The side panels start collapsed: the viewport is what an operator watches (they open with one click).
    return rrb.Blueprint(rrb.Horizontal(plots, side, column_shares=[share, 1 - share]),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(timeline=DEVICE_TIMELINE, state="collapsed"))


SCREENSHOT_ROW_SHARES = (1.0, 1.0, 1.0)
"""The screenshot layout: x1, x2 and offset, the whole viewport (``screenshot_blueprint``)."""


def screenshot_blueprint(window_s: float = WINDOW_S) -> rrb.Blueprint:
    """Only the three plots ``make screenshot`` checks, full width: a software rasterizer (headless Chromium, no
    GPU) draws the full layout at under one frame per second once 20 s of curves are on it, and the viewer
    takes in data between frames, so it fell tens of seconds behind (docs/viewer.md). ``window_s`` wider than
    the session at the capture keeps its first sample in view: the curve's length is then a clock
    (``magrehab.viz.screenshot_check``)."""
    return rrb.Blueprint(rrb.Vertical(_plot("/position/x1", "x1 bottom magnet (m)", window_s),
                                      _plot("/position/x2", "x2 top magnet / armrest (m)", window_s),
                                      _plot("/offset", "offset x1 − x2 (m) vs limits", window_s),
                                      row_shares=list(SCREENSHOT_ROW_SHARES)),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(timeline=DEVICE_TIMELINE, state="hidden"))  # its data-density bar: frame time
