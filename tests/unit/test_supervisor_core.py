"""The supervisor's pure parts: watchdog on force traces, recovery phases, arbiter clamps, the composed core."""

import math

import pytest
from magrehab.contracts.config import load_platform
from magrehab.drivers.protocol import FLAG_END_STOP_LATCHED, FLAG_TIMEOUT_STOP
from magrehab.estimation.model import PlatformModel
from magrehab.supervisor.arbiter import CommandArbiter
from magrehab.supervisor.recovery import RecoveryController, RecoveryInput
from magrehab.supervisor.safety_states import State
from magrehab.supervisor.supervisor_core import (
    DEVICE_RESET_GRACE_US,
    SUPERVISOR_RESTARTED,
    TOP_UNKNOWN,
    SetpointInput,
    SupervisorCore,
    SupervisorInput,
)
from magrehab.supervisor.watchdog import DetachmentWatchdog, SafetyLimits, WatchdogInput

PARAMS = load_platform()
MODEL = PlatformModel.from_params(PARAMS)
LIMITS = SafetyLimits(MODEL.peak_force_n, MODEL.critical_offset_m)
DT_US = 5000


def _force_trace(watchdog, forces_n, laser_offset_m=0.0, healthy=True):
    out = []
    for i, f in enumerate(forces_n):
        v, why = watchdog.step(WatchdogInput(i * DT_US, f, laser_offset_m, healthy))
        out.append((i, v, why))
    return [(i, v) for i, v, _ in out if v]


def test_limits_are_the_models_not_typed_in():
    w = DetachmentWatchdog(LIMITS)
    assert w.prealarm_n == pytest.approx(0.70 * MODEL.peak_force_n)
    stronger = DetachmentWatchdog(SafetyLimits(2 * MODEL.peak_force_n, MODEL.critical_offset_m))
    assert stronger.prealarm_n == pytest.approx(2 * w.prealarm_n)


def test_a_collapse_after_the_peak_is_a_detachment():
    # Force climbing to the peak as the offset grows, then collapsing as the top magnet leaves (5 ms steps).
    rise = [2 + 1.2 * k for k in range(10)]  # → 12.8 N
    collapse = [13.5, 12.0, 9.0, 6.0, 3.0, 1.0, 0.3]
    verdicts = _force_trace(DetachmentWatchdog(LIMITS), rise + collapse)
    kinds = [v for _, v in verdicts]
    assert kinds == ["prealarm", "detached"]
    detect_index = verdicts[-1][0]
    peak_index = len(rise)
    assert (detect_index - peak_index) * DT_US * 1e-6 <= 0.050


def test_a_strong_slow_push_is_not_a_detachment():
    # 11 N peak voluntary push at 1.5 Hz (the fastest voluntary band), sampled at 200 Hz for 4 s.
    forces = [11.0 * math.sin(2 * math.pi * 1.5 * i * 0.005) for i in range(800)]
    kinds = [v for _, v in _force_trace(DetachmentWatchdog(LIMITS), forces)]
    assert "detached" not in kinds
    assert kinds.count("prealarm") >= 4 and kinds.count("prealarm") == kinds.count("prealarm_clear")


def test_a_force_held_high_is_a_warning_not_a_detachment():
    # A patient resisting the motion holds the force near the limit, then relaxes over 0.3 s: warning
    # (slower), no detachment. (A drop from 12 to 5 N within 5 ms is a collapse: no arm lets go that fast.)
    relax = [12.0 - 7.0 * k / 60 for k in range(61)]
    verdicts = _force_trace(DetachmentWatchdog(LIMITS), [12.0] * 400 + relax + [5.0] * 10)
    assert [v for _, v in verdicts] == ["prealarm", "prealarm_clear"]


def test_a_healthy_laser_past_the_critical_offset_confirms():
    w = DetachmentWatchdog(LIMITS)
    assert _force_trace(w, [0.1], laser_offset_m=2 * LIMITS.critical_offset_m) == [(0, "detached")]
    assert _force_trace(DetachmentWatchdog(LIMITS), [0.1], laser_offset_m=2 * LIMITS.critical_offset_m,
                        healthy=False) == []


def _recovery_run(controller, x2_m, healthy=True, sigma=1e-3, steps=600, start_x1=0.30):
    x1 = start_x1
    controller.start(0)
    for i in range(1, steps):
        out = controller.step(RecoveryInput(i * DT_US, x1, x2_m, sigma, healthy, 0.0))
        x1 += out.velocity_mps * DT_US * 1e-6
        if out.reattached or out.failed:
            return out, i * DT_US * 1e-6, x1
    return out, None, x1


