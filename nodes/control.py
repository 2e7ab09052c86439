"""The control process: driver, estimator, scheduler and supervisor cores in ONE real-time loop thread.

``python -m magrehab.nodes.control --session S --port PATH --protocol FILE --peak-force-n F
--critical-offset-m D [common node flags] [--loop-deadline S] [--cpu N] [--fifo PRIO] [--nice N]``

Once per sample, on the loop thread, synchronously: serial bytes in → ``DriverCore.feed`` → ``DualEstimator.step``
→ ``TrajectoryScheduler.step`` → ``SupervisorCore.step`` → ``DriverCore.on_command`` → the COMMAND frame written
to the port. No Zenoh call, no lock on that path: these are the same cores the isolated nodes run
(nodes/driver.py, estimator.py, scheduler.py, supervisor.py), with the same message adapters, only the
transport between them is a function call (ROS 2 component composition; docs/control-loop.md).

* **Publishing** (every key the isolated nodes publish: samples, device events, estimates, set-points, commands,
  the supervisor's Controls, states, events, link status, node status) goes through ``Outbox``: a bounded deque
  the loop appends to (no lock: a CPython deque append is atomic) and a side thread drains into Zenoh. When it
  is full the oldest item is dropped and counted (``publish_dropped`` in the ``control`` node status).
* **Inputs** (operator Controls, injections) arrive on the bus runtime's handler thread and go into a
  ``SimpleQueue`` the loop drains every cycle.
* **Liveliness**: the process holds the tokens of the four components it hosts (and its own, ``control``),
  and publishes a ``node_status`` for each, so the launcher, ``session status`` and observers see the session
  they see from the isolated deployment.
* **Independent stops**: a watchdog thread writes a STOP frame itself when the loop has not completed a cycle
  for ``--loop-deadline`` of awake time (contracts/awake_clock.py) and publishes ``loop_deadline_missed``; the
  loop, before its next command, latches the ``loop_deadline`` fault (an operator reset clears it); device
  staleness (no sample for ``--input-stale``) is measured by the loop; below these the firmware's command
  timeout and end stops; above them the launcher, which ends the session if this process dies.
"""

from __future__ import annotations

import collections
import contextlib
import gc
import logging
import math
import os
import queue
import select
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any

import serial
from magrehab.contracts import messages as bus
from magrehab.contracts.awake_clock import AwakeClock
from magrehab.contracts.bus import Node
from magrehab.contracts.config import PlatformParams
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.node_args import node_main, node_parser, open_node, parse_node_args
from magrehab.contracts.node_status import STATUS_KIND, status_data
from magrehab.contracts.paths import DEFAULT_PROTOCOL
from magrehab.drivers import protocol as proto
from magrehab.drivers.driver_core import DEFAULT_COMMAND_STALE_S, DriverCore, DriverLimits, ReconnectBackoff
from magrehab.drivers.serial_link import LINK_ERRORS, WRITE_TIMEOUT_S, try_write
from magrehab.estimation.estimator import DualEstimator
from magrehab.nodes.estimator import estimate_message, estimator_input
from magrehab.nodes.scheduler import PROTOCOL_DONE, apply_control, setpoint_message
from magrehab.scheduler.protocol_file import load_protocol
from magrehab.scheduler.trajectory import TrajectoryScheduler
from magrehab.supervisor.supervisor_core import LOOP_DEADLINE, SetpointInput, SupervisorCore
from magrehab.supervisor.supervisor_duties import INPUT_STALE_S, OPERATOR_ACTIONS
from magrehab.supervisor.supervisor_messages import supervisor_input, transition_event
from magrehab.supervisor.supervisor_policy import stops_at_once
from magrehab.supervisor.watchdog import SafetyLimits

log = logging.getLogger("magrehab.control")

