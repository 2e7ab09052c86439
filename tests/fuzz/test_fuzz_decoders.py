"""Fuzzing the decoders: the serial FrameDecoder and every bus message decoder, at volume, in bounded time.

Contracts under test (docs/protocol.md §1, contracts/messages.py): ``FrameDecoder.feed`` never raises,
counts every rejected frame exactly once, and never buffers more than MAX_FRAME_LEN bytes;
``messages.decode`` / ``decode_any`` / ``Codec.decode`` never raise and return either a valid message of
the requested type or ``None``.

Inputs are both blind (arbitrary bytes, arbitrary msgpack documents) and structure-aware (valid packets
and messages with bytes flipped, truncated or extended, fields given hostile values, CRCs recomputed after
the mutation so the field validation behind the CRC is reached, one type's tag on another's fields).
Volumes: the defaults keep this file well under a minute on two shared cores; ``FUZZ_EXAMPLES=100000``
runs every property that many times (docs/performance.md). Each example runs under a watchdog that dumps
every thread's stack and exits if one example takes longer than WATCHDOG_S (a hang, even inside C code).
"""

from __future__ import annotations

import binascii
import faulthandler
import importlib.util
import math
import os
import random
import struct
import subprocess
import sys
import tracemalloc
from contextlib import contextmanager
from pathlib import Path

import msgspec
import pytest
from cobs import cobs
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from magrehab.contracts import messages as m
from magrehab.drivers import protocol as p

FUZZ_EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "0"))
pytestmark = pytest.mark.timeout(300 + FUZZ_EXAMPLES // 5)  # per test
WATCHDOG_S = 20.0


def fuzz(default: int) -> settings:
    """Hypothesis settings for a fuzz property: ``default`` examples unless FUZZ_EXAMPLES says otherwise."""
    return settings(max_examples=FUZZ_EXAMPLES or default, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])


@contextmanager
def watchdog(seconds: float = WATCHDOG_S):
    """Fail loudly (stack dump + exit) if the body does not return in time: catches hangs in C code too."""
    faulthandler.dump_traceback_later(seconds, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


# ---------------------------------------------------------------------------------------------------------
# Serial frames. The layouts are written out again from docs/protocol.md §4 (not taken from magrehab.drivers.protocol)
# so that the expected outcome of a mutated packet is derived from the spec.

LAYOUTS: dict[int, tuple[str, type]] = {
    0x01: ("<BBQIiHBBBfHIH", p.Sample),
    0x02: ("<BBQBiiH", p.Event),
    0x03: ("<BBQBBBBHHIH", p.Hello),
    0x81: ("<BBIfBH", p.Command),
    0x82: ("<BBIH", p.Reset),
}
PACKET_LEN = {t: struct.calcsize(fmt) for t, (fmt, _) in LAYOUTS.items()}
COMMAND_ENABLE_OFFSET = 10

_INT_RANGES = {"B": (0, 0xFF), "H": (0, 0xFFFF), "I": (0, 0xFFFF_FFFF), "Q": (0, 2**64 - 1),
               "i": (-(2**31), 2**31 - 1)}


def crc(body: bytes) -> bytes:
    return struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))


def with_crc(packet: bytes) -> bytes:
    """The packet with its last two bytes replaced by the CRC of the rest (for packets of 2+ bytes)."""
    return packet[:-2] + crc(packet[:-2]) if len(packet) >= 2 else packet


def frame(packet: bytes) -> bytes:
    return cobs.encode(packet) + b"\x00"


@st.composite
def valid_packets(draw, type_byte: int | None = None) -> bytes:
    """A valid version-1 packet of any (or the given) type: every field anywhere in its wire range."""
    t = draw(st.sampled_from(sorted(LAYOUTS))) if type_byte is None else type_byte
    fmt = LAYOUTS[t][0]
    values: list[object] = [t, 1]
    for i, code in enumerate(fmt[3:-1]):
        if code == "f":
            values.append(draw(st.floats(width=32)))  # NaN and ±inf included: they are legal on the wire
        elif t == p.TYPE_COMMAND and i == 2:
            values.append(draw(st.sampled_from([0, 1])))
        else:
            values.append(draw(st.integers(*_INT_RANGES[code])))
    body = struct.pack(fmt[:-1], *values)
    return body + crc(body)


