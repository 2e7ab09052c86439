"""The serial port as the driver node and the control loop use it (pyserial): I/O adapters, no decisions.

``PortLink`` opens the port (``serial.serial_for_url``: plain paths, ``loop://``, ``socket://``), reads what is
there, writes whole frames under a lock (never interleaved) and surfaces every failure as an exception;
``serve_port`` is the reader thread's loop around it; ``LoopPort`` is the control loop's (one thread, no lock).
What a lost or unopenable port means — events, backoff, the link fault — is ``drivers/link_watch.py``'s and the
driver core's; the loop only asks how long to wait.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
from collections.abc import Callable

import serial
from magrehab.contracts.errors import UserInputError

READ_TIMEOUT_S = 0.010
"""Longest a read blocks: bounds how late the reader notices a stop request or a broken write."""
WRITE_TIMEOUT_S = 0.300
"""A write blocked this long means the device is not reading: past its own 250 ms command timeout, and past
the host stalls of this machine (up to ~130 ms seen), which a 100 ms timeout took for a lost cable."""
LINK_ERRORS = (serial.SerialException, OSError, ValueError)
READ_CHUNK = 4096
"""Most bytes ``LoopPort`` reads at once."""


class PortLink:
    """The serial port: open, read what is there, write whole frames; failures surface as exceptions."""

    def __init__(self, url: str, baud: int) -> None:
        self.url, self.baud = url, baud
        self._port: serial.SerialBase | None = None
        self._write_lock = threading.Lock()
        self.broken: str | None = None
        """Set by a failed write (or an injected unplug); the next read then raises: the port is lost."""

    @classmethod
    def from_flags(cls, url: str, baud: int | None, default_baud: int) -> PortLink:
        """``--port`` / ``--baud`` checked (UserInputError: an unknown URL scheme is a usage error, not a missing
        device; a baud rate ≤ 0)."""
        baud = default_baud if baud is None else baud
        if baud <= 0:
            raise UserInputError(f"--baud: expected a positive integer, got {baud}")
        if "://" in url:
            try:
                serial.serial_for_url(url, do_not_open=True)
            except ValueError as e:
                raise UserInputError(f"--port {url!r}: {e}") from None
        return cls(url, baud)

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def open(self) -> None:
        self._port = serial.serial_for_url(self.url, baudrate=self.baud, timeout=READ_TIMEOUT_S,
                                           write_timeout=WRITE_TIMEOUT_S)
        self.broken = None

    def read(self) -> bytes:
        port = self._port
        if port is None:
            raise serial.SerialException("port closed")
        if self.broken:
            raise serial.SerialException(self.broken)
        return port.read(port.in_waiting or 1)

    def write(self, frame: bytes) -> bool:
        """Write one frame; False (and ``broken`` set) if the port is closed or the write failed."""
        with self._write_lock:
            port = self._port
            if port is None or self.broken:
                return False
            self.broken = try_write(port, frame)
            return not self.broken

    def close(self) -> None:
        with self._write_lock:
            port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(*LINK_ERRORS):
                port.close()


class LoopPort:
    """The serial port as the composed control loop uses it (nodes/control.py): open, wait-and-read (``select``,
    at most ``wait_max_s``), write whole frames; no lock (one writer at a time in practice: the loop, or the
    watchdog while the loop is stuck)."""

    def __init__(self, url: str, baud: int, wait_max_s: float) -> None:
        self.url, self.baud, self.wait_max_s = url, baud, wait_max_s
        self.port: serial.SerialBase | None = None
        self.fd: int | None = None
        self.broken: str | None = None

    @property
    def is_open(self) -> bool:
        return self.port is not None

    def open(self) -> None:
        self.port = serial.serial_for_url(self.url, baudrate=self.baud, timeout=self.wait_max_s,
                                          write_timeout=WRITE_TIMEOUT_S)
        try:
            self.fd = self.port.fileno()
        except (AttributeError, OSError, ValueError, serial.SerialException):
            self.fd = None  # pyserial URL handlers: their own timed read
        self.broken = None

    def read(self, timeout_s: float) -> bytes:
        """What arrived within ``timeout_s`` (b"" if nothing); raises on a lost port."""
        port, fd = self.port, self.fd
        if port is None:
            raise serial.SerialException("port closed")
        if self.broken:
            raise serial.SerialException(self.broken)
        if fd is None:
            return port.read(port.in_waiting or 1)
        if not select.select((fd,), (), (), timeout_s)[0]:
            return b""
        data = os.read(fd, READ_CHUNK)
        if not data:
            raise serial.SerialException("device closed the port")
        return data

    def write(self, frame: bytes) -> bool:
        """Write one frame: one ``os.write`` on the port's descriptor when it takes the whole frame (the common
        case: a frame is ~20 bytes), else ``write_all``'s waiting for room; False (and ``broken``) on failure."""
        port = self.port
        if port is None or self.broken:
            return False
        fd = self.fd
        if fd is not None:
            try:
                n = os.write(fd, frame)
            except BlockingIOError:
                n = 0
            except OSError as e:
                self.broken = f"write failed: {e}"
                return False
            if n == len(frame):
                return True
            frame = frame[n:]
        self.broken = try_write(port, frame)
        return not self.broken

    def close(self) -> None:
        port, self.port, self.fd = self.port, None, None
        if port is not None:
            with contextlib.suppress(*LINK_ERRORS):
                port.close()


def serve_port(link: PortLink, stop: threading.Event, opened: Callable[[], object],
               failed: Callable[[str, bool], float], received: Callable[[bytes], object]) -> None:
    """The reader thread: (re)open the port and read it until ``stop`` is set.

    ``failed(text, was_open)`` — the open port was lost, or an open failed — answers how long to wait."""
    while not stop.is_set():
        if not link.is_open:
            try:
                link.open()
            except LINK_ERRORS as e:
                stop.wait(failed(f"cannot open {link.url}: {e}", False))
                continue
            opened()
        try:
            data = link.read()
        except LINK_ERRORS as e:
            link.close()
            stop.wait(failed(f"port {link.url} lost: {e}", True))
            continue
        if data:
            received(data)


def try_write(port: serial.SerialBase, frame: bytes) -> str | None:
    """Write one frame within ``WRITE_TIMEOUT_S``: None, or the failure's text (the link is then broken)."""
    try:
        write_all(port, frame, WRITE_TIMEOUT_S)
    except (*LINK_ERRORS, serial.SerialTimeoutException) as e:
        return f"write failed: {e}"
    return None


def write_all(port: serial.SerialBase, frame: bytes, timeout_s: float) -> None:
    """Write every byte of ``frame``, waiting for room at most ``timeout_s`` in all.

    Why not ``port.write`` with pyserial's ``write_timeout``: pyserial (3.5, serialposix) checks its deadline
    right after ``os.write`` even when nothing is left to write, so a thread descheduled for that long
    between the two (a host stall, docs/performance.md) raised "Write timeout" for a frame already sent, and
    the driver declared the port lost (seen in soaks). Here the deadline only matters while bytes remain.
    Ports without a file descriptor (pyserial's URL handlers) keep pyserial's own write.
    """
    try:
        fd = port.fileno()
    except (AttributeError, OSError, ValueError, serial.SerialException):
        port.write(frame)
        return
    view = memoryview(frame)
    deadline = time.monotonic() + timeout_s
    while view:
        try:
            view = view[os.write(fd, view):]
        except BlockingIOError:
            pass
        except OSError as e:
            raise serial.SerialException(f"write failed: {e}") from None
        if view:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([], [fd], [], left)[1]:
                raise serial.SerialTimeoutException("Write timeout")
