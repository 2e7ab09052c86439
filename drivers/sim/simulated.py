"""The simulated platform's shell: the firmware core behind a real pseudo-terminal, paced to the wall clock.

It opens a pty, prints ``magrehab-sim: device /dev/pts/N`` as the first line of stdout, and from then on
behaves like the Arduino on a USB serial port: SAMPLE/EVENT/HELLO frames out, COMMAND/RESET frames in.
Device time advances in real time: each loop runs the physics ticks that are due, handles the bytes that
arrived, writes the frames, and sleeps in ``select`` until the next SAMPLE is due or a byte arrives (no
busy-waiting). Nothing above the serial port can tell it from the hardware.

The one simulation-only path is ``truth_path``: the true state at every SAMPLE as JSON lines (format in
docs/scenarios.md, "Ground truth"). It never goes into the serial stream.

On the bus (optional, ``bus``: drivers/sim/sim_bus.py): the truth also goes out on the session's ``sim/truth``
key, and fault injections (``block_laser``, ``unblock_laser``, ``spasm``, ``unplug_serial``) arrive from
``inject``; they are applied at the next loop, at that device time. ``unplug_serial`` closes the pty (the host
sees the port vanish: EIO / hang-up), keeps the physics running with nothing sent or read, and after
``duration_s`` opens a new pty and re-points ``link_path`` (a symlink the host opens as its port) to it.

While nobody reads the port, the pty's buffer fills; frames that do not fit into ``MAX_PENDING_BYTES`` are
dropped whole (a reader then sees a sequence gap, never a torn frame). The pty's master is in packet mode
(``TIOCPKT``) to see the host flush its input: a host opening the port late reads fresh frames, not a backlog.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import os
import select
import signal
import struct
import sys
import termios
import time
import tty
from collections import deque
from pathlib import Path
from typing import IO, TYPE_CHECKING

import msgspec
from magrehab.contracts.config import PlatformParams
from magrehab.contracts.errors import UserInputError
from magrehab.drivers.protocol import Sample
from magrehab.drivers.sim.firmware import US_PER_S, SimulatedFirmware
from magrehab.drivers.sim.scenario import Scenario

if TYPE_CHECKING:
    from magrehab.contracts.node_args import NodeArgs
    from magrehab.drivers.sim.sim_bus import SimBus

MAX_PENDING_BYTES = 64 * 1024
"""Output waiting for a reader that does not read, beyond the pty's own buffer (~17 KB): with it, ~2.5 s of
1 kHz samples before whole frames are dropped (a host stall). What waits here when the host opens the port (its
``tcflush``, as pyserial's open does) is dropped, as a USB-serial device drops what no host took: a restarted
driver would otherwise read seconds of stale history in one burst (11 s of 200 Hz samples latched
``estimates_stale`` in the isolated deployment)."""

READ_CHUNK_BYTES = 4096
MAX_COMMAND_TIMEOUT_S = 65.535  # HELLO.command_timeout_ms is a u16
MAX_SAMPLE_RATE_HZ = 65535  # HELLO.sample_rate_hz is a u16
DEVICE_LINE_PREFIX = "magrehab-sim: device "


def configure(params: PlatformParams, rate_hz: float | None = None, command_timeout_s: float | None = None
              ) -> PlatformParams:
    """The platform with the firmware's SAMPLE rate and command timeout overridden (flags), validated."""
    fw = params.firmware
    if rate_hz is not None:
        if not 0 < rate_hz <= min(fw.physics_rate_hz, MAX_SAMPLE_RATE_HZ) or rate_hz != round(rate_hz):
            raise UserInputError(f"--rate: expected a whole number of Hz in (0, {fw.physics_rate_hz:g}] "
                                 f"(the physics rate), got {rate_hz:g}")
        fw = dataclasses.replace(fw, sample_rate_hz=float(rate_hz))
    if command_timeout_s is not None:
        if not 0 < command_timeout_s <= MAX_COMMAND_TIMEOUT_S:
            raise UserInputError(f"--command-timeout: expected seconds in (0, {MAX_COMMAND_TIMEOUT_S}], "
                                 f"got {command_timeout_s:g}")
        fw = dataclasses.replace(fw, command_timeout_s=float(command_timeout_s))
    return dataclasses.replace(params, firmware=fw)


class PtyPort:
    """The device end of a pseudo-terminal: raw, non-blocking, with a bounded output queue of whole frames that
    a host's input flush empties."""

    def __init__(self) -> None:
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self.master_fd)
        tty.setraw(self._slave_fd)
        os.set_blocking(self.master_fd, False)
        self._packet_mode = _packet_mode(self.master_fd)
        # Keeping our own slave fd open means a host closing and reopening the port never gives us EIO.
        self.device_path = os.ttyname(self._slave_fd)
        self._pending: deque[bytes] = deque()
        self._pending_bytes = 0
        self._head_written = 0  # bytes of the first pending frame already written
        self.frames_dropped = 0
        self._fds_open = True

    @property
    def has_pending(self) -> bool:
        return bool(self._pending)

    def queue(self, frame: bytes) -> None:
        if self._pending_bytes + len(frame) > MAX_PENDING_BYTES:
            self.frames_dropped += 1
            return
        self._pending.append(frame)
        self._pending_bytes += len(frame)

    def flush(self) -> None:
        """Write what waits, as much as the pty takes (a frame it takes in part is finished next time)."""
        if not self._pending:
            return
        try:
            n = os.write(self.master_fd, b"".join(self._pending)[self._head_written:]) + self._head_written
        except BlockingIOError:
            return
        while self._pending and n >= len(self._pending[0]):
            n -= len(self._pending[0])
            self._pending_bytes -= len(self._pending.popleft())
        self._head_written = n

    def read(self) -> bytes:
        """The host's bytes; b"" when none (or on a host's input flush, which drops the frames waiting here)."""
        try:
            data = os.read(self.master_fd, READ_CHUNK_BYTES)
        except BlockingIOError:
            return b""
        except OSError as e:
            if e.errno == errno.EIO:
                return b""
            raise
        if not self._packet_mode or not data:
            return data
        if data[0] != termios.TIOCPKT_DATA:  # a status packet (one byte)
            if data[0] & termios.TIOCPKT_FLUSHREAD:
                self._drop_unwritten()
            return b""
        return data[1:]

    def _drop_unwritten(self) -> None:
        """The host flushed its input: what waits here is dropped too (a frame begun stays, to end whole)."""
        keep = self._pending.popleft() if self._pending and self._head_written else None
        self.frames_dropped += len(self._pending)
        self._pending.clear()
        self._pending_bytes = 0
        if keep is not None:
            self._pending.append(keep)
            self._pending_bytes = len(keep)

    def close(self) -> None:
        """Close both ends (once: a second close must not hit an fd number reused since)."""
        fds, self._fds_open = (self.master_fd, self._slave_fd) if self._fds_open else (), False
        for fd in fds:
            with contextlib.suppress(OSError):
                os.close(fd)


