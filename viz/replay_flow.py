"""A replay's flow control: how far the published samples may run ahead of the supervisor (pure: no bus, no clock).

The replay node (``magrehab.nodes.replay``) publishes ``magrehab.viz.replay``'s schedule; this is the state it
consults between puts. Why it behaves like this (docs/replay.md):

* **flow control by the supervisor's commands**: at most ``window`` samples (``WINDOW_SAMPLES``) are published
  beyond the last one the supervisor has commanded. Zenoh's BLOCK congestion control only pushes back when a
  socket is full, and every node queues what it receives; without a window a ``--speed max`` flood would run
  thousands of samples ahead and the supervisor's 256-sample set-point ring (``input_pairing.KEPT``) would
  pair estimates with the wrong set-points. With it, the decisions are the same on every replay;
* **barriers** (operator controls, the driver's link events) wait until every sample published before them
  has been commanded, and the next sample waits until the supervisor has counted the barrier
  (``SupervisorState.barriers_applied``), so it lands between the same two estimates every time;
* an ``inputs_through`` Event (every sample and set-point up to seq N is out) before a barrier, at the end
  and when the window has been full for a while: the supervisor then stops waiting for a set-point that
  the recording does not have (its replay ``--pair-wait`` is long: the wait must never run out by the
  clock, or one replay would pair differently from the next).
"""

from __future__ import annotations

import math
from collections import deque

from magrehab.contracts.bundle import BUNDLE_MAX_SAMPLES
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.messages import NO_DEVICE_TIME_US, Command, Event, SupervisorState
from magrehab.viz.replay import ReplaySchedule

WINDOW_SAMPLES = 128
"""Samples published beyond the last commanded one: well inside the supervisor's 256-sample pairing ring
(the replay node refuses a window its ring cannot keep deterministic)."""
INPUTS_THROUGH_KIND = "inputs_through"
"""``supervisor_node.INPUTS_THROUGH_KIND`` (not imported: a replay node stands in for a driver, DESIGN §2a)."""


def parse_speed(text: str) -> float:
    """``max`` → inf, else a finite number > 0 (a multiple of real time)."""
    if text.strip().lower() == "max":
        return math.inf
    try:
        v = float(text)
    except ValueError:
        raise UserInputError(f"--speed {text!r}: expected a number > 0 or 'max'") from None
    if not (math.isfinite(v) and v > 0):
        raise UserInputError(f"--speed {text!r}: expected a number > 0 or 'max'")
    return v


def device_span_s(schedule: ReplaySchedule, published: int) -> float:
    """Device time covered by ``published`` samples (whole passes included)."""
    if schedule.samples <= 1:
        return 0.0
    period_s = schedule.time_period_us * 1e-6 / schedule.samples
    return published * period_s


def schedule_line(schedule: ReplaySchedule) -> str:
    return (f"schedule samples={schedule.samples} items={len(schedule.items)} seq={schedule.first_seq}.."
            f"{schedule.last_seq} span_s={schedule.span_s:.3f}")


def inputs_through_event(seq: int, wall_ns: int) -> Event:
    """Every sample and set-point up to ``seq`` is out: the supervisor stops waiting for a missing set-point."""
    return Event(device_time_us=NO_DEVICE_TIME_US, wall_ns=wall_ns, source="replay", kind=INPUTS_THROUGH_KIND,
                 level="info", text=f"replayed inputs through seq {seq}", data={"seq": seq})


class ReplayFlow:
    """What is out, what the supervisor has done with it, and whether the next sample may go."""

    def __init__(self, window: int) -> None:
        self.window = window
        self.commanded_seq = -1
        self.decided = 0
        """Samples the supervisor has decided (a command with a new source_seq: one per estimate, in order)."""
        self.barriers_applied = 0
        self.in_flight: deque[int] = deque()
        """Seqs of the published samples not yet commanded, oldest first."""
        self.published = 0
        self.barriers = 0
        """Barriers published."""
        self.last_seq = -1
        self.said_through = -1
        self.bundled = 0
        """Samples in the bundle being collected."""

    # -- what the supervisor says (the node's handler thread) --------------------------------------------------
    def on_command(self, c: Command) -> None:
        if c.source_seq > self.commanded_seq:
            self.commanded_seq = c.source_seq
            self.decided += 1

    def on_state(self, s: SupervisorState) -> None:
        self.barriers_applied = max(self.barriers_applied, s.barriers_applied)

    # -- what the publishing loop asks -------------------------------------------------------------------------
    def room(self) -> bool:
        """The window has room for one more sample."""
        while self.in_flight and self.in_flight[0] <= self.commanded_seq:
            self.in_flight.popleft()
        return len(self.in_flight) < self.window

    def bundle_due(self, must_wait: bool) -> bool:
        """Put the collected bundle out before the next sample: it is full, or the loop is about to wait
        (``must_wait``: the next sample is not due yet; or the window is full)."""
        return self.bundled >= BUNDLE_MAX_SAMPLES or bool(self.bundled and (must_wait or not self.room()))

    def sample_sent(self, seq: int) -> None:
        self.in_flight.append(seq)
        self.last_seq = seq
        self.published += 1
        self.bundled += 1

    def through_to_say(self) -> int | None:
        """The seq an ``inputs_through`` Event should announce now (None: already said), marked as said."""
        if self.last_seq <= self.said_through:
            return None
        self.said_through = self.last_seq
        return self.last_seq

    def decided_through(self, seq: int) -> bool:
        return self.commanded_seq >= seq

    def drained(self) -> bool:
        """Every published sample has been commanded."""
        return self.commanded_seq >= self.last_seq

    def complete(self, drained: bool) -> bool:
        """The replay succeeded: drained in time and every published sample decided."""
        return drained and self.decided >= self.published

    def progress_line(self, schedule: ReplaySchedule, wall_s: float) -> str:
        return (f"progress samples={self.published} device_s={device_span_s(schedule, self.published):.3f} "
                f"wall_s={wall_s:.3f}")

    def done_line(self, schedule: ReplaySchedule, publish_s: float, wall_s: float, drained: bool) -> str:
        device_s = device_span_s(schedule, self.published)
        return (f"done samples={self.published} decided={self.decided} last_seq={self.last_seq} "
                f"commanded_seq={self.commanded_seq} publish_s={publish_s:.3f} wall_s={wall_s:.3f} "
                f"device_s={device_s:.3f} speed_x={device_s / wall_s:.2f} samples_per_s={self.published / wall_s:.0f} "
                f"drained={drained}")