NODE_NAME = "control"
COMPONENTS = ("driver", "estimator", "scheduler", "supervisor")
"""The components hosted here: their liveliness names and node-status sources, as in the isolated deployment."""
ORIGIN = "supervisor"
TICK_PERIOD_S = 0.010
"""Driver staleness tick (STOP heartbeats while not active) and device-staleness check."""
LINK_STATUS_PERIOD_S = 1.0
STATE_PERIOD_S = 0.2
"""``SupervisorState`` this often besides every transition (the isolated supervisor: 0.5 s): ``session status``
waits for one, and answers within ~0.5 s of joining."""
NODE_STATUS_PERIOD_S = 1.0
WAIT_MAX_S = 0.005
"""Longest the loop waits for bytes: it completes a cycle at least this often (the watchdog's heartbeat)."""
AWAKE_MAX_GAP_S = 0.040
"""Between two readings of the loop's clock (at least every ``WAIT_MAX_S``), more than this is a host stall."""
DEFAULT_LOOP_DEADLINE_S = 0.050
"""The watchdog's deadline: 10 periods at 200 Hz, 50 at 1 kHz; the loop's longest cycles under load are a
few ms (docs/control-loop.md)."""
WATCHDOG_PERIOD_S = 0.005
WATCHDOG_MAX_GAP_S = 0.020
"""The watchdog's own awake clock: a sleep of its own longer than this is a host stall, not the loop's fault."""
OUTBOX_MAX = 4096
"""Messages the publisher queue holds (~0.6 s of a 1 kHz session's ~6 messages per sample)."""
GC_COLLECT_PERIOD_S = 5.0
"""A young-generation collection at a safe point (right after a command went out) this often; the cyclic GC is
otherwise off in the control process (the messages are ``gc=False`` structs: they form no cycles)."""
READ_CHUNK = 4096
SWITCH_INTERVAL_S = 0.0005
"""The GIL is handed over at most this late (CPython's default 5 ms would let the publisher thread hold the loop
back for a whole sample period at 200 Hz)."""


class Outbox:
    """Bounded, drop-oldest, lock-free for the producer (the loop): ``put`` never blocks, a side thread publishes."""

    def __init__(self, node: Node, maxlen: int = OUTBOX_MAX) -> None:
        self.node = node
        self.items: collections.deque[tuple[str, Any]] = collections.deque(maxlen=maxlen)
        self.maxlen = maxlen
        self.dropped = 0
        self.high_water = 0
        self.published = 0
        self.errors = 0
        self._rfd, self._wfd = os.pipe()
        os.set_blocking(self._wfd, False)
        self._closing = False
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
        """Once per cycle, after the cycle's puts: one byte into a pipe (no lock; full pipe = already awake)."""
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._wfd, b"\0")

    def _run(self) -> None:
        self.native_id = threading.get_native_id()
        items, publish, rfd = self.items, self.node.publish, self._rfd
        while True:
            with contextlib.suppress(OSError):
                os.read(rfd, 4096)
            while items:
                key, msg = items.popleft()
                try:
                    publish(key, msg)
                    self.published += 1
                except Exception:  # the bus going away at shutdown must not kill the thread
                    self.errors += 1
            if self._closing:
                return

    def close(self, timeout_s: float = 2.0) -> None:
        """Publish what is queued, then stop the thread."""
        self._closing = True
        self.wake()
        self._thread.join(timeout_s)
        for fd in (self._rfd, self._wfd):
            with contextlib.suppress(OSError):
                os.close(fd)


class LoopPort:
    """The serial port as the loop uses it: open, wait-and-read, write whole frames; no lock (one writer at a
    time in practice: the loop, or the watchdog while the loop is stuck)."""

    def __init__(self, url: str, baud: int) -> None:
        self.url, self.baud = url, baud
        self.port: serial.SerialBase | None = None
        self.fd: int | None = None
        self.broken: str | None = None

    @property
    def is_open(self) -> bool:
        return self.port is not None

    def open(self) -> None:
        self.port = serial.serial_for_url(self.url, baudrate=self.baud, timeout=WAIT_MAX_S,
                                          write_timeout=WRITE_TIMEOUT_S)
        try:
            self.fd = self.port.fileno()
        except (AttributeError, OSError, ValueError, serial.SerialException):
            self.fd = None  # pyserial URL handlers: their own timed read
        self.broken = None

    def read(self, timeout_s: float) -> bytes:
        """What arrived within ``timeout_s`` (b"" if nothing); raises on a lost port."""
        port, fd = self.port, self.fd
        if port is None:
            raise serial.SerialException("port closed")
        if self.broken:
            raise serial.SerialException(self.broken)
        if fd is None:
            return port.read(port.in_waiting or 1)
        if not select.select((fd,), (), (), timeout_s)[0]:
            return b""
        data = os.read(fd, READ_CHUNK)
        if not data:
            raise serial.SerialException("device closed the port")
        return data

    def write(self, frame: bytes) -> bool:
        port = self.port
        if port is None or self.broken:
            return False
        self.broken = try_write(port, frame)
        return not self.broken

    def close(self) -> None:
        port, self.port, self.fd = self.port, None, None
        if port is not None:
            with contextlib.suppress(*LINK_ERRORS):
                port.close()


