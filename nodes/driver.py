"""The serial driver node: the platform's serial port on one side, the session's Zenoh bus on the other.

``python -m magrehab.nodes.driver --session S --port PATH_OR_URL [--listen EP ...] [--connect EP ...]``

A thin shell around ``DriverCore`` (drivers/driver_core.py), which makes every decision. Two threads:

* the **reader** owns the port: it opens it (``serial.serial_for_url``: plain paths, ``loop://``,
  ``socket://``), blocks in a short read, feeds the core and publishes samples and device events straight
  away (publishers are declared up front, and a Zenoh put is thread-safe), and on a lost port publishes a
  ``link_fault`` and reopens it with exponential backoff (50 ms → 1 s), then ``link_restored``;
* the **handler** thread (``Node.run``) takes commands, control, inject and the supervisor's liveliness,
  runs the staleness tick (100 Hz) and the LinkStatus (1 Hz). Reading the port at 1 kHz never waits on it.

One lock serialises calls into the core, another the port's writes (whole frames, never interleaved).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import queue
import select
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import serial
import zenoh
from magrehab.contracts import messages as bus
from magrehab.contracts.awake_clock import AwakeClock
from magrehab.contracts.bus import BusConfig, Node, endpoints
from magrehab.contracts.calibration import load_believed
from magrehab.contracts.config import PlatformParams, load_platform
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.keys import SessionKeys, check_name
from magrehab.contracts.node_args import add_security_flags, security_options
from magrehab.contracts.node_shape import Input, NodeShape, drive_node
from magrehab.drivers import protocol as proto
from magrehab.drivers.driver_core import DEFAULT_COMMAND_STALE_S, DriverCore, DriverLimits, ReconnectBackoff

log = logging.getLogger("magrehab.driver")

READ_TIMEOUT_S = 0.010
"""Longest a read blocks: bounds how late the reader notices a stop request or a broken write."""
WRITE_TIMEOUT_S = 0.300
"""A write blocked this long means the device is not reading: past its own 250 ms command timeout, and past
the host stalls of this machine (up to ~130 ms seen), which a 100 ms timeout took for a lost cable."""
TICK_PERIOD_S = 0.010
AWAKE_MAX_GAP_S = 0.040
"""Between two readings of the core's clock (the tick reads it every 10 ms, the reader per frame), more than
this is a host stall (contracts/awake_clock.py)."""
STATUS_PERIOD_S = 1.0
REJECT_EVENT_PERIOD_S = 1.0
"""At most one ``command_rejected`` Event per second (with the count), so a rogue flood cannot flood events."""
READER_JOIN_S = 2.0
SOURCE = "driver"
LINK_ERRORS = (serial.SerialException, OSError, ValueError)


class PortLink:
    """The serial port: open, read what is there, write whole frames; failures surface as exceptions."""

    def __init__(self, url: str, baud: int) -> None:
        self.url, self.baud = url, baud
        self._port: serial.SerialBase | None = None
        self._write_lock = threading.Lock()
        self.broken: str | None = None
        """Set by a failed write (or an injected unplug); the reader then treats the port as lost."""

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def open(self) -> None:
        self._port = serial.serial_for_url(self.url, baudrate=self.baud, timeout=READ_TIMEOUT_S,
                                           write_timeout=WRITE_TIMEOUT_S)
        self.broken = None

    def read(self) -> bytes:
        port = self._port
        if port is None:
            raise serial.SerialException("port closed")
        return port.read(port.in_waiting or 1)

    def write(self, frame: bytes) -> bool:
        """Write one frame; False (and ``broken`` set) if the port is closed or the write failed."""
        with self._write_lock:
            port = self._port
            if port is None or self.broken:
                return False
            self.broken = try_write(port, frame)
            return not self.broken

    def close(self) -> None:
        with self._write_lock:
            port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(*LINK_ERRORS):
                port.close()


def try_write(port: serial.SerialBase, frame: bytes) -> str | None:
    """Write one frame within ``WRITE_TIMEOUT_S``: None, or the failure's text (the link is then broken)."""
    try:
        write_all(port, frame, WRITE_TIMEOUT_S)
    except (*LINK_ERRORS, serial.SerialTimeoutException) as e:
        return f"write failed: {e}"
    return None


