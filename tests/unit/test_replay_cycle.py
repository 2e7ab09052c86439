"""The composed replay's core without a bus or a file: the committed sample through ReplayCycle.

Determinism (docs/replay.md): the sample's estimates come out bit for bit, its supervisor takes the live
transitions at the same device times (the operator's stop included: placed after the sample its transition was
decided at), one command per sample; the inputs read straight from /raw give the same schedule as read_recording.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from magrehab.app.replay_plan import REPLAY_INPUT_STALE_S, REPLAY_PAIR_WAIT_S, REPLAY_PENDING_MAX
from magrehab.contracts.config import load_platform
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.messages import encode
from magrehab.estimation.estimator import DualEstimator
from magrehab.estimation.model import PlatformModel
from magrehab.nodes.replay_cycle import ReplayCycle
from magrehab.supervisor.supervisor_core import SupervisorCore
from magrehab.supervisor.supervisor_duties import SupervisorDuties
from magrehab.supervisor.watchdog import SafetyLimits
from magrehab.viz.recordings import read_recording
from magrehab.viz.replay import REPLAYED_KINDS, build_schedule
from magrehab.viz.replay_inputs import read_replay_inputs

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "recordings" / "sample-spasm-laser.rrd"


@pytest.fixture(scope="module")
def sample_rec():
    return read_recording(SAMPLE)


def _run(schedule, params) -> tuple[list[tuple[str, object]], ReplayCycle]:
    model = PlatformModel.from_params(params)
    duties = SupervisorDuties(SupervisorCore(params, SafetyLimits(model.peak_force_n, model.critical_offset_m)),
                              input_stale_s=REPLAY_INPUT_STALE_S, pair_wait_s=REPLAY_PAIR_WAIT_S,
                              restart_check=False, pending_max=REPLAY_PENDING_MAX)
    out: list[tuple[str, object]] = []
    cycle = ReplayCycle(params, DualEstimator(params), duties, lambda topic, msg: out.append((topic, msg)),
                        lambda: 0)
    cycle.start()
    for _k, item in schedule.passes(False):
        cycle.feed(item)
    cycle.stop()
    return out, cycle


def test_the_inputs_read_from_raw_give_the_same_schedule(sample_rec) -> None:
    fast = read_replay_inputs(SAMPLE, REPLAYED_KINDS)
    assert fast.meta == sample_rec.meta
    assert build_schedule(fast) == build_schedule(sample_rec)
    assert build_schedule(fast, 5.0, 10.0) == build_schedule(sample_rec, 5.0, 10.0)


def test_a_missing_or_foreign_file_is_a_user_error(tmp_path: Path) -> None:
    with pytest.raises(UserInputError, match="recording not found"):
        read_replay_inputs(tmp_path / "missing.rrd", REPLAYED_KINDS)
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not a recording")
    with pytest.raises(UserInputError, match="not a readable Rerun recording"):
        read_replay_inputs(bad, REPLAYED_KINDS)


def test_the_sample_through_the_cycle_gives_its_live_estimates_and_decisions(sample_rec) -> None:
    params = load_platform(None)
    out, cycle = _run(build_schedule(read_replay_inputs(SAMPLE, REPLAYED_KINDS)), params)
    estimates = [m for t, m in out if t == "estimate"]
    recorded = {m.seq: encode(m) for _, m in read_replay_inputs(SAMPLE, ("estimate",)).logged["estimate"]}
    assert len(estimates) == len(sample_rec.samples["seq"]) == cycle.samples
    assert all(encode(e) == recorded[e.seq] for e in estimates)  # bit for bit: every field of every estimate
    live = [(e["device_time_us"], e["data"]["trigger"], e["data"]["to"]) for e in sample_rec.events
            if e["source"] == "supervisor" and e["kind"] == "transition"]
    replayed = [(m.device_time_us, m.data["trigger"], m.data["to"]) for t, m in out
                if t == "events" and m.kind == "transition"]
    assert replayed == live and replayed[-1][1] == "stop"
    commands = [m for t, m in out if t == "command"]
    assert {c.source_seq for c in commands} == {e.seq for e in estimates}  # one per sample
    assert cycle.complete() and cycle.decided == cycle.samples
    assert not commands[-1].enable  # leaving: the last command says stop


def test_twice_through_the_cycle_gives_identical_outputs() -> None:
    params = load_platform(None)
    schedule = build_schedule(read_replay_inputs(SAMPLE, REPLAYED_KINDS), 0.0, 8.0)
    a, _ = _run(schedule, params)
    b, _ = _run(schedule, params)
    assert a == b  # wall_ns is a fake clock here: every message equal


def _stop_control_placement(answer_logged_first: bool, named: bool) -> tuple[int, int]:
    """(device time of the sample the schedule puts the operator's stop after, device time the live supervisor
    took the stop at), with the recorder having seen the control 4 samples late, and the supervisor's answer
    before the control or after it."""
    import msgspec

    inputs = read_replay_inputs(SAMPLE, REPLAYED_KINDS)
    (j, (at, control)), = [(j, c) for j, c in enumerate(inputs.logged["control"]) if c[1].origin == "operator"]
    control_at = at + 4
    inputs.logged["control"][j] = (control_at, control)
    events = inputs.logged["event"]
    k, (_, answer) = next((k, e) for k, e in enumerate(events)
                          if e[1].kind == "transition" and e[1].data["trigger"] == "stop")
    # A live answer names its control already: unnamed, it is an older recording's answer.
    data = {**{k: v for k, v in answer.data.items() if k != "control_wall_ns"},
            **({"control_wall_ns": control.wall_ns} if named else {})}
    events[k] = (control_at - 2 if answer_logged_first else control_at, msgspec.structs.replace(answer, data=data))
    item, = [i for i in build_schedule(inputs).items if i.topic == "control"]
    return item.device_time_us, answer.device_time_us


def test_an_operator_control_goes_where_the_transition_that_names_it_was_decided() -> None:
    """The recorder may log the supervisor's answer before the control itself (separate publishers: in the
    isolated deployment the answer can overtake the CLI's message). The answer names the control it answers, so
    the control still lands after the sample the live supervisor acted at."""
    placed, acted = _stop_control_placement(answer_logged_first=True, named=True)
    assert placed == acted
    placed, acted = _stop_control_placement(answer_logged_first=False, named=False)  # an older recording
    assert placed == acted
    placed, acted = _stop_control_placement(answer_logged_first=True, named=False)  # what went wrong before
    assert placed != acted
