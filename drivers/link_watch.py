"""The serial link's loss and reconnect policy, pure: when a fault is said, how long to wait, what an outage was.

A lost port, or a first open that fails, is one ``link_fault``; the opens that fail after it only count as
attempts. Each failure waits the next exponential backoff delay (50 ms → 1 s, ``ReconnectBackoff``); the open
that succeeds says ``link_restored`` with the outage's length and the failed attempts (``link_open`` when the
link was never down), and resets the backoff. The caller passes its monotonic clock in.
"""

from __future__ import annotations

from magrehab.drivers import driver_notices as notices
from magrehab.drivers.driver_core import ReconnectBackoff
from magrehab.drivers.driver_notices import Notice


class LinkWatch:
    """One port's outages: feed it the opens and failures, get the notices and the delays."""

    def __init__(self, url: str, backoff: ReconnectBackoff | None = None) -> None:
        self.url = url
        self.backoff = backoff or ReconnectBackoff()
        self.down_since_s: float | None = None
        """When the current outage began (None: the link is up, or was never down)."""
        self.attempts = 0
        """Opens that failed in the current outage."""

    def opened(self, now_s: float) -> Notice:
        self.backoff.reset()
        down = self.down_since_s
        notice = notices.link_open(self.url, None if down is None else now_s - down, self.attempts)
        self.down_since_s, self.attempts = None, 0
        return notice

    def open_failed(self, now_s: float, text: str) -> tuple[float, Notice | None]:
        """(seconds to wait, the ``link_fault`` if this failure began the outage)."""
        self.attempts += 1
        fault = None
        if self.down_since_s is None:
            self.down_since_s = now_s
            fault = notices.link_fault(text)
        return self.backoff.next_delay_s(), fault

    def lost(self, now_s: float, text: str) -> tuple[float, Notice]:
        """The open port failed: (seconds to wait, its ``link_fault``)."""
        self.down_since_s = now_s
        return self.backoff.next_delay_s(), notices.link_fault(text)
