"""What the serial driver node does around ``DriverCore``, pure: each input in, a ``Duty`` out.

The node (nodes/driver.py) only moves things: it calls one method per port or bus input, under one lock, with
the input's host ``Clocks``, then carries the duty out — frames to the port, samples and device events to its
publish queue, link status and notices to the bus. Which events go out, when the link counts as down
(drivers/link_watch.py), how rejections are paced, which injections a real device refuses, whose liveliness
matters and which inputs read awake time are decided here, so they are testable without a port or a bus.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from magrehab.contracts import messages as bus
from magrehab.contracts.awake_clock import AwakeClock, Clocks
from magrehab.drivers import driver_notices as notices
from magrehab.drivers import protocol as proto
from magrehab.drivers.driver_core import DriverCore
from magrehab.drivers.driver_notices import Notice, RejectPacer
from magrehab.drivers.link_watch import LinkWatch

UNPLUG_TEXT = "injected unplug"
TICK_PERIOD_S = 0.010
"""How often the node calls ``tick``: the staleness STOP and the STOP heartbeats are at most this late."""
STATUS_PERIOD_S = 1.0
"""How often the node calls ``report`` (the ``LinkStatus``)."""
AWAKE_MAX_GAP_S = 0.040
"""Between two readings of the awake clock (the tick reads it every 10 ms, the reader per frame), more than
this is a host stall (contracts/awake_clock.py)."""


@dataclass
class Duty:
    """What the node does, in this order: write ``frames``, queue ``messages``, publish ``notices`` and ``status``,
    then call ``then`` (under the lock again) with whether every frame was written, and do its duty."""

    frames: list[proto.Message] = field(default_factory=list)
    messages: list[bus.Sample | bus.DeviceEvent] = field(default_factory=list)
    notices: list[Notice] = field(default_factory=list)
    status: bus.LinkStatus | None = None
    wait_s: float = 0.0
    """After a link failure: how long before the next open."""
    unplug: str | None = None
    """Break the port with this reason (an injected unplug): the reader then loses it."""
    log: str | None = None
    """A line for the node's log (a link fault)."""
    then: Callable[[bool, Clocks], Duty] | None = None