MUTATIONS = ("flip", "set", "truncate", "extend", "insert", "delete", "retype", "reversion", "enable",
             "retag_to_length")


@st.composite
def mutated_packets(draw) -> tuple[bytes, bool]:
    """(packet, fix_crc): a valid packet after 1–3 mutations, and whether to recompute its CRC afterwards."""
    pkt = bytearray(draw(valid_packets()))
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(MUTATIONS))
        n = len(pkt)
        if op == "flip" and n:
            pkt[draw(st.integers(0, n - 1))] ^= draw(st.integers(1, 255))
        elif op == "set" and n:
            pkt[draw(st.integers(0, n - 1))] = draw(st.integers(0, 255))
        elif op == "truncate":
            del pkt[draw(st.integers(0, n)):]
        elif op == "extend":
            pkt += draw(st.binary(min_size=1, max_size=40))
        elif op == "insert":
            i = draw(st.integers(0, n))
            pkt[i:i] = draw(st.binary(min_size=1, max_size=4))
        elif op == "delete" and n:
            i = draw(st.integers(0, n - 1))
            del pkt[i:i + draw(st.integers(1, 4))]
        elif op == "retype" and n:  # another type's byte on this layout (or an unknown one)
            pkt[0] = draw(st.sampled_from([*LAYOUTS, 0x00, 0x04, 0x7F, 0x80, 0x83, 0xFF]))
        elif op == "reversion" and n > 1:
            pkt[1] = draw(st.integers(0, 255))
        elif op == "enable" and pkt[:1] == bytes([p.TYPE_COMMAND]) and n > COMMAND_ENABLE_OFFSET:
            pkt[COMMAND_ENABLE_OFFSET] = draw(st.integers(0, 255))
        elif op == "retag_to_length" and n:  # another type's tag on these bytes, cut or padded to its length
            t = draw(st.sampled_from(sorted(LAYOUTS)))
            want = PACKET_LEN[t]
            pkt = bytearray([t]) + pkt[1:want] + bytes(max(0, want - n))
    return bytes(pkt), draw(st.booleans())


def expected_outcome(packet: bytes) -> str:
    """What the spec (§1 "Receiving") says a receiver does with this packet: ok / crc / bad / overflow."""
    if len(cobs.encode(packet)) > p.MAX_FRAME_LEN:
        return "overflow"
    if len(packet) < 4:
        return "bad"
    if binascii.crc_hqx(packet[:-2], 0xFFFF) != struct.unpack("<H", packet[-2:])[0]:
        return "crc"
    if packet[1] != 1 or packet[0] not in LAYOUTS or len(packet) != PACKET_LEN[packet[0]]:
        return "bad"
    if packet[0] == p.TYPE_COMMAND and packet[COMMAND_ENABLE_OFFSET] > 1:
        return "bad"
    return "ok"


def same(a: object, b: object) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def assert_fields_match(msg: p.Message, packet: bytes) -> None:
    fmt, cls = LAYOUTS[packet[0]]
    assert type(msg) is cls
    want = list(struct.unpack(fmt, packet)[2:-1])
    if cls is p.Command:
        want[2] = want[2] == 1
    got = list(msgspec.structs.astuple(msg))
    assert len(got) == len(want) and all(same(g, w) for g, w in zip(got, want, strict=True)), (got, want)


STAT_FIELDS = ("frames_ok", "crc_errors", "bad_frames", "overflows", "bytes_discarded", "resyncs")


def counts(dec: p.FrameDecoder) -> tuple[int, ...]:
    return tuple(getattr(dec.stats, f) for f in STAT_FIELDS)