def test_recovery_brings_the_bottom_magnet_under_the_top_one():
    out, t_s, x1 = _recovery_run(RecoveryController(LIMITS.critical_offset_m, 9.6), x2_m=0.35)
    assert out.reattached and not out.failed
    assert abs(x1 - 0.35) < 0.5 * LIMITS.critical_offset_m
    assert t_s < 3.0


def test_recovery_never_moves_to_a_guess():
    ctl = RecoveryController(LIMITS.critical_offset_m, 9.6)
    out, _, x1 = _recovery_run(ctl, x2_m=0.35, healthy=False)
    assert out.failed and "not known well enough" in out.reason
    assert x1 == 0.30  # never moved
    out, _, _ = _recovery_run(RecoveryController(LIMITS.critical_offset_m, 9.6), x2_m=0.35, sigma=0.02)
    assert out.failed


def test_recovery_times_out():
    ctl = RecoveryController(LIMITS.critical_offset_m, 9.6)
    ctl.start(0)
    out = None
    for i in range(1, 2000):  # the top magnet keeps running away
        out = ctl.step(RecoveryInput(i * DT_US, 0.30, 0.30 + 0.01 + i * 1e-4, 1e-3, True, 0.0))
        if out.failed:
            break
    assert out.failed and "within" in out.reason


def test_arbiter_clamps_speed_acceleration_and_travel():
    arb = CommandArbiter(PARAMS)
    _, hi = PARAMS.rail.soft_limits_m
    vmax, amax = PARAMS.limits.max_speed_mps, PARAMS.limits.max_accel_mps2
    last = 0.0
    for i in range(400):
        c = arb.decide(State.RUNNING, i * DT_US, 0.35, 1.0, None)
        assert abs(c.velocity_mps) <= vmax + 1e-12
        assert abs(c.velocity_mps - last) <= amax * DT_US * 1e-6 + 1e-12
        last = c.velocity_mps
    assert last == pytest.approx(vmax)
    # At the soft limit: nothing further out, moving back is allowed.
    arb = CommandArbiter(PARAMS)
    assert arb.decide(State.RUNNING, 0, hi + 0.001, 0.02, None).velocity_mps == 0.0
    arb2 = CommandArbiter(PARAMS)
    c = [arb2.decide(State.RUNNING, i * DT_US, hi + 0.001, -0.02, None) for i in range(100)][-1]
    assert c.velocity_mps == pytest.approx(-0.02)
    # Latched and idle states: zero, motor disabled, at once.
    for st in (State.FAULT, State.ESTOP, State.IDLE, State.DONE):
        c = arb2.decide(st, 100 * DT_US, 0.3, 0.04, 0.04)
        assert c.velocity_mps == 0.0 and not c.enable
    # Warning halves the set-point; recovering follows the controller.
    a3 = CommandArbiter(PARAMS)
    c = [a3.decide(State.WARNING, i * DT_US, 0.3, 0.04, None) for i in range(200)][-1]
    assert c.velocity_mps == pytest.approx(0.02)
    c = [a3.decide(State.RECOVERING, (200 + i) * DT_US, 0.3, 0.04, -0.01) for i in range(200)][-1]
    assert c.velocity_mps == pytest.approx(-0.01)


def _inp(i, **kw):
    base = dict(seq=i, device_time_us=i * DT_US, x1_m=0.3, coupling_force_n=0.5, laser_health="ok",
                sensor_x2_m=0.2999, sensor_x2_sigma_m=2e-4, sensor_offset_m=1e-4, fused_offset_sigma_m=2e-4)
    base.update(kw)
    return SupervisorInput(**base)


def test_core_faults_latch_until_the_cause_clears_and_an_operator_resets():
    core = SupervisorCore(PARAMS, LIMITS)
    sp = SetpointInput(0.02, False)
    assert core.step(_inp(0), sp).state == State.RUNNING
    core.set_fault("node_estimator", "liveliness token vanished")
    step = core.step(_inp(1), sp)
    assert step.state == State.FAULT and step.command.velocity_mps == 0.0 and not step.command.enable
    assert core.operator("reset") is None and "node_estimator still active" in core.refusal
    core.clear_fault("node_estimator")
    tr = core.operator("reset")
    assert tr is not None and tr.state == State.RUNNING
    assert core.step(_inp(2), sp).state == State.RUNNING


def test_a_start_hold_keeps_the_motor_stopped_until_released():
    core = SupervisorCore(PARAMS, LIMITS)
    sp = SetpointInput(0.02, False)
    core.hold_start("link_status", "waiting for the driver's link status")
    step = core.step(_inp(0), sp)
    assert step.state == State.IDLE and not step.command.enable and step.command.velocity_mps == 0.0
    core.release_start("link_status")
    assert core.step(_inp(1), sp).state == State.RUNNING


