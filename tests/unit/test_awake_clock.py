"""AwakeClock: a host stall (every process frozen at once) does not count as time an input was silent."""

from __future__ import annotations

import pytest
from magrehab.contracts.awake_clock import AwakeClock
from magrehab.supervisor.input_freshness import InputFreshness


def test_steady_readings_are_wall_time() -> None:
    c = AwakeClock(0.05)
    assert [c.now(t) for t in (10.0, 10.02, 10.04, 10.06)] == [10.0, 10.02, 10.04, 10.06]
    assert c.stalls == 0


def test_a_long_gap_counts_only_max_gap() -> None:
    c = AwakeClock(0.05)
    c.now(10.0)
    assert c.now(10.13) == pytest.approx(10.05)  # a 130 ms freeze: 50 ms counted
    assert c.now(10.15) == pytest.approx(10.07)
    assert (c.stalls, round(c.stalled_s, 3), round(c.longest_stall_s, 3)) == (1, 0.08, 0.13)


def test_an_out_of_order_reading_does_not_go_back() -> None:
    c = AwakeClock(0.05)
    c.now(10.0)
    c.now(10.03)
    assert c.now(10.01) == pytest.approx(10.03)


def test_a_freeze_does_not_make_inputs_stale_but_silence_while_awake_does() -> None:
    c, fresh = AwakeClock(0.05), InputFreshness(0.100)
    fresh.arrived("estimates", c.now(0.0))
    t = 0.0
    for _ in range(12):  # an estimate every 5 ms, the watch timer looking
        t += 0.005
        fresh.arrived("estimates", c.now(t))
        assert not fresh.went_stale("estimates", c.now(t))
    t += 0.13  # host freeze
    assert not fresh.went_stale("estimates", c.now(t))
    fresh.arrived("estimates", c.now(t + 0.001))  # the estimator was frozen too: its estimate comes at once
    t += 0.001
    while not fresh.went_stale("estimates", c.now(t)):  # now it really goes silent
        t += 0.02
    assert 0.099 <= t - 0.191 <= 0.121, t  # stale after 100 ms of awake time (one watch period of slack)


def test_bad_max_gap() -> None:
    with pytest.raises(ValueError):
        AwakeClock(0.0)
