"""The safety state machine: every allowed transition, and every (state, trigger) pair that must be refused."""

import itertools
from pathlib import Path

import pytest
from magrehab.supervisor.safety_states import (
    LATCHED_STATES,
    MOTION_STATES,
    TRANSITIONS,
    SafetyStateMachine,
    State,
    Trigger,
    transition_table_markdown,
)

DOCS = Path(__file__).resolve().parents[2] / "docs" / "safety.md"

EXPECTED = {
    (State.IDLE, Trigger.START): State.RUNNING,
    (State.RUNNING, Trigger.PAUSE): State.PAUSED,
    (State.WARNING, Trigger.PAUSE): State.PAUSED,
    (State.PAUSED, Trigger.RESUME): State.RUNNING,
    (State.RUNNING, Trigger.PREALARM): State.WARNING,
    (State.WARNING, Trigger.PREALARM_CLEAR): State.RUNNING,
    (State.RUNNING, Trigger.DETACHED): State.RECOVERING,
    (State.WARNING, Trigger.DETACHED): State.RECOVERING,
    # Detection never sleeps: where nothing moves it is an event (same state), and recovery comes first after.
    **{(s, Trigger.DETACHED): s for s in (State.IDLE, State.PAUSED, State.FAULT, State.ESTOP, State.DONE)},
    **{(s, Trigger.RECOVER): State.RECOVERING for s in (State.IDLE, State.PAUSED, State.FAULT)},
    (State.RECOVERING, Trigger.REATTACHED): State.RUNNING,
    (State.RECOVERING, Trigger.RECOVERY_FAILED): State.FAULT,
    (State.FAULT, Trigger.RESET): State.RUNNING,
    (State.ESTOP, Trigger.RESET): State.PAUSED,
    (State.RUNNING, Trigger.FINISHED): State.DONE,
    (State.WARNING, Trigger.FINISHED): State.DONE,
    **{(s, Trigger.FAULT): State.FAULT for s in (State.IDLE, State.RUNNING, State.WARNING, State.PAUSED,
                                                  State.RECOVERING, State.DONE)},
    **{(s, Trigger.STOP): State.ESTOP for s in (State.IDLE, State.RUNNING, State.WARNING, State.PAUSED,
                                                 State.RECOVERING, State.DONE, State.FAULT)},
}


def test_the_table_is_exactly_the_reviewed_one():
    assert TRANSITIONS == EXPECTED


@pytest.mark.parametrize(("pair", "target"), sorted(EXPECTED.items(), key=str))
def test_each_allowed_transition(pair, target):
    src, trig = pair
    m = SafetyStateMachine()
    m.state = src
    tr = m.fire(trig, 1234, "because")
    assert tr is not None and tr.previous == src and tr.state == target and tr.reason == "because"
    assert tr.device_time_us == 1234 and m.state == target and m.reason == "because"


FORBIDDEN = [p for p in itertools.product(State, Trigger) if p not in EXPECTED]


@pytest.mark.parametrize("pair", FORBIDDEN, ids=[f"{s}-{t}" for s, t in FORBIDDEN])
def test_every_other_pair_is_refused_and_changes_nothing(pair):
    src, trig = pair
    m = SafetyStateMachine()
    m.state, m.reason = src, "before"
    assert m.fire(trig, 1, "x") is None
    assert m.state == src and m.reason == "before" and m.refused == 1


def test_safety_properties_of_the_table():
    # A latched state is left only by an operator (reset, or reset while detached: recovery first) or escalates
    # to estop, never by the system; a detachment seen there is reported and keeps the state.
    for (src, trig), dst in TRANSITIONS.items():
        if src in LATCHED_STATES:
            assert trig in (Trigger.RESET, Trigger.RECOVER, Trigger.STOP) or (trig == Trigger.DETACHED and dst == src)
    # Detection never sleeps: every state but recovering (already recovering) takes a detachment, and no
    # state without motion starts motion on it.
    for s in State:
        if s != State.RECOVERING:
            assert (s, Trigger.DETACHED) in TRANSITIONS
            if s not in MOTION_STATES:
                assert TRANSITIONS[(s, Trigger.DETACHED)] == s
    # Resume and reset while detached go to recovery, never to plain motion.
    assert {TRANSITIONS[(s, Trigger.RECOVER)] for s in State if (s, Trigger.RECOVER) in TRANSITIONS} == {
        State.RECOVERING}
    # A fault is reachable from every state that can move the motor; so is the emergency stop.
    for s in MOTION_STATES | {State.PAUSED}:
        assert TRANSITIONS[(s, Trigger.FAULT)] == State.FAULT
        assert TRANSITIONS[(s, Trigger.STOP)] == State.ESTOP
    # Nothing but a confirmed re-attachment or a failed recovery ends a recovery (no pause, no finish).
    assert {t for (s, t) in TRANSITIONS if s == State.RECOVERING} == {
        Trigger.REATTACHED, Trigger.RECOVERY_FAILED, Trigger.FAULT, Trigger.STOP}


def test_docs_show_the_table_generated_from_the_code():
    from magrehab.supervisor.safety_doc import render

    assert transition_table_markdown() in DOCS.read_text()
    assert render() == DOCS.read_text(), "regenerate: magrehab docs safety > docs/safety.md"
