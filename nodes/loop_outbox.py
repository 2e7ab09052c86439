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
"""

from __future__ import annotations

import collections
import contextlib
import os
import threading
from typing import Any

from magrehab.contracts.bus import Node

OUTBOX_MAX = 4096
"""Messages the publisher queue holds (~0.6 s of a 1 kHz session's ~6 messages per sample)."""
YIELD_BELOW = OUTBOX_MAX // 8
"""The publisher yields to a busy loop only while fewer messages than this wait: a loop that stays busy (a backlog,
a starved host) must not starve the bus until the queue drops messages."""


class Outbox:
    """Bounded, drop-oldest, lock-free for the producer (the loop): ``put`` never blocks, a side thread publishes."""

    def __init__(self, node: Node, maxlen: int = OUTBOX_MAX, yield_below: int = YIELD_BELOW) -> None:
        self.node = node
        self.yield_below = yield_below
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

    def wake(self) -> None:
        """At the end of a cycle (``busy`` off): one byte into a pipe if the publisher sleeps and there is work
        (no lock; a full pipe means already awake). Most cycles of an idle publisher with nothing queued, and of
        a busy one, make no system call."""
        self.busy = False
        if self._sleeping and (self.items or self._closing):
            self._sleeping = False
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
