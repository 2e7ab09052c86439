"""The replay node: a recording's samples and set-points back on the bus, in place of the driver and scheduler.

``python -m magrehab.nodes.replay --session S --recording FILE [--speed X|max] [--from S] [--to S] [--loop]
[--window N] [--drain-timeout S] [common node flags]``

A thin shell: ``magrehab.viz.replay.ReplaySchedule`` says what, in which order and when;
``magrehab.viz.replay_flow.ReplayFlow`` how far ahead of the supervisor it may run (window, barriers,
``inputs_through``; docs/replay.md). Liveliness ``driver`` (the node's own token) and ``scheduler`` (a second
token): the supervisor watches both, and downstream cannot tell a replay from a session (DESIGN §5). Open
loop: commands are watched, never applied. At the end it waits (at most ``--drain-timeout``) until the last
sample's estimate and command have been seen, prints ``magrehab-replay: done ...`` and stays up (tokens alive)
until told to stop, so the launcher can stop the supervisor first and no "driver vanished" fault enters the
recording.

Stdout lines: ``magrehab-replay: schedule ...``, ``start``, ``progress ...`` (5 a second), ``done ...``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from magrehab.contracts.bus_security import REPLAY_OPEN_TOPICS
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.messages import Command, SupervisorState
from magrehab.contracts.node_args import node_main, node_parser, open_node, parse_node_args
from magrehab.contracts.node_status import final_status_line
from magrehab.supervisor.input_pairing import EARLIER_SETPOINT_SPAN, KEPT
from magrehab.viz.raw_messages import MESSAGE_OF_KIND
from magrehab.viz.recordings import read_recording
from magrehab.viz.replay import REPLAYED_KINDS, ReplaySchedule, build_schedule
from magrehab.viz.replay_flow import WINDOW_SAMPLES, ReplayFlow, parse_speed, schedule_line
from magrehab.viz.replay_pacing import ReplayPacer

NODE_NAME = "driver"
"""The replay node's liveliness name: it publishes the samples the driver would."""
SCHEDULER_TOKEN = "scheduler"
BUNDLE_SENDER = "replay"
"""Bundles go under the node's bus identity (the ACL accepts ``bundle/replay`` only from ``replay``)."""
LINE_PREFIX = "magrehab-replay: "
WINDOW_MAX = KEPT - EARLIER_SETPOINT_SPAN
"""The largest window that keeps a replay deterministic: the supervisor's ring keeps ``KEPT`` set-points and an
unpaired estimate looks ``EARLIER_SETPOINT_SPAN`` back for an earlier one; a window beyond the difference lets
set-points ahead overwrite slots that search reads, so the result would depend on how far ahead they got."""
DRAIN_TIMEOUT_S = 30.0
PEERS = ("estimator", "supervisor", "viz")
PEERS_TIMEOUT_S = 20.0
SETTLE_S = 0.5
"""After the peers' tokens are seen: time for their subscriber declarations to reach this node."""
TOPICS = {("events" if k == "event" else k): t for k, t in MESSAGE_OF_KIND.items()}


def _say(text: str) -> None:
    print(LINE_PREFIX + text, flush=True)


class _Port:
    """The node as ``ReplayPacer`` sees it: topics by ``SessionKeys`` attribute name."""

    def __init__(self, node: Any) -> None:
        self.node, self.poll, self.flush_bundle = node, node.poll, node.flush_bundle

    @property
    def stopping(self) -> bool:
        return self.node.stopping

    def publish(self, topic: str, message: Any) -> None:
        self.node.publish(getattr(self.node.keys, topic), message)


