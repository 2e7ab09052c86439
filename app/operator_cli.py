"""The operator's and the engineer's commands on a running session: pause/resume/stop/reset, status, inject.

Each command is a short-lived bus peer: it finds the session (app/run_dir.py), connects to every node's
endpoint, waits until the nodes it addresses are reachable, publishes, and — for operator actions — waits for the
supervisor's answer (the transition, or the refusal and why). Every injection is also published as an
``Event(kind="injection")`` so it shows on the timeline beside what it caused. On a real-hardware session fault
injection is refused unless the session was started with ``--allow-fault-injection``, and even then only the
software-side faults exist: the laser masked in the driver (``target="driver"``) and killing a node.
"""

from __future__ import annotations

import faulthandler
import os
import signal
import sys
import time
from typing import TextIO

from magrehab.app.run_dir import RunningSession
from magrehab.app.session_status import SessionStatus
from magrehab.contracts.bus import BusConfig, Node
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.keys import SessionKeys
from magrehab.contracts.messages import (
    NO_DEVICE_TIME_US,
    Control,
    Estimate,
    Event,
    Inject,
    LinkStatus,
    Sample,
    Setpoint,
    SupervisorState,
)

CLI_NODE_PREFIX = "op"
JOIN_TIMEOUT_S = 5.0
"""Longest wait for the addressed node's token after connecting (gossip + declarations take ~0.1 s)."""
DECLARATIONS_GRACE_S = 0.1
"""After a node's token is seen, a moment for its subscriber declarations to reach us too."""
ANSWER_TIMEOUT_S = 2.0
FLUSH_S = 0.2
"""Time for a last put to leave before the session closes."""
STATUS_WINDOW_S = 2.0
"""``status`` listens until it has a SupervisorState (every 0.2 s from the control loop, 0.5 s from an isolated
supervisor) and one closed rate window of ``STATUS_RATE_WINDOW_S`` — typically 0.1-0.2 s, so it answers in about
0.5 s, start-up included — or at most this long (a session whose supervisor says nothing)."""
STATUS_RATE_WINDOW_S = 0.1
KILL_ANNOUNCE_S = 0.2
"""The injection Event goes out this long before the SIGKILL, so the launcher knows the death is expected."""
SIM_ONLY = ("spasm", "unplug_serial")


JOIN_CONNECT_TIMEOUT_MS = 5000
"""How long ``zenoh.open`` may try to reach the session's nodes before the CLI reports them unreachable."""


STUCK_S = 25.0
"""An operator command (join, one put, close) takes seconds; still running after this it is stuck: its
threads' stacks go to stderr and it exits (``faulthandler``), so it never hangs the operator's terminal or a
script, and the stacks say where it hung."""


def join(info: RunningSession, wait_for: tuple[str, ...]) -> Node:
    """A bus peer connected to every endpoint of the session, once ``wait_for``'s tokens are seen."""
    faulthandler.dump_traceback_later(STUCK_S, exit=True)
    keys = SessionKeys(info.session)
    node = Node(_bus(info, keys), keys, f"{CLI_NODE_PREFIX}-{os.getpid()}", ordered=False)
    alive: dict[str, bool] = {}
    node.open()
    node.watch_liveliness(lambda n, a: alive.__setitem__(n, a))
    deadline = time.monotonic() + JOIN_TIMEOUT_S
    while not all(alive.get(n) for n in wait_for):
        node.poll(0.02)
        if time.monotonic() > deadline:
            node.close()
            missing = ", ".join(n for n in wait_for if not alive.get(n))
            hint = "" if node.config.auth is None else " (or the cli credentials in the run dir do not match)"
            raise SessionUnreachable(f"session {info.session}: {missing} not reachable within {JOIN_TIMEOUT_S:g} s"
                                     + hint)
    node.poll(DECLARATIONS_GRACE_S)
    return node