def test_a_restarted_supervisor_latches_until_an_operator_reset():
    core = SupervisorCore(PARAMS, LIMITS)
    sp = SetpointInput(0.02, False)
    core.hold_start("link_status", "waiting")
    core.step(_inp(0), sp)
    core.release_start("link_status")
    core.set_fault(SUPERVISOR_RESTARTED, "the driver lost 1 supervisor before this one")
    for i in range(1, 50):  # nothing clears it by itself
        step = core.step(_inp(i), sp)
        assert step.state == State.FAULT and not step.command.enable
    tr = core.operator("reset")
    assert tr is not None and tr.state == State.RUNNING and SUPERVISOR_RESTARTED not in core.active_faults
    assert core.step(_inp(50), sp).state == State.RUNNING


def test_the_scheduler_is_told_to_start_on_every_entry_into_running():
    """The scheduler begins its plan only on the supervisor's ``start`` (not at its first sample), so the core
    orders it on autostart, and again on a resume and a reset into running: a scheduler restarted meanwhile
    begins too (``start`` is a no-op for one already running)."""
    core = SupervisorCore(PARAMS, LIMITS)
    sp = SetpointInput(0.0, False)
    core.hold_start("link_status", "waiting")
    held = core.step(_inp(0), sp)
    assert held.state == State.IDLE and held.scheduler_actions == []
    core.release_start("link_status")
    started = core.step(_inp(1), sp)
    assert started.state == State.RUNNING and started.scheduler_actions == [("start", None)]
    assert core.step(_inp(2), sp).scheduler_actions == []  # once, not per estimate
    core.operator("pause")
    assert core.step(_inp(3), sp).scheduler_actions == [("pause", None)]
    core.operator("resume")
    assert core.step(_inp(4), sp).scheduler_actions == [("start", None), ("resume", None)]
    core.set_fault("node_scheduler", "token vanished")
    assert core.step(_inp(5), sp).scheduler_actions == []
    core.clear_fault("node_scheduler")
    assert core.operator("reset").state == State.RUNNING
    actions = core.step(_inp(6), sp).scheduler_actions
    assert [a for a, _ in actions] == ["start", "replan", "resume"]


def test_core_device_end_stop_faults_and_reset_clears_it():
    core = SupervisorCore(PARAMS, LIMITS)
    sp = SetpointInput(0.02, False)
    core.step(_inp(0), sp)
    step = core.step(_inp(1, device_flags=FLAG_END_STOP_LATCHED), sp)
    assert step.state == State.FAULT and "end stop" in step.transitions[-1].reason
    assert core.operator("reset").state == State.RUNNING  # the same reset clears the device latch
    assert core.step(_inp(2), sp).state == State.RUNNING


def test_core_device_latch_in_flight_after_a_reset_is_not_a_new_fault():
    """Samples sent before the firmware took the RESET still carry the latch; one without it ends the grace."""
    core = SupervisorCore(PARAMS, LIMITS)
    sp = SetpointInput(0.02, False)
    core.step(_inp(0), sp)
    assert core.step(_inp(1, device_flags=FLAG_TIMEOUT_STOP), sp).state == State.FAULT
    assert core.operator("reset").state == State.RUNNING
    assert core.step(_inp(2, device_flags=FLAG_TIMEOUT_STOP), sp).state == State.RUNNING  # still in flight
    assert core.step(_inp(3), sp).state == State.RUNNING  # the device took the RESET
    assert core.step(_inp(4, device_flags=FLAG_END_STOP_LATCHED), sp).state == State.FAULT  # a new latch
    # A device that never takes the RESET: the fault is back once the grace is over.
    core = SupervisorCore(PARAMS, LIMITS)
    core.step(_inp(0), sp)
    core.step(_inp(1, device_flags=FLAG_END_STOP_LATCHED), sp)
    core.operator("reset")
    grace_steps = DEVICE_RESET_GRACE_US // DT_US
    assert core.step(_inp(1 + grace_steps, device_flags=FLAG_END_STOP_LATCHED), sp).state == State.RUNNING
    assert core.step(_inp(2 + grace_steps, device_flags=FLAG_END_STOP_LATCHED), sp).state == State.FAULT


def test_core_estop_and_pause():
    core = SupervisorCore(PARAMS, LIMITS)
    sp = SetpointInput(0.02, False)
    core.step(_inp(0), sp)
    assert core.operator("pause").state == State.PAUSED
    assert core.operator("resume").state == State.RUNNING
    assert core.operator("stop").state == State.ESTOP
    assert core.operator("resume") is None
    assert core.operator("reset").state == State.PAUSED


