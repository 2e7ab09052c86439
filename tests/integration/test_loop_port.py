"""``LoopPort.write`` on a real pseudo-terminal: whole frames in one ``os.write``, the rest of a frame the port had
no room for once the other side reads, and a failed write marks the port broken."""

from __future__ import annotations

import os
import pty
import threading
import time
import tty

from magrehab.drivers.serial_link import LoopPort


def _open_pair() -> tuple[int, LoopPort]:
    master, slave = pty.openpty()
    tty.setraw(master)
    name = os.ttyname(slave)
    os.close(slave)
    port = LoopPort(name, 115200, 0.005)
    port.open()
    return master, port


def _read_exactly(fd: int, n: int) -> bytes:
    out = bytearray()
    while len(out) < n:
        out += os.read(fd, n - len(out))
    return bytes(out)


def test_a_frame_arrives_whole() -> None:
    master, port = _open_pair()
    try:
        frame = bytes(range(1, 21)) + b"\0"
        assert port.write(frame) and port.broken is None
        assert _read_exactly(master, len(frame)) == frame
    finally:
        port.close()
        os.close(master)


def test_a_frame_the_port_has_no_room_for_goes_out_whole_once_the_other_side_reads() -> None:
    master, port = _open_pair()
    try:
        filler = 0
        assert port.fd is not None
        while True:  # fill the terminal's buffer until it takes not one byte more
            try:
                filler += os.write(port.fd, b"\x55" * 256)
            except BlockingIOError:
                break
        frame = bytes(range(1, 200)) + b"\0"
        got = bytearray()

        def read_later() -> None:
            time.sleep(0.05)  # the write below finds no room first (its timeout is 300 ms)
            got.extend(_read_exactly(master, filler + len(frame)))

        reader = threading.Thread(target=read_later)
        reader.start()
        assert port.write(frame) and port.broken is None
        reader.join(30)
        assert bytes(got[filler:]) == frame and bytes(got[:filler]) == b"\x55" * filler
    finally:
        port.close()
        os.close(master)


def test_a_write_to_a_terminal_whose_other_side_is_gone_marks_the_port_broken() -> None:
    master, port = _open_pair()
    os.close(master)
    try:
        assert not port.write(b"\x01\x02\0")
        assert port.broken is not None and port.broken.startswith("write failed")
        assert not port.write(b"\x01\x02\0")  # broken stays broken until the port is opened again
    finally:
        port.close()
