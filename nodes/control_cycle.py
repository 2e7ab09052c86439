"""The composed control loop's decisions, pure: the four cores per sample, and the inputs between samples.

``received`` runs one read's samples synchronously: ``DriverCore.feed`` → ``DualEstimator.step`` →
``TrajectoryScheduler.step`` → ``SupervisorCore.step`` → ``DriverCore.on_command`` → the COMMAND frame. No port,
bus or clock of its own: frames go to the port the loop gives it (``write``; ``broken`` for an injected unplug),
messages to ``put`` (the loop's publisher queue), and the host clocks are ``LoopClocks`` (a test's are fakes).
The link policy is ``LinkWatch``'s, rejections are paced by ``RejectPacer`` and the driver's events are
drivers/driver_notices.py's, as in the isolated driver node; the loop thread itself is nodes/control.py.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

from magrehab.contracts import messages as bus
from magrehab.contracts.awake_clock import AwakeClock
from magrehab.contracts.config import PlatformParams
from magrehab.contracts.keys import SessionKeys
from magrehab.drivers import driver_notices as notices
from magrehab.drivers import protocol as proto
from magrehab.drivers.driver_core import DriverCore
from magrehab.drivers.driver_notices import Notice, RejectPacer
from magrehab.drivers.link_watch import LinkWatch
from magrehab.estimation.estimator import DualEstimator
from magrehab.nodes.estimator import estimate_message, estimator_input
from magrehab.nodes.scheduler import PROTOCOL_DONE, apply_control, setpoint_message
from magrehab.scheduler.trajectory import TrajectoryScheduler
from magrehab.supervisor.supervisor_core import LOOP_DEADLINE, SetpointInput, SupervisorCore
from magrehab.supervisor.supervisor_duties import INPUT_STALE_S, OPERATOR_ACTIONS
from magrehab.supervisor.supervisor_messages import supervisor_input, transition_event
from magrehab.supervisor.supervisor_policy import stops_at_once

ORIGIN = "supervisor"
AWAKE_MAX_GAP_S = 0.040
"""Between two readings of the loop's clock (at least every ``WAIT_MAX_S``), more than this is a host stall."""
DEFAULT_LOOP_DEADLINE_S = 0.050
"""The watchdog's deadline: 10 periods at 200 Hz, 50 at 1 kHz; the loop's longest cycles under load are a
few ms (docs/control-loop.md)."""
INJECT_PERMIT = "start the session with --allow-fault-injection"


class LoopClocks(NamedTuple):
    host_s: Callable[[], float]
    """Monotonic host seconds (``time.monotonic``)."""
    wall_ns: Callable[[], int]
    """Host wall clock (``time.time_ns``): message stamps and the closed-loop latency's write time."""


class FramePort(Protocol):
    url: str
    broken: str | None

    def write(self, frame: bytes) -> bool: ...


