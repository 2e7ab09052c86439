"""Regenerate firmware/test_vectors.txt from the host codec and the behaviour docs/protocol.md specifies.

The frames are built by the Python codec (drivers.protocol); the expected replies of the ``exchange``
vectors are written out here by hand from docs/protocol.md §7 (they are not recorded from the C core), so
the C core is checked against the document, and both codecs against the same bytes.

    .venv/bin/python firmware/tests/gen_vectors.py > firmware/test_vectors.txt
"""

from __future__ import annotations

import binascii
import math
import struct

from cobs import cobs
from magrehab.drivers import protocol as p

# config.h defaults the exchange vectors boot with.
HELLO_BOOT = p.Hello(0, 1, 0, 2, 0, 200, 250, 2400)
F32 = struct.Struct("<f")


def f32(v: float) -> float:
    return F32.unpack(F32.pack(v))[0]


def fields(msg: p.Message) -> str:
    out = [f"type=0x{p.encode_packet(msg)[0]:02x}"]
    for name in msg.__struct_fields__:
        v = getattr(msg, name)
        out.append(f"{name}={int(v) if isinstance(v, bool) else (repr(f32(v)) if isinstance(v, float) else v)}")
    return " ".join(out)


def crc(data: bytes) -> bytes:
    return struct.pack("<H", binascii.crc_hqx(data, p.CRC_INIT))


def raw_command(seq: int, velocity_bits: int, enable: int) -> bytes:
    """A COMMAND the codec refuses to build (non-finite velocity, enable not 0/1)."""
    body = struct.pack("<BBIIB", p.TYPE_COMMAND, 1, seq, velocity_bits, enable)
    return cobs.encode(body + crc(body)) + b"\x00"


def frame(name: str, expect: str, data: bytes, msg: p.Message | None = None) -> str:
    return f"frame {name} {expect} {data.hex()}" + (f" {fields(msg)}" if msg is not None else "")


def exchange(name: str, rx: bytes, ticks: int, replies: list[p.Message]) -> str:
    tx = b"".join(p.encode(m) for m in replies)
    return f"exchange {name} {rx.hex() or '-'} {ticks} {tx.hex() or '-'}"


def idle_samples(first_tick: int, last_tick: int, flags: int, command_seq: int, start_seq: int = 0) -> list:
    """SAMPLEs at 200 Hz from ticks first..last with the exchange's all-zero inputs."""
    out, seq = [], start_seq
    for t in range(first_tick, last_tick + 1):
        if t % 5 == 0:
            out.append(p.Sample(t * 1000, seq, 0, 0, 0, 0, 0, 0.0, flags, command_seq))
            seq += 1
    return out


