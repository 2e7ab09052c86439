"""What the safety supervisor does about things outside the estimate stream: pure, so any shell can run it.

The isolated supervisor node (nodes/supervisor.py) and the composed control loop (nodes/control.py) feed it
arrivals, liveliness, the driver's link events and status, operator actions and the time (awake time, passed
in); it sets and clears the core's faults and answers with a ``Reaction``: whether to send a zero, disabled
command now (the next estimate may never come) and whether the state must be published now.

* inputs silent for ``stale_after_s`` (awake time): estimates → ``estimates_stale`` (said to be upstream when the
  samples stopped too), set-points while running → ``setpoints_stale``; until estimates come, every watch
  answers with a stop (the driver's heartbeat, motor stopped);
* an expected node's token gone (after it was seen) → ``node_<name>``, active until it is back;
* the driver's ``link_fault`` / ``link_restored`` Events → the ``link`` fault set / cleared;
* a restart latches (DESIGN §3): no autostart before the driver's first ``LinkStatus``; when that says a
  supervisor was lost before this one, ``supervisor_restarted`` until an operator reset;
* after an operator transition, any state but running, warning, paused or recovering stops the motor at once.
"""

from __future__ import annotations

from dataclasses import dataclass

from magrehab.supervisor.input_freshness import InputFreshness
from magrehab.supervisor.safety_states import State, Transition
from magrehab.supervisor.supervisor_core import SUPERVISOR_RESTARTED, SupervisorCore

MOVING_STATES = frozenset({State.RUNNING, State.WARNING, State.PAUSED, State.RECOVERING})
"""After an operator's transition into any other state the motor is stopped at once."""
DRIVER_LINK_EVENTS = frozenset({"link_fault", "link_restored"})
LINK_STATUS_HOLD = "link_status"
"""``SupervisorCore.hold_start`` key: no autostart before the driver's first ``LinkStatus`` has said whether a
supervisor was lost before this one (``LinkStatus.supervisor_losses``)."""


@dataclass(frozen=True)
class Reaction:
    stop_now: bool = False
    """Send a zero, disabled command now."""
    publish_state: bool = False
    """The state or its active causes changed: publish the SupervisorState now."""
    barrier: bool = False
    """An input a replay waits for was applied (``SupervisorState.barriers_applied``)."""


NOTHING = Reaction()
STOP = Reaction(stop_now=True)


def stops_at_once(state: State) -> bool:
    """An operator's transition into ``state`` must stop the motor now (estop, idle, fault, stopped ...)."""
    return state not in MOVING_STATES


class SupervisorPolicy:
    """The rules above around one ``SupervisorCore``."""

    def __init__(self, core: SupervisorCore, expected: tuple[str, ...], stale_after_s: float,
                 driver: str = "driver", restart_check: bool = True) -> None:
        self.core, self.expected, self.driver = core, expected, driver
        self.fresh = InputFreshness(stale_after_s)
        self.seen_nodes: set[str] = set()
        self.restart_check = restart_check
        if restart_check:
            core.hold_start(LINK_STATUS_HOLD, "waiting for the driver's link status")

    # -- arrivals ---------------------------------------------------------------------------------------
    def sample(self, now_s: float) -> None:
        self.fresh.arrived("samples", now_s)

    def estimate(self, now_s: float) -> None:
        if self.fresh.arrived("estimates", now_s):
            self.core.clear_fault("estimates_stale")

    def setpoint(self, now_s: float) -> None:
        if self.fresh.arrived("setpoints", now_s):
            self.core.clear_fault("setpoints_stale")

    def setpoints_fresh(self, now_s: float) -> bool:
        return self.fresh.is_fresh("setpoints", now_s)

    # -- the periodic watch ---------------------------------------------------------------------------------
    def watch(self, now_s: float) -> Reaction:
        fresh, core = self.fresh, self.core
        ms = f"{fresh.stale_after_s * 1000:.0f} ms"
        reaction = NOTHING
        if fresh.went_stale("estimates", now_s):
            upstream = "" if fresh.is_fresh("samples", now_s) else " (no samples either: driver, link or device)"
            reaction = self._fault("estimates_stale", f"no estimate for {ms}{upstream}")
        elif not fresh.is_fresh("estimates", now_s):
            reaction = STOP  # the driver's heartbeat, motor stopped (also before the first estimate)
        if core.state in (State.RUNNING, State.WARNING) and fresh.went_stale("setpoints", now_s):
            reaction = self._fault("setpoints_stale", f"no set-point for {ms} while running")
        return reaction

    # -- other nodes ----------------------------------------------------------------------------------------
    def alive(self, name: str, alive: bool) -> Reaction:
        if name not in self.expected:
            return NOTHING
        key = f"node_{name}"
        if alive:
            self.seen_nodes.add(name)
            if key in self.core.active_faults:
                self.core.clear_fault(key)
                return Reaction(publish_state=True)
            return NOTHING
        if name in self.seen_nodes:
            return self._fault(key, f"{name}'s liveliness token vanished")
        return NOTHING

    def driver_event(self, source: str, kind: str, text: str) -> Reaction:
        if source != self.driver or kind not in DRIVER_LINK_EVENTS:
            return NOTHING
        if kind == "link_fault":
            self.core.set_fault("link", text)
            return Reaction(stop_now=True, publish_state=True, barrier=True)
        self.core.clear_fault("link")
        return Reaction(publish_state=True, barrier=True)

    def link_status(self, supervisor_losses: int) -> Reaction:
        """Only the first matters: is this supervisor the session's first?"""
        if LINK_STATUS_HOLD not in self.core.start_holds:
            return NOTHING
        self.core.release_start(LINK_STATUS_HOLD)
        n = supervisor_losses
        if n > 0:
            return self._fault(SUPERVISOR_RESTARTED, f"the driver lost {n} supervisor{'s' if n > 1 else ''} before "
                               "this one: the motor stays stopped until an operator reset")
        return NOTHING

    def operator(self, action: str) -> tuple[Transition | None, Reaction]:
        """The operator's action; the transition (None: refused, ``core.refusal`` says why) and the reaction."""
        tr = self.core.operator(action)
        stop = tr is not None and stops_at_once(tr.state)
        return tr, Reaction(stop_now=stop, publish_state=True, barrier=True)

    def _fault(self, key: str, reason: str) -> Reaction:
        self.core.set_fault(key, reason)
        return Reaction(stop_now=True, publish_state=True)
