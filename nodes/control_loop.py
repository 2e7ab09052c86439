"""The composed control loop's thread: the port, the timers, the inbox and the cycle's timing around a
``ControlCycle`` (nodes/control_cycle.py), which decides; ``run()`` is the thread's body (nodes/control.py
starts it)."""

from __future__ import annotations

import gc
import logging
import queue
import sys
import threading
import time
from typing import Any

import serial
from magrehab.contracts.bus import Node
from magrehab.drivers.driver_core import DriverCore
from magrehab.drivers.serial_link import LINK_ERRORS, LoopPort
from magrehab.estimation.estimator import DualEstimator
from magrehab.nodes.control_cycle import DEFAULT_LOOP_DEADLINE_S, ControlCycle, LoopClocks
from magrehab.nodes.loop_outbox import Outbox
from magrehab.nodes.realtime import thread_fifo
from magrehab.scheduler.trajectory import TrajectoryScheduler
from magrehab.supervisor.supervisor_core import SupervisorCore
from magrehab.supervisor.supervisor_duties import INPUT_STALE_S

log = logging.getLogger("magrehab.control")

TICK_PERIOD_S = 0.010
"""Driver staleness tick (STOP heartbeats while not active) and device-staleness check, run at the first cycle end
once due (≤ ``WAIT_MAX_S`` late, against a 100 ms command staleness): the loop wakes for bytes, not for the tick
(a third of its wake-ups at 200 Hz were tick timeouts a few ms before the next sample)."""
LINK_STATUS_PERIOD_S = 1.0
STATE_PERIOD_S = 0.2
"""``SupervisorState`` this often besides every transition (the isolated supervisor: 0.5 s): ``session status``
waits for one, and answers within ~0.5 s of joining."""
WAIT_MAX_S = 0.005
"""Longest the loop waits for bytes: it completes a cycle at least this often (the watchdog's heartbeat)."""
GC_COLLECT_PERIOD_S = 5.0
"""A young-generation collection at a safe point (right after a command went out) this often; the cyclic GC is
otherwise off in the control process (the messages are ``gc=False`` structs: they form no cycles)."""


