"""magrehab.drivers.protocol: round trips, CRC, framing, resynchronisation and a 10^6-byte noisy-stream property."""

from __future__ import annotations

import binascii
import dataclasses
import random
import struct

import pytest
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st
from magrehab.drivers import protocol as p

U8, U16, U32, U64 = 0xFF, 0xFFFF, 0xFFFF_FFFF, 0xFFFF_FFFF_FFFF_FFFF
I32_MIN, I32_MAX = -(2**31), 2**31 - 1
F32_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]


def f32(x: float) -> float:
    """x rounded to the nearest f32, i.e. what survives the wire."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def sample(**kw) -> p.Sample:
    base = dict(device_time_us=1_000, seq=1, encoder_counts=-12, laser_range_mm=385, laser_status=0,
                laser_seq=3, interrupters=0b00001, motor_force_n=1.5, flags=p.FLAG_MOTOR_ENABLED,
                command_seq=9)
    return p.Sample(**(base | kw))


EXTREMES = [
    sample(),
    sample(device_time_us=0, seq=0, encoder_counts=I32_MIN, laser_range_mm=0, laser_status=0, laser_seq=0,
           interrupters=0, motor_force_n=-F32_MAX, flags=0, command_seq=0),
    sample(device_time_us=U64, seq=U32, encoder_counts=I32_MAX, laser_range_mm=U16, laser_status=U8,
           laser_seq=U8, interrupters=U8, motor_force_n=F32_MAX, flags=U16, command_seq=U32),
    sample(motor_force_n=0.0, flags=p.FLAG_MOTOR_ENABLED | p.FLAG_END_STOP_LATCHED | p.FLAG_TIMEOUT_STOP
           | p.FLAG_COMMAND_CLAMPED | p.FLAG_SIMULATED),
    p.Event(device_time_us=0, code=0, arg0=I32_MIN, arg1=I32_MIN),
    p.Event(device_time_us=U64, code=U8, arg0=I32_MAX, arg1=I32_MAX),
    p.Event(device_time_us=5, code=p.EVENT_END_STOP_HIT, arg0=p.INTERRUPTER_HIGH_END, arg1=-7),
    p.Hello(device_time_us=0, protocol_version=0, firmware_major=0, firmware_minor=0, firmware_patch=0,
            sample_rate_hz=0, command_timeout_ms=0, counts_per_rev=0),
    p.Hello(device_time_us=U64, protocol_version=U8, firmware_major=U8, firmware_minor=U8,
            firmware_patch=U8, sample_rate_hz=U16, command_timeout_ms=U16, counts_per_rev=U32),
    p.Command(seq=0, velocity_mps=0.0, enable=False),
    p.Command(seq=U32, velocity_mps=-F32_MAX, enable=True),
    p.Command(seq=1, velocity_mps=F32_MAX, enable=True),
    p.Reset(seq=0),
    p.Reset(seq=U32),
]


@pytest.mark.parametrize("msg", EXTREMES, ids=lambda m: type(m).__name__)
def test_round_trip_of_every_type_at_extreme_values(msg):
    frame = p.encode(msg)
    assert frame.endswith(b"\x00") and b"\x00" not in frame[:-1]
    assert len(cobs.decode(frame[:-1])) == p.PACKET_LEN[type(msg)]
    assert p.decode_packet(cobs.decode(frame[:-1])) == msg
    dec = p.FrameDecoder()
    assert dec.feed(frame) == [msg]
    assert dec.stats == p.DecoderStats(frames_ok=1)


def test_packet_sizes_are_the_documented_ones():
    assert {c.__name__: n for c, n in p.PACKET_LEN.items()} == {
        "Sample": 35, "Event": 21, "Hello": 24, "Command": 13, "Reset": 8}
    assert max(len(p.encode(m)) - 1 for m in EXTREMES) <= p.MAX_FRAME_LEN


def test_floats_travel_as_f32():
    got = p.FrameDecoder().feed(p.encode(sample(motor_force_n=0.1)))[0]
    assert got.motor_force_n == f32(0.1) != 0.1


def test_crc_is_ccitt_false_with_its_check_value():
    assert binascii.crc_hqx(b"123456789", p.CRC_INIT) == 0x29B1
    packet = p.encode_packet(p.Reset(seq=1))
    assert packet[-2:] == struct.pack("<H", binascii.crc_hqx(packet[:-2], 0xFFFF))


def test_header_is_type_then_version():
    assert p.encode_packet(sample())[:2] == bytes([p.TYPE_SAMPLE, p.PROTOCOL_VERSION])
    assert p.encode_packet(p.Command(1, 0.0, True))[:2] == bytes([p.TYPE_COMMAND, 1])


def test_corrupted_byte_is_a_crc_error_and_the_next_frame_still_decodes():
    good = p.encode(sample(seq=1))
    bad = bytearray(good)
    bad[10] ^= 0x01 if bad[10] != 0x01 else 0x03  # a data byte: never a COBS code byte here
    assert bad[10] != 0
    dec = p.FrameDecoder()
    out = dec.feed(bytes(bad) + p.encode(sample(seq=2)))
    assert out == [sample(seq=2)]
    assert dec.stats.crc_errors == 1 and dec.stats.frames_ok == 1 and dec.stats.resyncs == 1
    assert dec.stats.bytes_discarded == len(good) - 1


def test_decode_packet_raises_typed_errors():
    packet = p.encode_packet(sample())
    with pytest.raises(p.CrcError):
        p.decode_packet(packet[:-1] + bytes([packet[-1] ^ 0xFF]))
    with pytest.raises(p.LengthError):
        p.decode_packet(b"\x01\x01\x00")
    for body, err in [(bytes([0x7E, 1]) + packet[2:-2], p.UnknownTypeError),
                      (bytes([p.TYPE_SAMPLE, 2]) + packet[2:-2], p.VersionError),
                      (packet[:-3], p.LengthError),
                      (bytes([p.TYPE_COMMAND, 1]) + struct.pack("<IfB", 1, 0.0, 2), p.PayloadError)]:
        with pytest.raises(err):
            p.decode_packet(body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF)))
    assert issubclass(p.CrcError, p.ProtocolError) and issubclass(p.UnknownTypeError, p.BadFrameError)


def reframe(body: bytes) -> bytes:
    """A frame around arbitrary header+payload bytes, with a correct CRC."""
    return cobs.encode(body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))) + b"\x00"


def test_unknown_type_and_version_are_counted_bad_frames():
    payload = p.encode_packet(sample())[2:-2]
    dec = p.FrameDecoder()
    out = dec.feed(reframe(bytes([0x7E, 1]) + payload) + reframe(bytes([p.TYPE_SAMPLE, 2]) + payload)
                   + p.encode(sample()))
    assert out == [sample()]
    assert (dec.stats.bad_frames, dec.stats.crc_errors, dec.stats.last_bad_version) == (2, 0, 2)


def test_wrong_length_and_bad_cobs_are_bad_frames():
    dec = p.FrameDecoder()
    short = reframe(p.encode_packet(sample())[:-3])
    not_cobs = b"\x09\x01\x01\x00"  # code byte claims 8 data bytes, only 2 follow
    assert dec.feed(short + not_cobs) == []
    assert dec.stats.bad_frames == 2


def test_encode_rejects_what_does_not_fit():
    with pytest.raises(p.EncodeError):
        p.encode(sample(seq=-1))
    with pytest.raises(p.EncodeError):
        p.encode(sample(laser_range_mm=U16 + 1))
    with pytest.raises(p.EncodeError):
        p.encode(p.Command(seq=1, velocity_mps=float("nan"), enable=True))
    with pytest.raises(p.EncodeError):
        p.encode(p.Command(seq=1, velocity_mps=1e39, enable=True))
    with pytest.raises(TypeError):
        p.encode("not a message")  # type: ignore[arg-type]


def test_partial_frames_across_feed_calls():
    frames = p.encode(sample(seq=1)) + p.encode(p.Event(1, p.EVENT_RESET_DONE, 0, 0))
    dec = p.FrameDecoder()
    out = []
    for i in range(len(frames)):
        out += dec.feed(frames[i:i + 1])
    assert out == [sample(seq=1), p.Event(1, p.EVENT_RESET_DONE, 0, 0)]
    assert dec.feed(b"") == []


def test_oversized_garbage_is_bounded_and_counted_once():
    dec = p.FrameDecoder()
    garbage = b"\x55" * (10 * p.MAX_FRAME_LEN)
    for i in range(0, len(garbage), 7):
        assert dec.feed(garbage[i:i + 7]) == []
        assert len(dec._buf) <= p.MAX_FRAME_LEN
    assert dec.feed(b"\x00" + p.encode(sample())) == [sample()]
    assert dec.stats.overflows == 1 and dec.stats.bytes_discarded == len(garbage)
    assert dec.stats.resyncs == 1


def test_empty_frames_are_ignored_silently():
    dec = p.FrameDecoder()
    assert dec.feed(b"\x00\x00\x00" + p.encode(sample()) + b"\x00") == [sample()]
    assert dec.stats == p.DecoderStats(frames_ok=1)


def test_a_frame_without_a_preceding_delimiter_is_lost():
    """Bytes glued in front of a frame become part of it: why a sender starts with a 0x00."""
    dec = p.FrameDecoder()
    assert dec.feed(b"\x42" + p.encode(sample())) == []
    assert dec.stats.frames_ok == 0 and dec.stats.bad_frames + dec.stats.crc_errors == 1


# --- Property: a noisy 10^6-byte stream ------------------------------------------------------------
#
# Hypothesis cannot draw megabytes itself, so each example draws a seed and the stream's shape; the
# garbage comes from random.Random(seed). 10 examples x 100_000 garbage bytes = 10^6 random bytes.
# A valid frame can only be recovered if the byte before it is a delimiter (garbage without one merges
# into the frame), so a 0x00 is written after every garbage chunk; that is the firmware's rule too.
# Random garbage forming a valid packet by chance needs a right type, version 1, exact length and a
# matching CRC-16: about 1e-9 over the whole run, so the exact-equality assertion is sound.

GARBAGE_BYTES_PER_EXAMPLE = 100_000
EXAMPLES = 10

messages = st.one_of(
    st.builds(p.Sample, st.integers(0, U64), st.integers(0, U32), st.integers(I32_MIN, I32_MAX),
              st.integers(0, U16), st.integers(0, 4), st.integers(0, U8), st.integers(0, 31),
              st.floats(width=32, allow_nan=False), st.integers(0, U16), st.integers(0, U32)),
    st.builds(p.Event, st.integers(0, U64), st.integers(0, U8), st.integers(I32_MIN, I32_MAX),
              st.integers(I32_MIN, I32_MAX)),
    st.builds(p.Command, st.integers(0, U32), st.floats(width=32, allow_nan=False, allow_infinity=False),
              st.booleans()),
    st.builds(p.Reset, st.integers(0, U32)),
)


@settings(max_examples=EXAMPLES, deadline=None)
@given(seed=st.integers(0, 2**32), msgs=st.lists(messages, min_size=1, max_size=400),
       chunk_seed=st.integers(0, 2**32))
def test_noisy_stream_returns_every_valid_frame_in_order(seed, msgs, chunk_seed):
    rng = random.Random(seed)
    cuts = sorted(rng.randrange(GARBAGE_BYTES_PER_EXAMPLE + 1) for _ in msgs)
    garbage = rng.randbytes(GARBAGE_BYTES_PER_EXAMPLE)
    parts, prev = [], 0
    for cut, msg in zip(cuts, msgs, strict=True):
        parts += [garbage[prev:cut], b"\x00", p.encode(msg)]
        prev = cut
    parts.append(garbage[prev:] + b"\x00")
    stream = b"".join(parts)

    one_shot = p.FrameDecoder()
    assert one_shot.feed(stream) == msgs

    chunked, out, pos = p.FrameDecoder(), [], 0
    crng = random.Random(chunk_seed)
    while pos < len(stream):
        n = crng.choice((1, 2, 3, 7, 36, 37, 64, 255, 256, 257, 1000, 4096))
        out += chunked.feed(stream[pos:pos + n])
        assert len(chunked._buf) <= p.MAX_FRAME_LEN
        pos += n
    assert out == msgs
    assert dataclasses.astuple(chunked.stats) == dataclasses.astuple(one_shot.stats)
    assert chunked.stats.frames_ok == len(msgs)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=2000), st.integers(1, 300))
def test_decoder_never_raises_on_arbitrary_bytes(data, chunk):
    dec = p.FrameDecoder()
    for i in range(0, len(data), chunk):
        dec.feed(data[i:i + chunk])
    dec.feed(memoryview(b"\x00"))
    assert len(dec._buf) == 0
