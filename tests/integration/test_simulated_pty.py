"""The simulated platform end to end: a real `magrehab sim` subprocess, a real pty, pyserial on the host side.

Frames are decoded with magrehab.drivers.protocol.FrameDecoder (another test decodes them independently).
"""

from __future__ import annotations

import itertools
import signal
import subprocess
import time
from pathlib import Path

import pytest
import serial
from magrehab.contracts.config import load_platform
from magrehab.drivers.protocol import (
    EVENT_END_STOP_HIT,
    EVENT_RESET_DONE,
    EVENT_TIMEOUT_STOP,
    FLAG_END_STOP_LATCHED,
    FLAG_MOTOR_ENABLED,
    FLAG_TIMEOUT_STOP,
    Command,
    Event,
    FrameDecoder,
    Hello,
    Reset,
    Sample,
    encode,
)

ROOT = Path(__file__).resolve().parents[2]
MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
COMMAND_PERIOD_S = 0.02  # 50 Hz, like the supervisor
LONG_RUN_S = 60.0
RATE_HZ = 1000
STOP_MARGIN_S = 0.05
END_STOP_BUDGET_S = 0.1  # the drive's velocity loop needs ~50 ms to stop the coupled pair from top speed
STILL_WINDOW_US = 50_000  # "stopped": the encoder moves at most one count over 50 ms
READ_POLL_S = 0.002
UNREAD_S = 3.0


