"""Bus message schemas: every type round-trips; garbage, schema violations and wrong tags give None."""

from __future__ import annotations

import os

import pytest
from magrehab.contracts import messages as m
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.keys import SessionKeys

FS = m.FilterState(x1_m=0.1, v1_mps=0.02, x2_m=0.099, v2_mps=0.02, disturbance_n=0.3,
                   sigma=[1e-5, 1e-4, 3e-4, 1e-3, 0.1], innovation=[1e-4], test_ratio=[0.2])

EXAMPLES: list = [
    m.Sample(seq=7, device_time_us=123_456, host_rx_ns=1_700_000_000_000_000_000, x1_m=0.25,
             encoder_counts=11363, laser_range_m=0.2512, laser_status=0, laser_valid=True, laser_seq=3,
             interrupters=0b10001, motor_force_n=-1.5, flags=2, command_seq=5),
    m.DeviceEvent(device_time_us=5, kind="end_stop_hit", detail="left", values={"x1_m": 0.01, "n": 2}),
    m.LinkStatus(frames=10, crc_errors=1, bad_frames=0, resyncs=1, seq_gaps=0, rate_hz=499.8,
                 port="/dev/pts/3", connected=True, commands_sent=9, commands_rejected=0, stale_stops=0),
    m.Estimate(seq=7, device_time_us=123_456, mode="sensor", sensor=FS, sensorless=FS, fused=FS,
               laser_health="ok", offset_m=0.001, offset_sigma_m=0.0003, coupling_force_n=4.2),
    m.Setpoint(seq=7, device_time_us=1, velocity_mps=0.022, target_m=0.6, step_index=2, phase="move",
               done=False),
    m.Command(seq=1, source_seq=7, device_time_us=1, velocity_mps=0.0, enable=False),
    m.SupervisorState(seq=7, device_time_us=1, state="running", reason=""),
    m.Event(device_time_us=m.NO_DEVICE_TIME_US, wall_ns=1, source="cli", kind="start", level="info",
            text="session started", data={"ok": True, "n": 1, "x": 0.5, "s": "a"}),
    m.Inject(kind="spasm", duration_s=0.2, force_n=20.0, target=None, wall_ns=2),
    m.Truth(seq=7, device_time_us=1, x1_m=0.1, v1_mps=0.0, x2_m=0.1, v2_mps=0.0, hand_force_n=1.0,
            motor_force_n=0.5, laser_blocked=False),
    m.Control(action="replan", from_m=0.3, wall_ns=3),
]


def test_every_type_has_an_example():
    assert {type(e) for e in EXAMPLES} == set(m.MESSAGE_TYPES)


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda e: type(e).__name__)
def test_round_trip(msg):
    payload = m.encode(msg)
    assert m.decode(payload, type(msg)) == msg
    assert m.decode_any(payload) == msg
    codec = m.Codec(type(msg))
    assert codec.decode(codec.encode(msg)) == msg


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda e: type(e).__name__)
def test_wrong_tag_is_none(msg):
    payload = m.encode(msg)
    for other in m.MESSAGE_TYPES:
        if other is not type(msg):
            assert m.decode(payload, other) is None


@pytest.mark.parametrize("payload", [b"", b"\xff", b"garbage", b"\x80", b"\x81\xa4type\xa6sample",
                                     b"\xc1" * 10, bytes(range(256))])
def test_garbage_is_none(payload):
    for t in m.MESSAGE_TYPES:
        assert m.decode(payload, t) is None
    assert m.decode_any(payload) is None


def test_random_bytes_never_raise():
    rnd = os.urandom(64 * 500)
    for i in range(500):
        chunk = rnd[i * 64:(i + 1) * 64][: i % 64]
        for t in m.MESSAGE_TYPES:
            assert m.decode(chunk, t) is None or isinstance(m.decode(chunk, t), t)


def test_truncated_payloads_are_none():
    payload = m.encode(EXAMPLES[0])
    for n in range(len(payload)):
        assert m.decode(payload[:n], m.Sample) is None


def test_schema_violations_are_none():
    import msgspec

    good = msgspec.to_builtins(EXAMPLES[0])
    for field, bad in [("seq", "seven"), ("laser_valid", 3), ("x1_m", None)]:
        doc = dict(good, **{field: bad})
        assert m.decode(msgspec.msgpack.encode(doc), m.Sample) is None
    doc = dict(good)
    del doc["seq"]
    assert m.decode(msgspec.msgpack.encode(doc), m.Sample) is None
    bad_literal = dict(msgspec.to_builtins(EXAMPLES[-1]), action="explode")
    assert m.decode(msgspec.msgpack.encode(bad_literal), m.Control) is None


def test_device_time_seconds():
    assert EXAMPLES[0].device_time_s == pytest.approx(0.123456)


def test_messages_are_frozen():
    with pytest.raises(AttributeError):
        EXAMPLES[0].seq = 8


def test_codec_refuses_wrong_type_on_encode():
    with pytest.raises(TypeError):
        m.Codec(m.Sample).encode(EXAMPLES[1])


def test_session_keys():
    k = SessionKeys("clinic-2_a")
    assert k.sample == "magrehab/clinic-2_a/driver/sample"
    assert k.device_event == "magrehab/clinic-2_a/driver/event"
    assert k.link_status == "magrehab/clinic-2_a/driver/status"
    assert k.estimate == "magrehab/clinic-2_a/estimator/state"
    assert k.setpoint == "magrehab/clinic-2_a/scheduler/setpoint"
    assert k.command == "magrehab/clinic-2_a/supervisor/command"
    assert k.supervisor_state == "magrehab/clinic-2_a/supervisor/state"
    assert k.control == "magrehab/clinic-2_a/control"
    assert k.events == "magrehab/clinic-2_a/events"
    assert k.inject == "magrehab/clinic-2_a/inject"
    assert k.truth == "magrehab/clinic-2_a/sim/truth"
    assert k.alive("driver") == "magrehab/clinic-2_a/alive/driver"
    assert k.node_of("magrehab/clinic-2_a/alive/driver") == "driver"
    assert k.node_of("magrehab/other/alive/driver") is None
    assert len(set(k.topics().values())) == 11


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "x" * 65, "é", "a b", "$x"])
def test_bad_session_name(bad):
    with pytest.raises(UserInputError, match="session name"):
        SessionKeys(bad)


def test_bad_node_name():
    with pytest.raises(UserInputError, match="node name"):
        SessionKeys("s").alive("a/b")
