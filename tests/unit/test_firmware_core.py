"""The firmware's C core: its own C tests, the shared vectors from Python, and proof the simulator runs it.

firmware/test_vectors.txt holds frames as hex with their decoded meaning, and byte-exact exchanges (host
bytes in, ticks, device bytes out). firmware/tests/test_core.c runs them in C; here the host codec
(magrehab.drivers.protocol) decodes and re-encodes every frame, and the C core loaded by ctypes replays
every exchange.
"""

from __future__ import annotations

import dataclasses
import shutil
import struct
import subprocess
from pathlib import Path

import pytest
from magrehab.drivers import protocol as p
from magrehab.drivers.sim.firmware import SimulatedFirmware
from magrehab.drivers.sim.firmware_core import firmware_dir, load_library

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"
VECTORS = FIRMWARE / "test_vectors.txt"


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


def _vectors(kind: str) -> list[list[str]]:
    rows = [line.split() for line in VECTORS.read_text().splitlines() if line and not line.startswith("#")]
    return [row[1:] for row in rows if row[0] == kind]


def test_the_c_unit_tests_pass(tmp_path: Path) -> None:
    """`make -C firmware test`: the core's C tests (vectors and reflexes), built with the host compiler."""
    if shutil.which("make") is None or shutil.which("cc") is None:
        pytest.fail("make and a C compiler are needed to build the firmware core")
    r = subprocess.run(["make", "-s", "-C", str(FIRMWARE), "test", f"BUILD={tmp_path}"], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0 and " 0 failures" in r.stdout, r.stdout + r.stderr


def test_the_package_ships_the_c_sources() -> None:
    assert (firmware_dir() / "core" / "fw_core.c").is_file() and (firmware_dir() / "config.h").is_file()


def test_crc_vector() -> None:
    [[text, crc]] = _vectors("crc")
    assert p.binascii.crc_hqx(text.encode(), p.CRC_INIT) == int(crc, 16)


@pytest.mark.parametrize("vec", _vectors("frame"), ids=lambda v: v[0])
def test_frame_vectors_with_the_host_codec(vec: list[str]) -> None:
    _name, expect, hex_frame, *fields = vec
    frame = bytes.fromhex(hex_frame)
    dec = p.FrameDecoder()
    msgs = dec.feed(frame)
    if expect == "crc":
        assert not msgs and dec.stats.crc_errors == 1
        return
    if expect == "bad":
        assert not msgs and dec.stats.bad_frames == 1
        return
    [msg] = msgs
    meaning = dict(f.split("=", 1) for f in fields)
    assert p.encode_packet(msg)[0] == int(meaning.pop("type"), 16)
    for key, text in meaning.items():
        value = getattr(msg, key)
        want = _f32(float(text)) if isinstance(value, float) else int(text)
        assert (_f32(value) if isinstance(value, float) else int(value)) == want, key
    assert p.encode(msg) == frame


@pytest.mark.parametrize("vec", _vectors("exchange"), ids=lambda v: v[0])
def test_exchange_vectors_with_the_c_core(vec: list[str]) -> None:
    """Byte-exact: what the C core (through ctypes) sends for the vector's input."""
    _name, rx, ticks, tx = vec
    lib = load_library()
    core = lib.new_core(lib.default_config())
    core.take_tx()  # the boot HELLO
    got = bytearray()
    if rx != "-":
        core.receive(bytes.fromhex(rx))
    got += core.take_tx()
    for _ in range(int(ticks)):
        if core.tick(0, 0, 0, 0, False, 0.0):
            got += core.take_tx()
    assert got.hex() == ("" if tx == "-" else tx)


def _timeout_event_after_last_command(fw: SimulatedFirmware) -> tuple[p.Hello, p.Event, int]:
    out = fw.tick()
    hello = next(m for m in out if isinstance(m, p.Hello))
    for seq in range(1, 6):
        fw.handle(p.Command(seq, 0.06, True))
        last_us = fw.now_us
        for _ in range(20):
            out += fw.tick()
    for _ in range(400):
        out += fw.tick()
    [ev] = [m for m in out if isinstance(m, p.Event) and m.code == p.EVENT_TIMEOUT_STOP]
    return hello, ev, ev.device_time_us - last_us


def test_the_simulators_reflexes_are_the_c_cores(params) -> None:
    """Rebuild the core with other compiled ceilings (config.h, -D): the Python simulator's behaviour follows."""
    assert params.firmware.command_timeout_s == 0.25 and params.motor.max_speed_mps == 0.088
    fw = SimulatedFirmware(params)
    hello, _, stop_after_us = _timeout_event_after_last_command(fw)
    assert hello.command_timeout_ms == 250 and 250_000 < stop_after_us <= 251_000
    assert fw.status().max_speed_mps == pytest.approx(0.088)

    lib = load_library({"FW_COMMAND_TIMEOUT_MAX_MS": "100u", "FW_MAX_SPEED_MPS": "0.05f"})
    fw = SimulatedFirmware(params, library=lib)
    fw.handle(p.Command(1, 0.06, True))
    for _ in range(5):
        fw.tick()
    assert fw.target_mps == pytest.approx(0.05)
    fw = SimulatedFirmware(params, library=lib)
    hello, ev, stop_after_us = _timeout_event_after_last_command(fw)
    assert hello.command_timeout_ms == 100 and 100_000 < stop_after_us <= 101_000 and ev.arg0 == 101
    assert lib.path != load_library().path


def test_rejected_commands_do_not_keep_the_motor_alive(params) -> None:
    """docs/protocol.md §7: a NaN COMMAND is refused and is no heartbeat, so the timeout still stops."""
    fast = dataclasses.replace(params, firmware=dataclasses.replace(params.firmware, sample_rate_hz=1000.0))
    fw = SimulatedFirmware(fast)
    fw.handle(p.Command(1, 0.02, True))
    out = []
    for i in range(400):
        if i % 20 == 0:
            fw.handle(p.Command(2 + i, float("nan"), True))
        out += fw.tick()
    rejected = [m for m in out if isinstance(m, p.Event) and m.code == p.EVENT_COMMAND_REJECTED]
    assert rejected and {e.arg0 for e in rejected} == {p.REJECT_VELOCITY_NOT_FINITE}
    assert [m for m in out if isinstance(m, p.Event) and m.code == p.EVENT_TIMEOUT_STOP]
    assert fw.timeout_stop and fw.command_seq == 1