class ControlCycle:
    """The cores and the per-sample path of one loop thread. Not thread-safe: only ``watchdog_stops`` is written by
    another thread (the watchdog's), and read here as a whole int."""

    def __init__(self, keys: SessionKeys, params: PlatformParams, port: FramePort, put: Callable[[str, Any], None],
                 clocks: LoopClocks, driver: DriverCore, estimator: DualEstimator, scheduler: TrajectoryScheduler,
                 supervisor: SupervisorCore, protocol_name: str, input_stale_s: float = INPUT_STALE_S,
                 allow_inject: bool = False, loop_deadline_s: float = DEFAULT_LOOP_DEADLINE_S) -> None:
        self.keys, self.params, self.port, self.put = keys, params, port, put
        self._host_s, self._wall_ns = clocks
        self.driver, self.estimator, self.scheduler, self.supervisor = driver, estimator, scheduler, supervisor
        self.protocol_name = protocol_name
        self.input_stale_s = input_stale_s
        self.allow_inject = allow_inject
        self.loop_deadline_s = loop_deadline_s
        self.clock = AwakeClock(AWAKE_MAX_GAP_S)
        self.link = LinkWatch(port.url)
        self.pacer = RejectPacer()
        self.beat = 0
        """Cycles completed (the watchdog's heartbeat)."""
        self.watchdog_stops = 0
        """Set by the watchdog thread: STOPs it wrote because the loop missed its deadline."""
        self._watchdog_seen = 0
        self.samples = 0
        self.commands = 0
        self.barriers_applied = 0
        self._cmd_seq = 0
        self._published = 0
        self._last_est: bus.Estimate | None = None
        self._last_sample_s: float | None = None
        self._samples_stale = False
        self._done_reported = False
        self._stopped = False

    def _awake(self, host_s: float) -> float:
        return self.clock.now(host_s)

    def start(self) -> None:
        self.driver.on_supervisor_liveliness(True, self._awake(self._host_s()))  # the supervisor is here
        self.publish_state()

    def end_cycle(self) -> None:
        """A cycle completed: a missed deadline the watchdog saw meanwhile is latched, then the heartbeat."""
        if self.watchdog_stops != self._watchdog_seen:
            self._latch_deadline_missed()
            self._stop_now()
        self.beat += 1

    # ---- the per-sample path ---------------------------------------------------------------------------
    def received(self, data: bytes) -> None:
        rx_ns = self._wall_ns()
        now_s = self._awake(self._host_s())
        driver, put, keys = self.driver, self.put, self.keys
        mismatch_before = driver.counts_mismatch
        msgs, writes = driver.feed(data, rx_ns, now_s)
        for frame in writes:  # a travel-limit STOP
            self.port.write(proto.encode(frame))
            self._notify(notices.travel_stop(driver.last_x1_m))
        for m in msgs:
            if type(m) is bus.Sample:
                put(keys.sample, m)
                self._on_sample(m, now_s)
            else:
                put(keys.device_event, m)
        if driver.counts_mismatch and not mismatch_before:
            self._notify(notices.config_mismatch(self.params.encoder.counts_per_rev))

    def _on_sample(self, s: bus.Sample, now_s: float) -> None:
        """Estimate → set-point → decision → command out."""
        self.samples += 1
        self.beat += 1  # progress: a backlog of samples read at once is worked off, not stuck
        self._last_sample_s = now_s
        if self._samples_stale:
            self._samples_stale = False
            self.supervisor.clear_fault("samples_stale")
        keys, put, sup = self.keys, self.put, self.supervisor
        est = estimate_message(self.estimator.step(estimator_input(self.params, s)))
        out = self.scheduler.step(s.device_time_us * 1e-6, s.x1_m)
        step = sup.step(supervisor_input(est, s.flags), SetpointInput(out.velocity_mps, out.done))
        self._last_est = est
        cmd = step.command
        self._command(s.seq, s.device_time_us, cmd.velocity_mps, cmd.enable, now_s)
        put(keys.estimate, est)
        put(keys.setpoint, setpoint_message(s, out))  # only the bus needs it: built after the command went out
        for action, from_m in step.scheduler_actions:
            ctl = bus.Control(action=action, from_m=from_m, wall_ns=self._wall_ns(), origin=ORIGIN)  # type: ignore
            self._stopped = self._stopped or action == "stop"
            apply_control(self.scheduler, ctl)
            put(keys.control, ctl)
        if out.done and not self._done_reported:
            self._done_reported = True
            put(keys.events, bus.Event(
                device_time_us=s.device_time_us, wall_ns=self._wall_ns(), source="scheduler", kind=PROTOCOL_DONE,
                level="info", text=f"protocol {self.protocol_name!r} {'stopped' if self._stopped else 'done'}",
                data={"seq": s.seq, "stopped": self._stopped}))
        if step.transitions:
            self._publish_transitions()

    def _command(self, source_seq: int, device_time_us: int, velocity_mps: float, enable: bool,
                 now_s: float) -> None:
        """The supervisor's command through the driver's checks to the port (and onto the bus); after a missed
        deadline not yet latched (the loop stalled anywhere, even between decision and write) a stop instead."""
        if self.watchdog_stops != self._watchdog_seen:
            self._latch_deadline_missed()
            velocity_mps, enable = 0.0, False
        self._cmd_seq += 1
        self.commands += 1
        cmd = bus.Command(seq=self._cmd_seq, source_seq=source_seq, device_time_us=device_time_us,
                          velocity_mps=velocity_mps, enable=enable)
        driver = self.driver
        verdict = driver.on_command(cmd, now_s)
        if driver.connected and self.port.write(proto.encode(verdict.frame)) and verdict.accepted:
            driver.record_loop_latency(source_seq, self._wall_ns())
        self.put(self.keys.command, cmd)
        if not verdict.accepted:
            said = self.pacer.rejected(cmd, verdict.reason, self._host_s())
            if said is not None:
                self._notify(said)

    # ---- timers, inputs, faults ------------------------------------------------------------------------
    def tick(self, host_s: float) -> None:
        """~100 Hz: the driver's staleness STOP and heartbeats; device staleness (no sample for a while)."""
        now_s = self._awake(host_s)
        driver = self.driver
        before = driver.stale_stops
        frame = driver.tick(now_s)
        if frame is not None:
            self.port.write(proto.encode(frame))
        if driver.stale_stops > before:
            self._notify(notices.stale_stop(driver.limits.command_stale_s))
        last = self._last_sample_s
        if last is not None and not self._samples_stale and now_s - last > self.input_stale_s:
            self._samples_stale = True
            self._fault("samples_stale", f"no sample for {self.input_stale_s * 1000:.0f} ms (link or device)")

    def handle(self, item: Any) -> None:
        """A bus input: an operator ``Control`` or an ``Inject``."""
        if isinstance(item, bus.Control):
            self._on_control(item)
        elif isinstance(item, bus.Inject):
            self._on_inject(item)

    def _on_control(self, c: bus.Control) -> None:
        if c.origin == ORIGIN or c.action not in OPERATOR_ACTIONS:
            return
        if c.action == "reset":  # the driver's part: RESET to the device (clears its latched stops)
            self._notify(notices.reset(self.port.write(proto.encode(self.driver.reset_frame()))))
        self.barriers_applied += 1
        sup = self.supervisor
        tr = sup.operator(c.action)
        if tr is None:
            self._event("supervisor", "operator_refused", "warning", sup.refusal, {"action": c.action})
        elif stops_at_once(tr.state):
            self._stop_now()
        self._publish_transitions(answering=c)
        self.publish_state()

    def _on_inject(self, inj: bus.Inject) -> None:
        if inj.target != "driver":
            return
        if not (self.driver.last_flags & proto.FLAG_SIMULATED or self.allow_inject):
            self._notify(notices.inject_refused(inj.kind, INJECT_PERMIT))
            return
        if inj.kind == "unplug_serial":
            self.port.broken = "injected unplug"
            applied = True
        else:
            applied = self.driver.on_inject(inj)
        self._notify(notices.inject_outcome(inj.kind, applied))

    def opened(self, host_s: float) -> None:
        """The loop opened the port: ``link_open``, or ``link_restored`` and the link fault cleared."""
        restored = self.link.down_since_s is not None
        self.driver.on_connected()
        self._notify(self.link.opened(host_s))
        if restored:
            self.barriers_applied += 1
            self.supervisor.clear_fault("link")
            self.publish_state()
        self.report_link()

    def open_failed(self, text: str, host_s: float) -> tuple[float, str | None]:
        """An open failed: (seconds before the next, the line to log if this failure began an outage, which
        latches the link fault)."""
        wait_s, fault = self.link.open_failed(host_s, text)
        if fault is not None:
            self._link_fault(fault)
        return wait_s, None if fault is None else text

    def lost(self, text: str, host_s: float) -> tuple[float, str]:
        """The loop lost the open port (and closed it): the link fault; (seconds before the next open, the line
        to log)."""
        wait_s, fault = self.link.lost(host_s, text)
        self._link_fault(fault)
        return wait_s, text

    def _link_fault(self, fault: Notice) -> None:
        self.driver.on_disconnected()
        self._notify(fault)
        self.report_link()
        self.barriers_applied += 1
        self._fault("link", fault.text)

    def _latch_deadline_missed(self) -> None:
        """The watchdog stopped the motor while this thread was stuck: a fault, latched until an operator reset."""
        self._watchdog_seen = self.watchdog_stops
        self.supervisor.set_fault(LOOP_DEADLINE, f"the control loop completed no cycle for "
                                  f"{self.loop_deadline_s * 1000:.0f} ms: the watchdog stopped the motor")
        self._publish_transitions()
        self.publish_state()

    def _fault(self, key: str, reason: str) -> None:
        self.supervisor.set_fault(key, reason)
        self._stop_now()
        self._publish_transitions()
        self.publish_state()

    def _stop_now(self) -> None:
        """A zero, disabled command now, without waiting for a sample that may never come."""
        e = self._last_est
        cmd = self.supervisor.idle_command(e.device_time_us if e else 0)
        self._command(e.seq if e else -1, e.device_time_us if e else bus.NO_DEVICE_TIME_US, cmd.velocity_mps,
                      cmd.enable, self._awake(self._host_s()))

    def shutdown(self) -> None:
        """Leaving, before the port closes: the supervisor's last command says stop, the driver's last frame is a
        STOP."""
        with contextlib.suppress(Exception):  # the driver's STOP below goes out whatever failed
            self._stop_now()
        self.port.write(proto.encode(self.driver.shutdown_stop(self._awake(self._host_s()))))

    def closed(self) -> None:
        """The loop closed the port."""
        self.driver.on_disconnected()
        self.report_link()
        self.publish_state()

    # ---- outputs ---------------------------------------------------------------------------------------
    def report_link(self) -> None:
        self.put(self.keys.link_status, self.driver.link_status())

    def _publish_transitions(self, answering: bus.Control | None = None) -> None:
        """Events for the transitions not yet published; ``answering``: the operator control they answer."""
        history = self.supervisor.history
        if self._published == len(history):
            return
        control_ns = None if answering is None else answering.wall_ns
        for tr in history[self._published:]:
            self.put(self.keys.events, transition_event(tr, self._wall_ns(), control_ns))
        self._published = len(history)
        self.publish_state()

    def publish_state(self) -> None:
        e, core = self._last_est, self.supervisor
        self.put(self.keys.supervisor_state, bus.SupervisorState(
            seq=e.seq if e else -1, device_time_us=e.device_time_us if e else bus.NO_DEVICE_TIME_US,
            state=str(core.state), reason=core.machine.reason, faults=dict(core.active_faults),
            barriers_applied=self.barriers_applied))

    def _notify(self, notice: Notice) -> None:
        """A driver notice onto the bus (source ``driver``, as the isolated driver node says it)."""
        self.put(self.keys.events, notice.event("driver", self._wall_ns()))

    def _event(self, source: str, kind: str, level: bus.EventLevel, text: str, data: dict | None = None) -> None:
        self.put(self.keys.events, bus.Event(device_time_us=bus.NO_DEVICE_TIME_US, wall_ns=self._wall_ns(),
                                             source=source, kind=kind, level=level, text=text, data=data or {}))