class ControlLoop:
    """The four cores and the per-sample path; ``run()`` is the loop thread's body."""

    def __init__(self, node: Node, params: PlatformParams, port: LoopPort, driver: DriverCore,
                 estimator: DualEstimator, scheduler: TrajectoryScheduler, supervisor: SupervisorCore,
                 protocol_name: str, input_stale_s: float = INPUT_STALE_S, allow_inject: bool = False,
                 loop_deadline_s: float = DEFAULT_LOOP_DEADLINE_S) -> None:
        self.node, self.keys, self.params, self.port = node, node.keys, params, port
        self.driver, self.estimator, self.scheduler, self.supervisor = driver, estimator, scheduler, supervisor
        self.protocol_name = protocol_name
        self.input_stale_s = input_stale_s
        self.allow_inject = allow_inject
        self.loop_deadline_s = loop_deadline_s
        self.outbox = Outbox(node)
        self.inbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.clock = AwakeClock(AWAKE_MAX_GAP_S)
        self.beat = 0
        """Cycles completed (the watchdog's heartbeat)."""
        self.watchdog_stops = 0
        """Set by the watchdog thread: STOPs it wrote because the loop missed its deadline."""
        self._watchdog_seen = 0
        self.stop_requested = False
        self.samples = 0
        self.commands = 0
        self.barriers_applied = 0
        self.longest_cycle_us = 0
        self.busy_us = 0
        """Time spent on received bytes (decode → command out, all samples of each read), µs in all."""
        self.waited_us = 0
        """Of ``busy_us``, the time this thread did not run (the host's other work, or the GIL held elsewhere)."""
        self.most_samples_per_read = 0
        """The largest backlog worked off at once (samples that waited in the port while the loop did not read)."""
        self._cmd_seq = 0
        self._published = 0
        self._last_est: bus.Estimate | None = None
        self._last_sample_s: float | None = None
        self._samples_stale = False
        self._done_reported = False
        self._stopped = False
        self._link_down_since: float | None = None
        self._link_attempts = 0
        self._backoff = ReconnectBackoff()
        self._next_open_s = 0.0
        self._pending_rejects = 0
        self._last_reject_event_s = -1e9
        self.gc_collections = 0
        self.fifo_priority: int | None = None
        """SCHED_FIFO priority the loop thread takes for itself (``--fifo``)."""
        self.native_id: int | None = None
        """The loop thread's kernel id (its scheduler statistics: ``LoopWatchdog``)."""
        self.thread_ident: int | None = None

    # ---- the loop thread -----------------------------------------------------------------------------
    def run(self) -> None:
        self.native_id, self.thread_ident = threading.get_native_id(), threading.get_ident()
        note = thread_fifo(self.fifo_priority)
        if note:
            sys.stderr.write(f"magrehab-control: note: {note}\n")
        mono = time.monotonic
        now = mono()
        next_tick, next_state, next_link, next_gc = now, now + STATE_PERIOD_S, now + LINK_STATUS_PERIOD_S, \
            now + GC_COLLECT_PERIOD_S
        self.driver.on_supervisor_liveliness(True, self._awake(now))  # the supervisor is here, in this thread
        self._publish_state()
        port, inbox, outbox = self.port, self.inbox, self.outbox
        while not self.stop_requested:
            now = mono()
            if not port.is_open:
                if now >= self._next_open_s:
                    self._open_port(now)
                if not port.is_open:
                    time.sleep(min(WAIT_MAX_S, max(0.0, self._next_open_s - now)))
            else:
                wait = min(WAIT_MAX_S, max(0.0, next_tick - now))
                try:
                    data = port.read(wait)
                except (*LINK_ERRORS, serial.SerialException) as e:
                    self._link_lost(f"port {port.url} lost: {e}", mono())
                    data = b""
                if data:
                    t0, cpu0, n0 = time.perf_counter_ns(), time.thread_time_ns(), self.samples
                    self._on_bytes(data)
                    cycle_us = (time.perf_counter_ns() - t0) // 1000
                    self.busy_us += cycle_us
                    self.waited_us += max(0, cycle_us - (time.thread_time_ns() - cpu0) // 1000)
                    if cycle_us > self.longest_cycle_us:
                        self.longest_cycle_us = cycle_us
                    if self.samples - n0 > self.most_samples_per_read:
                        self.most_samples_per_read = self.samples - n0
            while True:
                try:
                    item = inbox.get_nowait()
                except queue.Empty:
                    break
                self._handle(item)
            now = mono()
            if now >= next_tick:
                next_tick = max(next_tick + TICK_PERIOD_S, now)
                self._tick(now)
            if now >= next_state:
                next_state = max(next_state + STATE_PERIOD_S, now)
                self._publish_state()
            if now >= next_link:
                next_link = max(next_link + LINK_STATUS_PERIOD_S, now)
                outbox.put(self.keys.link_status, self.driver.link_status())
            if now >= next_gc:  # a safe point: the last command went out, the next sample is ~a period away
                next_gc = now + GC_COLLECT_PERIOD_S
                gc.collect(0)
                self.gc_collections += 1
            if self.watchdog_stops != self._watchdog_seen:
                self._latch_deadline_missed()
                self._stop_now()
            self.beat += 1
            outbox.wake()
        self._shutdown()

    def _awake(self, host_s: float) -> float:
        return self.clock.now(host_s)

    def _on_bytes(self, data: bytes) -> None:
        rx_ns = time.time_ns()
        now_s = self._awake(time.monotonic())
        driver, put, keys = self.driver, self.outbox.put, self.keys
        mismatch_before = driver.counts_mismatch
        msgs, writes = driver.feed(data, rx_ns, now_s)
        for frame in writes:  # a travel-limit STOP
            self.port.write(proto.encode(frame))
            self._event("driver", "travel_stop", "warning", "x1 reached a soft travel limit: driver stopped the "
                        "motor", {"x1_m": driver.last_x1_m or 0.0})
        for m in msgs:
            if type(m) is bus.Sample:
                put(keys.sample, m)
                self._on_sample(m, now_s)
            else:
                put(keys.device_event, m)
        if driver.counts_mismatch and not mismatch_before:
            self._event("driver", "config_mismatch", "error", "firmware counts_per_rev differs from the platform "
                        "file: x1 is wrong", {"platform_counts_per_rev": self.params.encoder.counts_per_rev})

    def _on_sample(self, s: bus.Sample, now_s: float) -> None:
        """The per-sample path: estimate → set-point → decision → command out."""
        self.samples += 1
        self.beat += 1  # progress: a backlog of samples read at once is worked off, not stuck
        self._last_sample_s = now_s
        if self._samples_stale:
            self._samples_stale = False
            self.supervisor.clear_fault("samples_stale")
        keys, put, sup = self.keys, self.outbox.put, self.supervisor
        est = estimate_message(self.estimator.step(estimator_input(self.params, s)))
        out = self.scheduler.step(s.device_time_us * 1e-6, s.x1_m)
        sp = setpoint_message(s, out)
        step = sup.step(supervisor_input(est, s.flags), SetpointInput(out.velocity_mps, out.done))
        self._last_est = est
        cmd = step.command
        self._command(s.seq, s.device_time_us, cmd.velocity_mps, cmd.enable, now_s)
        put(keys.estimate, est)
        put(keys.setpoint, sp)
        for action, from_m in step.scheduler_actions:
            ctl = bus.Control(action=action, from_m=from_m, wall_ns=time.time_ns(), origin=ORIGIN)  # type: ignore
            self._stopped = self._stopped or action == "stop"
            apply_control(self.scheduler, ctl)
            put(keys.control, ctl)
        if out.done and not self._done_reported:
            self._done_reported = True
            put(keys.events, bus.Event(
                device_time_us=s.device_time_us, wall_ns=time.time_ns(), source="scheduler", kind=PROTOCOL_DONE,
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
            driver.record_loop_latency(source_seq, time.time_ns())
        self.outbox.put(self.keys.command, cmd)
        if not verdict.accepted:
            self._pending_rejects += 1
            mono = time.monotonic()
            if mono - self._last_reject_event_s >= 1.0:
                self._event("driver", "command_rejected", "warning", f"command rejected ({verdict.reason}): motor "
                            "stopped", {"reason": verdict.reason or "", "seq": cmd.seq,
                                        "velocity_mps": velocity_mps, "count": self._pending_rejects},
                            device_time_us)
                self._pending_rejects, self._last_reject_event_s = 0, mono

    # ---- timers, inputs, faults ----------------------------------------------------------------------
    def _tick(self, host_s: float) -> None:
        now_s = self._awake(host_s)
        driver = self.driver
        before = driver.stale_stops
        frame = driver.tick(now_s)
        if frame is not None:
            self.port.write(proto.encode(frame))
        if driver.stale_stops > before:
            self._event("driver", "stale_stop", "warning", "no valid command for "
                        f"{driver.limits.command_stale_s * 1000:.0f} ms: driver stopped the motor")
        last = self._last_sample_s
        if last is not None and not self._samples_stale and now_s - last > self.input_stale_s:
            self._samples_stale = True
            self._fault("samples_stale", f"no sample for {self.input_stale_s * 1000:.0f} ms (link or device)")

    def _handle(self, item: Any) -> None:
        if isinstance(item, bus.Control):
            self._on_control(item)
        elif isinstance(item, bus.Inject):
            self._on_inject(item)

    def _on_control(self, c: bus.Control) -> None:
        if c.origin == ORIGIN or c.action not in OPERATOR_ACTIONS:
            return
        if c.action == "reset":  # the driver's part: RESET to the device (clears its latched stops)
            sent = self.port.write(proto.encode(self.driver.reset_frame()))
            self._event("driver", "reset_sent" if sent else "reset_not_sent", "info" if sent else "warning",
                        "RESET sent to the device" if sent else "RESET not sent: port down")
        self.barriers_applied += 1
        sup = self.supervisor
        tr = sup.operator(c.action)
        if tr is None:
            self._event("supervisor", "operator_refused", "warning", sup.refusal, {"action": c.action})
        elif stops_at_once(tr.state):
            self._stop_now()
        self._publish_transitions()
        self._publish_state()

    def _on_inject(self, inj: bus.Inject) -> None:
        if inj.target != "driver":
            return
        simulated = bool(self.driver.last_flags & proto.FLAG_SIMULATED)
        if not (simulated or self.allow_inject):
            self._event("driver", "inject_refused", "warning", f"inject {inj.kind} refused: real hardware "
                        "(start the session with --allow-fault-injection to permit it)")
            return
        if inj.kind == "unplug_serial":
            self.port.broken = "injected unplug"
            applied = True
        else:
            applied = self.driver.on_inject(inj)
        self._event("driver", "inject_applied" if applied else "inject_ignored", "info" if applied else "warning",
                    f"inject {inj.kind} {'applied' if applied else 'not supported by the driver'}")

    def _open_port(self, now: float) -> None:
        port = self.port
        try:
            port.open()
        except LINK_ERRORS as e:
            self._link_attempts += 1
            self._next_open_s = now + self._backoff.next_delay_s()
            if self._link_down_since is None:
                self._link_down_since = now
                self._link_fault(f"cannot open {port.url}: {e}")
            return
        self._backoff.reset()
        self.driver.on_connected()
        down = self._link_down_since
        self._event("driver", "link_restored" if down is not None else "link_open", "info", f"port {port.url} open",
                    {"outage_s": 0.0 if down is None else round(now - down, 3), "attempts": self._link_attempts})
        if down is not None:
            self.barriers_applied += 1
            self.supervisor.clear_fault("link")
            self._publish_state()
        self.outbox.put(self.keys.link_status, self.driver.link_status())
        self._link_down_since, self._link_attempts = None, 0

    def _link_lost(self, text: str, now: float) -> None:
        self.port.close()
        self._link_down_since = now
        self._next_open_s = now + self._backoff.next_delay_s()
        self._link_fault(text)

    def _link_fault(self, text: str) -> None:
        self.driver.on_disconnected()
        log.warning("%s", text)
        self._event("driver", "link_fault", "error", text)
        self.outbox.put(self.keys.link_status, self.driver.link_status())
        self.barriers_applied += 1
        self._fault("link", text)

    def _latch_deadline_missed(self) -> None:
        """The watchdog stopped the motor while this thread was stuck: a fault, latched until an operator reset."""
        self._watchdog_seen = self.watchdog_stops
        self.supervisor.set_fault(LOOP_DEADLINE, f"the control loop completed no cycle for "
                                  f"{self.loop_deadline_s * 1000:.0f} ms: the watchdog stopped the motor")
        self._publish_transitions()
        self._publish_state()

    def _fault(self, key: str, reason: str) -> None:
        self.supervisor.set_fault(key, reason)
        self._stop_now()
        self._publish_transitions()
        self._publish_state()

    def _stop_now(self) -> None:
        """A zero, disabled command now, without waiting for a sample that may never come."""
        e = self._last_est
        cmd = self.supervisor.idle_command(e.device_time_us if e else 0)
        self._command(e.seq if e else -1, e.device_time_us if e else bus.NO_DEVICE_TIME_US, cmd.velocity_mps,
                      cmd.enable, self._awake(time.monotonic()))

    # ---- outputs -------------------------------------------------------------------------------------
    def _publish_transitions(self) -> None:
        history = self.supervisor.history
        if self._published == len(history):
            return
        for tr in history[self._published:]:
            self.outbox.put(self.keys.events, transition_event(tr, time.time_ns()))
        self._published = len(history)
        self._publish_state()

    def _publish_state(self) -> None:
        e, core = self._last_est, self.supervisor
        self.outbox.put(self.keys.supervisor_state, bus.SupervisorState(
            seq=e.seq if e else -1, device_time_us=e.device_time_us if e else bus.NO_DEVICE_TIME_US,
            state=str(core.state), reason=core.machine.reason, faults=dict(core.active_faults),
            barriers_applied=self.barriers_applied))

    def _event(self, source: str, kind: str, level: bus.EventLevel, text: str, data: dict | None = None,
               device_time_us: int = bus.NO_DEVICE_TIME_US) -> None:
        self.outbox.put(self.keys.events, bus.Event(
            device_time_us=device_time_us, wall_ns=time.time_ns(), source=source, kind=kind, level=level,
            text=text, data=data or {}))

    def _shutdown(self) -> None:
        """Leaving: the supervisor's last command says stop, the driver's last frame is a STOP, port closed."""
        with contextlib.suppress(Exception):
            self._stop_now()
        self.port.write(proto.encode(self.driver.shutdown_stop(self._awake(time.monotonic()))))
        self.port.close()
        self.driver.on_disconnected()
        self.outbox.put(self.keys.link_status, self.driver.link_status())
        self._publish_state()

    def counters(self) -> dict[str, int]:
        """The ``control`` node status (read from another thread: ints, each read whole)."""
        return {"samples": self.samples, "commands": self.commands, "publish_dropped": self.outbox.dropped,
                "publish_queue_high_water": self.outbox.high_water, "publish_errors": self.outbox.errors,
                "publish_queue_max": self.outbox.maxlen, "watchdog_stops": self.watchdog_stops,
                "longest_cycle_us": self.longest_cycle_us, "host_stalls": self.clock.stalls,
                "busy_us_per_sample": self.busy_us // max(1, self.samples),
                "waited_us_per_sample": self.waited_us // max(1, self.samples),
                "most_samples_per_read": self.most_samples_per_read,
                "gc_collections": self.gc_collections}


class LoopWatchdog:
    """A thread of its own: when the loop completes no cycle for ``deadline_s`` of awake time, STOP to the port.

    It writes the frame itself (the loop may be stuck anywhere), once per missed deadline, counts it in
    ``loop.watchdog_stops`` and publishes ``loop_deadline_missed`` (with where the loop is); the loop latches the
    fault when it runs again. Awake time here also leaves out steps in which the loop thread, or a thread that may
    hold the GIL it needs (publisher, main), waited for a CPU (``ThreadSched``): on a loaded host a runnable thread
    the scheduler does not run is the host's stall, as a frozen VM is; a loop stuck in code or blocked in a call
    is caught. It needs the GIL like any Python thread: a loop stuck in C code holding it stalls this too, and the
    firmware's command timeout is the stop below (docs/control-loop.md)."""

    def __init__(self, loop: ControlLoop, deadline_s: float, fifo_priority: int | None = None) -> None:
        self.loop, self.deadline_s, self.fifo_priority = loop, deadline_s, fifo_priority
        self.clock = AwakeClock(WATCHDOG_MAX_GAP_S)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="loop-watchdog", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        thread_fifo(self.fifo_priority)  # the loop's note says whether it was permitted
        loop = self.loop
        outbox = getattr(loop, "outbox", None)
        threads = {"loop": lambda: getattr(loop, "native_id", None),  # the loop, and who may hold its GIL
                   "publisher": lambda: getattr(outbox, "native_id", None),
                   "main": lambda: threading.main_thread().native_id}
        sched = {name: ThreadSched() for name in threads}
        ran_before = dict.fromkeys(threads, 0)
        last_beat, last_s = loop.beat, self.clock.now(time.monotonic())
        stuck_s = queued_s = 0.0
        fired = False
        frame = proto.encode(proto.Command(0, 0.0, False))
        while not self._stop.wait(WATCHDOG_PERIOD_S):
            now = self.clock.now(time.monotonic())
            step_s, last_s = now - last_s, now
            waiting = False  # a thread the loop may need is runnable but got no CPU this step: the host's stall
            for name, tid in threads.items():
                state, ran = sched[name].read(tid())
                waiting = waiting or (state == "R" and ran == ran_before[name])
                ran_before[name] = ran
            beat = loop.beat
            if beat != last_beat:
                last_beat, stuck_s, queued_s, fired = beat, 0.0, 0.0, False
                continue
            if waiting:
                queued_s += step_s
            else:
                stuck_s += step_s
            if not fired and stuck_s > self.deadline_s and not loop.stop_requested:
                if loop.port.is_open:
                    loop.port.write(frame)
                fired = True
                loop.watchdog_stops += 1
                self._report(stuck_s, queued_s)
        for q in sched.values():
            q.close()

    def _report(self, stuck_s: float, queued_s: float) -> None:
        """Onto the bus now, from this thread (a deque append is atomic): recorded even if the loop never returns;
        with where the loop is (its innermost frames) and how long it waited for a CPU meanwhile."""
        outbox = getattr(self.loop, "outbox", None)
        if outbox is None:
            return
        where = ""
        frame = sys._current_frames().get(getattr(self.loop, "thread_ident", None) or -1)
        if frame is not None:
            where = " < ".join(f"{f.name}:{f.lineno}" for f in reversed(traceback.extract_stack(frame)[-4:]))
        outbox.put(self.loop.keys.events, bus.Event(
            device_time_us=bus.NO_DEVICE_TIME_US, wall_ns=time.time_ns(), source="control",
            kind="loop_deadline_missed", level="error", text=f"the control loop completed no cycle for "
            f"{stuck_s * 1000:.0f} ms of awake time: the watchdog stopped the motor",
            data={"watchdog_stops": self.loop.watchdog_stops, "stuck_ms": round(stuck_s * 1000, 1),
                  "queued_ms": round(queued_s * 1000, 1), "where": where}))
        outbox.wake()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(1.0)


class ThreadSched:
    """Whether a thread is runnable and how long it has run (Linux ``/proc/self/task/TID/{stat,schedstat}``, kept
    open: two ``pread``s). The kernel adds a wait for a CPU to the statistics only once the thread runs, so a
    thread waiting now shows as state ``R`` with a run time that does not advance."""

    def __init__(self) -> None:
        self._fds: tuple[int, int] | None = None
        self._tid: int | None = None

    def read(self, tid: int | None) -> tuple[str, int]:
        """(state letter, nanoseconds on a CPU) of thread ``tid``; ("?", 0) where the kernel does not say."""
        if tid is None:
            return "?", 0
        if tid != self._tid:
            self.close()
            self._tid = tid
            try:
                self._fds = (os.open(f"/proc/self/task/{tid}/stat", os.O_RDONLY),
                             os.open(f"/proc/self/task/{tid}/schedstat", os.O_RDONLY))
            except OSError:
                self._fds = None
        if self._fds is None:
            return "?", 0
        try:
            stat = os.pread(self._fds[0], 512, 0)
            ran = os.pread(self._fds[1], 64, 0).split()[0]
            return stat[stat.rindex(b")") + 2:][:1].decode(), int(ran)
        except (OSError, ValueError, IndexError):
            return "?", 0

    def close(self) -> None:
        fds, self._fds = self._fds, None
        for fd in fds or ():
            os.close(fd)


def thread_fifo(priority: int | None) -> str | None:
    """SCHED_FIFO for the calling thread only (Linux schedules threads): the loop and its watchdog, never the
    publisher, whose puts need Zenoh's own threads to run (a FIFO publisher starved them: queue full, drops) and
    the simulated device's process (a FIFO loop busy with a backlog starved it: its writes to the pty blocked).
    A note when not permitted, else None."""
    if priority is None:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError, ValueError) as e:
        return f"--fifo {priority}: not permitted ({e}; needs CAP_SYS_NICE or rtprio in limits.conf)"
    return None


def realtime_setup(cpu: int | None, nice: int | None) -> list[str]:
    """Optional affinity / nice for the whole process; a note for each one not permitted (SCHED_FIFO:
    ``thread_fifo``, per thread)."""
    notes = []
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, ValueError) as e:
            notes.append(f"--cpu {cpu}: not permitted ({e})")
    if nice is not None:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except OSError as e:
            notes.append(f"--nice {nice}: not permitted ({e})")
    return notes


def _positive(text: str) -> float:
    import argparse

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return v


def main(argv: list[str]) -> int:
    parser = node_parser("magrehab.nodes.control", "The control process: driver, estimator, scheduler and "
                         "supervisor in one real-time loop.")
    parser.add_argument("--port", required=True, help="Serial device path, or a pyserial URL.")
    parser.add_argument("--protocol", type=Path, default=DEFAULT_PROTOCOL, metavar="FILE")
    parser.add_argument("--peak-force-n", type=_positive, required=True, metavar="N")
    parser.add_argument("--critical-offset-m", type=_positive, required=True, metavar="M")
    parser.add_argument("--input-stale", type=_positive, default=INPUT_STALE_S, metavar="S",
                        help=f"Seconds without a sample before the supervisor latches samples_stale "
                             f"(default {INPUT_STALE_S:g}).")
    parser.add_argument("--command-stale", type=_positive, default=DEFAULT_COMMAND_STALE_S, metavar="S")
    parser.add_argument("--loop-deadline", type=_positive, default=DEFAULT_LOOP_DEADLINE_S, metavar="S",
                        help=f"Watchdog deadline of the loop, awake seconds (default {DEFAULT_LOOP_DEADLINE_S:g}).")
    parser.add_argument("--baud", type=int, default=None)
    parser.add_argument("--allow-inject", action="store_true")
    parser.add_argument("--cpu", type=int, default=None, help="Pin the process to this CPU.")
    parser.add_argument("--fifo", type=int, default=None, metavar="PRIO", help="SCHED_FIFO priority (1-99).")
    parser.add_argument("--nice", type=int, default=None, help="Nice value (negative needs privileges).")
    args = parse_node_args(parser, argv)
    ns = args.extra
    params = args.params()
    baud = ns.baud if ns.baud is not None else params.firmware.baud
    if baud <= 0:
        raise UserInputError(f"--baud: expected a positive integer, got {baud}")
    protocol = load_protocol(ns.protocol, params)
    node = open_node(args, NODE_NAME)
    tokens = [node.session.liveliness().declare_token(node.keys.alive(n)) for n in COMPONENTS]
    loop = ControlLoop(
        node, params, LoopPort(ns.port, baud),
        DriverCore(params, ns.port, DriverLimits.from_params(params, command_stale_s=ns.command_stale)),
        DualEstimator(params), TrajectoryScheduler(protocol, params, autostart=False),
        SupervisorCore(params, SafetyLimits(ns.peak_force_n, ns.critical_offset_m)), protocol.name,
        input_stale_s=ns.input_stale, allow_inject=ns.allow_inject, loop_deadline_s=ns.loop_deadline)
    k = node.keys
    for key, type_ in ((k.sample, bus.Sample), (k.device_event, bus.DeviceEvent), (k.estimate, bus.Estimate),
                       (k.setpoint, bus.Setpoint), (k.command, bus.Command), (k.control, bus.Control),
                       (k.supervisor_state, bus.SupervisorState), (k.events, bus.Event),
                       (k.link_status, bus.LinkStatus)):
        node.publisher(key, type_)  # declared here: the publisher thread never races a declaration
    node.subscribe(k.control, bus.Control, loop.inbox.put)
    node.subscribe(k.inject, bus.Inject, loop.inbox.put)
    node.every(NODE_STATUS_PERIOD_S, lambda: publish_statuses(node, loop))
    for note in realtime_setup(ns.cpu, ns.nice):
        sys.stderr.write(f"magrehab-control: note: {note}\n")
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    gc.collect()
    gc.freeze()
    gc.disable()
    loop.outbox.start()
    thread = threading.Thread(target=loop.run, name="control-loop", daemon=True)
    loop.fifo_priority = ns.fifo
    watchdog = LoopWatchdog(loop, ns.loop_deadline, ns.fifo)
    thread.start()
    watchdog.start()
    sys.stdout.write(f"magrehab-control: ready session {k.session} port {ns.port}\n")
    sys.stdout.flush()
    try:
        while not node.stopping and thread.is_alive():
            node.poll(0.1)
    finally:
        loop.stop_requested = True
        thread.join(3.0)
        watchdog.stop()
        loop.outbox.close()
        publish_statuses(node, loop)
        for t in tokens:
            with contextlib.suppress(Exception):
                t.undeclare()
        node.close()
    st = loop.driver.link_status()
    counters = " ".join(f"{key}={v}" for key, v in sorted(loop.counters().items()))
    sys.stderr.write(f"control: stopped; {st.frames} frames, {st.seq_gaps} samples lost, {st.commands_sent} "
                     f"commands sent, {st.commands_rejected} rejected, {st.stale_stops} stale stops; {counters}\n")
    return 0


def publish_statuses(node: Node, loop: ControlLoop) -> None:
    """The ``control`` node status, and one per hosted component with the counters the isolated nodes report
    (``received.sample`` at the estimator and scheduler, ``received.estimate`` at the supervisor)."""
    k = node.keys
    own = {**status_data(node), **loop.counters()}
    per = {"control": own, "driver": {"composed": 1},
           "estimator": {"received.sample": loop.samples, "composed": 1},
           "scheduler": {"received.sample": loop.samples, "composed": 1},
           "supervisor": {"received.estimate": loop.samples, "commands": loop.commands, "composed": 1}}
    for source, data in per.items():
        with contextlib.suppress(Exception):
            node.publish(k.events, bus.Event(device_time_us=bus.NO_DEVICE_TIME_US, wall_ns=time.time_ns(),
                                             source=source, kind=STATUS_KIND, level="info", text="", data=data))


if __name__ == "__main__":
    node_main(main, "magrehab.nodes.control")
