"""The viz mapping core: bus messages → columns to log (pure: no Rerun, no I/O)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from magrehab.contracts.messages import (
    NO_DEVICE_TIME_US,
    Command,
    Control,
    Estimate,
    Event,
    FilterState,
    LinkStatus,
    Sample,
    SupervisorState,
)
from magrehab.viz.mapping import (
    RAIL_PERIOD_US,
    RAW_COLUMN,
    Columns,
    DisplayLimits,
    RailGeometry,
    VizMapper,
    concat_batches,
    unpack_raw,
)

LIMITS = DisplayLimits(critical_offset_m=0.0035, warning_offset_m=0.002, peak_force_n=13.8, prealarm_force_n=9.7)
RAIL = RailGeometry(length_m=0.7, interrupters_m=(0.02, 0.185, 0.35, 0.515, 0.68), end_stops_m=(0.02, 0.68),
                    laser_position_m=-0.05)


def _sample(seq: int, valid: bool = True) -> Sample:
    return Sample(seq=seq, device_time_us=1000 * seq + 7, host_rx_ns=10**18 + seq, x1_m=0.1 + seq * 1e-5 + 1e-17,
                  encoder_counts=-3 + seq, laser_range_m=0.4 + seq * 1e-4, laser_status=0 if valid else 2,
                  laser_valid=valid, laser_seq=seq // 30, interrupters=5, motor_force_n=-0.25 * seq, flags=3,
                  command_seq=seq - 1)


def _filter(x1: float, x2: float) -> FilterState:
    return FilterState(x1_m=x1, v1_mps=0.01, x2_m=x2, v2_mps=0.01, disturbance_n=0.1,
                       sigma=[1e-5, 1e-3, 3e-4, 1e-3, 0.5], innovation=[1e-6, 2e-4], test_ratio=[0.1, 0.7])


def _estimate(seq: int) -> Estimate:
    return Estimate(seq=seq, device_time_us=1000 * seq + 7, mode="sensor", sensor=_filter(0.1, 0.0998),
                    sensorless=_filter(0.1, 0.0999), fused=_filter(0.1, 0.0998), laser_health="ok",
                    offset_m=2e-4, offset_sigma_m=3e-4, coupling_force_n=1.5)


def _unpacked(kind: str, c: Columns) -> dict[str, np.ndarray]:
    return unpack_raw(kind, list(c.values[RAW_COLUMN]))


def test_samples_keep_every_field_bit_exact_on_both_timelines() -> None:
    m = VizMapper(LIMITS, RAIL)
    samples = [_sample(i, valid=i % 3 != 0) for i in range(1, 11)]
    for s in samples:
        m.on_sample(s)
    raw = m.take().raw["/raw/sample"]
    assert raw.seq.tolist() == [s.seq for s in samples]
    assert raw.device_time_us.tolist() == [s.device_time_us for s in samples]
    assert list(raw.values) == [RAW_COLUMN]  # one column: the whole message
    fields = _unpacked("sample", raw)
    for name in Sample.__struct_fields__:
        assert [v.item() for v in fields[name]] == [getattr(s, name) for s in samples], name
    assert fields["host_rx_ns"].dtype == np.int64 and fields["laser_valid"].dtype == np.bool_


def test_laser_x2_is_logged_only_while_valid() -> None:
    m = VizMapper(LIMITS, RAIL)
    for i in range(1, 7):
        m.on_sample(_sample(i, valid=i % 2 == 0))
    b = m.take()
    laser = b.scalars["/position/x2/laser"]
    assert laser.seq.tolist() == [2, 4, 6]
    assert laser.values["value"].tolist() == [RAIL.laser_position_m + _sample(i).laser_range_m for i in (2, 4, 6)]
    assert b.scalars["/position/x1/encoder"].seq.tolist() == list(range(1, 7))
    assert b.scalars["/sensors/laser_valid"].values["value"].tolist() == [0, 1, 0, 1, 0, 1]


def test_estimates_fill_fixed_width_series_and_flat_raw_fields() -> None:
    m = VizMapper(LIMITS, RAIL)
    m.on_sample(_sample(1))
    m.on_estimate(_estimate(1))
    b = m.take()
    assert b.scalars["/position/x2/estimate"].values["value"].shape == (1, 3)
    band = b.scalars["/position/x2/sigma_band"].values["value"][0]
    assert band[0] == 0.0998 + 3e-4 and band[1] == 0.0998 - 3e-4
    off = b.scalars["/offset/estimate"].values["value"][0]
    assert off[2] == 2e-4 and off[3] == 2e-4 + 3e-4
    assert b.scalars["/innovation/test_ratio"].values["value"][0].tolist() == [0.1, 0.7, 0.1, 0.7]
    raw = _unpacked("estimate", b.raw["/raw/estimate"])
    assert raw["fused.sigma.2"][0] == 3e-4 and raw["sensorless.x2_m"][0] == 0.0999 and raw["mode"][0] == "sensor"
    lim = b.scalars["/offset/limits"]
    assert lim.values["value"][0].tolist() == [0.0035, -0.0035, 0.002, -0.002]


def test_untimed_messages_are_stamped_at_the_latest_sample_and_keep_their_own_fields() -> None:
    m = VizMapper(LIMITS, RAIL)
    m.on_sample(_sample(5))
    m.on_event(Event(device_time_us=NO_DEVICE_TIME_US, wall_ns=1, source="cli", kind="detachment", level="warning",
                     text="magnets parted", data={"force_n": 14.2}))
    m.on_control(Control(action="pause", wall_ns=2))
    m.on_link_status(LinkStatus(frames=1, crc_errors=0, bad_frames=0, resyncs=0, seq_gaps=0, rate_hz=200.0,
                                port="/dev/pts/1", connected=True, commands_sent=1, commands_rejected=0, stale_stops=0))
    b = m.take()
    ev = b.raw["/raw/event"]
    assert ev.seq.tolist() == [5] and ev.device_time_us.tolist() == [_sample(5).device_time_us]
    ev_fields = _unpacked("event", ev)
    assert ev_fields["device_time_us"].tolist() == [NO_DEVICE_TIME_US]
    assert ev_fields["data"][0] == '{"force_n": 14.2}'
    log = b.texts["/events"]
    assert log.level == ["WARN", "INFO"] and "magnets parted" in log.text[0] and "pause" in log.text[1]
    assert math.isnan(_unpacked("control", b.raw["/raw/control"])["from_m"][0])  # None → NaN


def test_state_changes_go_to_the_event_log_once() -> None:
    m = VizMapper(LIMITS, RAIL)
    m.on_sample(_sample(1))
    for state in ("running", "running", "recovering", "fault"):
        m.on_supervisor_state(SupervisorState(seq=1, device_time_us=1007, state=state, reason="r"))
    b = m.take()
    assert b.texts["/events"].level == ["INFO", "WARN", "ERROR"]
    assert b.scalars["/safety/state"].values["value"].tolist() == [1, 1, 4, 5]


def test_rail_frames_follow_device_time_not_the_sample_rate() -> None:
    m = VizMapper(LIMITS, RAIL)
    n = 1000  # 1 s at 1 kHz
    for i in range(n):
        m.on_sample(_sample(i))
    frames = m.take().rail
    assert math.floor(n * 1000 / (RAIL_PERIOD_US + 1000)) <= len(frames) <= math.ceil(n * 1000 / RAIL_PERIOD_US)
    assert all(b.device_time_us - a.device_time_us >= RAIL_PERIOD_US for a, b in itertools.pairwise(frames))


def test_commands_are_indexed_by_their_source_sample() -> None:
    m = VizMapper(LIMITS, RAIL)
    m.on_command(Command(seq=40, source_seq=12, device_time_us=12_007, velocity_mps=0.02, enable=True))
    c = m.take().scalars["/command/command"]
    assert c.seq.tolist() == [12] and c.values["value"].tolist() == [[0.02, 1.0]]


def test_batches_concatenate_to_what_one_take_would_give() -> None:
    whole, parts = VizMapper(LIMITS, RAIL), VizMapper(LIMITS, RAIL)
    batches = []
    for i in range(1, 31):
        for m in (whole, parts):
            m.on_sample(_sample(i, valid=i % 4 != 0))
            m.on_estimate(_estimate(i))
        if i % 10 == 0:
            batches.append(parts.take())
    one, joined = whole.take(), concat_batches(batches)
    for entity in ("/raw/sample", "/raw/estimate"):
        assert one.raw[entity].values[RAW_COLUMN].tolist() == joined.raw[entity].values[RAW_COLUMN].tolist()
    assert np.array_equal(one.scalars["/position/x2/laser"].seq, joined.scalars["/position/x2/laser"].seq)


def test_list_and_dict_fields_become_json_text() -> None:
    m = VizMapper(LIMITS, RAIL)
    m.on_sample(_sample(1))
    m.on_supervisor_state(SupervisorState(seq=1, device_time_us=1007, state="fault", reason="r"))
    raw = _unpacked("supervisor_state", m.take().raw["/raw/supervisor_state"])
    for name, value in raw.items():
        assert value.dtype.kind in "biufU", (name, value.dtype)


def test_rows_of_another_shape_widen_the_table_and_pad_what_they_lack() -> None:
    from magrehab.viz.mapping import _Table

    t = _Table()
    t.add({"a": 1.0, "b": "x"})
    t.add({"a": 2.0, "b": "y", "c": 3})  # a longer filter vector, say
    t.add({"b": "z", "a": 4.0})  # same keys, another order
    cols = t.columns()
    assert list(cols) == ["a", "b", "c"]
    assert cols["a"] == [1.0, 2.0, 4.0] and cols["b"] == ["x", "y", "z"] and cols["c"] == [-1, 3, -1]


def test_unpacking_only_some_fields_gives_the_same_columns_and_names_a_missing_field() -> None:
    m = VizMapper(LIMITS, RAIL)
    for i in range(1, 8):
        m.on_sample(_sample(i))
        m.on_estimate(_estimate(i))
    b = m.take()
    for kind in ("sample", "estimate"):
        payloads = list(b.raw[f"/raw/{kind}"].values[RAW_COLUMN])
        full = unpack_raw(kind, payloads)
        part = unpack_raw(kind, payloads, ("seq", "device_time_us"))
        assert sorted(part) == ["device_time_us", "seq"]
        for name in part:
            assert part[name].tolist() == full[name].tolist(), (kind, name)
    with pytest.raises(ValueError, match="no_such_field"):
        unpack_raw("sample", payloads, ("seq", "no_such_field"))
