"""When the viz node sends what: its inputs, and the two cadences of its two streams (docs/viewer.md).

Thousands of messages a second come in; each is only mapped (``VizMapper``) when it arrives. The deferred
topics wait in the inbox until the next timer or urgent message (no wake-up each); events, state changes and
operator actions go to the viewer at once. Every ``--viewer-period`` what has come since is sent, min/max
decimated (``LiveDecimator``), to the live viewer; every ``--file-flush-period`` everything since the last
file write goes to the file at full rate, as one chunk per entity, and is flushed to the OS — so every
message is in the recording, and a killed node loses at most one file period.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import msgspec
from magrehab.contracts.messages import (
    Command,
    Control,
    DeviceEvent,
    Estimate,
    Event,
    Inject,
    LinkStatus,
    Sample,
    Setpoint,
    SupervisorState,
    Truth,
)
from magrehab.viz.decimate import LiveDecimator
from magrehab.viz.mapping import Batch, VizMapper, concat_batches

VIZ_INPUTS: tuple[tuple[str, type[msgspec.Struct], str, bool], ...] = (
    ("sample", Sample, "on_sample", False), ("estimate", Estimate, "on_estimate", False),
    ("setpoint", Setpoint, "on_setpoint", False), ("command", Command, "on_command", False),
    ("supervisor_state", SupervisorState, "on_supervisor_state", True), ("truth", Truth, "on_truth", False),
    ("events", Event, "on_event", True), ("device_event", DeviceEvent, "on_device_event", True),
    ("link_status", LinkStatus, "on_link_status", False), ("control", Control, "on_control", True),
    ("inject", Inject, "on_inject", True),
)
"""(topic, message type, ``VizMapper`` handler, urgent): an urgent topic is handled on arrival and sent to
the viewer at once; the others are deferred (handled in bulk at the next timer or urgent message)."""

Handler = Callable[[Any, bytes], None]


class StreamBatcher:
    """Takes the mapper's batches: to the viewer each ``send_live``, to the file each ``write_file``.

    ``logger`` is a ``RerunLogger`` (``streams``, ``write``, ``flush``); ``on_live_send(rec)`` is called with the
    viewer stream after each send to it (the lag probe)."""

    def __init__(self, mapper: VizMapper, logger: Any, on_live_send: Callable[[Any], None] = lambda _rec: None,
                 live: LiveDecimator | None = None) -> None:
        self.mapper = mapper
        self.logger = logger
        self.on_live_send = on_live_send
        self.live = live if live is not None else LiveDecimator()
        self.pending: list[Batch] = []
        """Full-rate batches waiting for the file's next write."""

    def send_live(self) -> None:
        """What has come since the last call: decimated to the viewer now, full rate to the file's next write."""
        batch = self.mapper.take()
        if "viewer" in self.logger.streams:
            self.logger.write(self.live.take(batch), ("viewer",))  # columns go out as sent: no flush needed
            self.on_live_send(self.logger.streams.get("viewer"))
        self.pending.append(batch)

    def at_once(self, handler: Handler) -> Handler:
        """Events, state changes, operator actions: to the viewer now, not at the next send."""
        def run(msg: Any, payload: bytes) -> None:
            handler(msg, payload)
            if self.mapper.urgent:
                self.send_live()
        return run

    def write_file(self, timeout_s: float) -> None:
        """Everything since the last write to the file, full rate, then flushed to the OS."""
        self.send_live()
        self.logger.write(concat_batches(self.pending), ("file",))
        self.pending.clear()
        self.logger.flush("file", timeout_s)

    def inputs(self) -> list[tuple[str, type[msgspec.Struct], Handler, bool]]:
        """(topic, type, handler, deferred) for each of ``VIZ_INPUTS``, urgent handlers wrapped by ``at_once``."""
        out = []
        for topic, type_, method, urgent in VIZ_INPUTS:
            handler = getattr(self.mapper, method)
            out.append((topic, type_, self.at_once(handler) if urgent else handler, not urgent))
        return out
