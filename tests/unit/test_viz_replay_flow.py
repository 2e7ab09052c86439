"""A replay's flow control (viz/replay_flow.py) without a bus: the window, the bundles, ``inputs_through``."""

from __future__ import annotations

import math

import pytest
from magrehab.contracts.bundle import BUNDLE_MAX_SAMPLES
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.messages import Command, SupervisorState
from magrehab.viz.replay_flow import INPUTS_THROUGH_KIND, ReplayFlow, inputs_through_event, parse_speed


def _command(source_seq: int) -> Command:
    return Command(device_time_us=source_seq, seq=source_seq, source_seq=source_seq, velocity_mps=0.0, enable=True)


def _state(barriers: int) -> SupervisorState:
    return SupervisorState(device_time_us=0, seq=0, state="running", reason="", barriers_applied=barriers)


def test_speed() -> None:
    assert parse_speed("max") == math.inf and parse_speed(" MAX ") == math.inf and parse_speed("0.5") == 0.5
    for bad in ("0", "-2", "inf", "nan", "fast"):
        with pytest.raises(UserInputError, match="--speed"):
            parse_speed(bad)


def test_the_window_opens_as_the_supervisor_commands_and_only_a_new_seq_counts_as_decided() -> None:
    flow = ReplayFlow(window=3)
    for seq in (10, 11, 12):
        assert flow.room()
        flow.sample_sent(seq)
    assert not flow.room() and not flow.drained()
    flow.on_command(_command(10))
    flow.on_command(_command(10))  # a second command for the same sample: one decision
    assert flow.decided == 1 and flow.room() and flow.decided_through(10) and not flow.decided_through(11)
    flow.on_command(_command(12))
    assert flow.drained() and flow.complete(True) is False  # 11 was never decided on its own
    assert flow.decided == 2 and flow.published == 3


def test_the_barriers_applied_count_never_goes_back() -> None:
    flow = ReplayFlow(window=8)
    flow.on_state(_state(2))
    flow.on_state(_state(1))  # a state published before the last one, arriving late
    assert flow.barriers_applied == 2


def test_a_bundle_goes_out_when_full_or_before_a_wait() -> None:
    flow = ReplayFlow(window=1000)
    assert not flow.bundle_due(True)  # nothing collected: nothing to put
    flow.sample_sent(1)
    assert flow.bundle_due(True) and not flow.bundle_due(False)
    for seq in range(2, BUNDLE_MAX_SAMPLES + 1):
        flow.sample_sent(seq)
    assert flow.bundle_due(False)
    full = ReplayFlow(window=1)
    full.sample_sent(1)
    assert full.bundle_due(False)  # the window is full: the loop is about to wait


def test_inputs_through_is_said_once_per_new_seq() -> None:
    flow = ReplayFlow(window=8)
    assert flow.through_to_say() is None
    flow.sample_sent(5)
    assert flow.through_to_say() == 5 and flow.through_to_say() is None
    flow.sample_sent(6)
    assert flow.through_to_say() == 6
    ev = inputs_through_event(6, wall_ns=7)
    assert ev.kind == INPUTS_THROUGH_KIND and ev.data == {"seq": 6} and ev.source == "replay"