class DriverDuties:
    """``DriverCore`` plus the link watch, the reject pacer and the inject and liveliness rules. Not thread-safe."""

    def __init__(self, core: DriverCore, supervisor: str, allow_inject: bool = False,
                 rejected_on_bus: Callable[[], int] = lambda: 0) -> None:
        self.core, self.supervisor, self.allow_inject = core, supervisor, allow_inject
        self.rejected_on_bus = rejected_on_bus
        """Command payloads the bus runtime could not decode (they count as rejected commands)."""
        self.link = LinkWatch(core.port)
        self.pacer = RejectPacer()
        self.clock = AwakeClock(AWAKE_MAX_GAP_S)
        self.counters: dict[str, int] = {}
        """For the node's ``node_status``: host stalls."""

    def _awake(self, t: Clocks) -> float:
        """Awake time for the core's staleness (contracts/awake_clock.py), read by the inputs that decide with it."""
        now = self.clock.now(t.host_s)
        self.counters["host_stalls"] = self.clock.stalls
        return now

    def status(self) -> bus.LinkStatus:
        return self.core.link_status(extra_rejected=self.rejected_on_bus())

    def report(self, _t: Clocks) -> Duty:
        """The periodic ``LinkStatus``."""
        return Duty(status=self.status())

    # ---- the port --------------------------------------------------------------------------------------
    def opened(self, t: Clocks) -> Duty:
        self.core.on_connected()
        return Duty(notices=[self.link.opened(t.host_s)], status=self.status())

    def link_failed(self, text: str, was_open: bool, t: Clocks) -> Duty:
        """The port was lost (``was_open``) or did not open: wait, and say it if the outage begins."""
        wait_s, fault = self.link.lost(t.host_s, text) if was_open else self.link.open_failed(t.host_s, text)
        if fault is None:
            return Duty(wait_s=wait_s)
        self.core.on_disconnected()
        return Duty(notices=[fault], status=self.status(), wait_s=wait_s, log=text)

    def received(self, data: bytes, t: Clocks) -> Duty:
        core = self.core
        mismatch_before = core.counts_mismatch
        messages, frames = core.feed(data, t.wall_ns, self._awake(t))
        said = [notices.travel_stop(core.last_x1_m) for _ in frames]
        if core.counts_mismatch and not mismatch_before:
            said.append(notices.config_mismatch(core.params.encoder.counts_per_rev))
        return Duty(frames=frames, messages=messages, notices=said)

    def shutdown(self, t: Clocks) -> Duty:
        """The last frame before the port closes: a STOP."""
        return Duty(frames=[self.core.shutdown_stop(self._awake(t))])

    def closed(self, _t: Clocks) -> Duty:
        self.core.on_disconnected()
        return Duty(status=self.status())

    # ---- the bus ---------------------------------------------------------------------------------------
    def command(self, cmd: bus.Command, t: Clocks) -> Duty:
        """The supervisor's command: its frame (the command, or the STOP that answers a rejected one) if the port
        is up; a written, accepted one starts the closed-loop latency clock of its source sample."""
        core = self.core
        verdict = core.on_command(cmd, self._awake(t))
        duty = Duty(frames=[verdict.frame] if core.connected else [])
        if not verdict.accepted:
            said = self.pacer.rejected(cmd, verdict.reason, t.host_s)
            duty.notices += [] if said is None else [said]
        elif core.connected:
            duty.then = lambda written, after: self._written(cmd.source_seq, written, after)
        return duty

    def _written(self, source_seq: int, written: bool, t: Clocks) -> Duty:
        if written:
            self.core.record_loop_latency(source_seq, t.wall_ns)
        return Duty()

    def control(self, ctl: bus.Control, _t: Clocks) -> Duty:
        """An operator ``reset`` → RESET to the device (clears its latched stops); nothing else is the driver's."""
        if ctl.action != "reset":
            return Duty()
        return Duty(frames=[self.core.reset_frame()], then=lambda sent, _t: Duty(notices=[notices.reset(sent)]))

    def inject(self, inj: bus.Inject, _t: Clocks) -> Duty:
        """Driver-side faults: always on the simulated platform, on real hardware only with ``allow_inject``."""
        if inj.target != "driver":
            return Duty()
        if not (self.core.last_flags & proto.FLAG_SIMULATED or self.allow_inject):
            return Duty(notices=[notices.inject_refused(inj.kind)])
        if inj.kind == "unplug_serial":
            return Duty(notices=[notices.inject_outcome(inj.kind, True)], unplug=UNPLUG_TEXT)
        return Duty(notices=[notices.inject_outcome(inj.kind, self.core.on_inject(inj))])

    def liveliness(self, node: str, alive: bool, t: Clocks) -> Duty:
        """Only the supervisor's token matters: gone → STOP now."""
        if node != self.supervisor:
            return Duty()
        stop = self.core.on_supervisor_liveliness(alive, self._awake(t))
        return Duty(frames=[] if stop is None else [stop], notices=[notices.supervisor_token(alive, stop is not None)])

    def tick(self, t: Clocks) -> Duty:
        """~100 Hz: the staleness STOP and the STOP heartbeats (driver_core.py)."""
        core = self.core
        before = core.stale_stops
        stop = core.tick(self._awake(t))
        said = [notices.stale_stop(core.limits.command_stale_s)] if core.stale_stops > before else []
        return Duty(frames=[] if stop is None else [stop], notices=said)

    def summary(self) -> str:
        """The node's last stderr line."""
        st = self.core.link_status()
        return (f"magrehab-driver: stopped: {st.frames} frames, {st.seq_gaps} samples lost, "
                f"{st.commands_sent} commands sent, {st.commands_rejected} rejected, {st.stale_stops} stale stops\n")