class ControlLoop:
    """The loop thread around a ``ControlCycle``: port, timers, inbox, cycle timing; ``run()`` is its body. The
    watchdog reads ``beat`` and writes ``watchdog_stops`` here (the cycle's)."""

    def __init__(self, node: Node, params: Any, port: LoopPort, driver: DriverCore, estimator: DualEstimator,
                 scheduler: TrajectoryScheduler, supervisor: SupervisorCore, protocol_name: str,
                 input_stale_s: float = INPUT_STALE_S, allow_inject: bool = False,
                 loop_deadline_s: float = DEFAULT_LOOP_DEADLINE_S) -> None:
        self.node, self.keys, self.port = node, node.keys, port
        self.outbox = Outbox(node)
        self.inbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.cycle = ControlCycle(node.keys, params, port, self.outbox.put, LoopClocks(time.monotonic, time.time_ns),
                                  driver, estimator, scheduler, supervisor, protocol_name, input_stale_s,
                                  allow_inject, loop_deadline_s)
        self.stop_requested = False
        self.longest_cycle_us = self.busy_us = self.waited_us = self.most_samples_per_read = 0
        """Cycle timing: the longest; time spent on received bytes and, of it, time this thread did not run (the
        host's other work, or the GIL held elsewhere), µs in all; the largest backlog of samples read at once."""
        self._next_open_s = 0.0
        self.gc_collections = 0
        self.fifo_priority: int | None = None
        """SCHED_FIFO priority the loop thread takes for itself (``--fifo``)."""
        self.native_id: int | None = None
        """The loop thread's kernel id (its scheduler statistics: ``LoopWatchdog``)."""
        self.thread_ident: int | None = None

    @property
    def beat(self) -> int:
        return self.cycle.beat

    @property
    def watchdog_stops(self) -> int:
        return self.cycle.watchdog_stops

    @watchdog_stops.setter
    def watchdog_stops(self, n: int) -> None:
        self.cycle.watchdog_stops = n

    def run(self) -> None:
        self.native_id, self.thread_ident = threading.get_native_id(), threading.get_ident()
        note = thread_fifo(self.fifo_priority)
        if note:
            sys.stderr.write(f"magrehab-control: note: {note}\n")
        mono, cycle, port, inbox, outbox = time.monotonic, self.cycle, self.port, self.inbox, self.outbox
        now = mono()
        next_tick, next_state, next_link, next_gc = now, now + STATE_PERIOD_S, now + LINK_STATUS_PERIOD_S, \
            now + GC_COLLECT_PERIOD_S
        cycle.start()
        while not self.stop_requested:
            now = mono()
            if not port.is_open:
                if now >= self._next_open_s:
                    self._open_port(now)
                if not port.is_open:
                    time.sleep(min(WAIT_MAX_S, max(0.0, self._next_open_s - now)))
            else:
                try:
                    data = port.read(WAIT_MAX_S)
                except (*LINK_ERRORS, serial.SerialException) as e:
                    port.close()
                    now = mono()
                    self._wait_reopen(now, cycle.lost(f"port {port.url} lost: {e}", now))
                    data = b""
                if data:
                    outbox.busy = True  # the publisher waits until the cycle ends (``wake``)
                    self._received(data)
            while not inbox.empty():  # most cycles: one call, no exception raised and caught
                cycle.handle(inbox.get_nowait())
            now = mono()
            if now >= next_tick:
                next_tick = max(next_tick + TICK_PERIOD_S, now)
                cycle.tick(now)
            if now >= next_state:
                next_state = max(next_state + STATE_PERIOD_S, now)
                cycle.publish_state()
            if now >= next_link:
                next_link = max(next_link + LINK_STATUS_PERIOD_S, now)
                cycle.report_link()
            if now >= next_gc:  # a safe point: the last command went out, the next sample is ~a period away
                next_gc = now + GC_COLLECT_PERIOD_S
                gc.collect(0)
                self.gc_collections += 1
            cycle.end_cycle()
            outbox.wake()
        cycle.shutdown()
        port.close()
        cycle.closed()

    def _received(self, data: bytes) -> None:
        t0, cpu0, n0 = time.perf_counter_ns(), time.thread_time_ns(), self.cycle.samples
        self.cycle.received(data)
        cycle_us = (time.perf_counter_ns() - t0) // 1000
        self.busy_us += cycle_us
        self.waited_us += max(0, cycle_us - (time.thread_time_ns() - cpu0) // 1000)
        self.longest_cycle_us = max(self.longest_cycle_us, cycle_us)
        self.most_samples_per_read = max(self.most_samples_per_read, self.cycle.samples - n0)

    def _open_port(self, now: float) -> None:
        try:
            self.port.open()
        except LINK_ERRORS as e:
            self._wait_reopen(now, self.cycle.open_failed(f"cannot open {self.port.url}: {e}", now))
            return
        self.cycle.opened(now)

    def _wait_reopen(self, now: float, failed: tuple[float, str | None]) -> None:
        wait_s, say = failed
        self._next_open_s = now + wait_s
        if say is not None:
            log.warning("%s", say)

    def counters(self) -> dict[str, int]:
        """The ``control`` node status (read from another thread: ints, each read whole)."""
        c, box = self.cycle, self.outbox
        return {"samples": c.samples, "commands": c.commands, "publish_dropped": box.dropped,
                "publish_queue_high_water": box.high_water, "publish_errors": box.errors,
                "publish_queue_max": box.maxlen, "publish_wakeups": box.wakeups, "watchdog_stops": c.watchdog_stops,
                "longest_cycle_us": self.longest_cycle_us, "host_stalls": c.clock.stalls,
                "busy_us_per_sample": self.busy_us // max(1, c.samples),
                "waited_us_per_sample": self.waited_us // max(1, c.samples),
                "most_samples_per_read": self.most_samples_per_read, "gc_collections": self.gc_collections}
