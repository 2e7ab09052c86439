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

import time
from pathlib import Path

from magrehab.contracts.config import load_platform
from magrehab.contracts.messages import Control, Event, Sample, Setpoint
from magrehab.contracts.node_args import node_main, node_parser, open_node, parse_node_args
from magrehab.contracts.node_status import final_status_line, report_status_every
from magrehab.contracts.paths import DEFAULT_PROTOCOL
from magrehab.scheduler.protocol_file import load_protocol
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
    """Map the supervisor's order onto the core (operator actions reach the plan only through the supervisor)."""
    if c.action == "start":
        scheduler.start()
    elif c.action == "pause":
        scheduler.pause()
    elif c.action == "resume":
        scheduler.resume()
    elif c.action == "stop":
        scheduler.stop()
    elif c.action == "replan" and c.from_m is not None:
        scheduler.replan_from(c.from_m)


def main(argv: list[str]) -> int:
    parser = node_parser("magrehab.nodes.scheduler", "The trajectory scheduler node of a session.")
    parser.add_argument("--protocol", type=Path, default=DEFAULT_PROTOCOL, metavar="FILE",
                        help="Trajectory protocol (TOML, docs/protocols.md).")
    args = parse_node_args(parser, argv)
    params = load_platform(args.platform)
    protocol = load_protocol(args.extra.protocol, params)
    # The plan begins when the supervisor starts the protocol (its ``start`` order), not at the first sample:
    # the node is up before the driver, so it answers every sample (idle set-points until then), and the
    # protocol's first move begins when the motor may move, not some samples before.
    scheduler = TrajectoryScheduler(protocol, params, autostart=False)
    node = open_node(args, NODE_NAME)
    keys = node.keys
    done_reported = False
    stopped = False  # an operator / launcher stop ended the run early

    def on_sample(s: Sample) -> None:
        nonlocal done_reported
        out = scheduler.step(s.device_time_s, s.x1_m)
        node.publish(keys.setpoint, setpoint_message(s, out))
        if out.done and not done_reported:
            done_reported = True
            node.publish(keys.events, Event(
                device_time_us=s.device_time_us, wall_ns=time.time_ns(), source=NODE_NAME, kind=PROTOCOL_DONE,
                level="info", text=f"protocol {protocol.name!r} {'stopped' if stopped else 'done'}",
                data={"seq": s.seq, "stopped": stopped}))

    def on_control(c: Control) -> None:
        nonlocal stopped
        if c.origin != SUPERVISOR_ORIGIN:  # operator actions reach the plan only through the supervisor
            return
        stopped = stopped or c.action == "stop"
        apply_control(scheduler, c)

    try:
        node.subscribe(keys.sample, Sample, on_sample)
        node.subscribe(keys.control, Control, on_control)
        report_status_every(node)
        node.run()
    finally:
        final_status_line(node)
        node.close()
    return 0


if __name__ == "__main__":
    node_main(main, "magrehab.nodes.scheduler")
