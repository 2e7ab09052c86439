"""The scheduler node: every bus ``Sample`` → TrajectoryScheduler → one bus ``Setpoint``; ``Control`` obeyed.

A thin shell around ``magrehab.scheduler.trajectory.TrajectoryScheduler`` (device time and x1 of each sample in, one
set-point out, stamped with the sample's seq and device time). The supervisor's orders (``Control`` with
``origin="supervisor"``: pause, resume, stop, replan with ``from_m``) take effect from the last sample's device
time, as the core defines; operator Controls go to the supervisor, which decides what the plan does. When the
protocol is over (``done``: finished, or stopped and at rest) an ``Event(kind="protocol_done")`` goes out
once (``data.stopped`` tells which); the session launcher ends the session on it.
Run: ``python -m magrehab.nodes.scheduler --session S --protocol FILE [common node flags]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from magrehab.contracts.config import PlatformParams
from magrehab.contracts.messages import Control, Event, Sample, Setpoint
from magrehab.contracts.node_args import NodeArgs, node_main
from magrehab.contracts.node_shape import Input, NodeShape, run_node
from magrehab.contracts.paths import DEFAULT_PROTOCOL
from magrehab.scheduler.actions import apply_action
from magrehab.scheduler.protocol_file import TrajectoryProtocol, load_protocol
from magrehab.scheduler.trajectory import SetpointOut, TrajectoryScheduler

NODE_NAME = "scheduler"
SUPERVISOR_ORIGIN = "supervisor"
"""``Control.origin`` of the only authority the plan obeys: the safety supervisor decides pause/resume/replan."""
PROTOCOL_DONE = "protocol_done"
"""``Event.kind`` published once when the protocol is over and the set-point is at rest."""


def setpoint_message(s: Sample, out: SetpointOut) -> Setpoint:
    return Setpoint(seq=s.seq, device_time_us=s.device_time_us, velocity_mps=out.velocity_mps,
                    target_m=out.target_m, step_index=out.step_index, phase=out.phase, done=out.done)


def apply_control(scheduler: TrajectoryScheduler, c: Control) -> None:
    """The supervisor's order onto the core, exactly as ``evaluate`` applies it (operator actions reach the plan
    only through the supervisor)."""
    apply_action(scheduler, c.action, c.from_m)


class SchedulerNode(NodeShape):
    """One ``Setpoint`` per ``Sample``; the supervisor's Controls obeyed; ``protocol_done`` once."""

    name = NODE_NAME

    def __init__(self, protocol: TrajectoryProtocol, params: PlatformParams) -> None:
        super().__init__()
        self.protocol = protocol
        # The plan begins when the supervisor starts the protocol (its ``start`` order), not at the first sample:
        # the node is up before the driver, so it answers every sample (idle set-points until then), and the
        # protocol's first move begins when the motor may move, not some samples before.
        self.scheduler = TrajectoryScheduler(protocol, params, autostart=False)
        self.done_reported = False
        self.stopped = False  # an operator / launcher stop ended the run early
        self.inputs["sample"] = Input(Sample, self.on_sample)
        self.inputs["control"] = Input(Control, self.on_control)
        self.outputs.update(setpoint=Setpoint, events=Event)

    def on_sample(self, s: Sample) -> None:
        out = self.scheduler.step(s.device_time_s, s.x1_m)
        self.emit("setpoint", setpoint_message(s, out))
        if out.done and not self.done_reported:
            self.done_reported = True
            self.emit("events", Event(
                device_time_us=s.device_time_us, wall_ns=time.time_ns(), source=NODE_NAME, kind=PROTOCOL_DONE,
                level="info", text=f"protocol {self.protocol.name!r} {'stopped' if self.stopped else 'done'}",
                data={"seq": s.seq, "stopped": self.stopped}))

    def on_control(self, c: Control) -> None:
        if c.origin != SUPERVISOR_ORIGIN:  # operator actions reach the plan only through the supervisor
            return
        self.stopped = self.stopped or c.action == "stop"
        apply_control(self.scheduler, c)


def _flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--protocol", type=Path, default=DEFAULT_PROTOCOL, metavar="FILE",
                        help="Trajectory protocol (TOML, docs/protocols.md).")


def _make(args: NodeArgs) -> SchedulerNode:
    params = args.params()
    return SchedulerNode(load_protocol(args.extra.protocol, params), params)


def main(argv: list[str]) -> int:
    return run_node("magrehab.nodes.scheduler", "The trajectory scheduler node of a session.", _make, _flags, argv)


if __name__ == "__main__":
    node_main(main, "magrehab.nodes.scheduler")