def _packet_mode(master_fd: int) -> bool:
    """Put the pty's master in packet mode (it then sees the host's flushes); False where not supported."""
    try:
        fcntl.ioctl(master_fd, termios.TIOCPKT, struct.pack("i", 1))
    except (AttributeError, OSError):
        return False
    return True


class SimulatedPlatform:
    """Runs a SimulatedFirmware against the wall clock on a PtyPort until stopped or ``duration_s``."""

    def __init__(self, params: PlatformParams, scenario: Scenario, truth: IO[bytes] | None = None,
                 duration_s: float | None = None, bus: SimBus | None = None, link_path: Path | None = None
                 ) -> None:
        self.firmware = SimulatedFirmware(params, scenario)
        self.port = PtyPort()
        self.bus = bus
        self.link_path = link_path
        self._replug_at_s: float | None = None  # set while "unplugged" (monotonic time to plug back in)
        try:
            self._point_link()
        except OSError as e:
            self.port.close()
            raise UserInputError(f"--link {link_path}: cannot make the pty symlink there: {e.strerror}") from None
        self._truth = truth
        self._truth_encoder = msgspec.json.Encoder()
        self._duration_us = None if duration_s is None else round(duration_s * US_PER_S)
        self._stop = False
        self.samples_sent = 0

    def request_stop(self, *_args: object) -> None:
        self._stop = True

    def run(self) -> None:
        fw = self.firmware
        tick_us = US_PER_S / fw.params.firmware.physics_rate_hz
        start_s = time.monotonic()
        truth_lines: list[bytes] = []
        while not self._stop:
            if self.bus is not None:
                self._apply_injections()
            port = self.port
            now_us = (time.monotonic() - start_s) * US_PER_S
            self._run_due_ticks(now_us, tick_us, truth_lines)
            if self._duration_us is not None and fw.now_us >= self._duration_us:
                break
            if truth_lines and self._truth is not None:
                self._truth.write(b"".join(truth_lines))
                self._truth.flush()
            truth_lines.clear()
            wait_s = max(0.0, (fw.next_sample_us - (time.monotonic() - start_s) * US_PER_S) / US_PER_S)
            if self._replug_at_s is not None:  # unplugged: the physics runs, nothing goes over the cable
                time.sleep(wait_s)
                continue
            port.flush()
            writers = [port.master_fd] if port.has_pending else []
            try:
                readable, _, _ = select.select([port.master_fd], writers, [], wait_s)
            except InterruptedError:
                continue
            if readable:
                data = port.read()
                if data:
                    # Apply the bytes at the device time they arrived: catch the physics up first.
                    self._run_due_ticks((time.monotonic() - start_s) * US_PER_S, tick_us, truth_lines)
                    fw.receive(data)  # the firmware's C core frames and handles them
        if self._replug_at_s is None:
            self.port.flush()
        if truth_lines and self._truth is not None:
            self._truth.write(b"".join(truth_lines))
            self._truth.flush()

    def _apply_injections(self) -> None:
        """Apply the fault injections the bus thread queued, at the current device time."""
        assert self.bus is not None
        fw = self.firmware
        for inj in self.bus.take_injections():
            if inj.kind == "block_laser":
                fw.block_laser(inj.duration_s)
            elif inj.kind == "unblock_laser":
                fw.unblock_laser()
            elif inj.kind == "spasm" and inj.force_n is not None and inj.duration_s:
                fw.spasm(inj.force_n, inj.duration_s)
            elif inj.kind == "unplug_serial" and self._replug_at_s is None:
                self.port.close()
                self._replug_at_s = time.monotonic() + (inj.duration_s or 0.0)
            else:
                continue  # not applicable now (e.g. unplugged already): nothing to announce
            self.bus.applied(inj, fw.now_us)
        if self._replug_at_s is not None and time.monotonic() >= self._replug_at_s:
            self.port = PtyPort()
            self._replug_at_s = None
            self._point_link()

    def _point_link(self) -> None:
        """Make ``link_path`` (if any) a symlink to the current pty, atomically."""
        if self.link_path is None:
            return
        tmp = self.link_path.with_name(self.link_path.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(self.port.device_path, tmp)
        os.replace(tmp, self.link_path)

    def _run_due_ticks(self, now_us: float, tick_us: float, truth_lines: list[bytes]) -> None:
        fw, port = self.firmware, self.port
        while fw.now_us + tick_us <= now_us:
            if self._duration_us is not None and fw.now_us >= self._duration_us:
                return
            for frame, msg in fw.tick_frames():
                if self._replug_at_s is None:
                    port.queue(frame)
                if isinstance(msg, Sample):
                    self.samples_sent += 1
                    if self._truth is not None:
                        truth_lines.append(self._truth_encoder.encode(fw.truth()) + b"\n")
                    if self.bus is not None:
                        self.bus.put_truth(fw.truth())


def run_sim(params: PlatformParams, scenario: Scenario, truth_path: Path | None = None,
            duration_s: float | None = None, out: IO[str] | None = None, bus_args: NodeArgs | None = None,
            link_path: Path | None = None) -> int:
    """Open the pty, announce it, run until SIGINT/SIGTERM or the duration; returns the exit code (0).

    With ``bus_args`` the sim also joins the session's bus as node ``sim`` (truth out, injections in);
    with ``link_path`` it keeps a symlink to its current pty there (the path the driver opens).
    """
    out = out or sys.stdout
    if duration_s is not None and duration_s <= 0:
        raise UserInputError(f"--duration: expected seconds > 0, got {duration_s:g}")
    truth: IO[bytes] | None = None
    if truth_path is not None:
        try:
            truth = open(truth_path, "wb")  # noqa: SIM115 — closed in the finally below
        except OSError as e:
            raise UserInputError(f"{truth_path}: cannot write the ground-truth file: {e.strerror}") from None
    bus: SimBus | None = None
    if bus_args is not None:
        from magrehab.drivers.sim.sim_bus import SimBus

        bus = SimBus(bus_args)
    try:
        sim = SimulatedPlatform(params, scenario, truth, duration_s if duration_s is not None else scenario.duration_s,
                                bus=bus, link_path=link_path)
    except BaseException:  # e.g. an unwritable --link: nothing ran, close what was opened
        if truth is not None:
            truth.close()
        if bus is not None:
            bus.close()
        raise
    previous = {s: signal.signal(s, sim.request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        out.write(f"{DEVICE_LINE_PREFIX}{sim.port.device_path}\n")
        out.flush()
        sim.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        sim.port.close()
        if truth is not None:
            truth.close()
        if bus is not None:
            bus.close()
        if link_path is not None:
            with contextlib.suppress(OSError):
                link_path.unlink()
    fw = sim.firmware
    rx = fw.status().counters
    sys.stderr.write(f"magrehab-sim: stopped at device time {fw.device_time_s:.3f} s after {sim.samples_sent} "
                     f"samples ({sim.port.frames_dropped} frames dropped unread, "
                     f"{rx.frames_ok} frames received, {rx.crc_errors} CRC errors)\n")
    return 0
