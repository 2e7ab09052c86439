"""The safety state machine: explicit states, events and the one table of allowed transitions.

Pure and tiny on purpose: every transition the supervisor can make is a row of ``TRANSITIONS``, every other
(state, event) pair is refused (and reported as refused), and ``docs/safety.md`` is generated from this
table (``magrehab docs safety`` / ``transition_table_markdown``) so the drawing cannot drift from the code.

- ``idle``       session open, motor held at zero, waiting for start.
- ``running``    following the scheduler's set-point.
- ``warning``    the coupling force is near its limit (pre-alarm): set-point reduced.
- ``paused``     operator pause: zero velocity, plan kept.
- ``recovering`` magnets detached (confirmed): the P-controller brings the bottom magnet under the top one.
  Entered from motion at the detection, or by the resume / reset / start after a detachment seen while still.
- ``fault``      latched: motor stopped until an operator resets (and the cause has cleared).
- ``estop``      operator emergency stop: motor stopped at once, latched; reset leads to ``paused``.
- ``done``       the protocol finished: motor at zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class State(StrEnum):
    IDLE = "idle"
    RUNNING = "running"
    WARNING = "warning"
    PAUSED = "paused"
    RECOVERING = "recovering"
    FAULT = "fault"
    ESTOP = "estop"
    DONE = "done"


class Trigger(StrEnum):
    START = "start"  # inputs fresh, protocol loaded: begin
    PAUSE = "pause"  # operator
    RESUME = "resume"  # operator
    STOP = "stop"  # operator emergency stop
    RESET = "reset"  # operator, after a fault or an emergency stop (only when the cause has cleared)
    PREALARM = "prealarm"  # coupling force near its peak
    PREALARM_CLEAR = "prealarm_clear"
    DETACHED = "detached"  # detachment confirmed by the watchdog (in every state: never asleep)
    RECOVER = "recover"  # resume, reset or start while the magnets are (known) detached: recovery first
    REATTACHED = "reattached"  # re-attachment confirmed (force + offset band + hold time)
    RECOVERY_FAILED = "recovery_failed"  # timeout, or the top position is not known well enough
    FAULT = "fault"  # liveness, staleness, device end stop, link fault, estimator health
    FINISHED = "finished"  # the protocol is over


S, T = State, Trigger
_MOTION = (S.RUNNING, S.WARNING)
_ACTIVE = (S.IDLE, S.RUNNING, S.WARNING, S.PAUSED, S.RECOVERING, S.DONE)
_STILL = (S.IDLE, S.PAUSED, S.FAULT, S.ESTOP, S.DONE)

TRANSITIONS: dict[tuple[State, Trigger], State] = {
    (S.IDLE, T.START): S.RUNNING,
    **{(s, T.PAUSE): S.PAUSED for s in _MOTION},
    (S.PAUSED, T.RESUME): S.RUNNING,
    (S.RUNNING, T.PREALARM): S.WARNING,
    (S.WARNING, T.PREALARM_CLEAR): S.RUNNING,
    **{(s, T.DETACHED): S.RECOVERING for s in _MOTION},
    # Where no motion is commanded a detachment is reported (an event) and remembered, the state kept; the
    # resume / reset / start that follows goes through recovery (RECOVER), never straight to motion.
    **{(s, T.DETACHED): s for s in _STILL},
    **{(s, T.RECOVER): S.RECOVERING for s in (S.IDLE, S.PAUSED, S.FAULT)},
    (S.RECOVERING, T.REATTACHED): S.RUNNING,
    (S.RECOVERING, T.RECOVERY_FAILED): S.FAULT,
    **{(s, T.FAULT): S.FAULT for s in _ACTIVE},
    **{(s, T.STOP): S.ESTOP for s in (*_ACTIVE, S.FAULT)},
    (S.FAULT, T.RESET): S.RUNNING,
    (S.ESTOP, T.RESET): S.PAUSED,
    **{(s, T.FINISHED): S.DONE for s in _MOTION},
}

# States in which the motor may move at all (anything else commands zero with enable off).
MOTION_STATES = frozenset({S.RUNNING, S.WARNING, S.RECOVERING})
LATCHED_STATES = frozenset({S.FAULT, S.ESTOP})


@dataclass(frozen=True)
class Transition:
    device_time_us: int
    previous: State
    trigger: Trigger
    state: State
    reason: str


class SafetyStateMachine:
    """Holds the state; ``fire`` applies a trigger if the table allows it, else returns None (refused)."""

    def __init__(self) -> None:
        self.state = State.IDLE
        self.reason = "session opened"
        self.refused = 0

    def allows(self, trigger: Trigger) -> bool:
        return (self.state, trigger) in TRANSITIONS

    def fire(self, trigger: Trigger, device_time_us: int, reason: str) -> Transition | None:
        nxt = TRANSITIONS.get((self.state, trigger))
        if nxt is None:
            self.refused += 1
            return None
        t = Transition(device_time_us, self.state, trigger, nxt, reason)
        self.state, self.reason = nxt, reason
        return t


def transition_table_markdown() -> str:
    """The table of allowed transitions, one row per (from, trigger) → to, for docs/safety.md."""
    rows = ["| from | trigger | to |", "|---|---|---|"]
    order = {s: i for i, s in enumerate(State)}
    for (src, trig), dst in sorted(TRANSITIONS.items(), key=lambda kv: (order[kv[0][0]], kv[0][1].value)):
        rows.append(f"| `{src}` | `{trig}` | `{dst}` |")
    return "\n".join(rows) + "\n"


def mermaid_diagram() -> str:
    lines = ["stateDiagram-v2", "    [*] --> idle"]
    for (src, trig), dst in TRANSITIONS.items():
        lines.append(f"    {src} --> {dst}: {trig}")
    return "\n".join(lines) + "\n"