def main() -> None:
    lines = [
        "# magrehab protocol test vectors (docs/protocol.md), run by firmware/tests/test_core.c and",
        "# tests/test_firmware_vectors.py. Regenerate: .venv/bin/python firmware/tests/gen_vectors.py",
        "#",
        "# crc <ascii> <crc16 hex>",
        "# frame <name> <ok|crc|bad> <frame hex incl. 0x00> [field=value ...]   (ok: decoded meaning)",
        "# exchange <name> <rx hex|-> <ticks> <tx hex|->: a core booted with config.h defaults (its boot",
        "#   HELLO already read) receives rx, then runs <ticks> ticks with all-zero inputs; tx is exactly",
        "#   every byte it sends.",
        "crc 123456789 29b1",
    ]
    msgs = [
        ("sample_doc", p.Sample(1234567, 42, -1200, 385, 0, 7, 0b00100, 1.5,
                                p.FLAG_MOTOR_ENABLED | p.FLAG_SIMULATED, 41)),
        ("sample_extremes", p.Sample(2**64 - 1, 2**32 - 1, -(2**31), 65535, 255, 255, 0x1F, -0.1,
                                     p.FLAG_END_STOP_LATCHED | p.FLAG_TIMEOUT_STOP | p.FLAG_COMMAND_CLAMPED,
                                     2**32 - 1)),
        ("event_end_stop", p.Event(5000, p.EVENT_END_STOP_HIT, p.INTERRUPTER_LOW_END, 545)),
        ("event_timeout", p.Event(251000, p.EVENT_TIMEOUT_STOP, 251, 9)),
        ("event_rejected", p.Event(0, p.EVENT_COMMAND_REJECTED, p.REJECT_STOP_LATCHED, -1)),
        ("hello", HELLO_BOOT),
        ("command_move", p.Command(7, f32(0.022), True)),
        ("command_stop", p.Command(8, 0.0, False)),
        ("command_negative", p.Command(2**32 - 1, f32(-0.088), True)),
        ("reset_doc", p.Reset(1)),
        ("reset_zero", p.Reset(0)),
    ]
    lines += [frame(name, "ok", p.encode(m), m) for name, m in msgs]
    good = p.encode(p.Command(7, f32(0.022), True))
    corrupt = bytearray(good)
    corrupt[8] ^= 0x40  # a data byte of velocity_mps: still valid COBS
    version2 = bytearray(p.encode_packet(p.Reset(1)))
    version2[1] = 2
    version2[-2:] = struct.pack("<H", binascii.crc_hqx(bytes(version2[:-2]), p.CRC_INIT))
    lines += [
        frame("command_corrupt", "crc", bytes(corrupt)),
        frame("command_enable_2", "bad", raw_command(3, 0, 2)),
        frame("reset_version_2", "bad", cobs.encode(bytes(version2)) + b"\x00"),
        frame("unknown_type", "bad", cobs.encode(b"\x85\x01" + crc(b"\x85\x01")) + b"\x00"),
        frame("not_cobs", "bad", bytes([0x05, 0x81, 0x01, 0x00])),
        frame("too_short", "bad", bytes([0x02, 0x81, 0x00])),
    ]
    on = p.FLAG_MOTOR_ENABLED
    clamped = p.FLAG_COMMAND_CLAMPED
    nan = struct.unpack("<I", struct.pack("<f", math.nan))[0]
    # RESET: HELLO first, then RESET_DONE with the RESET's seq (§7).
    lines.append(exchange("reset_reply", p.encode(p.Reset(5)), 0, [HELLO_BOOT, p.Event(0, p.EVENT_RESET_DONE, 5, 0)]))
    # A non-finite velocity is rejected (reason 1) and echoes the seq; it is not applied (command_seq stays 0).
    lines.append(exchange("reject_nan", raw_command(2, nan, 1), 5,
                          [p.Event(0, p.EVENT_COMMAND_REJECTED, p.REJECT_VELOCITY_NOT_FINITE, 2),
                           *idle_samples(1, 5, 0, 0)]))
    # A bad frame gets no reply at all.
    lines.append(exchange("bad_frame_silent", raw_command(3, 0, 2) + bytes(corrupt), 0, []))
    # Enable at 0.02 m/s: the set-point ramps at 1 m/s² (0.001 m/s per tick), so the first 20 ticks are
    # slew-limited (FLAG_COMMAND_CLAMPED); the SAMPLE at tick 5 carries command_seq 1.
    lines.append(exchange("enable_ramp_clamped", p.encode(p.Command(1, f32(0.02), True)), 5,
                          idle_samples(1, 5, on | clamped, 1)))
    # Enabled at 0 m/s and then silent: the timeout stop fires at the first tick more than 250 ms after the
    # COMMAND (tick 251; arg0 = 251 ms, arg1 = the last applied COMMAND's seq) and latches.
    lines.append(exchange("timeout_stop", p.encode(p.Command(9, 0.0, True)), 255,
                          [*idle_samples(1, 250, on, 9),
                           p.Event(251000, p.EVENT_TIMEOUT_STOP, 251, 9),
                           *idle_samples(251, 255, p.FLAG_TIMEOUT_STOP, 9, start_seq=50)]))
    # Disabled: the timeout is not armed (no COMMAND ever, or a stop COMMAND): no stop event.
    lines.append(exchange("no_timeout_while_disabled", p.encode(p.Command(4, 0.0, False)), 300,
                          idle_samples(1, 300, 0, 4)))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
