"""What the safety supervisor node does with each bus input, pure: inputs and host clocks in, messages out.

The node (nodes/supervisor.py) hands every input here with its ``Clocks`` and publishes what comes back,
``(topic, message)`` in order. This holds what sits between the bus and ``SupervisorCore``:

* **One command per estimate** (= the sample rate): ``Command(seq=counter, source_seq=estimate.seq, ...)`` —
  these are also the driver's heartbeat. Estimate N is decided with set-point N and sample N's device flags,
  **paired by seq** (``input_pairing.InputPairing``): it waits until they are here or will not come (at most
  ``pair_wait_s``: 10 ms live, as long as it takes in a replay, whose ``inputs_through`` Events end a wait for
  one the recording lacks), so the same samples give the same decisions live and in replay.
* **Faults from outside the estimate stream** (awake time, liveliness, link, restart) are
  ``SupervisorPolicy``'s; its ``Reaction`` says when to stop at once with a zero, disabled command.
* **Operator Controls** (pause, resume, stop, reset) → the core; a refusal is an ``operator_refused`` Event.
  The core's orders to the scheduler go out as Controls with ``origin="supervisor"`` (ours are ignored here).
* **State out**: ``SupervisorState`` on every transition and on the node's timer, each transition also as
  ``Event(kind="transition")``.
"""

from __future__ import annotations

from typing import Any

from magrehab.contracts.awake_clock import AwakeClock, Clocks
from magrehab.contracts.messages import (
    NO_DEVICE_TIME_US,
    Command,
    Control,
    Estimate,
    Event,
    EventLevel,
    LinkStatus,
    Sample,
    Setpoint,
    SupervisorState,
)
from magrehab.supervisor.input_pairing import PENDING_MAX, InputPairing
from magrehab.supervisor.supervisor_core import SetpointInput, SupervisorCore
from magrehab.supervisor.supervisor_messages import SOURCE, supervisor_input, transition_event
from magrehab.supervisor.supervisor_policy import Reaction, SupervisorPolicy

ORIGIN = "supervisor"
"""``Control.origin`` of the orders the supervisor gives the scheduler."""
DEFAULT_EXPECTED = ("driver", "estimator", "scheduler")
INPUT_STALE_S = 0.150
"""Estimates or set-points older than this (awake time) are stale: 30 periods at 200 Hz. Not 100 ms: on this VM
one vCPU — and the processes on it, the simulated device's too — is now and then descheduled for up to ~130 ms
(docs/performance.md, "Host stalls"), which latched ``estimates_stale`` in soaks; 150 ms + the 20 ms watch still
stops the motor within the 200 ms deadline for a hung estimator."""
WATCH_PERIOD_S = 0.020
"""Freshness check and, while estimates are stale, stop-command heartbeat: 5x inside the driver's 100 ms."""
STATE_PERIOD_S = 0.5
AWAKE_MAX_GAP_S = 0.050
"""Between two readings of the awake clock (the watch reads it every 20 ms), more than this is a host stall."""
PAIR_WAIT_S = 0.010
"""How long an estimate waits for the set-point of its own sample (both leave their nodes ~together)."""
INPUTS_THROUGH_KIND = "inputs_through"
"""Event kind (``data={"seq": N}``): every sample and set-point up to seq N has been published."""
OPERATOR_ACTIONS = ("pause", "resume", "stop", "reset")

Out = list[tuple[str, Any]]
"""``(SessionKeys topic, message)`` to publish, in order."""


