"""``magrehab demo`` (what ``make run`` runs): the simulated platform driven over its real serial port.

It starts ``magrehab sim`` as a subprocess, opens the printed pty with pyserial like a host opens the
Arduino, sends a back-and-forth velocity trajectory (15 RPM between 0.25 and 0.45 m) at 50 Hz, decodes the
stream and shows a live status: device time, encoder x1, laser x2 and status, the offset as measured
(encoder − laser) beside the true one (from the simulator's ground-truth file — simulation only), motor
force, flags, sample rate, frame and error counts. Ctrl-C or ``--duration`` stops the motor, then the
simulator. This is a demonstration host, not the supervisor: it has no safety logic of its own.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

import serial
from magrehab.contracts.config import PlatformParams
from magrehab.contracts.errors import UserInputError
from magrehab.drivers.protocol import (
    FLAG_COMMAND_CLAMPED,
    FLAG_END_STOP_LATCHED,
    FLAG_MOTOR_ENABLED,
    FLAG_SIMULATED,
    FLAG_TIMEOUT_STOP,
    LASER_VALID,
    Command,
    Event,
    FrameDecoder,
    Hello,
    Sample,
    encode,
)
from magrehab.drivers.sim.simulated import DEVICE_LINE_PREFIX
from rich.console import Console
from rich.live import Live
from rich.table import Table

DEMO_SPEED_RPM = 15.0
DEMO_LOW_M = 0.25
DEMO_HIGH_M = 0.45
COMMAND_RATE_HZ = 50.0
"""Well above the firmware's 4 Hz heartbeat minimum (250 ms timeout), like a supervisor would send."""
DISPLAY_RATE_HZ = 10.0
RATE_WINDOW_S = 1.0  # sample rate averaged over the last second
SIM_START_TIMEOUT_S = 10.0
SIM_STOP_TIMEOUT_S = 3.0
MM_PER_M = 1000.0
FLAG_NAMES = ((FLAG_MOTOR_ENABLED, "enabled"), (FLAG_END_STOP_LATCHED, "END-STOP"),
              (FLAG_TIMEOUT_STOP, "TIMEOUT"), (FLAG_COMMAND_CLAMPED, "clamped"), (FLAG_SIMULATED, "sim"))


class BackAndForth:
    """Velocity command from the encoder position: constant speed, reversing at the two bounds."""

    def __init__(self, speed_mps: float, low_m: float, high_m: float) -> None:
        self.speed_mps, self.low_m, self.high_m = speed_mps, low_m, high_m
        self._direction = 1.0

    def velocity_mps(self, x1_m: float) -> float:
        if x1_m >= self.high_m:
            self._direction = -1.0
        elif x1_m <= self.low_m:
            self._direction = 1.0
        return self._direction * self.speed_mps


def flag_names(flags: int) -> str:
    return " ".join(name for bit, name in FLAG_NAMES if flags & bit) or "-"


class DemoStatus:
    """What the live table shows; fed with decoded messages and ground-truth lines."""

    def __init__(self, params: PlatformParams) -> None:
        self.params = params
        self.sample: Sample | None = None
        self.hello: Hello | None = None
        self.events: deque[str] = deque(maxlen=3)
        self.truth: dict | None = None
        self.gaps = 0
        self._arrivals: deque[float] = deque()

    def on_message(self, msg: object, wall_s: float) -> None:
        if isinstance(msg, Sample):
            if self.sample is not None and msg.seq != self.sample.seq + 1:
                self.gaps += 1
            self.sample = msg
            self._arrivals.append(wall_s)
            while self._arrivals and self._arrivals[0] < wall_s - RATE_WINDOW_S:
                self._arrivals.popleft()
        elif isinstance(msg, Hello):
            self.hello = msg
        elif isinstance(msg, Event):
            self.events.append(f"t={msg.device_time_us / 1e6:.3f} s code {msg.code} ({msg.arg0}, {msg.arg1})")

    @property
    def rate_hz(self) -> float:
        return len(self._arrivals) / RATE_WINDOW_S

    def x1_m(self) -> float | None:
        return None if self.sample is None else self.sample.encoder_counts * self.params.encoder_m_per_count

    def x2_laser_m(self) -> float | None:
        s = self.sample
        if s is None or s.laser_status != LASER_VALID:
            return None
        return s.laser_range_mm / MM_PER_M + self.params.laser.position_m

    def table(self, decoder: FrameDecoder, commands_sent: int) -> Table:
        t = Table(title="magrehab demo — simulated platform over its serial port", show_header=False)
        t.add_column("what", style="bold")
        t.add_column("value")
        s, st = self.sample, decoder.stats

        def mm(v: float | None) -> str:
            return "—" if v is None else f"{v * MM_PER_M:8.2f} mm"

        x1, x2 = self.x1_m(), self.x2_laser_m()
        t.add_row("device time", "—" if s is None else f"{s.device_time_us / 1e6:.3f} s (seq {s.seq})")
        t.add_row("x1 (encoder)", mm(x1))
        t.add_row("x2 (laser)", f"{mm(x2)}  status {'—' if s is None else s.laser_status}")
        true_off = None if self.truth is None else self.truth["offset_m"]
        meas_off = None if x1 is None or x2 is None else x1 - x2
        t.add_row("offset true / encoder−laser", f"{mm(true_off)} / {mm(meas_off)}")
        t.add_row("motor force", "—" if s is None else f"{s.motor_force_n:7.2f} N")
        t.add_row("flags", "—" if s is None else flag_names(s.flags))
        t.add_row("sample rate", f"{self.rate_hz:.0f} Hz")
        t.add_row("frames ok / CRC errors / bad", f"{st.frames_ok} / {st.crc_errors} / {st.bad_frames}")
        t.add_row("sequence gaps / commands sent", f"{self.gaps} / {commands_sent}")
        if self.hello is not None:
            h = self.hello
            t.add_row("firmware", f"v{h.firmware_major}.{h.firmware_minor}.{h.firmware_patch}, protocol "
                                  f"{h.protocol_version}, {h.sample_rate_hz} Hz, timeout {h.command_timeout_ms} ms")
        for e in self.events:
            t.add_row("event", e)
        return t


