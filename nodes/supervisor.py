"""The safety supervisor node: the session's only command authority, a thin shell around ``SupervisorCore``.

``python -m magrehab.nodes.supervisor --session S --peak-force-n F --critical-offset-m D [--expect NODES]
[common node flags]``

Why it looks like this (DESIGN §3.3-3.4, docs/architecture.md):

* **One command per estimate** (= the sample rate): ``Command(seq=counter, source_seq=estimate.seq, ...)`` —
  these are also the driver's heartbeat. Estimate N is decided with set-point N and sample N's device
  flags, **paired by seq** (``input_pairing.InputPairing``): it waits until they are here or will not come
  (at most ``--pair-wait``: 10 ms live, as long as it takes in a replay, whose ``inputs_through`` Events
  end a wait for one the recording lacks), so the same samples give the same decisions live and in replay,
  whichever message happens to arrive first.
* **Faults from outside the estimate stream** (wall clock, liveliness, link) are the pure
  ``SupervisorPolicy``'s (supervisor/supervisor_policy.py), which sets them on the core; they are answered
  at once with a zero, disabled command — the next estimate may never come: estimates silent →
  ``estimates_stale`` (a hung estimator keeps its token for the whole lease, so freshness is watched, and
  zero commands keep the driver's heartbeat while the motor stays stopped); set-points silent while running
  → ``setpoints_stale``; an expected node's token gone → ``node_<name>`` (active until it is back; reset
  still needed); the driver's ``link_fault`` / ``link_restored`` → ``link``.
* **A restart latches** (DESIGN §3): no autostart before the driver's first ``LinkStatus``; when its
  ``supervisor_losses`` says a supervisor was lost before this one, ``supervisor_restarted`` is latched until
  an operator reset: a plan that ran under another supervisor is never resumed unasked.
* **Operator Controls** (``origin="operator"``: pause, resume, stop, reset) → ``core.operator``; a refusal is
  published as an Event. The core's orders to the scheduler go out as Controls with ``origin="supervisor"``
  (the scheduler obeys only those; we ignore our own).
* **State out**: ``SupervisorState`` on every transition and every ``STATE_PERIOD_S``, each transition also
  as ``Event(kind="transition")`` for the timeline.
* The detachment limits come in as flags (the launcher derives them from the model): nothing here imports
  ``estimation/`` (DESIGN §2a).
"""

from __future__ import annotations

import argparse
import math
import time

from magrehab.contracts.awake_clock import AwakeClock
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.keys import check_name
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
from magrehab.contracts.node_args import NodeArgs, node_main
from magrehab.contracts.node_shape import Input, NodeShape, run_node
from magrehab.supervisor.input_pairing import PENDING_MAX, InputPairing
from magrehab.supervisor.safety_states import State, Transition
from magrehab.supervisor.supervisor_core import SetpointInput, SupervisorCore, SupervisorInput
from magrehab.supervisor.supervisor_policy import Reaction, SupervisorPolicy
from magrehab.supervisor.watchdog import SafetyLimits

NODE_NAME = "supervisor"
ORIGIN = "supervisor"
"""``Control.origin`` of the orders this node gives the scheduler."""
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
"""Between two readings of our clock (the watch timer reads it every 20 ms), more than this is a host stall."""
PAIR_WAIT_S = 0.010
"""How long an estimate waits for the set-point of its own sample (both leave their nodes ~together)."""
INPUTS_THROUGH_KIND = "inputs_through"
"""Event kind (``data={"seq": N}``): every sample and set-point up to seq N has been published."""
OPERATOR_ACTIONS = ("pause", "resume", "stop", "reset")
_LEVEL_BY_STATE: dict[State, EventLevel] = {State.FAULT: "error", State.ESTOP: "warning",
                                            State.RECOVERING: "warning", State.WARNING: "warning"}


def supervisor_input(est: Estimate, device_flags: int) -> SupervisorInput:
    """A bus ``Estimate`` as the core takes it (the same mapping ``evaluation.supervisor_input`` does)."""
    s = est.sensor
    return SupervisorInput(seq=est.seq, device_time_us=est.device_time_us, x1_m=est.fused.x1_m,
                           coupling_force_n=est.coupling_force_n, laser_health=est.laser_health,
                           sensor_x2_m=s.x2_m, sensor_x2_sigma_m=s.sigma[2] if len(s.sigma) > 2 else math.nan,
                           sensor_offset_m=s.x1_m - s.x2_m, fused_offset_sigma_m=est.offset_sigma_m,
                           device_flags=device_flags, peak_force_n=est.peak_force_n)


