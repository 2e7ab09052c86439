"""A replay's publishing loop: each scheduled item put on the bus when it is due and the flow control allows it.

Pure of the bus and the clock: ``port`` is the replay node's bus (``publish(topic, message)`` with ``topic`` a
``SessionKeys`` attribute name, ``poll(timeout_s)`` handling what has arrived, ``flush_bundle(keep_bundling)``,
``stopping``), ``clock`` monotonic seconds, ``say`` a stdout line; a test drives it with a fake of each.
Pacing is by device time (``viz.replay.due_s``); a sample waits for room in the window, a barrier for the
supervisor to have decided every sample before it and then to have counted it (``viz.replay_flow``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from magrehab.viz.replay import ReplaySchedule, due_s
from magrehab.viz.replay_flow import ReplayFlow, inputs_through_event

POLL_S = 0.002
BLOCKED_HINT_S = 0.02
"""Window full this long: say ``inputs_through`` (a missing set-point may be what the supervisor waits for)."""
PROGRESS_PERIOD_S = 0.2
"""A ``progress`` stdout line this often: the launcher draws the progress bar from it."""


class ReplayPacer:
    """Publishes a schedule through ``port`` under ``flow``'s control (the module docstring)."""

    def __init__(self, port: Any, flow: ReplayFlow, clock: Callable[[], float] = time.monotonic,
                 say: Callable[[str], None] = print, wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.port, self.flow, self.clock, self.say, self.wall_ns = port, flow, clock, say, wall_ns

    def wait(self, until: Callable[[], bool], timeout_s: float) -> bool:
        """Handle what arrives until ``until()`` holds (True), the node stops or ``timeout_s`` passes (False)."""
        deadline = self.clock() + timeout_s
        while not until():
            if self.port.stopping or self.clock() > deadline:
                return False
            self.port.poll(POLL_S)
        return True

    def say_through(self) -> None:
        seq = self.flow.through_to_say()
        if seq is not None:
            self.port.publish("events", inputs_through_event(seq, self.wall_ns()))

    def publish(self, schedule: ReplaySchedule, speed: float, loop: bool, drain_timeout_s: float) -> bool:
        """Every item of the schedule (forever with ``loop``, until stopping), then the drain: True when every
        published sample was commanded within ``drain_timeout_s``."""
        port, flow = self.port, self.flow
        t_start = self.clock()
        next_report = t_start + PROGRESS_PERIOD_S
        for _k, item in schedule.passes(loop):
            if port.stopping:
                break
            if item.topic == "sample":
                due = t_start + due_s(item.device_time_us, schedule.first_time_us, speed)
                if flow.bundle_due(self.clock() < due):
                    port.flush_bundle()  # full, or about to wait: what is collected must be out first
                    flow.bundled = 0
                while self.clock() < due and not port.stopping:
                    port.poll(min(POLL_S, max(0.0, due - self.clock())))
                if not flow.room() and not self.wait(flow.room, BLOCKED_HINT_S):
                    self.say_through()
                    self.wait(flow.room, math.inf)
            elif item.barrier:
                port.flush_bundle()
                flow.bundled = 0
                self.say_through()
                self.wait(lambda d=flow.last_seq: flow.decided_through(d), drain_timeout_s)
                flow.barriers += 1
                port.publish(item.topic, item.message)
                self.wait(lambda b=flow.barriers: flow.barriers_applied >= b, drain_timeout_s)
                continue
            port.publish(item.topic, item.message)
            if item.topic == "sample":
                flow.sample_sent(item.seq)
                if flow.published % 16 == 0:
                    port.poll(0.0)
                now = self.clock()
                if now >= next_report:
                    self.say(flow.progress_line(schedule, now - t_start))
                    next_report = now + PROGRESS_PERIOD_S
        port.flush_bundle(keep_bundling=False)
        publish_s = self.clock() - t_start
        self.say_through()
        drained = self.wait(flow.drained, drain_timeout_s)
        wall_s = max(self.clock() - t_start, 1e-9)
        self.say(flow.done_line(schedule, publish_s, wall_s, drained))
        return drained
