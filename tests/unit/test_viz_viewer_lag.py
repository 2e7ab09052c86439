"""The live viewer's lag probe (viz/viewer_lag.py) on a fake clock, run in the foreground: no thread, no Rerun."""

from __future__ import annotations

from magrehab.viz.viewer_lag import LAG_PROBE_PERIOD_S, LAG_PROBE_TIMEOUT_S, ViewerLagProbe


class _Clock:
    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


class _Stream:
    """A viewer stream whose blocking flush takes ``flush_s`` of the fake clock (or fails)."""

    def __init__(self, clock: _Clock, flush_s: float, fails: bool = False) -> None:
        self.clock, self.flush_s, self.fails, self.flushes = clock, flush_s, fails, 0

    def flush(self, timeout_sec: float) -> None:
        self.flushes += 1
        self.clock.now_s += self.flush_s
        if self.fails:
            raise ConnectionError("viewer gone")


def test_the_lag_is_the_flush_time_plus_one_batch_period_at_most_once_a_period() -> None:
    clock, counters = _Clock(), {}
    probe = ViewerLagProbe(counters, 0.5, clock=clock, start=lambda run: run())
    stream = _Stream(clock, 0.25)
    probe.probe(stream)
    assert counters["viewer_lag_ms"] == 750 and stream.flushes == 1
    probe.probe(stream)  # within the period: not measured again
    assert stream.flushes == 1
    clock.now_s += LAG_PROBE_PERIOD_S
    stream.flush_s = 2.0
    probe.probe(stream)
    assert counters["viewer_lag_ms"] == 2500 and stream.flushes == 2


def test_a_probe_under_way_or_no_viewer_starts_none_and_a_failed_flush_reports_the_timeout() -> None:
    clock, counters, started = _Clock(), {}, []
    probe = ViewerLagProbe(counters, 0.5, clock=clock, start=started.append)
    probe.probe(None)
    assert started == []
    probe.probe(_Stream(clock, 0.1, fails=True))
    clock.now_s += 10 * LAG_PROBE_PERIOD_S
    probe.probe(_Stream(clock, 0.1))  # the first is still running (not yet run): no second one
    assert len(started) == 1
    started[0]()
    assert counters["viewer_lag_ms"] == round(LAG_PROBE_TIMEOUT_S * 1000) and not probe.busy