def transition_event(tr: Transition) -> Event:
    return Event(device_time_us=tr.device_time_us, wall_ns=time.time_ns(), source=NODE_NAME, kind="transition",
                 level=_LEVEL_BY_STATE.get(tr.state, "info"), text=tr.reason,
                 data={"from": str(tr.previous), "trigger": str(tr.trigger), "to": str(tr.state)})


class SupervisorShell(NodeShape):
    """A SupervisorCore and its SupervisorPolicy as a node (contracts/node_shape.py: all handlers on one thread)."""

    name = NODE_NAME

    def __init__(self, core: SupervisorCore, expected: tuple[str, ...], input_stale_s: float = INPUT_STALE_S,
                 driver: str = "driver", pair_wait_s: float = PAIR_WAIT_S, restart_check: bool = True,
                 pending_max: int = PENDING_MAX) -> None:
        """``restart_check``: latch ``supervisor_restarted`` when the driver lost a supervisor before this one
        (off in a replay: there is no driver, and the recording's decisions are the reference)."""
        super().__init__()
        self.core = core
        self.policy = SupervisorPolicy(core, expected, input_stale_s, driver, restart_check)
        self.clock = AwakeClock(AWAKE_MAX_GAP_S)
        self.pairing: InputPairing[Estimate, Setpoint] = InputPairing(pair_wait_s, pending_max)
        self.barriers_applied = 0
        self._last_est: Estimate | None = None
        self._cmd_seq = 0
        self._published = 0  # transitions of core.history already published
        self.outputs.update(command=Command, supervisor_state=SupervisorState, events=Event, control=Control)
        self.inputs.update(sample=Input(Sample, self.on_sample, bundled=True),
                           estimate=Input(Estimate, self.on_estimate, bundled=True),
                           setpoint=Input(Setpoint, self.on_setpoint, bundled=True),
                           control=Input(Control, self.on_control), events=Input(Event, self.on_event))
        if restart_check:
            self.inputs["link_status"] = Input(LinkStatus, lambda st: self._react(
                self.policy.link_status(st.supervisor_losses)))
        self.on_liveliness = lambda name, alive: self._react(self.policy.alive(name, alive))
        self.timers += [(WATCH_PERIOD_S, self.watch), (STATE_PERIOD_S, self.publish_state)]

    def _now(self) -> float:
        """Awake time (awake_clock.py): a host stall that froze us too does not make our inputs stale."""
        t = self.clock.now(time.monotonic())
        self.counters["host_stalls"] = self.clock.stalls
        return t

    def start(self) -> None:
        self.publish_state()

    def stop(self) -> None:
        self._stop_now()  # leaving: the last command says stop (the driver stops on our token going anyway)

    # -- inputs ----------------------------------------------------------------------------------------
    def on_sample(self, s: Sample) -> None:
        self.policy.sample(self._now())
        self.pairing.sample(s.seq, s.flags)

    def on_estimate(self, e: Estimate) -> None:
        now = self._now()
        self.policy.estimate(now)
        self.pairing.estimate(e, now)
        self._decide_pending(now)

    def on_setpoint(self, sp: Setpoint) -> None:
        now = self._now()
        self.pairing.setpoint(sp)
        self.policy.setpoint(now)
        self._decide_pending(now)

    def _decide_pending(self, now: float) -> None:
        """Decide every estimate the pairing hands out (input_pairing.py: by seq, in seq order)."""
        for p in self.pairing.ready(now, self.policy.setpoints_fresh(now)):
            self._decide(p.estimate, p.setpoint, p.flags)
        self.counters["unpaired_estimates"] = self.pairing.unpaired

    def _decide(self, e: Estimate, sp: Setpoint | None, flags: int) -> None:
        self._last_est = e
        step = self.core.step(supervisor_input(e, flags),
                              None if sp is None else SetpointInput(sp.velocity_mps, sp.done))
        self._command(e.seq, e.device_time_us, step.command.velocity_mps, step.command.enable)
        for action, from_m in step.scheduler_actions:
            self.emit("control", Control(action=action, from_m=from_m,  # type: ignore[arg-type]
                                         wall_ns=time.time_ns(), origin=ORIGIN))
        self._publish_transitions()

    def on_control(self, c: Control) -> None:
        if c.origin == ORIGIN or c.action not in OPERATOR_ACTIONS:
            return  # our own orders to the scheduler, or one that is the scheduler's alone (replan)
        tr, reaction = self.policy.operator(c.action)
        if tr is None:
            self._event("operator_refused", "warning", self.core.refusal, {"action": c.action})
        self._react(reaction)  # the state carries barriers_applied: a replay waits for it

    def on_event(self, ev: Event) -> None:
        if ev.kind == INPUTS_THROUGH_KIND:
            seq = ev.data.get("seq")
            if isinstance(seq, int) and not isinstance(seq, bool):
                self.pairing.inputs_through(seq)
                self._decide_pending(self._now())
            return
        self._react(self.policy.driver_event(ev.source, ev.kind, ev.text))

    def watch(self) -> None:
        now = self._now()
        self._decide_pending(now)
        self._react(self.policy.watch(now))

    def _react(self, r: Reaction) -> None:
        self.barriers_applied += r.barrier
        if r.stop_now:
            self._stop_now()
        if r.stop_now or r.publish_state:
            self._publish_transitions()
        if r.publish_state:
            self.publish_state()  # the active causes changed even when the state did not

    # -- outputs ---------------------------------------------------------------------------------------
    def publish_state(self) -> None:
        e, core = self._last_est, self.core
        self.emit("supervisor_state", SupervisorState(
            seq=e.seq if e else -1, device_time_us=e.device_time_us if e else NO_DEVICE_TIME_US,
            state=str(core.state), reason=core.machine.reason, faults=dict(core.active_faults),
            barriers_applied=self.barriers_applied))

    def _stop_now(self) -> None:
        """A zero, disabled command now, without waiting for an estimate that may never come."""
        e = self._last_est
        cmd = self.core.idle_command(e.device_time_us if e else 0)
        self._command(e.seq if e else -1, e.device_time_us if e else NO_DEVICE_TIME_US, cmd.velocity_mps,
                      cmd.enable)

    def _command(self, source_seq: int, device_time_us: int, velocity_mps: float, enable: bool) -> None:
        self._cmd_seq += 1
        self.emit("command", Command(seq=self._cmd_seq, source_seq=source_seq, device_time_us=device_time_us,
                                     velocity_mps=velocity_mps, enable=enable))

    def _publish_transitions(self) -> None:
        history = self.core.history
        if self._published == len(history):
            return
        for tr in history[self._published:]:
            self.emit("events", transition_event(tr))
        self._published = len(history)
        self.publish_state()

    def _event(self, kind: str, level: EventLevel, text: str, data: dict | None = None) -> None:
        e = self._last_est
        self.emit("events", Event(
            device_time_us=e.device_time_us if e else NO_DEVICE_TIME_US, wall_ns=time.time_ns(),
            source=NODE_NAME, kind=kind, level=level, text=text, data=data or {}))


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return v


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not 1 <= v <= 100_000:
        raise argparse.ArgumentTypeError(f"expected 1-100000, got {v}")
    return v


