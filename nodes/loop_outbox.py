"""The composed loop's publisher queue: the loop thread appends, a side thread of its own publishes to the bus.

Bounded and drop-oldest (a full queue drops the oldest message and counts it: ``publish_dropped`` in the
``control`` node status), and lock-free for the producer: a CPython deque append is atomic, and one byte into
a pipe wakes the publisher at the end of a cycle, when it sleeps and there is something to publish.

The publisher yields to the loop: it publishes only while the loop waits for bytes (``busy`` is set from bytes
read to the end of the cycle) and looks at ``busy`` after every message, so the loop never waits for the GIL
longer than one message's encode and put; with ``yield_below`` messages waiting it no longer yields (a loop
that stays busy must not starve the bus). Before, the publisher drained its queue regardless; each of the loop's
own system calls then handed it the GIL for up to a switch interval (0.5 ms), several times a sample in a
backlog, and at 1 kHz a backlog fed itself (a p99 of 17 ms).

The loop wakes it at most every ``period_s`` (and at once when it yielded mid-queue, or for the watchdog), so it
puts a few cycles' messages back to back, each still a put of its own: one wake-up of it, and of each
subscriber's receiving thread, per burst rather than per sample (each wake-up of an idle thread here costs
more than a put: docs/performance.md).
"""

from __future__ import annotations

import collections
import contextlib
import os
import threading
import time
from collections.abc import Callable
from typing import Any

from magrehab.contracts.bus import Node

OUTBOX_MAX = 4096
"""Messages the publisher queue holds (~0.6 s of a 1 kHz session's ~6 messages per sample)."""
YIELD_BELOW = OUTBOX_MAX // 8
"""The publisher yields to a busy loop only while fewer messages than this wait: a loop that stays busy (a backlog,
a starved host) must not starve the bus until the queue drops messages."""
PUBLISH_PERIOD_S = 0.020
"""The publisher is woken at most this often: 4 samples' messages a burst at 200 Hz, 20 at 1 kHz. What the bus
sees comes ≤ 20 ms later, against the viewer's 0.5 s batches and a 1 s status line."""


class Outbox:
    """Bounded, drop-oldest, lock-free for the producer (the loop): ``put`` never blocks, a side thread publishes."""

    def __init__(self, node: Node, maxlen: int = OUTBOX_MAX, yield_below: int = YIELD_BELOW,
                 period_s: float = PUBLISH_PERIOD_S, clock: Callable[[], float] = time.monotonic) -> None:
        self.node = node
        self.yield_below = yield_below
        self.period_s, self._clock = period_s, clock
        self._next_wake_s = 0.0
        self._resume = False
        """It stopped with messages left (the loop began a cycle): the cycle's end wakes it, whatever the period."""
        self.wakeups = 0
        self.items: collections.deque[tuple[str, Any]] = collections.deque(maxlen=maxlen)
        self.maxlen = maxlen
        self.dropped = 0
        self.high_water = 0
        self.published = 0
        self.errors = 0
        self._rfd, self._wfd = os.pipe()
        os.set_blocking(self._wfd, False)
        self._closing = False
        self.busy = False
        """Set by the loop while it works a cycle: the publisher waits."""
        self._sleeping = False
        """The publisher is (about to be) blocked on the pipe: ``wake`` must write."""
        self.native_id: int | None = None
        """The publisher thread's kernel id (``LoopWatchdog``: it may hold the GIL the loop waits for)."""
        self._thread = threading.Thread(target=self._run, name="publisher", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def put(self, key: str, msg: Any) -> None:
        items = self.items
        n = len(items)
        if n >= self.maxlen:
            self.dropped += 1  # the deque drops the oldest itself
        elif n >= self.high_water:
            self.high_water = n + 1
        items.append((key, msg))

    def wake(self, now: bool = False) -> None:
        """At the end of a cycle (``busy`` off): one byte into a pipe if the publisher sleeps, there is work and
        ``period_s`` has passed since its last wake-up (``now``: whatever the period; no lock, a full pipe means
        already awake). Most cycles make no system call."""
        self.busy = False
        if self._sleeping and (self.items or self._closing):
            if not (now or self._resume or self._closing or len(self.items) >= self.yield_below):
                t = self._clock()
                if t < self._next_wake_s:
                    return
                self._next_wake_s = t + self.period_s
            self._sleeping = False
            self.wakeups += 1
            with contextlib.suppress(BlockingIOError, OSError):
                os.write(self._wfd, b"\0")

    def _run(self) -> None:
        self.native_id = threading.get_native_id()
        items, publish, rfd = self.items, self.node.publish, self._rfd
        while True:
            self._sleeping = True  # then look again: a put and a wake in between are seen, or wake writes
            if not (items and self._may_publish()) and not self._closing:
                with contextlib.suppress(OSError):
                    os.read(rfd, 4096)
            self._sleeping = False
            while items and self._may_publish():
                key, msg = items.popleft()
                try:
                    publish(key, msg)
                    self.published += 1
                except Exception:  # the bus going away at shutdown must not kill the thread
                    self.errors += 1
            self._resume = bool(items)
            if self._closing:
                while items:  # the loop has stopped: what is left goes out
                    key, msg = items.popleft()
                    try:
                        publish(key, msg)
                        self.published += 1
                    except Exception:
                        self.errors += 1
                return

    def _may_publish(self) -> bool:
        return not self.busy or len(self.items) >= self.yield_below

    def close(self, timeout_s: float = 2.0) -> None:
        """Publish what is queued, then stop the thread."""
        self._closing = True
        self._sleeping = True
        self.wake()
        self._thread.join(timeout_s)
        for fd in (self._rfd, self._wfd):
            with contextlib.suppress(OSError):
                os.close(fd)
