"""The byte-level serial protocol between the host and the firmware (docs/protocol.md is the spec).

Each packet is ``[type u8][version u8][payload, fixed little-endian layout][crc16 LE]``, the CRC being
CRC-16/CCITT-FALSE over every byte before it; the packet is COBS-encoded and followed by one 0x00
delimiter. ``encode`` builds a complete frame; ``FrameDecoder`` turns an arbitrary byte stream back into
messages, counting (never raising on) anything malformed, so a noisy line cannot crash the driver.
"""

from __future__ import annotations

import binascii
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from operator import attrgetter
from typing import Any

import msgspec
from cobs import cobs
from magrehab.contracts.device import EVENT_COMMAND_REJECTED as EVENT_COMMAND_REJECTED
from magrehab.contracts.device import EVENT_END_STOP_HIT as EVENT_END_STOP_HIT
from magrehab.contracts.device import EVENT_HELLO as EVENT_HELLO
from magrehab.contracts.device import EVENT_RESET_DONE as EVENT_RESET_DONE
from magrehab.contracts.device import EVENT_TIMEOUT_STOP as EVENT_TIMEOUT_STOP
from magrehab.contracts.device import FLAG_COMMAND_CLAMPED as FLAG_COMMAND_CLAMPED
from magrehab.contracts.device import FLAG_END_STOP_LATCHED as FLAG_END_STOP_LATCHED
from magrehab.contracts.device import FLAG_MOTOR_ENABLED as FLAG_MOTOR_ENABLED  # re-exported: the codec's public names
from magrehab.contracts.device import FLAG_SIMULATED as FLAG_SIMULATED
from magrehab.contracts.device import FLAG_TIMEOUT_STOP as FLAG_TIMEOUT_STOP
from magrehab.contracts.device import INTERRUPTER_COUNT as INTERRUPTER_COUNT
from magrehab.contracts.device import INTERRUPTER_HIGH_END as INTERRUPTER_HIGH_END
from magrehab.contracts.device import INTERRUPTER_LOW_END as INTERRUPTER_LOW_END
from magrehab.contracts.device import LASER_MIN_RANGE_FAIL as LASER_MIN_RANGE_FAIL
from magrehab.contracts.device import LASER_PHASE_FAIL as LASER_PHASE_FAIL
from magrehab.contracts.device import LASER_SIGMA_FAIL as LASER_SIGMA_FAIL
from magrehab.contracts.device import LASER_SIGNAL_FAIL as LASER_SIGNAL_FAIL
from magrehab.contracts.device import LASER_VALID as LASER_VALID
from magrehab.contracts.device import REJECT_STOP_LATCHED as REJECT_STOP_LATCHED
from magrehab.contracts.device import REJECT_VELOCITY_NOT_FINITE as REJECT_VELOCITY_NOT_FINITE

PROTOCOL_VERSION = 1
"""Sent in byte 1 of every packet; a packet with any other version is counted as a bad frame."""

DELIMITER = b"\x00"
MAX_FRAME_LEN = 256
"""Longest COBS-encoded frame (delimiter excluded) the decoder buffers; longer runs are discarded.

The largest packet of version 1 (SAMPLE) encodes to 36 bytes, so this leaves room for later versions
while bounding the decoder's memory whatever arrives on the line.
"""

CRC_INIT = 0xFFFF
"""CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, xorout 0; check value 0x29B1."""

# Packet type bytes; bit 7 set = host → device.
TYPE_SAMPLE = 0x01
TYPE_EVENT = 0x02
TYPE_HELLO = 0x03
TYPE_COMMAND = 0x81
TYPE_RESET = 0x82



class Sample(msgspec.Struct, frozen=True):
    """Device → host, once per sample period: the firmware's sensors and state at device_time_us."""

    device_time_us: int
    seq: int
    encoder_counts: int
    laser_range_mm: int
    laser_status: int
    laser_seq: int
    interrupters: int
    motor_force_n: float
    flags: int
    command_seq: int


class Event(msgspec.Struct, frozen=True):
    """Device → host, when something happens (end stop, timeout stop, reset, rejected command)."""

    device_time_us: int
    code: int
    arg0: int
    arg1: int


class Hello(msgspec.Struct, frozen=True):
    """Device → host at boot and after each RESET: who the firmware is and how it is configured."""

    device_time_us: int
    protocol_version: int
    firmware_major: int
    firmware_minor: int
    firmware_patch: int
    sample_rate_hz: int
    command_timeout_ms: int
    counts_per_rev: int