def _node_list(text: str) -> tuple[str, ...]:
    try:
        return tuple(check_name(n.strip(), "--expect node") for n in text.split(",") if n.strip())
    except UserInputError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--peak-force-n", type=_positive, required=True, metavar="N",
                        help="The coupling's peak force (the model's; the launcher derives it).")
    parser.add_argument("--critical-offset-m", type=_positive, required=True, metavar="M",
                        help="The offset at the force peak (the model's; the launcher derives it).")
    parser.add_argument("--expect", type=_node_list, default=DEFAULT_EXPECTED, metavar="NODES",
                        help="Comma-separated nodes whose liveliness is watched (default driver,estimator,scheduler).")
    parser.add_argument("--input-stale", type=_positive, default=INPUT_STALE_S, metavar="S",
                        help=f"Seconds of silence after which estimates / set-points are stale "
                             f"(default {INPUT_STALE_S:g}).")
    parser.add_argument("--pair-wait", type=_positive, default=PAIR_WAIT_S, metavar="S",
                        help="Longest wait of an estimate for its set-point and sample (default 0.01; replay: long).")
    parser.add_argument("--pending-max", type=_count, default=PENDING_MAX, metavar="N",
                        help=f"Estimates that may wait for their set-points (default {PENDING_MAX}; replay: more "
                             "than its window).")
    parser.add_argument("--no-restart-check", dest="restart_check", action="store_false",
                        help="Start without the driver's word on earlier supervisors (a replay: there is no driver).")


def _make(args: NodeArgs) -> SupervisorShell:
    ns = args.extra
    core = SupervisorCore(args.params(), SafetyLimits(ns.peak_force_n, ns.critical_offset_m))
    return SupervisorShell(core, ns.expect, ns.input_stale, pair_wait_s=ns.pair_wait,
                           restart_check=ns.restart_check, pending_max=ns.pending_max)


def main(argv: list[str]) -> int:
    return run_node("magrehab.nodes.supervisor", "The safety supervisor node (the only command authority).",
                    _make, _flags, argv)


if __name__ == "__main__":
    node_main(main, "magrehab.nodes.supervisor")