def _bus(info: RunningSession, keys: SessionKeys) -> BusConfig:
    """Connect to every node as identity ``cli``, with the credentials the launcher left in the run dir."""
    from magrehab.contracts.session_credentials import join_auth

    # A bounded connect: the nodes' own "retry forever" (-1) would let a CLI command hang in zenoh.open().
    return BusConfig.joiner(tuple(info.endpoints.values()), JOIN_CONNECT_TIMEOUT_MS,
                            auth=join_auth(info.run_dir, keys))


class SessionUnreachable(UserInputError):
    exit_code = 1


def _event(node: Node, kind: str, text: str, data: dict, level: str = "warning") -> Event:
    return Event(device_time_us=NO_DEVICE_TIME_US, wall_ns=time.time_ns(), source=node.name, kind=kind,
                 level=level, text=text, data=data)  # type: ignore[arg-type]


# -- operator actions --------------------------------------------------------------------------------------
def operator_action(info: RunningSession, action: str, out: TextIO = sys.stdout) -> int:
    """Send ``action`` to the supervisor; print its answer. 0 = done, 1 = refused or no answer."""
    node = join(info, ("supervisor",))
    answers: list[Event] = []
    node.subscribe(node.keys.events, Event, lambda e: answers.append(e) if e.source == "supervisor" and e.kind in (
        "transition", "operator_refused") else None)
    node.poll(DECLARATIONS_GRACE_S)
    try:
        node.publish(node.keys.control, Control(action=action, wall_ns=time.time_ns()))  # type: ignore[arg-type]
        deadline = time.monotonic() + ANSWER_TIMEOUT_S
        while time.monotonic() < deadline:
            node.poll(0.02)
            for ev in answers:
                if ev.kind == "operator_refused" and ev.data.get("action") == action:
                    out.write(f"{info.session}: {action} refused: {ev.text}\n")
                    return 1
                if ev.kind == "transition" and (ev.data.get("trigger") == action or (
                        action in ("reset", "resume") and ev.data.get("trigger") == "recover")):
                    out.write(f"{info.session}: {ev.data.get('from')} → {ev.data.get('to')} ({ev.text})\n")
                    return 0
        out.write(f"{info.session}: {action} sent; no answer from the supervisor within {ANSWER_TIMEOUT_S:g} s\n")
        return 1
    finally:
        node.close()


# -- status ------------------------------------------------------------------------------------------------
def _expected(info: RunningSession) -> tuple[str, ...]:
    composed = "control" in info.endpoints or "control" in info.pids  # it holds its components' tokens
    names = [n for n in ("sim", "driver", "estimator", "scheduler", "supervisor") if n in info.endpoints
             or n in info.pids or (composed and n != "sim")]
    return tuple(names) or ("driver", "estimator", "scheduler", "supervisor")


def status_text(st: SessionStatus, now_s: float) -> str:
    sup = st.supervisor
    faults = ", ".join(f"{k} ({v})" for k, v in sup.faults.items()) if sup and sup.faults else "none"
    link = st.link
    lines = [
        f"session     {st.session}",
        f"state       {sup.state if sup else '-'}  ({sup.reason if sup else 'no SupervisorState heard'})",
        f"faults      {faults}",
        f"nodes       {st.nodes_text()}",
        f"rates       samples {st.samples.rate_hz:.1f} Hz, estimates {st.estimates.rate_hz:.1f} Hz, "
        f"set-points {st.setpoints.rate_hz:.1f} Hz",
        f"link        {'connected' if link.connected else 'DISCONNECTED'}, {link.commands_rejected} commands "
        f"rejected, {link.stale_stops} stale stops" if link else "link        -",
        f"last event  {st.last_event.source}: {st.last_event.kind} {st.last_event.text}" if st.last_event
        else "last event  -",
    ]
    return "\n".join(lines) + "\n"