def write_all(port: serial.SerialBase, frame: bytes, timeout_s: float) -> None:
    """Write every byte of ``frame``, waiting for room at most ``timeout_s`` in all.

    Why not ``port.write`` with pyserial's ``write_timeout``: pyserial (3.5, serialposix) checks its deadline
    right after ``os.write`` even when nothing is left to write, so a thread descheduled for that long
    between the two (a host stall, docs/performance.md) raised "Write timeout" for a frame already sent, and
    the driver declared the port lost (seen in soaks). Here the deadline only matters while bytes remain.
    Ports without a file descriptor (pyserial's URL handlers) keep pyserial's own write.
    """
    try:
        fd = port.fileno()
    except (AttributeError, OSError, ValueError, serial.SerialException):
        port.write(frame)
        return
    view = memoryview(frame)
    deadline = time.monotonic() + timeout_s
    while view:
        try:
            view = view[os.write(fd, view):]
        except BlockingIOError:
            pass
        except OSError as e:
            raise serial.SerialException(f"write failed: {e}") from None
        if view:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([], [fd], [], left)[1]:
                raise serial.SerialTimeoutException("Write timeout")


class SerialDriverNode(NodeShape):
    """A PortLink and a DriverCore as a node (contracts/node_shape.py); ``emit`` is thread-safe (a Zenoh put)."""

    def __init__(self, core: DriverCore, link: PortLink, supervisor: str, allow_inject: bool = False,
                 name: str = SOURCE, rejected_on_bus: Callable[[], int] = lambda: 0) -> None:
        super().__init__()
        self.name = name
        self.core, self.link = core, link
        self.rejected_on_bus = rejected_on_bus
        """Command payloads the bus runtime could not decode (they count as rejected commands)."""
        self.supervisor = supervisor
        self.allow_inject = allow_inject
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name="serial-reader", daemon=True)
        # Samples go out through a queue and a thread of their own: a Zenoh put with BLOCK congestion
        # control waits for slow subscribers, and if the reader waited with it the pty would not be drained,
        # the device's output buffer would overflow and whole frames would be lost (seen at 1 kHz under load).
        self._outbox: queue.SimpleQueue[tuple[str, Any] | None] = queue.SimpleQueue()
        self._publisher = threading.Thread(target=self._publish_loop, name="sample-publisher", daemon=True)
        self._pending_rejects = 0
        self._last_reject_event_s = -1e9
        self.clock = AwakeClock(AWAKE_MAX_GAP_S)
        # Declared up front by the runtime, so the reader thread never races a declaration.
        self.outputs.update(sample=bus.Sample, device_event=bus.DeviceEvent, link_status=bus.LinkStatus,
                            events=bus.Event)
        self.inputs.update(command=Input(bus.Command, self._on_command), control=Input(bus.Control, self._on_control),
                           inject=Input(bus.Inject, self._on_inject))
        self.on_liveliness = self._on_liveliness
        self.timers += [(TICK_PERIOD_S, self._tick), (STATUS_PERIOD_S, self._publish_status)]

    def _awake(self) -> float:
        """Awake time for the core's staleness (awake_clock.py; call with ``_lock`` held: one caller at a time)."""
        t = self.clock.now(time.monotonic())
        self.counters["host_stalls"] = self.clock.stalls
        return t

    # ---- lifecycle -----------------------------------------------------------------------------------

    def start(self) -> None:
        self._publisher.start()
        self._reader.start()

    def _publish_loop(self) -> None:
        publish = self.emit
        while (item := self._outbox.get()) is not None:
            with contextlib.suppress(Exception):  # the bus going away at shutdown must not kill the thread
                publish(*item)

    def stop(self) -> None:
        self.shutdown()

    def shutdown(self) -> None:
        """STOP to the device first, then stop reading, close the port, say goodbye on the bus."""
        with self._lock:
            frame = self.core.shutdown_stop(self._awake())
        self._write(frame)
        self._stop.set()
        self._reader.join(READER_JOIN_S)
        self._outbox.put(None)  # after the last sample read: everything read is still published
        self._publisher.join(READER_JOIN_S)
        self.link.close()
        with self._lock:
            self.core.on_disconnected()
            status = self._status()
        with contextlib.suppress(Exception):
            self.emit("link_status", status)

    # ---- the reader thread ---------------------------------------------------------------------------

    def _read_loop(self) -> None:
        backoff = ReconnectBackoff()
        down_since: float | None = None
        attempts = 0
        while not self._stop.is_set():
            if not self.link.is_open:
                try:
                    self.link.open()
                except LINK_ERRORS as e:
                    attempts += 1
                    if down_since is None:
                        down_since = time.monotonic()
                        self._link_fault(f"cannot open {self.link.url}: {e}")
                    self._stop.wait(backoff.next_delay_s())
                    continue
                backoff.reset()
                with self._lock:
                    self.core.on_connected()
                    status = self._status()
                self._event("link_restored" if down_since is not None else "link_open", "info",
                            f"port {self.link.url} open", {"outage_s": 0.0 if down_since is None else
                                                           round(time.monotonic() - down_since, 3),
                                                           "attempts": attempts})
                self.emit("link_status", status)
                down_since, attempts = None, 0
            try:
                if self.link.broken:
                    raise serial.SerialException(self.link.broken)
                data = self.link.read()
            except LINK_ERRORS as e:
                self.link.close()
                down_since = time.monotonic()
                self._link_fault(f"port {self.link.url} lost: {e}")
                self._stop.wait(backoff.next_delay_s())
                continue
            if data:
                self._on_bytes(data)

    def _on_bytes(self, data: bytes) -> None:
        rx_ns = time.time_ns()
        with self._lock:
            mismatch_before = self.core.counts_mismatch
            msgs, writes = self.core.feed(data, rx_ns, self._awake())
            mismatch = self.core.counts_mismatch and not mismatch_before
        for frame in writes:
            self._write(frame)
            self._event("travel_stop", "warning", "x1 reached a soft travel limit: driver stopped the motor",
                        {"x1_m": self.core.last_x1_m or 0.0})
        sample_key, event_key, put = "sample", "device_event", self._outbox.put
        for m in msgs:
            put((sample_key if isinstance(m, bus.Sample) else event_key, m))
        if mismatch:
            self._event("config_mismatch", "error", "firmware counts_per_rev differs from the platform file: "
                        "x1 is wrong", {"platform_counts_per_rev": self.core.params.encoder.counts_per_rev})

    def _link_fault(self, text: str) -> None:
        with self._lock:
            self.core.on_disconnected()
            status = self._status()
        log.warning("%s", text)
        self._event("link_fault", "error", text)
        self.emit("link_status", status)

    # ---- the handler thread --------------------------------------------------------------------------

    def _on_command(self, cmd: bus.Command) -> None:
        with self._lock:
            verdict = self.core.on_command(cmd, self._awake())
            connected = self.core.connected
        if connected and self._write(verdict.frame) and verdict.accepted:
            with self._lock:
                self.core.record_loop_latency(cmd.source_seq, time.time_ns())
        if not verdict.accepted:
            self._pending_rejects += 1
            now = time.monotonic()
            if now - self._last_reject_event_s >= REJECT_EVENT_PERIOD_S:
                self._event("command_rejected", "warning", f"command rejected ({verdict.reason}): motor stopped",
                            {"reason": verdict.reason or "", "seq": cmd.seq, "velocity_mps": cmd.velocity_mps,
                             "count": self._pending_rejects}, cmd.device_time_us)
                self._pending_rejects, self._last_reject_event_s = 0, now

    def _on_control(self, ctl: bus.Control) -> None:
        if ctl.action != "reset":
            return
        with self._lock:
            frame = self.core.reset_frame()
        sent = self._write(frame)
        self._event("reset_sent" if sent else "reset_not_sent", "info" if sent else "warning",
                    "RESET sent to the device" if sent else "RESET not sent: port down")

    def _on_inject(self, inj: bus.Inject) -> None:
        if inj.target != "driver":
            return
        simulated = bool(self.core.last_flags & proto.FLAG_SIMULATED)
        if not (simulated or self.allow_inject):
            self._event("inject_refused", "warning", f"inject {inj.kind} refused: real hardware "
                        "(start the driver with --allow-inject to permit it)")
            return
        if inj.kind == "unplug_serial":
            self.link.broken = "injected unplug"
            applied = True
        else:
            with self._lock:
                applied = self.core.on_inject(inj)
        self._event("inject_applied" if applied else "inject_ignored", "info" if applied else "warning",
                    f"inject {inj.kind} {'applied' if applied else 'not supported by the driver'}")

    def _on_liveliness(self, node: str, alive: bool) -> None:
        if node != self.supervisor:
            return
        with self._lock:
            frame = self.core.on_supervisor_liveliness(alive, self._awake())
        if frame is not None:
            self._write(frame)
        self._event("supervisor_alive" if alive else "supervisor_lost", "info" if alive else "warning",
                    f"supervisor token {'up' if alive else 'gone'}" + ("" if frame is None else ": motor stopped"))

    def _tick(self) -> None:
        with self._lock:
            before = self.core.stale_stops
            frame = self.core.tick(self._awake())
            stale = self.core.stale_stops > before
        if frame is not None:
            self._write(frame)
        if stale:
            self._event("stale_stop", "warning", "no valid command for "
                        f"{self.core.limits.command_stale_s * 1000:.0f} ms: driver stopped the motor")

    def _publish_status(self) -> None:
        with self._lock:
            status = self._status()
        self.emit("link_status", status)

    # ---- helpers -------------------------------------------------------------------------------------

    def _status(self) -> bus.LinkStatus:
        return self.core.link_status(extra_rejected=self.rejected_on_bus())

    def _write(self, frame: proto.Message) -> bool:
        return self.link.write(proto.encode(frame))

    def _event(self, kind: str, level: bus.EventLevel, text: str, data: dict | None = None,
               device_time_us: int = bus.NO_DEVICE_TIME_US) -> None:
        self.emit("events", bus.Event(
            device_time_us=device_time_us, wall_ns=time.time_ns(), source=SOURCE, kind=kind, level=level,
            text=text, data=data or {}))


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 (never the usage block)
        raise UserInputError(f"serial_driver: {message}")


