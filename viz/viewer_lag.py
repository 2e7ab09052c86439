"""The live viewer's lag, in the viz node's status (``viewer_lag_ms``, shown by the session's panel).

About once a second, off the handler thread: the time a blocking flush of the viewer stream takes (until
everything sent so far is in the viewer's hands), plus the age of the oldest row of a batch when it was
sent (one batch period). A viewer that does not keep up makes the flush, and so the lag, grow.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

LAG_PROBE_PERIOD_S = 1.0
"""How often the viewer's lag is measured (a blocking flush of the viewer stream, off the handler thread)."""
LAG_PROBE_TIMEOUT_S = 5.0


def _in_background(run: Callable[[], None]) -> None:
    threading.Thread(target=run, daemon=True, name="viewer-lag").start()


class ViewerLagProbe:
    """Writes ``counters["viewer_lag_ms"]``; ``clock`` (monotonic seconds) and ``start`` (how a probe is run:
    a daemon thread) are parameters so that a test can drive it."""

    def __init__(self, counters: dict[str, int], batch_period_s: float,
                 clock: Callable[[], float] = time.monotonic,
                 start: Callable[[Callable[[], None]], None] = _in_background) -> None:
        self.counters = counters
        self.batch_period_s = batch_period_s
        self.clock = clock
        self.start = start
        self.busy = False
        self.next_s = 0.0

    def probe(self, rec: Any) -> None:
        """Measure now if a period has passed and no probe is under way (``rec``: the viewer stream, or None)."""
        now = self.clock()
        if rec is None or self.busy or now < self.next_s:
            return
        self.busy, self.next_s = True, now + LAG_PROBE_PERIOD_S

        def run() -> None:
            t0 = self.clock()
            try:
                rec.flush(timeout_sec=LAG_PROBE_TIMEOUT_S)
                lag_s = self.clock() - t0 + self.batch_period_s
                self.counters["viewer_lag_ms"] = round(lag_s * 1000)
            except Exception:  # a viewer going away: the node's viewer check reports it
                self.counters["viewer_lag_ms"] = round(LAG_PROBE_TIMEOUT_S * 1000)
            finally:
                self.busy = False
        self.start(run)
