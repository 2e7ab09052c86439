"""Awake time: the host's monotonic clock minus the stretches this process was not running.

Why: this machine (a VM on a shared host) freezes as a whole for 30-130 ms a few times a minute, seen by two
processes at the same instants (a 1 ms sleep loop, docs/performance.md "Host stalls"). Every process freezes
together — the device simulator too — and on waking the supervisor found its inputs 100+ ms old and latched
``estimates_stale``; the driver counted its commands stale and stopped the motor. Nothing had failed but the
host. Input staleness is therefore measured in awake time: a gap between two consecutive readings longer than
``max_gap_s`` (a few periods of the node's own timer, which runs throughout) counts only as ``max_gap_s``.

What it costs: a node that was itself not running for a while judges its inputs up to that long later.
It could not act during the stall anyway, and the layers below keep their own clocks (the driver's
staleness for the supervisor, the firmware's 250 ms command timeout for the driver). A silent input while
the node runs is still stale after ``stale_after_s`` of awake time = wall time.

Pure: the caller passes its monotonic reading in (one caller at a time).
"""

from __future__ import annotations

from dataclasses import dataclass


class AwakeClock:
    """``now(host_s)`` → awake seconds (never decreasing); ``stalls`` / ``stalled_s`` count what was left out."""

    def __init__(self, max_gap_s: float) -> None:
        if not max_gap_s > 0:
            raise ValueError("max_gap_s must be > 0")
        self.max_gap_s = max_gap_s
        self._last_host_s: float | None = None
        self.stalled_s = 0.0
        self.stalls = 0
        self.longest_stall_s = 0.0

    def now(self, host_s: float) -> float:
        last = self._last_host_s
        if last is not None:
            gap = host_s - last
            if gap < 0:  # a caller's reading from before the previous one (taken, then delayed): no time passed
                return last - self.stalled_s
            if gap > self.max_gap_s:
                self.stalled_s += gap - self.max_gap_s
                self.stalls += 1
                self.longest_stall_s = max(self.longest_stall_s, gap)
        self._last_host_s = host_s
        return host_s - self.stalled_s


@dataclass(frozen=True)
class Clocks:
    """The host's two readings when a node hands an input to its core: the core keeps any ``AwakeClock`` and
    feeds it ``host_s`` only where it needs awake time, so it reads the clocks as often as the input needs."""

    host_s: float
    """Monotonic host seconds (``time.monotonic()``)."""
    wall_ns: int
    """Host wall clock (``time.time_ns()``): message stamps, receive and write times."""
