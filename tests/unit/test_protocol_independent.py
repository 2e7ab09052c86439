"""A second implementation written from docs/protocol.md alone must agree with magrehab.drivers.protocol.

Nothing here uses the `cobs` package, binascii or the driver's layouts: COBS, the CRC and the field tables
are re-implemented by hand from the document, so a mistake in either the code or the doc shows up.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import pytest
from magrehab.drivers import protocol

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"

# docs/protocol.md §4: (type byte, payload format after the two header bytes, field names).
DOC_LAYOUTS = {
    0x01: ("<QIiHBBBfHI", ("device_time_us", "seq", "encoder_counts", "laser_range_mm", "laser_status",
                           "laser_seq", "interrupters", "motor_force_n", "flags", "command_seq")),
    0x02: ("<QBii", ("device_time_us", "code", "arg0", "arg1")),
    0x03: ("<QBBBBHHI", ("device_time_us", "protocol_version", "firmware_major", "firmware_minor",
                         "firmware_patch", "sample_rate_hz", "command_timeout_ms", "counts_per_rev")),
    0x81: ("<IfB", ("seq", "velocity_mps", "enable")),
    0x82: ("<I", ("seq",)),
}
DOC_PACKET_LEN = {0x01: 35, 0x02: 21, 0x03: 24, 0x81: 13, 0x82: 8}


def crc16_ccitt_false(data: bytes) -> int:
    """§3, bit by bit: poly 0x1021, init 0xFFFF, no reflection, xorout 0."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def cobs_decode(frame: bytes) -> bytes:
    """§2: code byte n → n-1 data bytes, then a zero unless n == 0xFF or it is the last group."""
    out, i = bytearray(), 0
    while i < len(frame):
        n = frame[i]
        if n == 0 or i + n > len(frame):
            raise ValueError("invalid COBS")
        out += frame[i + 1:i + n]
        i += n
        if n != 0xFF and i < len(frame):
            out.append(0)
    return bytes(out)


def cobs_encode(packet: bytes) -> bytes:
    """§2 for packets under 254 bytes: one code byte per zero-terminated group."""
    out = bytearray()
    for group in packet.split(b"\x00"):
        assert len(group) < 254
        out += bytes([len(group) + 1]) + group
    return bytes(out)


def doc_decode(frame: bytes) -> tuple[int, dict]:
    """One frame (with its trailing 0x00) → (type, fields), following §1's receiving rules."""
    assert frame[-1] == 0 and 0 not in frame[:-1]
    packet = cobs_decode(frame[:-1])
    assert len(packet) >= 4
    assert struct.unpack("<H", packet[-2:])[0] == crc16_ccitt_false(packet[:-2])
    type_byte, version = packet[0], packet[1]
    assert version == 1
    assert len(packet) == DOC_PACKET_LEN[type_byte]
    fmt, names = DOC_LAYOUTS[type_byte]
    return type_byte, dict(zip(names, struct.unpack(fmt, packet[2:-2]), strict=True))


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


MESSAGES = [
    protocol.Sample(device_time_us=2**64 - 1, seq=2**32 - 1, encoder_counts=-(2**31), laser_range_mm=65535,
                    laser_status=4, laser_seq=255, interrupters=0b10001, motor_force_n=-12.25,
                    flags=protocol.FLAG_END_STOP_LATCHED | protocol.FLAG_COMMAND_CLAMPED, command_seq=0),
    protocol.Sample(device_time_us=0, seq=0, encoder_counts=0, laser_range_mm=0, laser_status=0,
                    laser_seq=0, interrupters=0, motor_force_n=0.1, flags=0, command_seq=77),
    protocol.Event(device_time_us=123, code=protocol.EVENT_END_STOP_HIT, arg0=4, arg1=-2400),
    protocol.Event(device_time_us=9, code=protocol.EVENT_TIMEOUT_STOP, arg0=251, arg1=0),
    protocol.Hello(device_time_us=5, protocol_version=1, firmware_major=1, firmware_minor=2,
                   firmware_patch=3, sample_rate_hz=1000, command_timeout_ms=250, counts_per_rev=2400),
    protocol.Command(seq=7, velocity_mps=-0.025, enable=True),
    protocol.Command(seq=0, velocity_mps=0.0, enable=False),
    protocol.Reset(seq=1),
]
TYPE_OF = {protocol.Sample: 0x01, protocol.Event: 0x02, protocol.Hello: 0x03, protocol.Command: 0x81,
           protocol.Reset: 0x82}


def test_crc_check_value():
    assert crc16_ccitt_false(b"123456789") == 0x29B1


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_doc_decoder_reads_what_the_driver_encodes(msg):
    type_byte, fields = doc_decode(protocol.encode(msg))
    assert type_byte == TYPE_OF[type(msg)]
    for name, value in fields.items():
        expected = getattr(msg, name)
        if isinstance(expected, float):
            expected = f32(expected)
        assert value == expected, name


def test_hand_encoded_command_is_accepted_by_the_driver():
    body = struct.pack("<BBIfB", 0x81, 1, 4242, -0.03125, 1)
    frame = cobs_encode(body + struct.pack("<H", crc16_ccitt_false(body))) + b"\x00"
    dec = protocol.FrameDecoder()
    assert dec.feed(b"\x00" + frame) == [protocol.Command(seq=4242, velocity_mps=-0.03125, enable=True)]
    assert dec.stats.frames_ok == 1


def test_hand_encoder_matches_the_doc_worked_example():
    doc = DOC.read_text()
    packet = bytes.fromhex("82 01 01 00 00 00 95 8d")
    assert crc16_ccitt_false(packet[:-2]) == 0x8D95
    assert cobs_encode(packet).hex(" ") + " 00" == "04 82 01 01 01 01 03 95 8d 00"
    assert protocol.encode(protocol.Reset(seq=1)).hex(" ") in doc


def test_doc_sample_dump_is_what_the_code_produces():
    doc = DOC.read_text()
    msg = protocol.Sample(device_time_us=1234567, seq=42, encoder_counts=-1200, laser_range_mm=385,
                          laser_status=0, laser_seq=7, interrupters=0b00100, motor_force_n=1.5,
                          flags=protocol.FLAG_MOTOR_ENABLED | protocol.FLAG_SIMULATED, command_seq=41)
    frame = protocol.encode(msg)
    assert frame.hex(" ") in doc
    assert protocol.encode_packet(msg).hex(" ") in doc
    assert doc_decode(frame)[1]["command_seq"] == 41


def test_doc_tables_match_the_packet_lengths_and_constants():
    doc = DOC.read_text()
    for cls, type_byte in TYPE_OF.items():
        assert protocol.PACKET_LEN[cls] == DOC_PACKET_LEN[type_byte] == struct.calcsize(
            DOC_LAYOUTS[type_byte][0]) + 4
    for name in ("FLAG_MOTOR_ENABLED", "FLAG_END_STOP_LATCHED", "FLAG_TIMEOUT_STOP", "FLAG_COMMAND_CLAMPED",
                 "FLAG_SIMULATED"):
        row = re.search(rf"\| (\d+)\s+\| `0x([0-9A-Fa-f]+)` \| `{name}`", doc)
        assert row, name
        assert getattr(protocol, name) == 1 << int(row[1]) == int(row[2], 16)
    for name in ("EVENT_HELLO", "EVENT_END_STOP_HIT", "EVENT_TIMEOUT_STOP", "EVENT_RESET_DONE",
                 "EVENT_COMMAND_REJECTED"):
        row = re.search(rf"\| (\d+)\s+\| `{name}`", doc)
        assert row and getattr(protocol, name) == int(row[1]), name
