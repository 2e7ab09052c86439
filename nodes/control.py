"""The control process: driver, estimator, scheduler and supervisor cores in ONE real-time loop thread.

``python -m magrehab.nodes.control --session S --port PATH --protocol FILE --peak-force-n F
--critical-offset-m D [common node flags] [--loop-deadline S] [--cpu N] [--fifo PRIO] [--nice N]``

A shell (docs/control-loop.md): the loop thread (``ControlLoop``, nodes/control_loop.py) reads the port and hands
the bytes to ``ControlCycle`` (nodes/control_cycle.py), which runs the cores synchronously, no Zenoh call and no
lock on that path, and queues what it publishes (every key the isolated nodes publish) in ``Outbox``
(nodes/loop_outbox.py), drained into Zenoh by a side thread. Operator Controls and injections arrive on the bus
runtime's thread into a ``SimpleQueue`` the loop drains every cycle. The process holds the liveliness tokens
of the four components it hosts (and its own, ``control``) and publishes a ``node_status`` for each. Stops
independent of this thread: ``LoopWatchdog`` (nodes/loop_watchdog.py), the firmware's command timeout and end
stops, and the launcher, which ends the session if this process dies.
"""

from __future__ import annotations

import contextlib
import gc
import math
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from magrehab.contracts import messages as bus
from magrehab.contracts.bus import Node
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.node_args import node_main, node_parser, number_flag, open_node, parse_node_args
from magrehab.contracts.node_status import STATUS_KIND, status_data
from magrehab.contracts.paths import DEFAULT_PROTOCOL
from magrehab.drivers.driver_core import DEFAULT_COMMAND_STALE_S, DriverCore, DriverLimits
from magrehab.drivers.serial_link import LoopPort
from magrehab.estimation.estimator import DualEstimator
from magrehab.nodes.control_cycle import DEFAULT_LOOP_DEADLINE_S
from magrehab.nodes.control_loop import WAIT_MAX_S, ControlLoop
from magrehab.nodes.loop_watchdog import LoopWatchdog
from magrehab.nodes.realtime import realtime_setup
from magrehab.scheduler.protocol_file import load_protocol
from magrehab.scheduler.trajectory import TrajectoryScheduler
from magrehab.supervisor.supervisor_core import SupervisorCore
from magrehab.supervisor.supervisor_duties import INPUT_STALE_S
from magrehab.supervisor.watchdog import SafetyLimits

NODE_NAME = "control"
COMPONENTS = ("driver", "estimator", "scheduler", "supervisor")
"""The components hosted here: their liveliness names and node-status sources, as in the isolated deployment."""
NODE_STATUS_PERIOD_S = 1.0
SWITCH_INTERVAL_S = 0.0005
"""The GIL is handed over at most this late (CPython's default 5 ms would let the publisher thread hold the loop
back for a whole sample period at 200 Hz)."""


_positive = number_flag(float, "a number", lambda v: math.isfinite(v) and v > 0, "a finite number > 0")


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
        node, params, LoopPort(ns.port, baud, WAIT_MAX_S),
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
    node.every(NODE_STATUS_PERIOD_S, lambda: publish_statuses(node, loop, loop.outbox.put))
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
    st = loop.cycle.driver.link_status()
    counters = " ".join(f"{key}={v}" for key, v in sorted(loop.counters().items()))
    sys.stderr.write(f"control: stopped; {st.frames} frames, {st.seq_gaps} samples lost, {st.commands_sent} "
                     f"commands sent, {st.commands_rejected} rejected, {st.stale_stops} stale stops; {counters}\n")
    return 0


def publish_statuses(node: Node, loop: ControlLoop, send: Callable[[str, Any], None] | None = None) -> None:
    """The ``control`` node status, and one per hosted component with the counters the isolated nodes report
    (``received.sample`` at the estimator and scheduler, ``received.estimate`` at the supervisor).

    ``send``: while the loop runs, its outbox's ``put`` (queued; the loop's end of cycle wakes the publisher), so
    no thread but the publisher calls into Zenoh for the loop's messages; at shutdown, straight onto the bus."""
    k = node.keys
    own = {**status_data(node), **loop.counters()}
    per = {"control": own, "driver": {"composed": 1},
           "estimator": {"received.sample": loop.cycle.samples, "composed": 1},
           "scheduler": {"received.sample": loop.cycle.samples, "composed": 1},
           "supervisor": {"received.estimate": loop.cycle.samples, "commands": loop.cycle.commands,
                          "composed": 1}}
    publish = send or node.publish
    for source, data in per.items():
        with contextlib.suppress(Exception):
            publish(k.events, bus.Event(device_time_us=bus.NO_DEVICE_TIME_US, wall_ns=time.time_ns(),
                                             source=source, kind=STATUS_KIND, level="info", text="", data=data))


if __name__ == "__main__":
    node_main(main, "magrehab.nodes.control")
