"""Firmware in the loop: the AVR build (firmware/build/magrehab.elf) under simavr, over a real pty.

firmware/sim/fw_sim runs the ELF on simavr's ATmega2560 with UART0 bridged to a pseudo-terminal and a
kinematic plant (the slider follows the drive's step pulses, the encoder, interrupters and a VL53L0X model
follow the slider). This test speaks the protocol to it with pyserial: HELLO, the SAMPLE stream, COMMAND,
the timeout stop, RESET and the end-stop latch, and decodes the stream with both the driver's codec and the
independent decoder written from docs/protocol.md.

It needs gcc-avr, avr-libc and libsimavr-dev (`make firmware-toolchain`; CI installs them). Missing, it
fails; set MAGREHAB_ALLOW_NO_AVR=1 to skip it on a machine without them.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import serial
from magrehab.drivers.protocol import (
    EVENT_COMMAND_REJECTED,
    EVENT_END_STOP_HIT,
    EVENT_RESET_DONE,
    EVENT_TIMEOUT_STOP,
    FLAG_COMMAND_CLAMPED,
    FLAG_END_STOP_LATCHED,
    FLAG_MOTOR_ENABLED,
    FLAG_SIMULATED,
    FLAG_TIMEOUT_STOP,
    LASER_VALID,
    REJECT_STOP_LATCHED,
    Command,
    Event,
    FrameDecoder,
    Hello,
    Reset,
    Sample,
    encode,
)
from unit.test_protocol_independent import doc_decode

ROOT = Path(__file__).resolve().parents[2]
FIRMWARE = ROOT / "firmware"
ELF = FIRMWARE / "build" / "magrehab.elf"
FW_SIM = FIRMWARE / "build" / "fw_sim"
COMMAND_PERIOD_S = 0.02
START_M = 0.045  # 2.5 cm above the low-end interrupter (0.02 m), so the end stop is reached in ~1 s
M_PER_COUNT = 0.088 / 2400
LASER_POSITION_M = -0.05
TIMEOUT_US = 250_000
TICK_US = 1000

pytestmark = pytest.mark.integration


def _toolchain_missing() -> str | None:
    missing = [tool for tool in ("avr-gcc", "make", "cc") if shutil.which(tool) is None]
    if not Path("/usr/include/simavr/sim_avr.h").exists():
        missing.append("libsimavr-dev")
    return ", ".join(missing) or None


@pytest.fixture(scope="module")
def fw_sim_built() -> Path:
    missing = _toolchain_missing()
    if missing:
        if os.environ.get("MAGREHAB_ALLOW_NO_AVR") == "1":
            pytest.skip(f"AVR toolchain missing ({missing}); MAGREHAB_ALLOW_NO_AVR=1")
        pytest.fail(f"AVR toolchain missing ({missing}): run `make firmware-toolchain` "
                    "(or set MAGREHAB_ALLOW_NO_AVR=1 to skip)")
    r = subprocess.run(["make", "-s", "-C", str(FIRMWARE), "all", "sim"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return FW_SIM


class AvrUnderTest:
    """fw_sim running the ELF; the test is the host on the other end of its pty."""

    def __init__(self, fw_sim: Path, *args: str) -> None:
        self.proc = subprocess.Popen([str(fw_sim), str(ELF), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        for _ in range(10):  # simavr prints its own "Loaded ..." lines first
            line = self.proc.stdout.readline()
            if line.startswith("fw_sim: device "):
                break
        else:
            raise AssertionError(f"no device line from fw_sim: {self.proc.stderr.read()}")
        self.port = serial.Serial(line.split("device ", 1)[1].strip(), 1_000_000, timeout=0)
        self.decoder = FrameDecoder()
        self.raw = bytearray()
        self.msgs: list = []
        self.seq = 0

    def command(self, v: float, enable: bool = True) -> int:
        self.seq += 1
        self.port.write(encode(Command(self.seq, v, enable)))
        return self.seq

    def reset(self) -> int:
        self.seq += 1
        self.port.write(encode(Reset(self.seq)))
        return self.seq

    def pump(self, seconds: float, velocity: float | None = None) -> list:
        """Read for ``seconds`` (wall; fw_sim is paced to it), commanding ``velocity`` at 50 Hz if given."""
        new: list = []
        end = time.monotonic() + seconds
        next_cmd = time.monotonic()
        while time.monotonic() < end:
            if velocity is not None and time.monotonic() >= next_cmd:
                self.command(velocity)
                next_cmd += COMMAND_PERIOD_S
            data = self.port.read(self.port.in_waiting or 1)
            if data:
                self.raw += data
                new.extend(self.decoder.feed(data))
            else:
                time.sleep(0.002)
        self.msgs.extend(new)
        return new

    def close(self) -> dict:
        self.port.close()
        self.proc.terminate()
        out, _ = self.proc.communicate(timeout=10)
        lines = [ln for ln in out.splitlines() if ln.startswith("{")]
        return json.loads(lines[-1]) if lines else {}


def samples(msgs: list) -> list[Sample]:
    return [m for m in msgs if isinstance(m, Sample)]


def events(msgs: list, code: int) -> list[Event]:
    return [m for m in msgs if isinstance(m, Event) and m.code == code]


def x_m(s: Sample) -> float:
    """The slider's position: counts from the boot position (FW_ENCODER_BOOT_COUNTS = home) plus where it was."""
    return START_M + (s.encoder_counts - 9545) * M_PER_COUNT


