"""The safety supervisor node: the session's only command authority, a thin shell around ``SupervisorDuties``.

``python -m magrehab.nodes.supervisor --session S --peak-force-n F --critical-offset-m D [--expect NODES]
[common node flags]``

Every input goes to ``SupervisorDuties`` (supervisor/supervisor_duties.py: the seq pairing, ``SupervisorCore``
and ``SupervisorPolicy``) with the host clocks, and what it returns is published: one command per estimate,
the scheduler's orders, the state and the transitions. The detachment limits come in as flags (the launcher
derives them from the model): nothing here imports ``estimation/`` (DESIGN §2a).
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

from magrehab.contracts.awake_clock import Clocks
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.keys import check_name
from magrehab.contracts.messages import Command, Control, Estimate, Event, LinkStatus, Sample, Setpoint, SupervisorState
from magrehab.contracts.node_args import NodeArgs, node_main, number_flag
from magrehab.contracts.node_shape import Input, NodeShape, run_node
from magrehab.supervisor.input_pairing import PENDING_MAX
from magrehab.supervisor.supervisor_core import SupervisorCore
from magrehab.supervisor.supervisor_duties import (
    DEFAULT_EXPECTED,
    INPUT_STALE_S,
    PAIR_WAIT_S,
    STATE_PERIOD_S,
    WATCH_PERIOD_S,
    Out,
    SupervisorDuties,
)
from magrehab.supervisor.watchdog import SafetyLimits

NODE_NAME = "supervisor"


class SupervisorShell(NodeShape):
    """SupervisorDuties as a node (contracts/node_shape.py: all handlers on one thread)."""

    name = NODE_NAME

    def __init__(self, duties: SupervisorDuties) -> None:
        super().__init__()
        self.duties = d = duties
        self.counters = d.counters
        on = self._on
        self.outputs.update(command=Command, supervisor_state=SupervisorState, events=Event, control=Control)
        self.inputs.update(sample=Input(Sample, on(d.sample), bundled=True),
                           estimate=Input(Estimate, on(d.estimate), bundled=True),
                           setpoint=Input(Setpoint, on(d.setpoint), bundled=True),
                           control=Input(Control, on(d.control)), events=Input(Event, on(d.event)))
        if d.restart_check:
            self.inputs["link_status"] = Input(LinkStatus, on(d.link_status))
        self.on_liveliness = on(d.liveliness)
        self.timers += [(WATCH_PERIOD_S, on(d.watch)), (STATE_PERIOD_S, on(d.state))]

    def _on(self, decide: Callable[..., Out]) -> Callable[..., None]:
        """A handler: ``decide(*inputs, clocks)``, then publish what it says, in order."""
        def handle(*inputs: object) -> None:
            for topic, msg in decide(*inputs, Clocks(time.monotonic(), time.time_ns())):
                self.emit(topic, msg)
        return handle

    def start(self) -> None:
        self._on(self.duties.state)()

    def stop(self) -> None:
        self._on(self.duties.stop)()


def _node_list(text: str) -> tuple[str, ...]:
    try:
        return tuple(check_name(n.strip(), "--expect node") for n in text.split(",") if n.strip())
    except UserInputError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _flags(parser: argparse.ArgumentParser) -> None:
    positive = number_flag(float, "a number", lambda v: math.isfinite(v) and v > 0, "a finite number > 0")
    add = parser.add_argument
    add("--peak-force-n", type=positive, required=True, metavar="N",
        help="The coupling's peak force (the model's; the launcher derives it).")
    add("--critical-offset-m", type=positive, required=True, metavar="M",
        help="The offset at the force peak (the model's; the launcher derives it).")
    add("--expect", type=_node_list, default=DEFAULT_EXPECTED, metavar="NODES",
        help="Comma-separated nodes whose liveliness is watched (default driver,estimator,scheduler).")
    add("--input-stale", type=positive, default=INPUT_STALE_S, metavar="S",
        help=f"Seconds of silence after which estimates / set-points are stale (default {INPUT_STALE_S:g}).")
    add("--pair-wait", type=positive, default=PAIR_WAIT_S, metavar="S",
        help="Longest wait of an estimate for its set-point and sample (default 0.01; replay: long).")
    add("--pending-max", type=number_flag(int, "a whole number", lambda v: 1 <= v <= 100_000, "1-100000"),
        default=PENDING_MAX, metavar="N",
        help=f"Estimates that may wait for their set-points (default {PENDING_MAX}; replay: more than its window).")
    add("--no-restart-check", dest="restart_check", action="store_false",
        help="Start without the driver's word on earlier supervisors (a replay: there is no driver).")


def _make(args: NodeArgs) -> SupervisorShell:
    ns = args.extra
    core = SupervisorCore(args.params(), SafetyLimits(ns.peak_force_n, ns.critical_offset_m))
    return SupervisorShell(SupervisorDuties(core, ns.expect, ns.input_stale, pair_wait_s=ns.pair_wait,
                                            restart_check=ns.restart_check, pending_max=ns.pending_max))


def main(argv: list[str]) -> int:
    return run_node("magrehab.nodes.supervisor", "The safety supervisor node (the only command authority).",
                    _make, _flags, argv)


if __name__ == "__main__":
    node_main(main, "magrehab.nodes.supervisor")