def test_core_non_finite_estimate_is_a_fault():
    core = SupervisorCore(PARAMS, LIMITS)
    core.step(_inp(0), SetpointInput(0.02, False))
    assert core.step(_inp(1, sensor_x2_m=math.nan), SetpointInput(0.02, False)).state == State.FAULT


def test_a_failed_recovery_latches_until_reset_and_reset_clears_it():
    core = SupervisorCore(PARAMS, LIMITS)
    sp = SetpointInput(0.02, False)
    core.step(_inp(0), sp)
    # Detached (laser-confirmed), then the laser goes away: the top position is unknown → fault.
    step = core.step(_inp(1, sensor_offset_m=2 * LIMITS.critical_offset_m), sp)
    assert step.state == State.RECOVERING
    i = 2
    while core.state == State.RECOVERING and i < 1000:
        core.step(_inp(i, laser_health="invalid"), sp)
        i += 1
    assert core.state == State.FAULT and "recovery" in core.active_faults
    tr = core.operator("reset")
    assert tr is not None and tr.state == State.RUNNING and "recovery" not in core.active_faults


def _still_core():
    core = SupervisorCore(PARAMS, LIMITS, autostart=False)
    return core


def _estimate(t_us, force_n, offset_m=0.0, health="ok"):
    return SupervisorInput(seq=t_us // DT_US, device_time_us=t_us, x1_m=0.3, coupling_force_n=force_n,
                           laser_health=health, sensor_x2_m=0.3 - offset_m, sensor_x2_sigma_m=1e-3,
                           sensor_offset_m=offset_m, fused_offset_sigma_m=1e-3)


@pytest.mark.parametrize("still", ["idle", "paused", "fault", "estop", "done"])
def test_detection_never_sleeps(still):
    """In a state without motion a detachment is reported (an event), the state kept, no motion commanded."""
    core = _still_core()
    core.machine.state = State(still)
    step = core.step(_estimate(0, 0.1, offset_m=3 * LIMITS.critical_offset_m), None)
    assert core.state == State(still)
    assert [(t.trigger, t.state) for t in step.transitions] == [("detached", State(still))]
    assert step.command.velocity_mps == 0.0


def test_resume_while_detached_goes_to_recovery_not_running():
    core = _still_core()
    core.machine.state = State.PAUSED
    core.step(_estimate(0, 0.1, offset_m=3 * LIMITS.critical_offset_m), None)
    tr = core.operator("resume", DT_US)
    assert tr is not None and tr.state == State.RECOVERING and tr.trigger == "recover"


def test_reset_while_detached_goes_to_recovery_not_running():
    core = _still_core()
    core.set_fault("recovery", "re-attachment not confirmed", 0)
    core.step(_estimate(DT_US, 0.1, offset_m=3 * LIMITS.critical_offset_m), None)
    assert core.state == State.FAULT
    tr = core.operator("reset", 2 * DT_US)
    assert tr is not None and tr.state == State.RECOVERING


def test_a_blind_laser_near_the_limit_stops_the_motor():
    """Laser blocked, the force at 0.8 of the limit while moving: fault top_unknown; a reset waits for the laser."""
    core = SupervisorCore(PARAMS, LIMITS)
    sp = SetpointInput(0.02, False)
    near = 0.82 * LIMITS.peak_force_n
    assert core.step(_inp(0), sp).state == State.RUNNING
    assert core.step(_inp(1, coupling_force_n=near), sp).state in (State.RUNNING, State.WARNING)  # laser sees
    assert core.step(_inp(2, coupling_force_n=0.7 * LIMITS.peak_force_n, laser_health="invalid"), sp).state \
        in (State.RUNNING, State.WARNING)  # blind, but held well below the limit
    step = core.step(_inp(3, coupling_force_n=near, laser_health="invalid"), sp)
    assert step.state == State.FAULT and TOP_UNKNOWN in core.active_faults and not step.command.enable
    core.step(_inp(4, laser_health="invalid"), sp)
    assert core.operator("reset") is None and TOP_UNKNOWN in core.refusal
    core.step(_inp(5), sp)  # the laser sees the top magnet again
    assert TOP_UNKNOWN not in core.active_faults and core.operator("reset") is not None


def test_a_detachment_seen_while_a_fault_holds_the_motor_is_reported_once():
    core = _still_core()
    core.machine.state = State.FAULT
    apart = 3 * LIMITS.critical_offset_m
    first = core.step(_estimate(0, 0.1, offset_m=apart), None)
    assert [t.trigger for t in first.transitions] == ["detached"]
    core.step(_estimate(DT_US, 0.1, offset_m=0.0), None)  # the laser sees them together ...
    again = core.step(_estimate(2 * DT_US, 0.1, offset_m=apart), None)  # ... the armrest swings past again
    assert again.transitions == [] and core.detached_while_still