def test_protocol_round_trip_against_the_avr_build(fw_sim_built: Path) -> None:
    avr = AvrUnderTest(fw_sim_built, "--start-m", str(START_M))
    try:
        # Boot: HELLO, then SAMPLEs at 200 Hz, 5 ms apart, consecutive seqs; the laser ranges.
        out = avr.pump(0.6)
        hello = [m for m in out if isinstance(m, Hello)]
        if not hello:
            # The boot HELLO went out before we opened the pty, and pyserial's open flushes the input (tcflush):
            # a host that opened the port late asks for it with a RESET (docs/protocol.md, HELLO).
            avr.reset()
            out = avr.pump(0.6)
            hello = [m for m in out if isinstance(m, Hello)]
        assert hello and hello[0] == Hello(hello[0].device_time_us, 1, 0, 2, 0, 200, 250, 2400), hello
        ss = samples(out)
        assert len(ss) >= 60, len(ss)
        assert [s.seq for s in ss] == list(range(ss[0].seq, ss[0].seq + len(ss)))
        assert {b.device_time_us - a.device_time_us for a, b in itertools.pairwise(ss)} == {5000}
        assert not any(s.flags & (FLAG_MOTOR_ENABLED | FLAG_SIMULATED) for s in ss)
        assert ss[-1].laser_status == LASER_VALID and ss[-1].laser_seq != ss[0].laser_seq
        assert abs(ss[-1].laser_range_mm - (START_M - LASER_POSITION_M) * 1000) <= 1

        # COMMAND: enabled, applied (command_seq echoed), slewed (clamped while ramping), and the slider moves.
        x0 = x_m(ss[-1])
        out = avr.pump(0.6, 0.02)
        ss = samples(out)
        assert ss[-1].flags & FLAG_MOTOR_ENABLED and ss[-1].command_seq > 0
        assert any(s.flags & FLAG_COMMAND_CLAMPED for s in ss[:4])
        assert not ss[-1].flags & FLAG_COMMAND_CLAMPED
        assert x_m(ss[-1]) > x0 + 0.005, (x0, x_m(ss[-1]))

        # Silence: the timeout stop, once, 250 ms + at most a tick after the last applied COMMAND; latched.
        last_seq = avr.seq
        out = avr.pump(0.6)
        ev = events(out, EVENT_TIMEOUT_STOP)
        assert len(ev) == 1 and ev[0].arg1 == last_seq
        cmd_us = next(s.device_time_us for s in samples(avr.msgs) if s.command_seq == last_seq)
        assert TIMEOUT_US - 5000 < ev[0].device_time_us - cmd_us <= TIMEOUT_US + 5000 + TICK_US
        assert 250 <= ev[0].arg0 <= 251
        ss = samples(out)
        assert ss[-1].flags & FLAG_TIMEOUT_STOP and not ss[-1].flags & FLAG_MOTOR_ENABLED
        assert ss[-1].encoder_counts == ss[-5].encoder_counts  # standing still
        # Commands alone do not clear it: rejected (reason 2), still latched.
        out = avr.pump(0.2, 0.02)
        rej = events(out, EVENT_COMMAND_REJECTED)
        assert rej and all(e.arg0 == REJECT_STOP_LATCHED for e in rej)
        assert samples(out)[-1].flags & FLAG_TIMEOUT_STOP

        # RESET: HELLO then RESET_DONE (with its seq); the latch clears; the motor stays disabled.
        reset_seq = avr.reset()
        out = avr.pump(0.2)
        replies = [m for m in out if isinstance(m, Hello) or (isinstance(m, Event) and m.code == EVENT_RESET_DONE)]
        assert len(replies) == 2 and isinstance(replies[0], Hello) and replies[1].arg0 == reset_seq
        assert not samples(out)[-1].flags & (FLAG_TIMEOUT_STOP | FLAG_MOTOR_ENABLED)

        # End stop: down onto interrupter 0 → stopped at once, EVENT_END_STOP_HIT(0, counts), latched.
        out = avr.pump(2.5, -0.03)
        hit = events(out, EVENT_END_STOP_HIT)
        assert len(hit) == 1 and hit[0].arg0 == 0, hit
        after = [s for s in samples(out) if s.device_time_us > hit[0].device_time_us]
        assert after and all(s.flags & FLAG_END_STOP_LATCHED for s in after)
        assert after[-1].interrupters & 1 and abs(x_m(after[-1]) - 0.02) < 0.003
        assert after[-1].encoder_counts == after[0].encoder_counts  # stopped within the tick
        assert events(out, EVENT_COMMAND_REJECTED)
        # RESET with the stop still blocked: towards it refused (no motion, no new latch), away applied.
        avr.reset()
        out = avr.pump(0.4, -0.02)
        ss = samples(out)
        assert not ss[-1].flags & FLAG_END_STOP_LATCHED and not events(out, EVENT_END_STOP_HIT)
        assert ss[-1].encoder_counts == after[-1].encoder_counts and ss[-1].flags & FLAG_COMMAND_CLAMPED
        out = avr.pump(0.6, 0.02)
        assert x_m(samples(out)[-1]) > x_m(after[-1]) + 0.005

        # Nothing torn or corrupt on the line; the document's own decoder reads every frame too.
        st = avr.decoder.stats
        assert st.crc_errors == 0 and st.bad_frames == 0 and st.overflows == 0, st
        frames = bytes(avr.raw).split(b"\x00")[1:-1]
        decoded = [doc_decode(f + b"\x00") for f in frames if f]
        assert len(decoded) == len(avr.msgs) - (1 if avr.raw[:1] != b"\x00" else 0) or len(decoded) > 300
    finally:
        report = avr.close()
    assert report.get("cpu_state") not in (None, 7), report
    assert 0 < report["tick_cycles_max"] < 16_000_000 // 1000, report
