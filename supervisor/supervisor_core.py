"""The safety supervisor's core: watchdog + recovery + state machine + arbiter, one ``step`` per estimate.

Pure (device time only, no I/O): the supervisor node feeds it estimates, set-points, device flags, operator
actions and the faults its liveness/staleness watchers find; the in-process evaluation feeds it the same
things from the simulated firmware. It returns the motor command, the state, the transitions (each with
its reason, published as an event) and what the scheduler must do (pause on detachment, re-plan from the
magnets' position and resume after re-attachment or a reset).

Faults are *latched* in the state machine and *active* while their cause lasts: an operator reset is
refused while any cause is still active (the end-stop latch of the device is the exception: the same reset
clears it in the device, through the driver).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

from magrehab.contracts.config import PlatformParams
from magrehab.contracts.device import FLAG_END_STOP_LATCHED, FLAG_TIMEOUT_STOP
from magrehab.supervisor.arbiter import ArbiterTuning, ArbitratedCommand, CommandArbiter
from magrehab.supervisor.recovery import RecoveryController, RecoveryInput, RecoveryTuning
from magrehab.supervisor.safety_states import LATCHED_STATES, SafetyStateMachine, State, Transition, Trigger
from magrehab.supervisor.watchdog import DetachmentWatchdog, SafetyLimits, WatchdogTuning

DEVICE_LATCH_FAULTS = frozenset({"device_end_stop", "device_timeout_stop"})
# Causes that are events, not conditions: nothing can "clear" them but the operator's reset itself (after a
# failed recovery the operator puts the armrest back over the magnet and resets).
SUPERVISOR_RESTARTED = "supervisor_restarted"
"""Fault key: this supervisor is not the session's first (the driver lost one before): the plan it finds is
not one an operator started under it, so it waits for an operator reset (DESIGN §3: faults latch)."""
LOOP_DEADLINE = "loop_deadline"
"""Fault key: the composed control loop missed its deadline and its watchdog stopped the motor (an event: the
operator's reset clears it)."""
TOP_UNKNOWN = "top_unknown"
"""Fault key: the laser gives no top position and the coupling is loaded near its limit, where the force alone
cannot tell a coupling that holds from one just past its critical offset (the motor stops: the safe outcome)."""
BLIND_LASER = frozenset({"stale", "invalid", "failed"})
"""Laser health without a top position the supervisor can use (``rejected``: readings still come)."""
RESET_CLEARS = DEVICE_LATCH_FAULTS | {"recovery", SUPERVISOR_RESTARTED, LOOP_DEADLINE}
DEVICE_RESET_GRACE_US = 300_000
"""After an operator reset that cleared a device latch: samples sent before the firmware took the RESET (which
reaches it over the serial port a few ms after the reset) still carry the latch flag; they are not a new fault
for this long of device time, unless a sample without the flags came first (the device took the RESET). Both
firmware stops latch until RESET (docs/protocol.md §7)."""
DEVICE_LATCH_FLAGS = FLAG_END_STOP_LATCHED | FLAG_TIMEOUT_STOP


class SupervisorInput(NamedTuple):
    """One estimate as the supervisor needs it (from messages.Estimate or the estimator core). Named tuples,
    this and SetpointInput: immutable, and built per sample at a third of a frozen dataclass's cost."""

    seq: int
    device_time_us: int
    x1_m: float
    coupling_force_n: float
    laser_health: str
    sensor_x2_m: float
    sensor_x2_sigma_m: float
    sensor_offset_m: float
    fused_offset_sigma_m: float
    device_flags: int = 0
    peak_force_n: float = math.nan  # the estimator's adapted peak force (nan: the model's)
    # The sensor-based filter's laser innovation (reading − predicted x2) on this estimate, 0 when no reading
    # came, gate-rejected ones included: a run of them on the parting's side is detachment evidence.
    laser_innovation_m: float = 0.0


class SetpointInput(NamedTuple):
    velocity_mps: float
    done: bool


@dataclass(frozen=True)
class SupervisorTuning:
    # The estimate's offset σ may exceed the critical offset briefly (a filter re-acquiring the laser);
    # only this long a stretch is an estimator health failure. Non-finite values fail at once.
    estimator_unhealthy_after_s: float = 0.3
    # Without the laser, the top magnet's offset is read off the believed coupling curve. Near its peak the
    # force hardly changes with the offset (dF/dD = 0 at the peak): at 0.8 of the limit the believed offset
    # is ~0.6 × the critical one, and a coupling 20 % weaker than believed is at its peak there. Past it a
    # graze (0.01-1 mm beyond the critical offset, the force at 93 %+ of its peak) cannot be told apart from
    # a held load within 50 ms, so the motor stops (fault ``top_unknown``). 0.8 is above what a coupled
    # stroke transmits (≤ 10.8 N of 13.8 on the sweep's heaviest platforms).
    blind_force_fraction: float = 0.8
    watchdog: WatchdogTuning = field(default_factory=WatchdogTuning)
    recovery: RecoveryTuning = field(default_factory=RecoveryTuning)
    arbiter: ArbiterTuning = field(default_factory=ArbiterTuning)


class SupervisorStep(NamedTuple):
    """One per estimate (a named tuple: built per sample at a third of a dataclass's cost)."""

    command: ArbitratedCommand
    state: State
    transitions: list[Transition]
    scheduler_actions: list[tuple[str, float | None]]
    """(action, from_m) for the scheduler: ``start`` on every entry into running (start, resume, reset after a
    fault: the scheduler begins its plan only then, and a restarted one begins at all), ``pause``, ``resume``,
    ``replan`` (from_m), ``stop``."""
    recovery_phase: str


ESTIMATE_GAP_US = 100_000
"""Device time between two estimates beyond which the detector starts afresh (20 samples at 200 Hz)."""
GAP_SETTLE_US = 200_000
"""How long after such a gap the estimator's derived force is not evidence (its filters re-converge)."""


class SupervisorCore:
    def __init__(self, params: PlatformParams, limits: SafetyLimits, tuning: SupervisorTuning | None = None,
                 *, autostart: bool = True) -> None:
        self.tuning = tuning or SupervisorTuning()
        self.limits = limits
        self.machine = SafetyStateMachine()
        self.watchdog = DetachmentWatchdog(limits, self.tuning.watchdog)
        self.recovery = RecoveryController(limits.critical_offset_m, self.watchdog.prealarm_n, self.tuning.recovery)
        self.arbiter = CommandArbiter(params, self.tuning.arbiter)
        self.active_faults: dict[str, str] = {}
        self._autostart = autostart
        self._start_holds: dict[str, str] = {}
        """What the autostart still waits for (``hold_start``): not faults, nothing has gone wrong yet."""
        self._pending: list[Transition] = []
        self._actions: list[tuple[str, float | None]] = []
        self._last_x1_m = math.nan
        self._last_us = 0
        self._detect_after_us = 0
        self._device_reset_at_us: int | None = None  # an operator reset cleared a device latch (grace above)
        self._uncertain_since_us: int | None = None
        self.history: list[Transition] = []
        self.detached_while_still = ""
        """Why the magnets are believed apart (a detection while nothing moved), until a recovery re-attaches
        them: the next resume / reset / start goes through recovery."""

    @property
    def state(self) -> State:
        return self.machine.state

    # -- inputs from outside the estimate stream -----------------------------------------------------------
    def set_fault(self, key: str, reason: str, device_time_us: int | None = None) -> None:
        """A fault cause became active (liveness, staleness, link, device latch, estimator health)."""
        self.active_faults[key] = reason
        self._fire(Trigger.FAULT, device_time_us, f"{key}: {reason}")

    def clear_fault(self, key: str) -> None:
        self.active_faults.pop(key, None)

    def hold_start(self, key: str, reason: str) -> None:
        """Keep the autostart back until ``release_start(key)`` (a fact the shell must learn first)."""
        self._start_holds[key] = reason

    def release_start(self, key: str) -> None:
        self._start_holds.pop(key, None)

    @property
    def start_holds(self) -> dict[str, str]:
        return dict(self._start_holds)

    def operator(self, action: str, device_time_us: int | None = None) -> Transition | None:
        """pause | resume | stop | reset. Returns the transition, or None when refused (reason in .refusal)."""
        t_us = self._last_us if device_time_us is None else device_time_us
        self.refusal = ""
        if action == "pause":
            tr = self._fire(Trigger.PAUSE, t_us, "operator pause")
            if tr:
                self._actions.append(("pause", None))
        elif action == "resume":
            if self.detached_while_still and self.machine.allows(Trigger.RECOVER):
                tr = self._recover(t_us, "operator resume")
            else:
                tr = self._fire(Trigger.RESUME, t_us, "operator resume")
                if tr:
                    self._actions += [("start", None), ("resume", None)]
        elif action == "stop":
            tr = self._fire(Trigger.STOP, t_us, "operator emergency stop")
            if tr:
                self._actions.append(("pause", None))
        elif action == "reset":
            blocking = {k: v for k, v in self.active_faults.items() if k not in RESET_CLEARS}
            if blocking:
                key, why = next(iter(blocking.items()))
                self.refusal = f"reset refused: {key} still active ({why})"
                return None
            if DEVICE_LATCH_FAULTS & self.active_faults.keys():
                self._device_reset_at_us = t_us
            for k in RESET_CLEARS:
                self.active_faults.pop(k, None)
            self.watchdog.reset()
            if self.detached_while_still and self.machine.allows(Trigger.RECOVER):
                return self._recover(t_us, "operator reset")
            tr = self._fire(Trigger.RESET, t_us, "operator reset")
            if tr and tr.state == State.RUNNING:
                self._actions += [("start", None), ("replan", self._last_x1_m), ("resume", None)]
        else:
            self.refusal = f"unknown operator action {action!r}"
            return None
        if tr is None and not self.refusal:
            self.refusal = f"{action} not allowed in state {self.state}"
        return tr

    # -- the per-estimate step ------------------------------------------------------------------------------
    def step(self, inp: SupervisorInput, setpoint: SetpointInput | None) -> SupervisorStep:
        t_us = inp.device_time_us
        if self._last_us and t_us - self._last_us > ESTIMATE_GAP_US:
            # After a gap (a lost link, a stall) the estimator's derived coupling force jumps while it catches up:
            # no detachment evidence from before the gap, and none from the first GAP_SETTLE_US after it.
            self.watchdog.reset()
            self._detect_after_us = t_us + GAP_SETTLE_US
        self._last_us, self._last_x1_m = t_us, inp.x1_m
        laser_ok = inp.laser_health == "ok"
        self._device_faults(inp)
        self._estimator_health(inp)
        self._blind_load(inp)
        if self.state == State.IDLE and self._autostart and not self.active_faults and not self._start_holds:
            if self.detached_while_still:
                self._recover(t_us, "start")
            elif self._fire(Trigger.START, t_us, "inputs fresh: starting the protocol"):
                self._actions.append(("start", None))
        verdict, why = self.watchdog.check(t_us, inp.coupling_force_n, inp.sensor_offset_m, laser_ok,
                                           inp.laser_health, inp.peak_force_n, inp.laser_innovation_m)
        if t_us < self._detect_after_us:
            verdict = None
        if verdict == "prealarm":
            self._fire(Trigger.PREALARM, t_us, why)
        elif verdict == "prealarm_clear":
            self._fire(Trigger.PREALARM_CLEAR, t_us, why)
        elif verdict == "detached" and self.state in (State.RUNNING, State.WARNING):
            if self._fire(Trigger.DETACHED, t_us, why):
                self.watchdog.evidence.learn_parting()
                self.recovery.start(t_us)
                self._actions.append(("pause", None))
        elif verdict == "detached" and self.state != State.RECOVERING and (
                "recovery" in self.active_faults or (self.detached_while_still and self.state in LATCHED_STATES)):
            # A failed recovery's fault latched, or one reported while a fault held the motor: the magnets are
            # already believed apart, and the armrest swinging back over the bottom magnet is the same detachment,
            # not a new one. Remembered, not reported again.
            self.detached_while_still = why
        elif verdict == "detached" and self.state != State.RECOVERING \
                and self._fire(Trigger.DETACHED, t_us, f"{why} (while {self.state}: no motion commanded)"):
            # Nothing moves: reported (an event, the state kept) and remembered for the next resume/reset.
            self.detached_while_still = why
        recovery_v = None
        phase = "idle"
        if self.state == State.RECOVERING:
            out = self.recovery.step(RecoveryInput(t_us, inp.x1_m, inp.sensor_x2_m, inp.sensor_x2_sigma_m, laser_ok,
                                                   inp.coupling_force_n))
            phase = out.phase
            if out.failed:
                self.active_faults["recovery"] = out.reason
                self._fire(Trigger.RECOVERY_FAILED, t_us, out.reason)
            elif out.reattached:
                self._fire(Trigger.REATTACHED, t_us, out.reason)
                self.detached_while_still = ""
                self.watchdog.reset()
                self._actions += [("replan", inp.x1_m), ("resume", None)]
            else:
                recovery_v = out.velocity_mps
        if setpoint is not None and setpoint.done and self.state in (State.RUNNING, State.WARNING):
            self._fire(Trigger.FINISHED, t_us, "protocol finished")
        cmd = self.arbiter.decide(self.state, t_us, inp.x1_m, setpoint.velocity_mps if setpoint else None, recovery_v)
        transitions, self._pending = self._pending, []
        actions, self._actions = self._actions, []
        return SupervisorStep(cmd, self.state, transitions, actions, phase)

    def idle_command(self, device_time_us: int) -> ArbitratedCommand:
        """A command without a fresh estimate (inputs stale): whatever the state, stop."""
        return self.arbiter.decide(State.FAULT, device_time_us, self._last_x1_m, None, None)

    # -- internals -------------------------------------------------------------------------------------------
    def _recover(self, t_us: int, what: str) -> Transition | None:
        """``what`` (resume / reset / start) while the magnets are known apart: recovery first."""
        tr = self._fire(Trigger.RECOVER, t_us, f"{what} while detached ({self.detached_while_still}): recovery first")
        if tr:
            self.recovery.start(t_us)
            self._actions.append(("start", None))
        return tr

    def _device_faults(self, inp: SupervisorInput) -> None:
        if not inp.device_flags & DEVICE_LATCH_FLAGS and self._device_reset_at_us is None \
                and "device_end_stop" not in self.active_faults and "device_timeout_stop" not in self.active_faults:
            return  # the common case, per sample: nothing latched, nothing to clear
        if self._device_reset_at_us is not None:
            if inp.device_flags & DEVICE_LATCH_FLAGS and \
                    inp.device_time_us - self._device_reset_at_us <= DEVICE_RESET_GRACE_US:
                return  # sent before the device took the operator's RESET
            self._device_reset_at_us = None
        for flag, key, why in ((FLAG_END_STOP_LATCHED, "device_end_stop", "device end stop latched"),
                               (FLAG_TIMEOUT_STOP, "device_timeout_stop", "device stopped: host commands timed out")):
            if inp.device_flags & flag:
                if key not in self.active_faults:
                    self.set_fault(key, why, inp.device_time_us)
            elif key in self.active_faults and self.state not in LATCHED_STATES:
                self.clear_fault(key)

    def _estimator_health(self, inp: SupervisorInput) -> None:
        isfinite = math.isfinite
        bad = not (isfinite(inp.x1_m) and isfinite(inp.coupling_force_n) and isfinite(inp.sensor_x2_m)
                   and isfinite(inp.fused_offset_sigma_m))
        if not bad:
            uncertain = self.state != State.RECOVERING and inp.fused_offset_sigma_m > self.limits.critical_offset_m
            if not uncertain:
                self._uncertain_since_us = None
            elif self._uncertain_since_us is None:
                self._uncertain_since_us = inp.device_time_us
            bad = uncertain and (inp.device_time_us - self._uncertain_since_us) * 1e-6 \
                >= self.tuning.estimator_unhealthy_after_s
        if bad:
            if "estimator_health" not in self.active_faults:
                self.set_fault("estimator_health", "estimate not finite or offset σ above the critical offset",
                               inp.device_time_us)
        elif "estimator_health" in self.active_faults:
            self.clear_fault("estimator_health")

    def _blind_load(self, inp: SupervisorInput) -> None:
        """The laser blind and the coupling force near the limit while the motor moves: fault ``top_unknown``."""
        blind = inp.laser_health in BLIND_LASER and self.state in (State.RUNNING, State.WARNING) \
            and abs(inp.coupling_force_n) >= self.tuning.blind_force_fraction * self.watchdog.evidence.limit_n
        if blind and TOP_UNKNOWN not in self.active_faults:
            self.set_fault(TOP_UNKNOWN, f"laser {inp.laser_health} and the coupling force at "
                           f"{abs(inp.coupling_force_n):.1f} N: the top magnet may be past the critical offset",
                           inp.device_time_us)
        elif not blind and TOP_UNKNOWN in self.active_faults and inp.laser_health not in BLIND_LASER:
            self.clear_fault(TOP_UNKNOWN)

    def _fire(self, trigger: Trigger, device_time_us: int | None, reason: str) -> Transition | None:
        tr = self.machine.fire(trigger, self._last_us if device_time_us is None else device_time_us, reason)
        if tr is not None:
            self._pending.append(tr)
            self.history.append(tr)
        return tr