def feed_checked(dec: p.FrameDecoder, chunk: bytes) -> list[p.Message]:
    """Feed one chunk; check it did not raise, kept the buffer bounded and only ever increased the counts."""
    before = counts(dec)
    out = dec.feed(chunk)
    after = counts(dec)
    assert len(dec._buf) <= p.MAX_FRAME_LEN
    assert all(a >= b for a, b in zip(after, before, strict=True)), (before, after)
    assert after[0] - before[0] == len(out)  # every returned message was counted ok, nothing else was
    assert all(isinstance(x, p.Sample | p.Event | p.Hello | p.Command | p.Reset) for x in out)
    return out


@example(packet_fixed=(bytes([p.TYPE_COMMAND, 1, 1, 0, 0, 0, 0, 0, 0, 0, 2, 0, 0]), True))  # enable = 2
@example(packet_fixed=(bytes([p.TYPE_RESET, 2, 1, 0, 0, 0, 0, 0]), True))  # version 2, CRC right
@given(packet_fixed=mutated_packets())
@fuzz(3000)
def test_mutated_packet_is_decoded_or_counted_as_the_spec_says(packet_fixed):
    packet, fixed = packet_fixed
    if fixed:
        packet = with_crc(packet)
    dec = p.FrameDecoder()
    with watchdog():
        out = feed_checked(dec, b"\x00" + frame(packet))
    want = expected_outcome(packet)
    s = dec.stats
    if want == "ok":
        assert len(out) == 1 and s.frames_ok == 1
        assert_fields_match(out[0], packet)
    else:
        assert out == [] and s.frames_ok == 0
        assert (s.crc_errors, s.bad_frames, s.overflows) == {
            "crc": (1, 0, 0), "bad": (0, 1, 0), "overflow": (0, 0, 1)}[want], (want, packet.hex())
        assert s.bytes_discarded == len(frame(packet)) - 1
        crc_ok = len(packet) >= 4 and with_crc(packet) == packet
        assert s.last_bad_version == (packet[1] if want == "bad" and crc_ok and packet[1] != 1 else -1)
    # The decoder is not left in a bad state: a good frame right after is received.
    good = frame(bytes.fromhex("820101000000958d"))  # docs/protocol.md §2 worked example
    with watchdog():
        assert feed_checked(dec, good) == [p.Reset(seq=1)]


def _no_zeros(b: bytes) -> bytes:
    return b.replace(b"\x00", b"\x01")