class Command(msgspec.Struct, frozen=True):
    """Host → device: the velocity set-point; also the heartbeat that keeps the motor enabled."""

    seq: int
    velocity_mps: float
    enable: bool


class Reset(msgspec.Struct, frozen=True):
    """Host → device: clear a latched end-stop or timeout stop."""

    seq: int


Message = Sample | Event | Hello | Command | Reset


class ProtocolError(ValueError):
    """A packet that cannot be decoded, or a message that cannot be encoded."""


class CrcError(ProtocolError):
    """The packet's CRC does not match its bytes: corruption on the line."""


class BadFrameError(ProtocolError):
    """A frame that is intact (or not even COBS) but not a packet this host understands."""


class CobsError(BadFrameError):
    """The frame is not valid COBS."""


class LengthError(BadFrameError):
    """The packet is too short, or its length does not match its type's layout."""


class VersionError(BadFrameError):
    """The packet's protocol version is not PROTOCOL_VERSION."""

    def __init__(self, version: int) -> None:
        super().__init__(f"protocol version {version}, expected {PROTOCOL_VERSION}")
        self.version = version


class UnknownTypeError(BadFrameError):
    """The packet's type byte is not one of the TYPE_* values."""


class PayloadError(BadFrameError):
    """A field holds a value its layout forbids (e.g. COMMAND.enable not 0 or 1)."""


class EncodeError(ProtocolError):
    """A message field does not fit its wire type (out of range, or a non-finite command velocity)."""


_CRC = struct.Struct("<H")
_CRC_LEN = _CRC.size
_HEADER_LEN = 2


@dataclass(frozen=True)
class _Layout:
    """How one message class maps to bytes: its type byte, header+payload struct and field order."""

    type_byte: int
    cls: type
    body: struct.Struct
    fields: Callable[[Any], tuple]

    @property
    def packet_len(self) -> int:
        return self.body.size + _CRC_LEN


def _layout(type_byte: int, cls: type, payload_fmt: str,
            fields: Callable[[Any], tuple] | None = None) -> _Layout:
    names = cls.__struct_fields__
    if fields is not None:
        getter = fields
    elif len(names) == 1:  # attrgetter of one name returns the value, not a tuple
        one = attrgetter(names[0])
        getter = lambda msg: (one(msg),)  # noqa: E731
    else:
        getter = attrgetter(*names)
    return _Layout(type_byte, cls, struct.Struct("<BB" + payload_fmt), getter)


def _command_fields(msg: Command) -> tuple:
    """COMMAND fields with ``enable`` as exactly 0 or 1, the only bytes the firmware accepts."""
    return msg.seq, msg.velocity_mps, 1 if msg.enable else 0


_LAYOUTS = (
    _layout(TYPE_SAMPLE, Sample, "QIiHBBBfHI"),
    _layout(TYPE_EVENT, Event, "QBii"),
    _layout(TYPE_HELLO, Hello, "QBBBBHHI"),
    _layout(TYPE_COMMAND, Command, "IfB", _command_fields),
    _layout(TYPE_RESET, Reset, "I"),
)
_BY_CLASS = {lay.cls: lay for lay in _LAYOUTS}
_BY_TYPE = {lay.type_byte: lay for lay in _LAYOUTS}

PACKET_LEN = {lay.cls: lay.packet_len for lay in _LAYOUTS}
"""Unframed packet length in bytes (header + payload + CRC) per message class."""


def encode_packet(msg: Message) -> bytes:
    """The unframed packet (header, payload, CRC) for ``msg``; ``encode`` adds COBS and the delimiter."""
    lay = _BY_CLASS.get(type(msg))
    if lay is None:
        raise TypeError(f"not a protocol message: {type(msg).__name__}")
    if lay.cls is Command and not math.isfinite(msg.velocity_mps):
        raise EncodeError(f"Command.velocity_mps must be finite, got {msg.velocity_mps!r}")
    try:
        body = lay.body.pack(lay.type_byte, PROTOCOL_VERSION, *lay.fields(msg))
    except (struct.error, OverflowError, TypeError) as exc:
        raise EncodeError(f"{lay.cls.__name__}: a field does not fit its wire type ({exc})") from None
    return body + _CRC.pack(binascii.crc_hqx(body, CRC_INIT))


def encode(msg: Message) -> bytes:
    """The complete frame for ``msg``: COBS(packet) followed by the 0x00 delimiter."""
    return cobs.encode(encode_packet(msg)) + DELIMITER


