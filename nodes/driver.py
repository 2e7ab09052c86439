"""The serial driver node: the platform's serial port on one side, the session's Zenoh bus on the other.

``python -m magrehab.nodes.driver --session S --port PATH_OR_URL [--supervisor NAME] [--command-stale S]
[--baud N] [--allow-inject] [--name NAME] [common node flags]``

A shell: ``DriverDuties`` (drivers/driver_duties.py) decides, ``PortLink`` (drivers/serial_link.py) is the port.
A reader thread owns the port and queues samples for a publisher thread (reading at 1 kHz never waits on the
bus); the handler thread (``Node.run``) takes the bus inputs and timers. One lock serialises the duties.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import threading
import time
from collections.abc import Callable

from magrehab.contracts import messages as bus
from magrehab.contracts.awake_clock import Clocks
from magrehab.contracts.keys import check_name
from magrehab.contracts.node_args import NodeArgs, node_main, number_flag
from magrehab.contracts.node_shape import Input, NodeShape, run_node
from magrehab.contracts.publish_queue import PublishQueue
from magrehab.drivers import protocol as proto
from magrehab.drivers.driver_core import DEFAULT_COMMAND_STALE_S, DriverCore, DriverLimits
from magrehab.drivers.driver_duties import STATUS_PERIOD_S, TICK_PERIOD_S, DriverDuties, Duty
from magrehab.drivers.serial_link import PortLink, serve_port

log = logging.getLogger("magrehab.driver")

READER_JOIN_S = 2.0
SOURCE = "driver"


class SerialDriverNode(NodeShape):
    """A PortLink and DriverDuties as a node (contracts/node_shape.py); ``emit`` is thread-safe (a Zenoh put)."""

    def __init__(self, duties: DriverDuties, link: PortLink, name: str = SOURCE, ready_line: str = "") -> None:
        super().__init__()
        self.name, self.duties, self.link, self.ready_line = name, duties, link, ready_line
        duties.rejected_on_bus = lambda: self.malformed("command")
        self.counters = duties.counters
        self._lock, self._stop = threading.Lock(), threading.Event()
        self._queue = PublishQueue(lambda topic, msg: self.emit(topic, msg), name="sample-publisher")
        on = self._on
        self._reader = threading.Thread(target=serve_port, name="serial-reader", daemon=True, args=(
            link, self._stop, on(duties.opened), lambda text, was_open: on(duties.link_failed)(text, was_open).wait_s,
            on(duties.received)))
        # Declared up front by the runtime, so the reader thread never races a declaration.
        self.outputs.update(sample=bus.Sample, device_event=bus.DeviceEvent, link_status=bus.LinkStatus,
                            events=bus.Event)
        self.inputs.update(command=Input(bus.Command, on(duties.command)),
                           control=Input(bus.Control, on(duties.control)), inject=Input(bus.Inject, on(duties.inject)))
        self.on_liveliness = on(duties.liveliness)
        self.timers += [(TICK_PERIOD_S, on(duties.tick)), (STATUS_PERIOD_S, on(duties.report))]

    def _on(self, decide: Callable[..., Duty]) -> Callable[..., Duty]:
        """A handler: ``decide(*inputs, clocks)`` under the lock (the host clock is read there), then its duty."""
        def handle(*inputs: object) -> Duty:
            wall_ns = time.time_ns()
            with self._lock:
                duty = decide(*inputs, Clocks(time.monotonic(), wall_ns))
            self._do(duty)
            return duty
        return handle

    def _do(self, duty: Duty) -> None:
        written = all([self.link.write(proto.encode(frame)) for frame in duty.frames])
        if duty.unplug is not None:
            self.link.broken = duty.unplug
        if duty.log is not None:
            log.warning("%s", duty.log)
        for m in duty.messages:
            self._queue.put("sample" if isinstance(m, bus.Sample) else "device_event", m)
        for n in duty.notices:
            self.emit("events", n.event(SOURCE, time.time_ns()))
        if duty.status is not None:
            self.emit("link_status", duty.status)
        if duty.then is not None:
            self._on(duty.then)(written)

    def start(self) -> None:
        self._queue.start()
        self._reader.start()

    def ready(self) -> None:
        print(self.ready_line, flush=True)  # the launcher and tests wait for it

    def stop(self) -> None:
        """STOP to the device first, then stop reading, close the port, say goodbye on the bus."""
        self._on(self.duties.shutdown)()
        self._stop.set()
        self._reader.join(READER_JOIN_S)
        self._queue.close(READER_JOIN_S)  # after the last sample read: everything read is still published
        self.link.close()
        with contextlib.suppress(Exception):
            self._on(self.duties.closed)()
        sys.stderr.write(self.duties.summary())


def _flags(p: argparse.ArgumentParser) -> None:
    seconds = number_flag(float, "seconds", lambda v: 0 < v <= 10, "seconds in (0, 10]")
    p.add_argument("--port", required=True, help="Serial device path, or a pyserial URL (loop://, socket://h:p).")
    p.add_argument("--name", default=SOURCE, help="This node's name (liveliness token).")
    p.add_argument("--supervisor", default="supervisor", help="Node name of the only command authority.")
    p.add_argument("--command-stale", type=seconds, default=DEFAULT_COMMAND_STALE_S, metavar="S",
                   help="Seconds without a valid command before the driver stops the motor (default 0.1).")
    p.add_argument("--baud", type=int, default=None, help="Baud rate (default: the platform file's).")
    p.add_argument("--allow-inject", action="store_true", help="Accept driver-side fault injection on real "
                   "hardware (always accepted on the simulated platform).")


def _make(args: NodeArgs) -> SerialDriverNode:
    ns, params = args.extra, args.params()
    name, supervisor = check_name(ns.name, "--name"), check_name(ns.supervisor, "--supervisor")
    link = PortLink.from_flags(ns.port, ns.baud, params.firmware.baud)
    core = DriverCore(params, ns.port, DriverLimits.from_params(params, command_stale_s=ns.command_stale))
    return SerialDriverNode(DriverDuties(core, supervisor, ns.allow_inject), link, name,
                            f"magrehab-driver: ready session {args.keys.session} port {ns.port}")


def main(argv: list[str]) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    return run_node("magrehab.nodes.driver", "The serial driver node of a session.", _make, _flags, argv)


if __name__ == "__main__":
    node_main(main, "magrehab.nodes.driver")