class SimUnderTest:
    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen([str(MAGREHAB), "sim", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        assert line.startswith("magrehab-sim: device /dev/"), line
        self.port = serial.Serial(line.split("device ", 1)[1].strip(), 1_000_000, timeout=0)
        self.decoder = FrameDecoder()
        self.msgs: list = []
        self.seq = 0

    def command(self, v: float, enable: bool = True) -> int:
        self.seq += 1
        self.port.write(encode(Command(self.seq, v, enable)))
        return self.seq

    def reset(self) -> None:
        self.seq += 1
        self.port.write(encode(Reset(self.seq)))

    def pump(self, seconds: float, velocity=None) -> list:
        """Read for ``seconds`` (wall), sending ``velocity(last_sample)`` at 50 Hz if given."""
        new: list = []
        end = time.monotonic() + seconds
        next_cmd = time.monotonic()
        while time.monotonic() < end:
            if velocity is not None and time.monotonic() >= next_cmd:
                last = next((m for m in reversed(new or self.msgs) if isinstance(m, Sample)), None)
                self.command(velocity(last))
                next_cmd += COMMAND_PERIOD_S
            data = self.port.read(self.port.in_waiting or 1)
            if data:
                new.extend(self.decoder.feed(data))
            else:
                time.sleep(READ_POLL_S)
        self.msgs.extend(new)
        return new

    def close(self) -> str:
        self.port.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        _, err = self.proc.communicate(timeout=10)
        assert self.proc.returncode == 0, err
        return err


def samples(msgs) -> list[Sample]:
    return [m for m in msgs if isinstance(m, Sample)]


def events(msgs, code) -> list[Event]:
    return [m for m in msgs if isinstance(m, Event) and m.code == code]


def _stopped_at_us(ss: list[Sample], after_us: int) -> int | None:
    """Device time from which the encoder stays within one count for STILL_WINDOW_US."""
    ss = [s for s in ss if s.device_time_us >= after_us]
    for i, s in enumerate(ss):
        window = [w.encoder_counts for w in ss[i:] if w.device_time_us <= s.device_time_us + STILL_WINDOW_US]
        if ss[-1].device_time_us < s.device_time_us + STILL_WINDOW_US:
            return None
        if max(window) - min(window) <= 1:
            return s.device_time_us
    return None


@pytest.mark.integration
def test_1khz_for_60s_no_gap_then_timeout_stop() -> None:
    params = load_platform()
    speed = params.rpm_to_mps(15.0)
    m_per_count = params.encoder_m_per_count
    direction = [1.0]

    def back_and_forth(last: Sample | None) -> float:
        if last is not None:
            x1 = last.encoder_counts * m_per_count
            if x1 > 0.45:
                direction[0] = -1.0
            elif x1 < 0.25:
                direction[0] = 1.0
        return direction[0] * speed

    sim = SimUnderTest("--rate", str(RATE_HZ))
    try:
        sim.pump(LONG_RUN_S, back_and_forth)
        ss = samples(sim.msgs)
        seqs = [s.seq for s in ss]
        gaps = sum(1 for a, b in itertools.pairwise(seqs) if b != a + 1)
        span_s = (ss[-1].device_time_us - ss[0].device_time_us) / 1e6
        print(f"\n{len(ss)} samples over {span_s:.2f} s device time, {gaps} gaps, "
              f"decoder {sim.decoder.stats}")
        assert gaps == 0
        assert len(ss) == pytest.approx(LONG_RUN_S * RATE_HZ, rel=0.02)
        assert span_s == pytest.approx(LONG_RUN_S, rel=0.02)
        assert sim.decoder.stats.crc_errors == 0 and sim.decoder.stats.bad_frames == 0
        assert all(b.device_time_us - a.device_time_us == 1000 for a, b in itertools.pairwise(ss))
        assert ss[-1].flags & FLAG_MOTOR_ENABLED
        assert max(s.encoder_counts for s in ss) * m_per_count > 0.44  # it really went back and forth
        # Stop commanding: the firmware's timeout stops the motor.
        last_seq = sim.seq
        tail = sim.pump(1.0)
        ts = samples(tail)
        cmd_us = next(s.device_time_us for s in ss + ts if s.command_seq == last_seq)
        ev = events(tail, EVENT_TIMEOUT_STOP)
        assert len(ev) == 1
        stop_us = _stopped_at_us(ts, cmd_us)
        assert stop_us is not None
        budget_us = (params.firmware.command_timeout_s + STOP_MARGIN_S) * 1e6
        print(f"timeout event {(ev[0].device_time_us - cmd_us) / 1e3:.1f} ms and encoder still "
              f"{(stop_us - cmd_us) / 1e3:.1f} ms after the last command")
        assert stop_us - cmd_us <= budget_us
        assert ev[0].device_time_us - cmd_us <= budget_us
        assert ts[-1].flags & FLAG_TIMEOUT_STOP and not ts[-1].flags & FLAG_MOTOR_ENABLED
    finally:
        sim.close()


@pytest.mark.integration
def test_a_host_that_opens_the_port_late_reads_fresh_frames_not_a_backlog() -> None:
    """Nobody reads the port for 3 s of 1 kHz samples (a driver restarted late): opening it (pyserial flushes the
    input) drops what waited in the device too, so the host reads fresh frames — not seconds of history in one
    burst (a restarted isolated driver used to replay 11 s of them and latch ``estimates_stale``)."""
    proc = subprocess.Popen([str(MAGREHAB), "sim", "--rate", str(RATE_HZ)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("magrehab-sim: device /dev/"), line
        time.sleep(UNREAD_S)  # ~3000 frames: more than the pty's buffer and the device's queue hold together
        port = serial.Serial(line.split("device ", 1)[1].strip(), 1_000_000, timeout=0)  # open flushes the pty
        decoder, got = FrameDecoder(), []
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            data = port.read(port.in_waiting or 1)
            got += samples(decoder.feed(data)) if data else []
            if not data:
                time.sleep(READ_POLL_S)
        port.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    assert got, err
    # Kept, the backlog would start right after what the pty's buffer held (~540 frames) and the flush dropped.
    assert got[0].seq >= (UNREAD_S - 1.0) * RATE_HZ, (got[0].seq, err)
    assert [s.seq for s in got] == list(range(got[0].seq, got[0].seq + len(got)))  # then every frame
    assert "frames dropped unread" in err and " 0 frames dropped unread" not in err, err


@pytest.mark.integration
def test_end_stop_stops_and_latches_over_the_pty() -> None:
    params = load_platform()
    sim = SimUnderTest("--rate", "200")
    try:
        out = sim.pump(6.0, lambda _last: -params.motor.max_speed_mps)
        hit = events(out, EVENT_END_STOP_HIT)
        assert len(hit) == 1 and hit[0].arg0 == 0
        ss = samples(out)
        after = [s for s in ss if s.device_time_us > hit[0].device_time_us]
        assert after and all(s.flags & FLAG_END_STOP_LATCHED for s in after)
        stop_us = _stopped_at_us(ss, hit[0].device_time_us)
        assert stop_us is not None and stop_us - hit[0].device_time_us < END_STOP_BUDGET_S * 1e6
        lo = params.rail.end_stops_m[0]
        assert abs(after[-1].encoder_counts * params.encoder_m_per_count - lo) < params.rail.interrupter_half_width_m
        assert after[-1].interrupters & 1
        # Latched: commands to move away are refused too, until RESET.
        out = sim.pump(0.5, lambda _last: 0.02)
        assert samples(out)[-1].flags & FLAG_END_STOP_LATCHED
        sim.reset()
        out = sim.pump(0.3)
        assert events(out, EVENT_RESET_DONE) and any(isinstance(m, Hello) for m in out)
        assert not samples(out)[-1].flags & FLAG_END_STOP_LATCHED
        x_before = samples(out)[-1].encoder_counts
        out = sim.pump(1.0, lambda _last: 0.02)
        assert samples(out)[-1].encoder_counts * params.encoder_m_per_count > \
            x_before * params.encoder_m_per_count + 0.01
    finally:
        sim.close()


@pytest.mark.integration
def test_truth_file_and_duration(tmp_path: Path) -> None:
    import json

    truth = tmp_path / "truth.jsonl"
    proc = subprocess.run([str(MAGREHAB), "sim", "--rate", "500", "--duration", "1.5", "--truth", str(truth),
                           "--scenario", str(ROOT / "scenarios" / "nominal.toml")],
                          capture_output=True, text=True, timeout=20)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("magrehab-sim: device /dev/")
    lines = truth.read_text().splitlines()
    assert len(lines) == 750
    rec = json.loads(lines[-1])
    assert rec["device_time_us"] == 1_500_000 and rec["seq"] == 749
    assert set(rec) >= {"x1_m", "v1_mps", "x2_m", "v2_mps", "hand_force_n", "motor_force_n", "laser_blocked"}


def _cli(*args: str, timeout: float = 20) -> subprocess.CompletedProcess:
    return subprocess.run([str(MAGREHAB), *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize(("args", "expected"), [
    (("sim", "--rate", "0"), "--rate: expected"),
    (("sim", "--rate", "5000"), "--rate: expected"),
    (("sim", "--rate", "abc"), "--rate"),
    (("sim", "--command-timeout", "-1"), "--command-timeout: expected"),
    (("sim", "--duration", "0"), "--duration: expected"),
    (("sim", "--scenario", "/nonexistent/s.toml"), "scenario file not found"),
    (("sim", "--link", "/nonexistent/dir/port"), "--link /nonexistent/dir/port: cannot make the pty symlink"),
    (("sim", "--link", "/proc/magrehab-port"), "--link /proc/magrehab-port: cannot make the pty symlink"),
])
def test_bad_flags_one_line_exit_2(args, expected) -> None:
    r = _cli(*args)
    assert r.returncode == 2, r
    assert expected in r.stderr and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert "magrehab-sim: device" not in r.stdout


@pytest.mark.parametrize(("text", "expected"), [
    ('name = "x"\nseed = [', "invalid TOML"),
    ('name = "x"\nseed = 1\nbogus = 2', "bogus: unknown key"),
    ('name = "x"\nseed = 1\n[plant]\nKd = 9', "plant.Kd: expected a value in [0.5, 1.5]"),
])
def test_bad_scenario_one_line_exit_2(tmp_path: Path, text: str, expected: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    r = _cli("sim", "--scenario", str(p))
    assert r.returncode == 2
    assert expected in r.stderr and str(p) in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
