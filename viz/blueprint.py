"""The explicit Rerun layout of a session: what the operator and the engineer see first, without fiddling.

Why explicit: the viewer's automatic layout puts every entity in its own view and rearranges itself as
entities appear; a fixed layout (as LeRobot does) keeps the plots where people expect them. The plots show
the last ``WINDOW_S`` seconds of device time around the cursor; the recording holds everything.
"""

from __future__ import annotations

import rerun.blueprint as rrb
from magrehab.viz.logger import DEVICE_TIMELINE

WINDOW_S = 10.0
"""Width of the scrolling time window of the plots (device time)."""


def _window() -> rrb.VisibleTimeRange:
    return rrb.VisibleTimeRange(DEVICE_TIMELINE, start=rrb.TimeRangeBoundary.cursor_relative(seconds=-WINDOW_S),
                                end=rrb.TimeRangeBoundary.cursor_relative())


def _plot(origin: str, name: str) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(origin=origin, name=name, time_ranges=[_window()])


def session_blueprint() -> rrb.Blueprint:
    """Plots on the left (positions, offset vs limits, forces, test ratios, commands, state), the rail, the
    event log and the session's metadata on the right; the time panel follows ``device_time``."""
    plots = rrb.Vertical(
        _plot("/position/x1", "x1 bottom magnet (m)"),
        _plot("/position/x2", "x2 top magnet / armrest (m)"),
        _plot("/offset", "offset x1 − x2 (m) vs limits"),
        _plot("/force", "forces (N)"),
        _plot("/innovation", "innovation test ratios"),
        rrb.Horizontal(_plot("/command", "command (m/s, enable)"), _plot("/safety", "safety state")),
        row_shares=[2, 2, 2, 1.5, 1, 1],
    )
    side = rrb.Vertical(
        rrb.Spatial2DView(origin="/rail", name="rail"),
        rrb.TextLogView(origin="/events", contents="/events", name="events"),
        rrb.Tabs(rrb.TextDocumentView(origin="/meta", name="session"),
                 rrb.TextLogView(origin="/events/status", name="node status")),
        row_shares=[1, 2, 1],
    )
    return rrb.Blueprint(rrb.Horizontal(plots, side, column_shares=[3, 2]),
                         rrb.TimePanel(timeline=DEVICE_TIMELINE), collapse_panels=False)
