"""The replay schedule: what a replay publishes, in which order, and when (pure: no bus, no clock).

Why this order (docs/replay.md): the replay node stands in for the driver and the scheduler, so downstream
cannot tell the difference (DESIGN §5). For every recorded sample N, in seq order: the recorded set-point(s)
of seq N first (the supervisor pairs estimate N with set-point N, so it must be there before estimate N
can be), then sample N, then the other inputs the recording's viz node saw while N was the latest sample
(truth, device events, link status, the driver's and simulator's events, operator controls, injections),
in logging order within a kind (kinds in ``EXTRA_KINDS`` order: the recording keeps no order across
entities). Outputs of the nodes that run again (estimates, commands, supervisor states, their
events) are never republished: they are what the replay recomputes.

Operator controls and the driver's link events change the supervisor's decisions, so they are
**barriers**: the shell publishes one only once the supervisor has decided every sample published before
it, and before the next sample — the same control lands between the same two estimates on every replay.
An operator control goes after the sample its recorded answer (the supervisor's transition) was decided at,
not after the one the recorder had seen: the composed loop runs ahead of the recorder, so that is a sample or
more earlier than where the live supervisor acted.

Pacing is by device time: item i is due ``(t_i − t_first) / speed`` wall seconds after the start
(``speed = inf``: as fast as the pipeline allows). ``--loop`` shifts each further pass by the recording's
span in seq and device time, so downstream sees one monotonic stream.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import msgspec
from magrehab.viz.raw_messages import MESSAGE_OF_KIND, message_from_row, without_log_columns
from magrehab.viz.recordings import Recording
from magrehab.viz.replay_inputs import ReplayInputs

RECOMPUTED_SOURCES = frozenset({"estimator", "supervisor", "viz", "replay"})
"""Event sources that run again in a replay (the replay node too): their recorded events are not republished."""
PERIODIC_EVENT_KINDS = frozenset({"node_status"})
"""Housekeeping events (once a second of wall time, per node): meaningless in a replay."""
DRIVER_DECISION_EVENTS = frozenset({"link_fault", "link_restored"})
"""Driver events the supervisor acts on (``supervisor_node.DRIVER_LINK_EVENTS``): barriers."""
EXTRA_KINDS = ("truth", "device_event", "link_status", "event", "control", "inject")
REPLAYED_KINDS = ("sample", "setpoint", *EXTRA_KINDS)
"""The ``/raw/<kind>`` entities ``build_schedule`` reads."""


class ReplayItem(msgspec.Struct, frozen=True, gc=False):
    """One message to publish: ``topic`` is a ``SessionKeys`` attribute (``sample``, ``setpoint``…).

    A struct, not a dataclass: a schedule has several items per sample, and a frozen dataclass's ``__init__``
    (``object.__setattr__`` per field) cost ~0.1 s of a 60 s recording's start-up. ``gc=False``: it refers only to
    a message (itself untracked) and to numbers, so it can be in no reference cycle."""

    topic: str
    message: msgspec.Struct
    seq: int
    """The sample this item goes with (its own seq for samples and set-points)."""
    device_time_us: int
    """Device time that paces it (the sample's)."""
    barrier: bool = False
    """Publish only once the supervisor has decided every sample published before it."""


@dataclass(frozen=True)
class ReplaySchedule:
    """One pass of a recording, in publishing order, plus what a loop needs to shift further passes."""

    items: tuple[ReplayItem, ...]
    first_seq: int
    last_seq: int
    first_time_us: int
    last_time_us: int
    samples: int

    @property
    def span_s(self) -> float:
        return (self.last_time_us - self.first_time_us) * 1e-6

    def passes(self, loop: bool) -> Iterator[tuple[int, ReplayItem]]:
        """(pass index, item) for one pass, or forever with ``loop`` (each pass shifted past the previous)."""
        k = 0
        while True:
            for item in self.items:
                yield k, item if k == 0 else shifted(item, k * self.seq_period, k * self.time_period_us)
            k += 1
            if not loop or not self.items:
                return

    @property
    def seq_period(self) -> int:
        return self.last_seq - self.first_seq + 1

    @property
    def time_period_us(self) -> int:
        """The span plus one sample period, so the next pass's first sample follows the last one."""
        period_us = (self.last_time_us - self.first_time_us) // max(self.samples - 1, 1)
        return self.last_time_us - self.first_time_us + max(period_us, 1)


def due_s(device_time_us: int, first_time_us: int, speed: float) -> float:
    """Wall seconds after the start at which an item of this device time is due (0 for ``speed = inf``)."""
    if math.isinf(speed):
        return 0.0
    return (device_time_us - first_time_us) * 1e-6 / speed


def shifted(item: ReplayItem, seq_shift: int, time_shift_us: int) -> ReplayItem:
    """The item of a later loop pass: seq and device time moved on (``-1`` "no device time" stays)."""
    msg = item.message
    changes: dict[str, int] = {}
    if hasattr(msg, "seq"):
        changes["seq"] = msg.seq + seq_shift  # type: ignore[attr-defined]
    t = getattr(msg, "device_time_us", None)
    if t is not None and t >= 0:
        changes["device_time_us"] = t + time_shift_us
    return ReplayItem(item.topic, msgspec.structs.replace(msg, **changes) if changes else msg,
                      item.seq + seq_shift, item.device_time_us + time_shift_us, item.barrier)


def _topic(kind: str) -> str:
    return "events" if kind == "event" else kind


def _is_republished(kind: str, msg: msgspec.Struct) -> tuple[bool, bool]:
    """(republish it, it is a barrier)."""
    if kind == "event":
        src, ev_kind = msg.source, msg.kind  # type: ignore[attr-defined]
        if src in RECOMPUTED_SOURCES or ev_kind in PERIODIC_EVENT_KINDS:
            return False, False
        return True, src == "driver" and ev_kind in DRIVER_DECISION_EVENTS
    if kind == "control":
        operator = msg.origin == "operator"  # type: ignore[attr-defined]
        return operator, operator  # the supervisor's own orders to the scheduler are outputs
    return True, False


OPERATOR_TRIGGERS = {"pause": ("pause",), "resume": ("resume", "recover"), "stop": ("stop",),
                     "reset": ("reset", "recover")}
"""The transition triggers that answer each operator action (``supervisor_core.operator``)."""


def _answered_at_us(events: list[tuple[int, msgspec.Struct]], controls: list[tuple[int, msgspec.Struct]]
                    ) -> dict[int, int]:
    """For each operator control (by its index in ``controls``: ``(log_sample, message)``) the device time of the
    supervisor's transition that answered it: the one that names the control (``data["control_wall_ns"]``, which
    the recorder may log before or after the control itself); in a recording without that, the first unclaimed
    one with a matching trigger the recorder logged no earlier than the control. A refused control has none (it
    stays where the recorder saw it)."""
    answers = [(at, ev.data.get("trigger"), ev.device_time_us, ev.data.get("control_wall_ns"))  # type: ignore[attr-defined]
               for at, ev in events
               if ev.source == "supervisor" and ev.kind == "transition"]  # type: ignore[attr-defined]
    claimed: set[int] = set()
    out: dict[int, int] = {}
    named = {control_ns: j for j, (_, _, t_us, control_ns) in reversed(list(enumerate(answers)))
             if isinstance(control_ns, int) and t_us >= 0}
    for k, (_, msg) in enumerate(controls):
        j = named.get(msg.wall_ns)  # type: ignore[attr-defined]
        if j is not None:
            claimed.add(j)
            out[k] = answers[j][2]
    for k, (control_at, msg) in enumerate(controls):
        if k in out:
            continue
        triggers = OPERATOR_TRIGGERS.get(msg.action, ())  # type: ignore[attr-defined]
        for j, (logged_at, trigger, t_us, _) in enumerate(answers):
            if j not in claimed and trigger in triggers and logged_at >= control_at and t_us >= 0:
                claimed.add(j)
                out[k] = t_us
                break
    return out


def logged_messages(rec: Recording | ReplayInputs, kind: str) -> list[tuple[int, msgspec.Struct]]:
    """``(log_sample, message)`` of every recorded message of ``kind``, in logging order."""
    if isinstance(rec, ReplayInputs):
        return rec.logged.get(kind, [])
    type_ = MESSAGE_OF_KIND[kind]
    return [(int(row["log_sample"]), message_from_row(type_, without_log_columns(row))) for row in rec.messages(kind)]


def sample_window(device_times_us: Sequence[int], from_s: float, to_s: float) -> tuple[int, int]:
    """The device-time window [lo, hi] (µs) of ``--from``/``--to``; ValueError when no sample lies in it."""
    if not len(device_times_us):
        raise ValueError("the recording holds no samples")
    t0 = int(device_times_us[0])
    lo_us, hi_us = t0 + round(from_s * 1e6), t0 + (round(to_s * 1e6) if math.isfinite(to_s) else 1 << 62)
    if not any(lo_us <= t <= hi_us for t in device_times_us):
        raise ValueError(f"no samples between --from {from_s:g} s and --to {to_s:g} s "
                         f"(the recording spans {(int(device_times_us[-1]) - t0) * 1e-6:.3f} s)")
    return lo_us, hi_us


def window_span_s(device_times_us: Sequence[int], from_s: float, to_s: float) -> float:
    """Device time the replay of ``--from``/``--to`` covers (what ``build_schedule(...).span_s`` gives)."""
    lo_us, hi_us = sample_window(device_times_us, from_s, to_s)
    inside = [int(t) for t in device_times_us if lo_us <= t <= hi_us]
    return (inside[-1] - inside[0]) * 1e-6


def build_schedule(rec: Recording | ReplayInputs, from_s: float = 0.0, to_s: float = math.inf) -> ReplaySchedule:
    """The items of ``rec`` whose sample lies in [from_s, to_s] seconds of device time after the first sample.

    ``rec``: a ``read_recording`` of (at least) ``REPLAYED_KINDS``, or their ``read_replay_inputs``: the same
    schedule. ValueError when the recording has no samples in that window.
    """
    samples = rec.sample_messages()
    lo_us, hi_us = sample_window([s.device_time_us for s in samples], from_s, to_s)
    chosen = [s for s in samples if lo_us <= s.device_time_us <= hi_us]
    seqs = [s.seq for s in chosen]
    before: dict[int, list[ReplayItem]] = {}
    after: dict[int, list[ReplayItem]] = {}
    for _at, sp in logged_messages(rec, "setpoint"):
        before.setdefault(sp.seq, []).append(ReplayItem("setpoint", sp, sp.seq, sp.device_time_us))  # type: ignore[attr-defined]
    all_seqs = [s.seq for s in samples]
    all_times = [s.device_time_us for s in samples]
    head: list[ReplayItem] = []
    events = logged_messages(rec, "event")
    for kind in EXTRA_KINDS:
        rows = events if kind == "event" else logged_messages(rec, kind)
        kept = [(at, msg, *_is_republished(kind, msg)) for at, msg in rows]
        kept = [k for k in kept if k[2]]
        answered = _answered_at_us(events, [(at, msg) for at, msg, _, _ in kept]) if kind == "control" else {}
        for k, (at, msg, _, barrier) in enumerate(kept):
            if k in answered:  # after the sample the live supervisor had decided when it acted on it
                i = bisect.bisect_right(all_times, answered[k]) - 1
            else:  # after the latest sample at or before the one the viz node had seen last (logging order kept)
                i = bisect.bisect_right(all_seqs, at) - 1
            if i < 0:
                if chosen[0] is samples[0]:
                    head.append(ReplayItem(_topic(kind), msg, seqs[0], chosen[0].device_time_us, barrier))
                continue
            s = samples[i]
            if lo_us <= s.device_time_us <= hi_us:
                after.setdefault(s.seq, []).append(
                    ReplayItem(_topic(kind), msg, s.seq, s.device_time_us, barrier))
    items: list[ReplayItem] = [*head]
    for s in chosen:
        items += before.get(s.seq, [])
        items.append(ReplayItem("sample", s, s.seq, s.device_time_us))
        items += after.get(s.seq, [])
    return ReplaySchedule(tuple(items), seqs[0], seqs[-1], chosen[0].device_time_us, chosen[-1].device_time_us,
                          len(chosen))
