"""The minimal supervisor node: ``Setpoint`` → ``Command`` through ``CommandForwarder``; ``Control`` obeyed.

It is the session's only command authority until the safety supervisor replaces it, so it takes the
liveliness name ``supervisor`` (the driver stops the motor when ``alive/supervisor`` vanishes). Besides one
command per set-point it sends a stop command every ``HEARTBEAT_PERIOD_S`` while no fresh set-point drives
the motor (paused, stopped, scheduler silent), and publishes ``SupervisorState`` on every change and once a
second. Run: ``python -m supervisor.forwarder_node --session S [common node flags]``.
"""

from __future__ import annotations

import time

from supervisor.forwarder import CommandForwarder
from supervisor.messages import NO_DEVICE_TIME_US, Control, Setpoint, SupervisorState
from supervisor.node_args import node_main, node_parser, open_node, parse_node_args
from supervisor.node_status import final_status_line, report_status_every

NODE_NAME = "supervisor"
HEARTBEAT_PERIOD_S = 0.02
"""Stop commands at 50 Hz while idle: well inside the driver's 100 ms staleness limit."""
STATE_PERIOD_S = 1.0


def main(argv: list[str]) -> int:
    args = parse_node_args(node_parser("supervisor.forwarder_node", "The minimal supervisor node."), argv)
    forwarder = CommandForwarder()
    node = open_node(args, NODE_NAME)
    keys = node.keys

    def publish_state() -> None:
        sp = forwarder.last_setpoint
        node.publish(keys.supervisor_state, SupervisorState(
            seq=sp.seq if sp else -1, device_time_us=sp.device_time_us if sp else NO_DEVICE_TIME_US,
            state=forwarder.state, reason=forwarder.reason))

    def on_setpoint(sp: Setpoint) -> None:
        node.publish(keys.command, forwarder.on_setpoint(sp, time.monotonic()))

    def on_control(c: Control) -> None:
        if forwarder.on_control(c):
            publish_state()
            heartbeat()

    def heartbeat() -> None:
        cmd = forwarder.heartbeat(time.monotonic())
        if cmd is not None:
            node.publish(keys.command, cmd)

    try:
        node.subscribe(keys.setpoint, Setpoint, on_setpoint)
        node.subscribe(keys.control, Control, on_control)
        node.every(HEARTBEAT_PERIOD_S, heartbeat)
        node.every(STATE_PERIOD_S, publish_state)
        report_status_every(node)
        publish_state()
        node.run()
    finally:
        final_status_line(node)
        node.close()
    return 0


if __name__ == "__main__":
    node_main(main, "supervisor.forwarder_node")
