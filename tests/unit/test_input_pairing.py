"""InputPairing: estimate N is decided with set-point N and sample N's flags, whatever the arrival order."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

from hypothesis import given, settings
from hypothesis import strategies as st
from magrehab.app.replay_session import REPLAY_PENDING_MAX
from magrehab.supervisor.input_pairing import PENDING_MAX, InputPairing

LIVE_WAIT_S = 0.010
REPLAY_WAIT_S = 60.0


@dataclass(frozen=True)
class Est:
    seq: int


@dataclass(frozen=True)
class Sp:
    seq: int
    velocity_mps: float


def _decided(p: InputPairing, now: float = 0.0) -> list[tuple[int, int | None, int, bool]]:
    return [(r.estimate.seq, None if r.setpoint is None else r.setpoint.seq, r.flags, r.paired)
            for r in p.ready(now, setpoints_fresh=True)]


def test_an_estimate_waits_for_its_own_setpoint_and_flags() -> None:
    p = InputPairing(LIVE_WAIT_S)
    p.estimate(Est(5), 0.0)
    assert _decided(p) == []
    p.setpoint(Sp(5, 0.1))
    assert _decided(p) == []  # its sample's flags are not here yet
    p.sample(5, 0b100)
    assert _decided(p) == [(5, 5, 0b100, True)]


def test_a_later_setpoint_means_the_own_one_will_not_come() -> None:
    p = InputPairing(REPLAY_WAIT_S)
    p.setpoint(Sp(3, 0.3))
    p.sample(4, 0)
    p.estimate(Est(4), 0.0)
    assert _decided(p) == []  # set-point 4 may still come
    p.setpoint(Sp(5, 0.5))  # one sender, seq order: set-point 4 never will
    assert _decided(p) == [(4, 3, 0, False)]  # the latest *earlier* one, never the later one
    assert p.unpaired == 1


def test_inputs_through_ends_the_wait_at_the_end_of_a_replay() -> None:
    p = InputPairing(REPLAY_WAIT_S)
    p.setpoint(Sp(9, 0.9))
    p.sample(9, 0)
    p.sample(10, 1)
    p.estimate(Est(9), 0.0)
    p.estimate(Est(10), 0.0)
    assert _decided(p, now=30.0) == [(9, 9, 0, True)]  # 10 waits: a replay's wait never runs out by the clock
    p.inputs_through(10)
    assert _decided(p, now=30.0) == [(10, 9, 1, False)]


def test_live_the_wait_is_bounded_by_the_clock() -> None:
    p = InputPairing(LIVE_WAIT_S)
    p.sample(1, 0)
    p.estimate(Est(1), 0.0)
    assert _decided(p, now=0.005) == []
    assert _decided(p, now=0.011) == [(1, None, 0, False)]


def test_stale_setpoints_give_none() -> None:
    p = InputPairing(LIVE_WAIT_S)
    p.setpoint(Sp(1, 0.1))
    p.sample(2, 0)
    p.estimate(Est(2), 0.0)
    assert [r.setpoint for r in p.ready(1.0, setpoints_fresh=False)] == [None]


def test_too_many_waiting_releases_the_oldest() -> None:
    p = InputPairing(REPLAY_WAIT_S)
    for s in range(PENDING_MAX + 1):
        p.estimate(Est(s), 0.0)
    assert [d[0] for d in _decided(p)] == [0]
    assert p.waiting == PENDING_MAX


def test_a_replay_lets_estimates_run_a_whole_window_ahead_of_their_setpoints() -> None:
    """A lagging supervisor can get the estimator's link far ahead of the replay node's (seen: 80 samples).
    With the replay's limit every estimate still gets its own set-point; the live limit would have decided
    the oldest without theirs, so how far ahead they ran would change the decisions."""
    ahead = 130  # more than the replay window (128)
    for pending_max, paired in ((REPLAY_PENDING_MAX, ahead), (PENDING_MAX, PENDING_MAX)):
        p = InputPairing(REPLAY_WAIT_S, pending_max)
        out = []
        for s in range(ahead):
            p.estimate(Est(s), 0.0)
            out += _decided(p)
        for s in range(ahead):
            p.sample(s, 0)
            p.setpoint(Sp(s, s * 0.01))
            out += _decided(p)
        assert [d[0] for d in out] == list(range(ahead))
        assert sum(d[3] for d in out) == paired, pending_max


@settings(max_examples=200, deadline=None)
@given(st.randoms(use_true_random=False), st.sets(st.integers(0, 39), max_size=10))
def test_any_interleaving_of_three_in_order_senders_gives_the_same_pairs(rnd, missing: set[int]) -> None:
    """Estimator, scheduler and driver each send in seq order; their streams interleave arbitrarily."""
    n = 40
    streams = {"est": [("est", s) for s in range(n)],
               "sp": [("sp", s) for s in range(n) if s not in missing],
               "sample": [("sample", s) for s in range(n)]}

    def run(order: list[tuple[str, int]]) -> list[tuple[int, int | None, int, bool]]:
        p = InputPairing(REPLAY_WAIT_S)
        out = []
        for kind, s in order:
            {"est": lambda s=s: p.estimate(Est(s), 0.0), "sp": lambda s=s: p.setpoint(Sp(s, s * 0.01)),
             "sample": lambda s=s: p.sample(s, s % 3)}[kind]()
            out += _decided(p)
        p.inputs_through(n - 1)
        return out + _decided(p)

    def interleave() -> list[tuple[str, int]]:
        queues = {k: list(v) for k, v in streams.items()}
        order = []
        while any(queues.values()):
            k = rnd.choice([k for k, q in queues.items() if q])
            order.append(queues[k].pop(0))
        return order

    sequential = list(itertools.chain(streams["sp"], streams["sample"], streams["est"]))
    expected = run(sequential)
    assert [d[0] for d in expected] == list(range(n))
    assert all(d[3] == (d[0] not in missing) for d in expected)
    assert all(d[2] == d[0] % 3 for d in expected)
    assert run(interleave()) == expected
