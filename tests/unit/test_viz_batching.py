"""The viz node's stream cadences (viz/batching.py), on a recording logger stand-in: no bus, no Rerun."""

from __future__ import annotations

from typing import Any

from magrehab.contracts.messages import NO_DEVICE_TIME_US, Event, Sample
from magrehab.viz.batching import VIZ_INPUTS, StreamBatcher
from magrehab.viz.mapping import RAW_COLUMN, Batch, DisplayLimits, RailGeometry, VizMapper, unpack_raw

LIMITS = DisplayLimits(critical_offset_m=0.0035, warning_offset_m=0.002, peak_force_n=13.8, prealarm_force_n=9.7)
RAIL = RailGeometry(length_m=0.7, interrupters_m=(0.02, 0.185, 0.35, 0.515, 0.68), end_stops_m=(0.02, 0.68),
                    laser_position_m=-0.05)


class _Logger:
    """What ``StreamBatcher`` uses of a ``RerunLogger``: the writes and flushes, per stream, in order."""

    def __init__(self, streams: tuple[str, ...]) -> None:
        self.streams: dict[str, Any] = {n: object() for n in streams}
        self.writes: list[tuple[tuple[str, ...], Batch]] = []
        self.flushes: list[str] = []

    def write(self, batch: Batch, names: tuple[str, ...]) -> None:
        self.writes.append((names, batch))

    def flush(self, name: str, timeout_s: float) -> None:
        self.flushes.append(name)


def _sample(seq: int) -> Sample:
    return Sample(seq=seq, device_time_us=1000 * seq, host_rx_ns=seq, x1_m=0.1, encoder_counts=seq,
                  laser_range_m=0.4, laser_status=0, laser_valid=True, laser_seq=seq, interrupters=0,
                  motor_force_n=0.0, flags=0, command_seq=seq - 1)


def _event(kind: str) -> Event:
    return Event(device_time_us=NO_DEVICE_TIME_US, wall_ns=1, source="supervisor", kind=kind, level="warning",
                 text=kind)


def _file_seqs(log: _Logger) -> list[int]:
    seqs: list[int] = []
    for names, batch in log.writes:
        if names == ("file",) and "/raw/sample" in batch.raw:
            seqs += [int(s) for s in unpack_raw("sample", list(batch.raw["/raw/sample"].values[RAW_COLUMN]))["seq"]]
    return seqs


def test_every_sample_reaches_the_file_once_in_order_whatever_the_viewer_sends_between() -> None:
    log = _Logger(("file", "viewer"))
    probed: list[Any] = []
    b = StreamBatcher(VizMapper(LIMITS, RAIL), log, probed.append)
    for seq in range(1, 301):
        b.mapper.on_sample(_sample(seq))
        if seq % 40 == 0:
            b.send_live()
        if seq % 125 == 0:
            b.write_file(1.0)
    b.write_file(1.0)
    assert _file_seqs(log) == list(range(1, 301))
    assert log.flushes == ["file"] * 3 and b.pending == []
    assert len(probed) == 7 + 3 and all(r is log.streams["viewer"] for r in probed)  # after each viewer send


def test_without_a_viewer_nothing_is_sent_live_and_the_file_still_gets_everything() -> None:
    log = _Logger(("file",))
    b = StreamBatcher(VizMapper(LIMITS, RAIL), log, lambda _rec: (_ for _ in ()).throw(AssertionError("probed")))
    for seq in range(1, 11):
        b.mapper.on_sample(_sample(seq))
    b.send_live()
    b.write_file(1.0)
    assert [names for names, _ in log.writes] == [("file",)]
    assert _file_seqs(log) == list(range(1, 11))


def test_urgent_topics_go_to_the_viewer_at_once_and_the_others_wait() -> None:
    log = _Logger(("file", "viewer"))
    b = StreamBatcher(VizMapper(LIMITS, RAIL), log)
    handlers = {topic: (handler, deferred) for topic, _t, handler, deferred in b.inputs()}
    assert set(handlers) == {topic for topic, *_ in VIZ_INPUTS}
    assert {t for t, (_h, deferred) in handlers.items() if not deferred} == {
        "supervisor_state", "events", "device_event", "control", "inject"}
    handlers["sample"][0](_sample(1), None)
    assert log.writes == []  # deferred: waits for the next send
    handlers["events"][0](_event("fault"), None)
    assert [names for names, _ in log.writes] == [("viewer",)]
    assert b.pending and not b.pending[-1].empty  # the same rows wait for the file at full rate
