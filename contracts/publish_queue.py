"""A publish queue with a thread of its own, for a producer that must never wait on the bus.

Why: a Zenoh put with BLOCK congestion control waits for slow subscribers. The serial driver's reader must not
wait with it: the pty would not be drained, the device's output buffer would overflow and whole frames would
be lost (seen at 1 kHz under load). Unbounded: what is read is published, in order.
"""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Callable
from typing import Any


class PublishQueue:
    """``put(topic, message)`` returns at once; the thread hands each item to ``emit`` in order."""

    def __init__(self, emit: Callable[[str, Any], None], name: str = "publisher") -> None:
        self.emit = emit
        self._items: queue.SimpleQueue[tuple[str, Any] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def put(self, topic: str, message: Any) -> None:
        self._items.put((topic, message))

    def _run(self) -> None:
        while (item := self._items.get()) is not None:
            with contextlib.suppress(Exception):  # the bus going away at shutdown must not kill the thread
                self.emit(*item)

    def close(self, timeout_s: float) -> None:
        """Publish everything queued so far, then end the thread (waiting at most ``timeout_s``)."""
        self._items.put(None)
        self._thread.join(timeout_s)