# Pieces of a noisy line: garbage, delimiter runs, over-long runs, valid and mutated frames, half frames.
stream_pieces = st.one_of(
    st.binary(max_size=64),
    st.binary(min_size=1, max_size=4).map(lambda b: b"\x00" * len(b)),
    st.binary(min_size=p.MAX_FRAME_LEN - 4, max_size=3 * p.MAX_FRAME_LEN).map(_no_zeros),
    valid_packets().map(frame),
    mutated_packets().map(lambda pf: frame(pf[0])),
    valid_packets().map(lambda pkt: frame(pkt)[: len(pkt) // 2]),
)


def segments(stream: bytes) -> list[bytes]:
    """The non-empty runs between delimiters: each is one frame the decoder must account for."""
    return [s for s in stream.split(b"\x00") if s]


def frame_ok(seg: bytes) -> bool:
    if len(seg) > p.MAX_FRAME_LEN:
        return False
    try:
        return expected_outcome(cobs.decode(seg)) == "ok"
    except cobs.DecodeError:
        return False


@example(pieces=[b"\x01" * (p.MAX_FRAME_LEN + 1), b"\x00", b"\x02\x00"], cuts=[p.MAX_FRAME_LEN, 1])
@given(pieces=st.lists(stream_pieces, max_size=24),
       cuts=st.lists(st.integers(0, 400), max_size=12))
@fuzz(1500)
def test_noisy_stream_every_frame_is_accounted_for_whatever_the_chunking(pieces, cuts):
    stream = b"".join(pieces) + b"\x00"  # end on a delimiter so every frame is complete
    dec, whole = p.FrameDecoder(), p.FrameDecoder()
    got: list[p.Message] = []
    pos = 0
    with watchdog():
        for c in cuts:
            got += feed_checked(dec, stream[pos:pos + c])
            pos += c
        got += feed_checked(dec, stream[pos:])
        want = feed_checked(whole, stream)
    assert counts(dec) == counts(whole)  # chunking changes nothing
    assert [repr(x) for x in got] == [repr(x) for x in want]
    segs = segments(stream)
    s = dec.stats
    assert s.frames_ok + s.crc_errors + s.bad_frames + s.overflows == len(segs)
    assert s.frames_ok == sum(frame_ok(x) for x in segs)
    assert s.bytes_discarded == sum(len(x) for x in segs if not frame_ok(x))
    resyncs, lost = 0, False  # a good frame after one or more rejected ones ends a loss episode
    for x in segs:
        if frame_ok(x):
            resyncs, lost = resyncs + lost, False
        else:
            lost = True
    assert s.resyncs == resyncs


@given(data=st.binary(max_size=2048), chunk=st.integers(1, 300))
@fuzz(1500)
def test_frame_decoder_never_raises_on_arbitrary_bytes(data, chunk):
    dec = p.FrameDecoder()
    with watchdog():
        for i in range(0, len(data), chunk):
            feed_checked(dec, data[i:i + chunk])
        feed_checked(dec, memoryview(bytearray(data))[::2])  # any bytes-like object, even non-contiguous


def _garbage_chunks(rng: random.Random, total: int, kind: str):
    """``total`` bytes of one kind of garbage, in chunks of 1–4096 bytes, generated on the fly."""
    good = frame(bytes.fromhex("820101000000958d"))
    sent = 0
    while sent < total:
        n = rng.randint(1, 4096)
        if kind == "random":
            chunk = rng.randbytes(n)
        elif kind == "no_zeros":
            chunk = _no_zeros(rng.randbytes(n))
        else:  # valid frames with random garbage between them
            chunk = rng.randbytes(n // 2) + good * rng.randint(0, 8)
        sent += len(chunk)
        yield chunk


def _peak_while_feeding(kind: str, total: int, seed: int) -> tuple[int, p.FrameDecoder]:
    rng = random.Random(seed)
    dec = p.FrameDecoder()
    tracemalloc.start()
    try:
        for chunk in _garbage_chunks(rng, total, kind):
            dec.feed(chunk)
            assert len(dec._buf) <= p.MAX_FRAME_LEN
        return tracemalloc.get_traced_memory()[1], dec
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("kind", ["random", "no_zeros", "frames_and_garbage"])
def test_memory_stays_bounded_over_a_long_garbage_stream(kind):
    """Peak traced memory while decoding 4 MiB is that of 256 KiB: nothing accumulates with the input."""
    scale = max(1, FUZZ_EXAMPLES // 10_000)
    small, _ = _peak_while_feeding(kind, 256 * 1024, seed=1)
    with watchdog(120.0):
        large, dec = _peak_while_feeding(kind, 16 * 256 * 1024 * scale, seed=2)
    s = dec.stats
    assert s.bytes_discarded > 1024 * 1024  # the garbage really went through the rejection paths
    if kind == "no_zeros":
        assert s.overflows == 1 and s.frames_ok == 0  # one endless run: one overflow, counted once
    if kind == "frames_and_garbage":
        assert s.frames_ok > 1000
    assert large < 512 * 1024, large  # a few chunks and the outputs of one feed, whatever the input size
    assert large <= small + 64 * 1024, (small, large)


# ---------------------------------------------------------------------------------------------------------
# Bus messages (msgspec msgpack).

FS = m.FilterState(x1_m=0.1, v1_mps=0.02, x2_m=0.099, v2_mps=0.02, disturbance_n=0.3,
                   sigma=[1e-5, 1e-4], innovation=[1e-4], test_ratio=[0.2])
BASES: dict[type, msgspec.Struct] = {type(x): x for x in [
    m.Sample(seq=7, device_time_us=123_456, host_rx_ns=1_700_000_000_000_000_000, x1_m=0.25,
             encoder_counts=11363, laser_range_m=0.2512, laser_status=0, laser_valid=True, laser_seq=3,
             interrupters=0b10001, motor_force_n=-1.5, flags=2, command_seq=5),
    m.DeviceEvent(device_time_us=5, kind="end_stop_hit", detail="left", values={"x1_m": 0.01, "n": 2}),
    m.LinkStatus(frames=10, crc_errors=1, bad_frames=0, resyncs=1, seq_gaps=0, rate_hz=499.8, port="/dev/pts/3",
                 connected=True, commands_sent=9, commands_rejected=0, stale_stops=0, loop_latency_us=[3, 4]),
    m.Estimate(seq=7, device_time_us=123_456, mode="sensor", sensor=FS, sensorless=FS, fused=FS,
               laser_health="ok", offset_m=0.001, offset_sigma_m=0.0003, coupling_force_n=4.2),
    m.Setpoint(seq=7, device_time_us=1, velocity_mps=0.022, target_m=0.6, step_index=2, phase="move", done=False),
    m.Command(seq=1, source_seq=7, device_time_us=1, velocity_mps=0.0, enable=False),
    m.SupervisorState(seq=7, device_time_us=1, state="running", reason="", faults={"laser": "stale"}),
    m.Event(device_time_us=m.NO_DEVICE_TIME_US, wall_ns=1, source="cli", kind="start", level="info",
            text="session started", data={"ok": True, "n": 1, "x": 0.5, "s": "a"}),
    m.Inject(kind="spasm", duration_s=0.2, force_n=20.0, target=None, wall_ns=2),
    m.Truth(seq=7, device_time_us=1, x1_m=0.1, v1_mps=0.0, x2_m=0.1, v2_mps=0.0, hand_force_n=1.0,
            motor_force_n=0.5, laser_blocked=False),
    m.Control(action="replan", from_m=0.3, wall_ns=3),
]}
TYPES = list(m.MESSAGE_TYPES)
TAG = {t: msgspec.inspect.type_info(t).tag for t in TYPES}
CODECS = {t: m.Codec(t) for t in TYPES}


def test_every_message_type_is_fuzzed():
    assert set(BASES) == set(TYPES)


def deep(depth: int, kind: str) -> bytes:
    """msgpack bytes of a value nested ``depth`` levels deep (arrays or maps), built without recursion."""
    return (b"\x91" * depth if kind == "list" else b"\x81\xa1a" * depth) + b"\x01"


def raw_map(items: list[tuple[str, bytes]]) -> bytes:
    """A msgpack map from already-encoded values (lets a field hold deep nesting msgspec cannot encode)."""
    out = bytearray(b"\xdf" + struct.pack(">I", len(items)))
    for k, v in items:
        out += msgspec.msgpack.encode(k) + v
    return bytes(out)


def decode_all(payload: object) -> dict[object, object]:
    """Every decoder on ``payload``; each must return None or an instance of its type, never raise."""
    results: dict[object, object] = {}
    with watchdog():
        for t in TYPES:
            r = m.decode(payload, t)
            assert r is None or type(r) is t, (t, r)
            r2 = CODECS[t].decode(payload)
            assert repr(r2) == repr(r)  # both paths agree
            results[t] = r
        any_ = m.decode_any(payload)
    assert any_ is None or type(any_) in TYPES
    if any_ is not None:  # decode_any picks the type by tag: that decoder accepts it too, the others refuse
        assert repr(results[type(any_)]) == repr(any_)
    results["any"] = any_
    for t, r in results.items():
        if r is not None:  # a decoded message is a valid one: it re-encodes and decodes to itself
            again = m.encode(r)
            assert m.encode(m.decode(again, type(r))) == again, t
    return results


HOSTILE_PAYLOADS = [
    deep(5000, "map"),  # RecursionError while skipping an unknown key's value (fixed in contracts/messages.py)
    raw_map([("type", msgspec.msgpack.encode("sample")), ("x", deep(5000, "list"))]),
    raw_map([("type", msgspec.msgpack.encode("device_event")), ("device_time_us", b"\x01"),
             ("kind", msgspec.msgpack.encode("hello")), ("values", deep(5000, "map"))]),
    memoryview(msgspec.msgpack.encode(BASES[m.Command]) * 2)[::2],  # BufferError (fixed: decoded as a copy)
    b"\xdd\xff\xff\xff\xff",  # array of 2^32-1 elements, none present
    b"\xdf\xff\xff\xff\xff",  # map of 2^32-1 pairs
    b"\xdb\xff\xff\xff\xff",  # str of 4 GiB
    b"\xc7\x05\x01abcde", b"\xd6\xff\x00\x00\x00\x01",  # ext, timestamp
    b"\xc1", b"",
]


@pytest.mark.parametrize("payload", HOSTILE_PAYLOADS, ids=range(len(HOSTILE_PAYLOADS)))
def test_hostile_payloads_give_none_or_a_message(payload):
    results = decode_all(payload)
    if isinstance(payload, bytes) and payload.startswith(b"\x81\xa1a"):
        assert all(r is None for r in results.values())


def test_non_contiguous_memoryview_decodes_like_bytes():
    for t, base in BASES.items():
        payload = m.encode(base)
        spread = bytearray(2 * len(payload))
        spread[::2] = payload
        view = memoryview(spread)[::2]
        assert m.decode(view, t) == base
        assert m.decode_any(view) == base
        assert CODECS[t].decode(view) == base


@example(payload=deep(3000, "map"))
@example(payload=deep(3000, "list"))
@given(payload=st.binary(max_size=512))
@fuzz(2000)
def test_message_decoders_never_raise_on_arbitrary_bytes(payload):
    decode_all(payload)


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=12), inner, max_size=5),
    max_leaves=20,
)


@given(doc=msgpack_values | st.dictionaries(st.sampled_from(["type", "seq", "kind", "x1_m", "wall_ns", "action"]),
                                            msgpack_values, max_size=6))
@fuzz(800)
def test_message_decoders_never_raise_on_arbitrary_msgpack(doc):
    decode_all(msgspec.msgpack.encode(doc))


# Values chosen to break things: extreme ints, non-finite and signed-zero floats, odd strings, wrong kinds.
HOSTILE_VALUES = [0, -1, 1, 2**31, 2**32, 2**53 + 1, 2**63 - 1, 2**63, 2**64 - 1, -(2**63), 0.5, -0.0, 1e308,
                  math.nan, math.inf, -math.inf, True, False, None, "", "x" * 300, "\x00", "é\u2028\x85",
                  b"", b"\xff", [], [1], [math.nan], {}, {"a": 1}, {"": None}, [[[[[[]]]]]]]


def _accepts(ti: msgspec.inspect.Type, v: object) -> bool | None:
    """Whether a strict msgpack decoder must accept ``v`` for a field of type ``ti`` (None: not judged)."""
    ins = msgspec.inspect
    if isinstance(ti, ins.IntType):
        return isinstance(v, int) and not isinstance(v, bool)
    if isinstance(ti, ins.FloatType):
        return isinstance(v, int | float) and not isinstance(v, bool)
    if isinstance(ti, ins.BoolType):
        return isinstance(v, bool)
    if isinstance(ti, ins.StrType):
        return isinstance(v, str)
    if isinstance(ti, ins.LiteralType):
        return isinstance(v, str) and v in ti.values
    if isinstance(ti, ins.NoneType):
        return v is None
    if isinstance(ti, ins.UnionType):
        verdicts = [_accepts(t, v) for t in ti.types]
        return None if None in verdicts else any(verdicts)
    return None  # containers and nested structs: only "never raises" is checked


FIELDS = {t: msgspec.inspect.type_info(t).fields for t in TYPES}


@st.composite
def field_mutations(draw):
    t = draw(st.sampled_from(TYPES))
    fields = FIELDS[t]
    op = draw(st.sampled_from(["drop", "extra", "replace", "retag", "untag", "others_fields"]))
    f = draw(st.sampled_from(fields))
    value = draw(st.sampled_from(HOSTILE_VALUES) | msgpack_values)
    other = draw(st.sampled_from([u for u in TYPES if u is not t]))
    return t, op, f.name, value, other


@given(case=field_mutations())
@fuzz(1500)
def test_field_level_mutations_of_every_message_type(case):
    t, op, name, value, other = case
    base = BASES[t]
    doc = msgspec.to_builtins(base)
    field = next(f for f in FIELDS[t] if f.name == name)
    if op == "drop":
        del doc[name]
    elif op == "extra":
        doc["zz_" + name] = value
    elif op == "replace":
        doc[name] = value
    elif op == "retag":
        doc["type"] = TAG[other]
    elif op == "untag":
        del doc["type"]
    else:  # another type's fields under this type's tag
        doc = {**msgspec.to_builtins(BASES[other]), "type": TAG[t]}
    payload = msgspec.msgpack.encode(doc)
    results = decode_all(payload)
    got = results[t]
    if op == "drop":
        if field.required:
            assert got is None
        else:
            default = field.default_factory() if field.default is msgspec.NODEFAULT else field.default
            assert got is not None and getattr(got, name) == default
    elif op == "extra":
        assert got == base  # unknown fields are ignored (a newer peer may add fields)
    elif op == "replace":
        verdict = _accepts(field.type, value)
        if verdict is False:
            assert got is None, (t.__name__, name, value)
        elif verdict is True:
            assert got is not None, (t.__name__, name, value)
            v = getattr(got, name)
            assert same(v, value) or (isinstance(value, int) and v == float(value)), (v, value)
    elif op == "retag":
        assert got is None  # a tag mismatch is never decoded as the expected type
    elif op == "untag":
        assert results["any"] is None  # without a tag no type can be chosen
    else:
        assert results[other] is None  # the tag says t: never decoded as `other`
    # Byte-level damage to the same (valid) payload: cut short or extended is always rejected.
    valid = m.encode(base)
    for cut in (len(valid) - 1, len(valid) // 2, 1):
        assert all(r is None for r in decode_all(valid[:cut]).values())
    assert all(r is None for r in decode_all(valid + b"\x00").values())


@given(t=st.sampled_from(TYPES), flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(1, 255)),
                                                 min_size=1, max_size=4))
@fuzz(1500)
def test_bit_flipped_messages_give_none_or_a_message(t, flips):
    payload = bytearray(m.encode(BASES[t]))
    for pos, x in flips:
        payload[pos % len(payload)] ^= x
    decode_all(bytes(payload))


# ---------------------------------------------------------------------------------------------------------
# Coverage-guided, when atheris is installed (optional): a bounded libFuzzer run of tests/fuzz/fuzz_atheris_harness.py.

@pytest.mark.skipif(importlib.util.find_spec("atheris") is None, reason="atheris not installed (optional)")
def test_atheris_coverage_guided_run(tmp_path):
    runs = FUZZ_EXAMPLES * 10 or 30_000
    harness = Path(__file__).with_name("fuzz_atheris_harness.py")
    r = subprocess.run([sys.executable, str(harness), f"-atheris_runs={runs}", "-max_len=512", "-seed=1",
                        f"-artifact_prefix={tmp_path}/"], capture_output=True, text=True, timeout=240 + runs // 1000,
                       cwd=Path(__file__).resolve().parents[2])
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"Done {runs} " in r.stderr, r.stderr[-3000:]
    assert not list(tmp_path.glob("crash-*"))