def _start_sim(truth_path: Path, platform_path: Path | None, scenario_path: Path | None
               ) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "magrehab.app.cli", "sim", "--truth", str(truth_path)]
    if platform_path is not None:
        cmd += ["--platform", str(platform_path)]
    if scenario_path is not None:
        cmd += ["--scenario", str(scenario_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline() if proc.stdout else ""
    if not line.startswith(DEVICE_LINE_PREFIX):
        proc.wait(SIM_START_TIMEOUT_S)
        raise UserInputError(f"the simulated platform did not start (exit code {proc.returncode})")
    return proc, line[len(DEVICE_LINE_PREFIX):].strip()


def run_demo(params: PlatformParams, platform_path: Path | None = None, scenario_path: Path | None = None,
             duration_s: float | None = None) -> int:
    if duration_s is not None and duration_s <= 0:
        raise UserInputError(f"--duration: expected seconds > 0, got {duration_s:g}")
    console = Console()
    with tempfile.TemporaryDirectory(prefix="magrehab-demo-") as tmp:
        truth_path = Path(tmp) / "truth.jsonl"
        proc, device = _start_sim(truth_path, platform_path, scenario_path)
        port = serial.Serial(device, params.firmware.baud, timeout=0)
        decoder, status = FrameDecoder(), DemoStatus(params)
        trajectory = BackAndForth(params.rpm_to_mps(DEMO_SPEED_RPM), DEMO_LOW_M, DEMO_HIGH_M)
        seq = 0
        truth_file = open(truth_path, "rb")  # noqa: SIM115 — closed below
        truth_tail = b""
        start = time.monotonic()
        next_command = next_display = start
        try:
            with Live(status.table(decoder, seq), console=console, auto_refresh=False) as live:
                while duration_s is None or time.monotonic() - start < duration_s:
                    now = time.monotonic()
                    if now >= next_command:
                        x1 = status.x1_m()
                        v = 0.0 if x1 is None else trajectory.velocity_mps(x1)
                        seq += 1
                        port.write(encode(Command(seq, v, x1 is not None)))
                        next_command += 1.0 / COMMAND_RATE_HZ
                    for msg in decoder.feed(port.read(port.in_waiting or 1)):
                        status.on_message(msg, now)
                    truth_tail += truth_file.read()
                    *lines, truth_tail = truth_tail.split(b"\n")
                    if lines and lines[-1]:
                        status.truth = json.loads(lines[-1])
                    if now >= next_display:
                        live.update(status.table(decoder, seq), refresh=True)
                        next_display += 1.0 / DISPLAY_RATE_HZ
                    if proc.poll() is not None:
                        break
                    time.sleep(max(0.0, min(next_command, next_display) - time.monotonic()))
        except KeyboardInterrupt:
            pass
        finally:
            with contextlib.suppress(OSError, serial.SerialException):
                port.write(encode(Command(seq + 1, 0.0, False)))
                port.flush()
            port.close()
            truth_file.close()
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(SIM_STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    console.line()
    console.print(f"demo: {decoder.stats.frames_ok} frames, {decoder.stats.crc_errors} CRC errors, "
                  f"{status.gaps} sequence gaps")
    return 0