class SupervisorDuties:
    """A SupervisorCore, its SupervisorPolicy and the seq pairing, fed one bus input at a time (one thread)."""

    def __init__(self, core: SupervisorCore, expected: tuple[str, ...] = DEFAULT_EXPECTED,
                 input_stale_s: float = INPUT_STALE_S, driver: str = "driver", pair_wait_s: float = PAIR_WAIT_S,
                 restart_check: bool = True, pending_max: int = PENDING_MAX) -> None:
        """``restart_check``: latch ``supervisor_restarted`` when the driver lost a supervisor before this one
        (off in a replay: there is no driver, and the recording's decisions are the reference)."""
        self.core, self.restart_check = core, restart_check
        self.policy = SupervisorPolicy(core, expected, input_stale_s, driver, restart_check)
        self.clock = AwakeClock(AWAKE_MAX_GAP_S)
        self.pairing: InputPairing[Estimate, Setpoint] = InputPairing(pair_wait_s, pending_max)
        self.barriers_applied = 0
        self.counters: dict[str, int] = {}
        """For the node's ``node_status``: host stalls, estimates decided without their set-point."""
        self._last_est: Estimate | None = None
        self._cmd_seq = 0
        self._published = 0  # transitions of core.history already published
        self._out: Out = []

    def _now(self, t: Clocks) -> float:
        """Awake time (awake_clock.py): a host stall that froze us too does not make our inputs stale."""
        now = self.clock.now(t.host_s)
        self.counters["host_stalls"] = self.clock.stalls
        return now

    def _take(self) -> Out:
        out, self._out = self._out, []
        return out

    # -- inputs ----------------------------------------------------------------------------------------
    def sample(self, s: Sample, t: Clocks) -> Out:
        self.policy.sample(self._now(t))
        self.pairing.sample(s.seq, s.flags)
        return self._take()

    def estimate(self, e: Estimate, t: Clocks) -> Out:
        now = self._now(t)
        self.policy.estimate(now)
        self.pairing.estimate(e, now)
        self._decide_pending(now, t)
        return self._take()

    def setpoint(self, sp: Setpoint, t: Clocks) -> Out:
        now = self._now(t)
        self.pairing.setpoint(sp)
        self.policy.setpoint(now)
        self._decide_pending(now, t)
        return self._take()

    def control(self, c: Control, t: Clocks) -> Out:
        if c.origin != ORIGIN and c.action in OPERATOR_ACTIONS:  # not ours, nor the scheduler's alone (replan)
            tr, reaction = self.policy.operator(c.action)
            if tr is None:
                self._event("operator_refused", "warning", self.core.refusal, {"action": c.action}, t)
            self._react(reaction, t, answering=c)  # the state carries barriers_applied: a replay waits for it
        return self._take()

    def event(self, ev: Event, t: Clocks) -> Out:
        if ev.kind != INPUTS_THROUGH_KIND:
            self._react(self.policy.driver_event(ev.source, ev.kind, ev.text), t)
        elif isinstance(seq := ev.data.get("seq"), int) and not isinstance(seq, bool):
            self.pairing.inputs_through(seq)
            self._decide_pending(self._now(t), t)
        return self._take()

    def link_status(self, st: LinkStatus, t: Clocks) -> Out:
        self._react(self.policy.link_status(st.supervisor_losses), t)
        return self._take()

    def liveliness(self, name: str, alive: bool, t: Clocks) -> Out:
        self._react(self.policy.alive(name, alive), t)
        return self._take()

    def watch(self, t: Clocks) -> Out:
        """The periodic freshness check (every ``WATCH_PERIOD_S``)."""
        now = self._now(t)
        self._decide_pending(now, t)
        self._react(self.policy.watch(now), t)
        return self._take()

    def state(self, _t: Clocks) -> Out:
        """The periodic ``SupervisorState`` (and the first, at start)."""
        self._publish_state()
        return self._take()

    def stop(self, _t: Clocks) -> Out:
        """Leaving: the last command says stop (the driver stops on our token going anyway)."""
        self._stop_now()
        return self._take()

    # -- decisions -------------------------------------------------------------------------------------
    def _decide_pending(self, now: float, t: Clocks) -> None:
        """Decide every estimate the pairing hands out (input_pairing.py: by seq, in seq order)."""
        for p in self.pairing.ready(now, self.policy.setpoints_fresh(now)):
            self._decide(p.estimate, p.setpoint, p.flags, t)
        self.counters["unpaired_estimates"] = self.pairing.unpaired

    def _decide(self, e: Estimate, sp: Setpoint | None, flags: int, t: Clocks) -> None:
        self._last_est = e
        step = self.core.step(supervisor_input(e, flags),
                              None if sp is None else SetpointInput(sp.velocity_mps, sp.done))
        self._command(e.seq, e.device_time_us, step.command.velocity_mps, step.command.enable)
        for action, from_m in step.scheduler_actions:
            self._out.append(("control", Control(action=action, from_m=from_m,  # type: ignore[arg-type]
                                                 wall_ns=t.wall_ns, origin=ORIGIN)))
        self._publish_transitions(t)

    def _react(self, r: Reaction, t: Clocks, answering: Control | None = None) -> None:
        self.barriers_applied += r.barrier
        if r.stop_now:
            self._stop_now()
        if r.stop_now or r.publish_state:
            self._publish_transitions(t, answering)
        if r.publish_state:
            self._publish_state()  # the active causes changed even when the state did not

    # -- outputs ---------------------------------------------------------------------------------------
    def _publish_state(self) -> None:
        e, core = self._last_est, self.core
        self._out.append(("supervisor_state", SupervisorState(
            seq=e.seq if e else -1, device_time_us=e.device_time_us if e else NO_DEVICE_TIME_US,
            state=str(core.state), reason=core.machine.reason, faults=dict(core.active_faults),
            barriers_applied=self.barriers_applied)))

    def _stop_now(self) -> None:
        """A zero, disabled command now, without waiting for an estimate that may never come."""
        e = self._last_est
        cmd = self.core.idle_command(e.device_time_us if e else 0)
        self._command(e.seq if e else -1, e.device_time_us if e else NO_DEVICE_TIME_US, cmd.velocity_mps,
                      cmd.enable)

    def _command(self, source_seq: int, device_time_us: int, velocity_mps: float, enable: bool) -> None:
        self._cmd_seq += 1
        self._out.append(("command", Command(seq=self._cmd_seq, source_seq=source_seq, device_time_us=device_time_us,
                                             velocity_mps=velocity_mps, enable=enable)))

    def _publish_transitions(self, t: Clocks, answering: Control | None = None) -> None:
        """Events for the transitions not yet published; ``answering``: the operator control they answer."""
        history = self.core.history
        if self._published == len(history):
            return
        control_ns = None if answering is None else answering.wall_ns
        self._out += [("events", transition_event(tr, t.wall_ns, control_ns)) for tr in history[self._published:]]
        self._published = len(history)
        self._publish_state()

    def _event(self, kind: str, level: EventLevel, text: str, data: dict, t: Clocks) -> None:
        e = self._last_est
        self._out.append(("events", Event(
            device_time_us=e.device_time_us if e else NO_DEVICE_TIME_US, wall_ns=t.wall_ns, source=SOURCE,
            kind=kind, level=level, text=text, data=data)))

