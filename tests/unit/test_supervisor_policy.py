"""The supervisor's rules outside the estimate stream, without a bus: staleness, liveliness, link, restart."""

from __future__ import annotations

from magrehab.supervisor.safety_states import State
from magrehab.supervisor.supervisor_core import SUPERVISOR_RESTARTED, SupervisorCore
from magrehab.supervisor.supervisor_policy import LINK_STATUS_HOLD, SupervisorPolicy, stops_at_once
from magrehab.supervisor.watchdog import SafetyLimits


def _policy(params, **kw) -> SupervisorPolicy:
    core = SupervisorCore(params, SafetyLimits(13.8, 0.0035))
    return SupervisorPolicy(core, ("driver", "estimator", "scheduler"), 0.15, **kw)


def test_silent_estimates_latch_once_and_say_when_the_samples_stopped_too(params) -> None:
    p = _policy(params, restart_check=False)
    assert p.watch(0.0).stop_now  # before the first estimate: the stop heartbeat
    p.sample(0.0)
    p.estimate(0.0)
    assert not p.watch(0.1).stop_now
    r = p.watch(0.2)
    assert r.stop_now and r.publish_state
    assert "estimates_stale" in p.core.active_faults and "no samples either" in p.core.active_faults["estimates_stale"]
    assert p.watch(0.25).stop_now and not p.watch(0.25).publish_state  # latched once; the heartbeat goes on
    p.estimate(0.3)
    assert "estimates_stale" not in p.core.active_faults  # the cause cleared (the latch waits for a reset)


def test_a_vanished_token_is_a_fault_only_after_it_was_seen(params) -> None:
    p = _policy(params, restart_check=False)
    assert not p.alive("estimator", False).stop_now  # never seen: not yet started
    p.alive("estimator", True)
    assert p.alive("estimator", False).stop_now and "node_estimator" in p.core.active_faults
    assert p.alive("estimator", True).publish_state and "node_estimator" not in p.core.active_faults
    assert not p.alive("viz", False).stop_now  # not an expected node


def test_link_events_from_the_driver_only(params) -> None:
    p = _policy(params, restart_check=False)
    assert not p.driver_event("scheduler", "link_fault", "x").stop_now
    r = p.driver_event("driver", "link_fault", "port lost")
    assert r.stop_now and r.barrier and p.core.active_faults["link"] == "port lost"
    assert p.driver_event("driver", "link_restored", "").barrier and "link" not in p.core.active_faults


def test_a_restarted_supervisor_holds_and_latches(params) -> None:
    p = _policy(params)
    assert LINK_STATUS_HOLD in p.core.start_holds
    assert p.link_status(1).stop_now and SUPERVISOR_RESTARTED in p.core.active_faults
    assert LINK_STATUS_HOLD not in p.core.start_holds
    fresh = _policy(params)
    assert not fresh.link_status(0).stop_now and not fresh.core.start_holds


def test_which_operator_transitions_stop_at_once() -> None:
    assert stops_at_once(State.ESTOP) and stops_at_once(State.FAULT) and stops_at_once(State.IDLE)
    assert not any(stops_at_once(s) for s in (State.RUNNING, State.WARNING, State.PAUSED, State.RECOVERING))