def replay(node: Any, schedule: ReplaySchedule, speed: float, loop: bool, window: int,
           drain_timeout_s: float) -> int:
    """Publish the schedule; returns the exit code (0: every sample estimated and commanded)."""
    keys = node.keys
    node.bundle_as(BUNDLE_SENDER)
    flow = ReplayFlow(window)
    pacer = ReplayPacer(_Port(node), flow, say=_say)
    node.subscribe(keys.command, Command, flow.on_command, bundled=True)
    # Not the estimates: a command per estimate says as much, and each subscription costs the pipeline CPU.
    node.subscribe(keys.supervisor_state, SupervisorState, flow.on_state)
    for topic in TOPICS:  # declared now, not on first use: a fresh publisher's first put can lag (seen)
        node.publisher(getattr(keys, topic), TOPICS[topic])
    alive: set[str] = set()
    node.watch_liveliness(lambda name, up: alive.add(name) if up else alive.discard(name))
    if not pacer.wait(lambda: all(p in alive for p in PEERS), PEERS_TIMEOUT_S):
        _say(f"error: peers not up: {', '.join(p for p in PEERS if p not in alive)}")
        return 1
    pacer.wait(lambda: False, SETTLE_S)
    node.start_bundle()  # samples, set-points and truth go out BUNDLE_MAX_SAMPLES samples to a put
    _say("start")
    drained = pacer.publish(schedule, speed, loop, drain_timeout_s)
    if not flow.complete(drained):
        _say("warning: not every published sample was estimated and commanded in time")
    return 0 if flow.complete(drained) else 1


def _accepting_commands(args: Any) -> Any:
    """The node args with the ACL opened for the supervisor's commands (``bus_security.REPLAY_OPEN_TOPICS``)."""
    auth = args.bus.auth
    if auth is None or auth.policy is None:
        return args
    senders = {t: who for t, who in auth.policy.senders.items() if t not in REPLAY_OPEN_TOPICS}
    policy = dataclasses.replace(auth.policy, senders=senders,
                                 open_bundles=(*auth.policy.open_bundles, "supervisor"))
    return dataclasses.replace(args, bus=dataclasses.replace(args.bus, auth=dataclasses.replace(auth, policy=policy)))


def _parser() -> Any:
    p = node_parser("magrehab.nodes.replay", "Replay a recording's samples and set-points on a session's bus.")
    p.add_argument("--recording", type=Path, required=True, metavar="FILE", help="The .rrd to replay.")
    p.add_argument("--speed", default="1", help="Multiple of real time, or 'max' (default 1).")
    p.add_argument("--from", dest="from_s", type=float, default=0.0, metavar="S",
                   help="Start this many seconds of device time after the first sample.")
    p.add_argument("--to", dest="to_s", type=float, default=math.inf, metavar="S",
                   help="End this many seconds of device time after the first sample.")
    p.add_argument("--loop", action="store_true", help="Start over at the end (each pass shifted in time).")
    p.add_argument("--window", type=int, default=WINDOW_SAMPLES,
                   help=f"Samples ahead of the commands (1-{WINDOW_MAX}).")
    p.add_argument("--drain-timeout", type=float, default=DRAIN_TIMEOUT_S, metavar="S",
                   help="Longest wait at the end for the last estimate and command.")
    return p


def main(argv: list[str]) -> int:
    args = parse_node_args(_parser(), argv)
    ns = args.extra
    speed = parse_speed(ns.speed)
    if not 1 <= ns.window <= WINDOW_MAX:
        raise UserInputError(f"--window {ns.window}: expected 1-{WINDOW_MAX} (the supervisor keeps {KEPT} set-points "
                             f"and looks {EARLIER_SETPOINT_SPAN} back for an earlier one)")
    if not (ns.from_s >= 0 and ns.to_s > ns.from_s):
        raise UserInputError(f"--from {ns.from_s:g} --to {ns.to_s:g}: expected 0 ≤ from < to")
    rec = read_recording(ns.recording, kinds=REPLAYED_KINDS)  # not the outputs the replay recomputes
    try:
        schedule = build_schedule(rec, ns.from_s, ns.to_s)
    except ValueError as e:
        raise UserInputError(f"{ns.recording}: {e}") from None
    _say(schedule_line(schedule))
    node = open_node(_accepting_commands(args), NODE_NAME)
    token = node.session.liveliness().declare_token(node.keys.alive(SCHEDULER_TOKEN))
    code = 1
    try:
        code = replay(node, schedule, speed, ns.loop, ns.window, ns.drain_timeout)
        node.run()  # stay up (tokens alive) until the launcher stops us
    finally:
        final_status_line(node)
        token.undeclare()
        node.close()
    return code


if __name__ == "__main__":
    node_main(main, "magrehab.nodes.replay")
