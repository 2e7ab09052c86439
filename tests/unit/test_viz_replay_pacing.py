"""A replay's publishing loop (viz/replay_pacing.py) on a fake bus and clock: a supervisor stand-in that
commands each sample one poll after it is out, and counts the barriers it gets."""

from __future__ import annotations

import math
from typing import Any

from magrehab.contracts.messages import Command, Control, Sample, SupervisorState
from magrehab.viz.replay import ReplayItem, ReplaySchedule
from magrehab.viz.replay_flow import INPUTS_THROUGH_KIND, ReplayFlow
from magrehab.viz.replay_pacing import ReplayPacer


def _sample(seq: int) -> Sample:
    return Sample(seq=seq, device_time_us=1000 * seq, host_rx_ns=seq, x1_m=0.1, encoder_counts=seq,
                  laser_range_m=0.4, laser_status=0, laser_valid=True, laser_seq=seq, interrupters=0,
                  motor_force_n=0.0, flags=0, command_seq=seq - 1)


class _Bus:
    """Fake clock + bus: each poll advances the clock by its timeout (at least 1 µs) and commands what is out."""

    def __init__(self) -> None:
        self.now_s = 0.0
        self.stopping = False
        self.log: list[tuple[float, str, Any]] = []
        self.unanswered: list[int] = []
        self.flow: ReplayFlow | None = None
        self.barriers = 0
        self.commanded_at: dict[int, float] = {}

    def clock(self) -> float:
        return self.now_s

    def publish(self, topic: str, message: Any) -> None:
        self.log.append((self.now_s, topic, message))
        if topic == "sample":
            self.unanswered.append(message.seq)
        elif topic == "control":
            self.barriers += 1

    def poll(self, timeout_s: float) -> None:
        self.now_s += max(timeout_s, 1e-6)
        assert self.flow is not None
        for seq in self.unanswered:
            self.commanded_at[seq] = self.now_s
            self.flow.on_command(Command(device_time_us=0, seq=seq, source_seq=seq, velocity_mps=0.0, enable=True))
        self.unanswered.clear()
        self.flow.on_state(SupervisorState(device_time_us=0, seq=0, state="running", reason="",
                                           barriers_applied=self.barriers))

    def flush_bundle(self, keep_bundling: bool = True) -> None:
        self.log.append((self.now_s, "flush", keep_bundling))


def _schedule(n: int, barrier_after: int) -> ReplaySchedule:
    items = []
    for seq in range(1, n + 1):
        items.append(ReplayItem("sample", _sample(seq), seq, 1000 * seq))
        if seq == barrier_after:
            items.append(ReplayItem("control", Control(wall_ns=0, origin="operator",
                                                       action="pause"), seq, 1000 * seq, barrier=True))
    return ReplaySchedule(tuple(items), 1, n, 1000, 1000 * n, n)


def _run(speed: float, window: int = 4) -> tuple[_Bus, ReplayFlow, list[str], bool]:
    bus, flow, lines = _Bus(), ReplayFlow(window), []
    bus.flow = flow
    drained = ReplayPacer(bus, flow, clock=bus.clock, say=lines.append, wall_ns=lambda: 0).publish(
        _schedule(40, barrier_after=20), speed, False, 5.0)
    return bus, flow, lines, drained


def test_every_sample_goes_out_once_in_order_and_is_drained() -> None:
    bus, flow, lines, drained = _run(math.inf)
    assert [m.seq for _t, topic, m in bus.log if topic == "sample"] == list(range(1, 41))
    assert drained and flow.complete(drained) and flow.published == 40
    assert lines[-1].startswith("done samples=40 decided=40 last_seq=40") and "drained=True" in lines[-1]
    assert bus.log[-1][1] == "events" and bus.log[-1][2].kind == INPUTS_THROUGH_KIND  # said at the end


def test_the_barrier_waits_for_every_earlier_sample_and_the_next_sample_for_the_barrier() -> None:
    bus, _flow, _lines, _ = _run(math.inf)
    topics = [topic for _t, topic, _m in bus.log]
    k = topics.index("control")
    t_barrier = bus.log[k][0]
    assert all(bus.commanded_at[s] <= t_barrier for s in range(1, 21))
    assert topics[k - 2:k] == ["flush", "events"]  # the bundle out, then inputs_through 20
    assert bus.log[k - 1][2].data == {"seq": 20}
    first_after = next(m for _t, topic, m in bus.log[k:] if topic == "sample")
    assert first_after.seq == 21


def test_never_more_than_the_window_ahead_of_the_commands() -> None:
    bus, _flow, _lines, _ = _run(math.inf, window=3)
    for t, topic, m in bus.log:
        if topic == "sample":
            ahead = [s for s in range(1, m.seq) if bus.commanded_at.get(s, math.inf) > t]
            assert len(ahead) < 3, (m.seq, ahead)


def test_at_real_time_each_sample_goes_out_at_its_device_time() -> None:
    bus, _flow, _lines, _ = _run(1.0)
    for t, topic, m in bus.log:
        if topic == "sample":
            assert t >= (m.device_time_us - 1000) * 1e-6 - 1e-9
    last = max(t for t, topic, _m in bus.log if topic == "sample")
    assert last < 0.039 + 0.01