def _positive_s(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not 0 < v <= 10:
        raise argparse.ArgumentTypeError(f"expected seconds in (0, 10], got {text!r}")
    return v


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = _Parser(prog="python -m magrehab.nodes.driver", description=__doc__.splitlines()[0])
    p.add_argument("--session", required=True, help="session name (key namespace)")
    p.add_argument("--port", required=True, help="serial device path, or a pyserial URL (loop://, socket://h:p)")
    p.add_argument("--listen", action="append", default=[], help="Zenoh endpoint(s) to listen on "
                   "(default tcp/127.0.0.1:0)")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint(s) of other nodes")
    p.add_argument("--platform", type=Path, default=None, help="platform parameter file")
    p.add_argument("--calibration", type=Path, default=None,
                   help="overrides of platform-file keys (magrehab calibrate --out): what the driver believes")
    add_security_flags(p)
    p.add_argument("--name", default="driver", help="this node's name (liveliness token)")
    p.add_argument("--supervisor", default="supervisor", help="node name of the only command authority")
    p.add_argument("--command-stale", type=_positive_s, default=DEFAULT_COMMAND_STALE_S,
                   help="seconds without a valid command before the driver stops the motor (default 0.1)")
    p.add_argument("--baud", type=int, default=None, help="baud rate (default: the platform file's)")
    p.add_argument("--allow-inject", action="store_true", help="accept driver-side fault injection on "
                   "real hardware (always accepted on the simulated platform)")
    return p.parse_args(argv)


def run(argv: list[str]) -> int:
    args = parse_args(argv)
    keys = SessionKeys(args.session)
    name = check_name(args.name, "--name")
    supervisor = check_name(args.supervisor, "--supervisor")
    params: PlatformParams = load_believed(load_platform(args.platform), args.calibration)
    baud = args.baud if args.baud is not None else params.firmware.baud
    if baud <= 0:
        raise UserInputError(f"--baud: expected a positive integer, got {baud}")
    if "://" in args.port:
        try:  # an unknown URL scheme is a usage error, not a missing device
            serial.serial_for_url(args.port, do_not_open=True)
        except ValueError as e:
            raise UserInputError(f"--port {args.port!r}: {e}") from None
    listen = endpoints(args.listen) or ("tcp/127.0.0.1:0",)
    cfg = BusConfig(listen=listen, connect=endpoints(args.connect), **security_options(args, keys))
    node = Node(cfg, keys, name)
    try:
        node.open()
    except zenoh.ZError as e:
        detail = str(e).split(" at /", 1)[0]
        raise UserInputError(f"--listen/--connect: Zenoh refused the endpoints: {detail}") from None
    node.install_signal_handlers()
    core = DriverCore(params, args.port, DriverLimits.from_params(params, command_stale_s=args.command_stale))
    shell = SerialDriverNode(core, PortLink(args.port, baud), supervisor, allow_inject=args.allow_inject, name=name,
                             rejected_on_bus=lambda: node.dropped_malformed.get(keys.command, 0))

    def ready() -> None:
        sys.stdout.write(f"magrehab-driver: ready session {args.session} port {args.port}\n")
        sys.stdout.flush()

    try:
        drive_node(node, shell, ready)
    finally:
        node.close()
    st = core.link_status()
    sys.stderr.write(f"magrehab-driver: stopped: {st.frames} frames, {st.seq_gaps} samples lost, "
                     f"{st.commands_sent} commands sent, {st.commands_rejected} rejected, "
                     f"{st.stale_stops} stale stops\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    try:
        return run(sys.argv[1:] if argv is None else argv)
    except UserInputError as e:
        sys.stderr.write(f"{e}\n")
        return e.exit_code


if __name__ == "__main__":
    raise SystemExit(main())