def decode_packet(raw_unframed: bytes) -> Message:
    """Decode one COBS-decoded packet; raises a ``ProtocolError`` subclass if it is not a valid one.

    Checks run in the order CRC → version → type → length, so corruption is always a ``CrcError`` and
    only intact packets are judged on their content.
    """
    n = len(raw_unframed)
    if n < _HEADER_LEN + _CRC_LEN:
        raise LengthError(f"packet of {n} bytes is shorter than header + CRC")
    (crc,) = _CRC.unpack_from(raw_unframed, n - _CRC_LEN)
    if binascii.crc_hqx(raw_unframed[:-_CRC_LEN], CRC_INIT) != crc:
        raise CrcError("CRC mismatch")
    if raw_unframed[1] != PROTOCOL_VERSION:
        raise VersionError(raw_unframed[1])
    lay = _BY_TYPE.get(raw_unframed[0])
    if lay is None:
        raise UnknownTypeError(f"unknown packet type 0x{raw_unframed[0]:02x}")
    if n != lay.packet_len:
        raise LengthError(f"{lay.cls.__name__} packet of {n} bytes, expected {lay.packet_len}")
    values = lay.body.unpack_from(raw_unframed)[_HEADER_LEN:]
    if lay.cls is Command:
        if values[2] > 1:
            raise PayloadError(f"Command.enable byte {values[2]}, expected 0 or 1")
        return Command(values[0], values[1], values[2] == 1)
    return lay.cls(*values)


@dataclass
class DecoderStats:
    """What ``FrameDecoder`` has seen; counts are independent of how the stream was chunked.

    ``bad_frames`` covers COBS failures, wrong lengths, unknown types and wrong versions;
    ``overflows`` frames longer than MAX_FRAME_LEN; ``bytes_discarded`` the encoded bytes of every
    rejected frame (delimiters excluded); ``resyncs`` how many times a good frame followed a loss,
    i.e. the number of loss episodes the decoder recovered from; ``last_bad_version`` the last
    unknown protocol version seen (-1 if none), to say "the firmware speaks version N".
    """

    frames_ok: int = 0
    crc_errors: int = 0
    bad_frames: int = 0
    overflows: int = 0
    bytes_discarded: int = 0
    resyncs: int = 0
    last_bad_version: int = -1


class FrameDecoder:
    """Splits a byte stream on 0x00 into frames and decodes them; never raises on any byte input.

    Partial frames are buffered across ``feed`` calls. Bytes before the first delimiter may be the tail
    of a frame that started before we listened, so they are decoded like any frame and simply fail
    (counted) if incomplete. A frame is recoverable only if the byte before it was a delimiter.
    """

    def __init__(self) -> None:
        self.stats = DecoderStats()
        self._buf = b""
        self._discarding = False  # inside an oversized frame: drop bytes until the next delimiter
        self._lost = False  # a frame was rejected since the last good one

    def feed(self, data: bytes) -> list[Message]:
        """Decode every frame completed by ``data`` (any bytes-like object), in order."""
        out: list[Message] = []
        parts = bytes(data).split(DELIMITER)
        tail = parts.pop()
        stats = self.stats
        for i, part in enumerate(parts):
            if i == 0:
                if self._discarding:
                    stats.bytes_discarded += len(part)
                    self._discarding = False
                    continue
                if self._buf:
                    part = self._buf + part
                    self._buf = b""
            if not part:
                continue  # consecutive delimiters: an empty frame, allowed as line padding
            msg = self._decode_frame(part)
            if msg is not None:
                out.append(msg)
        if self._discarding:
            stats.bytes_discarded += len(tail)
        elif tail:
            buf = self._buf + tail if self._buf else tail
            if len(buf) > MAX_FRAME_LEN:
                self._overflow(len(buf))
                self._buf = b""
                self._discarding = True
            else:
                self._buf = buf
        return out

    def _overflow(self, n_bytes: int) -> None:
        self.stats.overflows += 1
        self.stats.bytes_discarded += n_bytes
        self._lost = True

    def _decode_frame(self, frame: bytes) -> Message | None:
        """One complete frame (no delimiter) → message, or None after counting why it was rejected."""
        stats = self.stats
        if len(frame) > MAX_FRAME_LEN:
            self._overflow(len(frame))
            return None
        try:
            msg = decode_packet(cobs.decode(frame))
        except CrcError:
            stats.crc_errors += 1
        except VersionError as exc:
            stats.bad_frames += 1
            stats.last_bad_version = exc.version
        except Exception:  # cobs.DecodeError, BadFrameError, or anything unforeseen: never raise
            stats.bad_frames += 1
        else:
            stats.frames_ok += 1
            if self._lost:
                stats.resyncs += 1
                self._lost = False
            return msg
        stats.bytes_discarded += len(frame)
        self._lost = True
        return None