def status(info: RunningSession, watch: bool = False, out: TextIO = sys.stdout) -> int:
    """Listen one rate window and print the session's state; with ``watch`` every second until interrupted."""
    keys = SessionKeys(info.session)
    node = Node(_bus(info, keys), keys, f"{CLI_NODE_PREFIX}-{os.getpid()}", ordered=False)
    st = SessionStatus(info.session, _expected(info))
    for meter in (st.samples, st.estimates, st.setpoints):
        meter.window_s = STATUS_RATE_WINDOW_S
    now = time.monotonic
    node.open()
    try:
        node.watch_liveliness(st.on_alive)
        node.subscribe(keys.sample, Sample, lambda m: st.on_sample(m, now()))
        node.subscribe(keys.estimate, Estimate, lambda m: st.on_estimate(m, now()))
        node.subscribe(keys.setpoint, Setpoint, lambda m: st.on_setpoint(m, now()))
        node.subscribe(keys.supervisor_state, SupervisorState, lambda m: setattr(st, "supervisor", m))
        node.subscribe(keys.link_status, LinkStatus, lambda m: setattr(st, "link", m))
        node.subscribe(keys.events, Event, st.on_event)
        while True:
            end = now() + STATUS_WINDOW_S
            while now() < end and not (st.supervisor is not None and st.samples.rate_hz > 0):
                node.poll(0.02)
                st.tick(now())
            out.write(status_text(st, now()))
            out.flush()
            if not watch:
                return 0
            out.write("\n")
            end += 1.0  # once a second
            while now() < end:
                node.poll(0.02)
                st.tick(now())
    except KeyboardInterrupt:
        return 0
    finally:
        node.close()


# -- fault injection ---------------------------------------------------------------------------------------
def check_injection_allowed(info: RunningSession, kind: str) -> None:
    """Refuse (UserInputError, exit 2) what this session may not be given."""
    if info.mode == "sim":
        return
    if not info.allow_fault_injection:
        raise UserInputError(f"fault injection refused: session {info.session} runs on real hardware "
                             "(start it with --allow-fault-injection to permit software-side faults)")
    if kind in SIM_ONLY:
        raise UserInputError(f"{kind.replace('_', '-')}: only on the simulated platform (real hardware allows "
                             "block-laser, unblock-laser and kill)")


def inject(info: RunningSession, kind: str, duration_s: float | None = None, force_n: float | None = None,
           out: TextIO = sys.stdout) -> int:
    """Publish one ``Inject`` (to the sim, or on hardware to the driver) and its timeline Event."""
    check_injection_allowed(info, kind)
    target = "sim" if info.mode == "sim" else "driver"
    node = join(info, (target, "cli"))
    try:
        inj = Inject(kind=kind, duration_s=duration_s, force_n=force_n, target=target,  # type: ignore[arg-type]
                     wall_ns=time.time_ns())
        data: dict = {"kind": kind, "target": target}
        if duration_s is not None:
            data["duration_s"] = duration_s
        if force_n is not None:
            data["force_n"] = force_n
        node.publish(node.keys.events, _event(node, "injection", f"inject {kind} → {target}", data))
        node.publish(node.keys.inject, inj)
        node.poll(FLUSH_S)
        out.write(f"{info.session}: injected {kind} ({target}) at wall_ns={inj.wall_ns}\n")
        return 0
    finally:
        node.close()


def kill_node(info: RunningSession, name: str, out: TextIO = sys.stdout) -> int:
    """SIGKILL one node of the session (its pid from the launcher's pids.json), announced on the timeline."""
    check_injection_allowed(info, "kill")
    pid = info.pids.get(name)
    if pid is None:
        known = ", ".join(sorted(info.pids)) or "none recorded"
        raise UserInputError(f"kill {name!r}: not a node of session {info.session} (nodes: {known})")
    node = join(info, ("cli",))  # the launcher must hear it first: this death is expected
    try:
        node.publish(node.keys.events, _event(node, "injection", f"inject kill {name} (SIGKILL pid {pid})",
                                              {"kind": "kill", "node": name, "pid": pid}))
        node.poll(KILL_ANNOUNCE_S)
        killed_ns = time.time_ns()
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            out.write(f"{info.session}: {name} (pid {pid}) was not running\n")
            return 1
        out.write(f"{info.session}: killed {name} (pid {pid}) at wall_ns={killed_ns}\n")
        return 0
    finally:
        node.close()
