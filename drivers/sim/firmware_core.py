"""The firmware's C core (firmware/core) on the host: compiled once into a shared library, run through ctypes.

The simulated platform runs the reflexes that ship on the Arduino, not a Python copy of them: the same
``fw_core.c`` is built by avr-gcc for the board and by the host's C compiler for this library.

Build: lazily, at the first ``load_library()``, with ``$CC`` (default ``cc``) into ``firmware/build/host``
beside the sources when that is writable (a checkout, an editable install), else into
``$XDG_CACHE_HOME/magrehab/firmware`` (``~/.cache``). The file name carries a hash of the sources, the
compiler and the flags, so an edited source or a ``-D`` override (``defines``) gets a library of its own and a
stale one is never loaded. A file lock serialises concurrent builds; the library appears atomically.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import hashlib
import os
import shlex
import subprocess
import tempfile
from functools import cache
from importlib.resources import files
from pathlib import Path

SOURCES = ("core/fw_core.c", "core/fw_proto.c", "host/fw_host.c", "host/sim_world.c")
HEADERS = ("config.h", "core/fw_core.h", "core/fw_proto.h")
CFLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", "-ffp-contract=off", "-fno-builtin-pow")
"""-ffp-contract=off and -fno-builtin-pow: sim_world.c computes what Python's float arithmetic and libm give."""
LIBS = ("-lm",)
BUILD_TIMEOUT_S = 120
TX_READ_BYTES = 4096  # more than the core's 256-byte ring: one read empties it


class FirmwareBuildError(RuntimeError):
    """The C core could not be compiled (no compiler, or a compile error): the simulator cannot run."""


def firmware_dir() -> Path:
    """Where the C sources are: the ``magrehab.firmware`` package data (the repository's firmware/)."""
    return Path(str(files("magrehab.firmware")))


FW_REAL = ctypes.c_double
"""fw_real_t of the host build (firmware/config.h: double off the AVR): velocities and limits."""


class FwConfig(ctypes.Structure):
    _fields_ = (("tick_rate_hz", ctypes.c_uint16), ("sample_rate_hz", ctypes.c_uint16),
                ("command_timeout_ms", ctypes.c_uint16), ("extra_flags", ctypes.c_uint16),
                ("max_speed_mps", FW_REAL), ("max_accel_mps2", FW_REAL),
                ("counts_per_rev", ctypes.c_uint32))


class FwCounters(ctypes.Structure):
    _fields_ = tuple((name, ctypes.c_uint32) for name in (
        "frames_ok", "crc_errors", "bad_frames", "overflows", "commands_rejected", "tx_frames_dropped"))


class FwStatus(ctypes.Structure):
    """fwh_status_t (firmware/host/fw_host.c): the core's state, flat."""

    _fields_ = (("now_us", ctypes.c_uint64), ("last_command_us", ctypes.c_uint64), ("ticks", ctypes.c_uint32),
                ("sample_seq", ctypes.c_uint32), ("command_seq", ctypes.c_uint32), ("target_mps", FW_REAL),
                ("setpoint_mps", FW_REAL), ("max_speed_mps", FW_REAL), ("flags", ctypes.c_uint16),
                ("command_timeout_ms", ctypes.c_uint16), ("enabled", ctypes.c_uint8),
                ("end_stop_latched", ctypes.c_uint8), ("timeout_stop", ctypes.c_uint8), ("laser_seq", ctypes.c_uint8),
                ("counters", FwCounters))


class FwTickOut(ctypes.Structure):
    """fwh_tick_out_t: what a tick gives the plant."""

    _fields_ = (("now_us", ctypes.c_uint64), ("velocity_mps", FW_REAL), ("drive_enable", ctypes.c_uint8),
                ("_pad", ctypes.c_uint8 * 7))


_SIZEOF = {1: FwConfig, 4: FwStatus, 5: FwTickOut}  # fwh_sizeof() ids of the structs mirrored here


def _compiler() -> list[str]:
    return shlex.split(os.environ.get("CC", "cc"))


def _build_key(src: Path, defines: tuple[tuple[str, str], ...]) -> str:
    h = hashlib.sha256()
    for rel in (*SOURCES, *HEADERS):
        h.update(rel.encode() + b"\0" + (src / rel).read_bytes())
    h.update(repr((_compiler(), CFLAGS, LIBS, defines)).encode())
    return h.hexdigest()[:16]


def _cache_dirs(src: Path) -> list[Path]:
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return [src / "build" / "host", Path(xdg) / "magrehab" / "firmware"]


def _writable_dir(candidates: list[Path]) -> Path:
    for d in candidates:
        with contextlib.suppress(OSError):
            d.mkdir(parents=True, exist_ok=True)
            if os.access(d, os.W_OK):
                return d
    tried = ", ".join(map(str, candidates))
    raise FirmwareBuildError(f"no writable directory for the firmware library (tried {tried})")


def build_library(defines: dict[str, str] | None = None) -> Path:
    """The host library of the C core (built if missing); ``defines`` become ``-DNAME=value`` (config.h)."""
    src = firmware_dir()
    defs = tuple(sorted((defines or {}).items()))
    name = f"libmagrehab_fw-{_build_key(src, defs)}.so"
    dirs = _cache_dirs(src)
    for d in dirs:
        if (d / name).exists():
            return d / name
    out_dir = _writable_dir(dirs)
    target = out_dir / name
    with open(out_dir / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if target.exists():  # another process built it while we waited
            return target
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".so", dir=out_dir)
        os.close(fd)
        cmd = [*_compiler(), *CFLAGS, *(f"-D{k}={v}" for k, v in defs), "-o", tmp, *(str(src / s) for s in SOURCES),
               *LIBS]
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
        except (OSError, subprocess.TimeoutExpired) as e:
            Path(tmp).unlink(missing_ok=True)
            raise FirmwareBuildError(f"cannot run the C compiler {_compiler()[0]!r} for the firmware core: {e}"
                                     ) from None
        if r.returncode != 0:
            Path(tmp).unlink(missing_ok=True)
            raise FirmwareBuildError(f"compiling the firmware core failed: {shlex.join(cmd)}\n{r.stderr.strip()}")
        os.replace(tmp, target)
    return target


class FirmwareLibrary:
    """One loaded build of the C core; ``new_core()`` gives independent firmware instances."""

    def __init__(self, path: Path) -> None:
        self.path = path
        lib = self._lib = ctypes.CDLL(str(path))
        lib.fwh_sizeof.argtypes, lib.fwh_sizeof.restype = [ctypes.c_int], ctypes.c_size_t
        for which, struct in _SIZEOF.items():
            if lib.fwh_sizeof(which) != ctypes.sizeof(struct):
                raise FirmwareBuildError(f"{path}: {struct.__name__} is {lib.fwh_sizeof(which)} bytes in C, "
                                         f"{ctypes.sizeof(struct)} here (firmware_core.py out of date)")
        self.state_bytes = lib.fwh_sizeof(0)
        p = ctypes.c_void_p
        lib.fw_default_config.argtypes, lib.fw_default_config.restype = [ctypes.POINTER(FwConfig)], None
        lib.fw_init.argtypes, lib.fw_init.restype = [p, ctypes.POINTER(FwConfig)], None
        lib.fwh_rx.argtypes, lib.fwh_rx.restype = [p, ctypes.c_char_p, ctypes.c_size_t], None
        lib.fwh_tx_read.argtypes, lib.fwh_tx_read.restype = [p, ctypes.c_char_p, ctypes.c_size_t], ctypes.c_size_t
        lib.fwh_status.argtypes, lib.fwh_status.restype = [p, ctypes.POINTER(FwStatus)], None
        lib.fwh_tick.argtypes = [p, ctypes.c_int32, ctypes.c_uint8, ctypes.c_uint16, ctypes.c_uint8, ctypes.c_uint8,
                                 ctypes.c_float, ctypes.POINTER(FwTickOut)]
        lib.fwh_tick.restype = ctypes.c_int
        lib.fwh_drive.argtypes, lib.fwh_drive.restype = [p, ctypes.POINTER(FwTickOut)], None
        lib.fwh_sense.argtypes, lib.fwh_sense.restype = lib.fwh_tick.argtypes, ctypes.c_int
        lib.fwh_command.argtypes = [p, ctypes.c_uint32, ctypes.c_double, ctypes.c_uint8]
        lib.fwh_command.restype = ctypes.c_int
        lib.sw_sizeof.argtypes, lib.sw_sizeof.restype = [], ctypes.c_size_t

    def default_config(self) -> FwConfig:
        cfg = FwConfig()
        self._lib.fw_default_config(ctypes.byref(cfg))
        return cfg

    def new_core(self, cfg: FwConfig) -> FirmwareCore:
        return FirmwareCore(self._lib, self.state_bytes, cfg)


class FirmwareCore:
    """One firmware instance: bytes in (``receive``), a tick with the sensors, bytes out (``take_tx``)."""

    def __init__(self, lib: ctypes.CDLL, state_bytes: int, cfg: FwConfig) -> None:
        self._lib = self.lib = lib  # the library, for the compiled world (world_core.py) that ticks this core
        self._state = self.state_buffer = ctypes.create_string_buffer(state_bytes)  # fw_state_t
        self._tick = lib.fwh_tick
        self._tx_read = lib.fwh_tx_read
        self._drive, self._sense, self._command = lib.fwh_drive, lib.fwh_sense, lib.fwh_command
        self.last = FwTickOut()  # the last tick's device time and set-point
        self._last_ref = ctypes.byref(self.last)
        self._tx = ctypes.create_string_buffer(TX_READ_BYTES)
        lib.fw_init(self._state, ctypes.byref(cfg))

    def receive(self, data: bytes) -> None:
        """Bytes from the host, as the UART would hand them over; complete frames are handled at once."""
        self._lib.fwh_rx(self._state, bytes(data), len(data))

    def tick(self, encoder_counts: int, interrupters: int, laser_range_mm: int, laser_status: int, laser_new: bool,
             motor_force_n: float) -> int:
        """One control tick; ``last`` holds its device time and the set-point. Returns the TX bytes waiting."""
        return self._tick(self._state, encoder_counts, interrupters, laser_range_mm, laser_status, laser_new,
                          motor_force_n, self._last_ref)

    def drive(self) -> float:
        """First half of a split tick: the set-point for this tick's plant step (also in ``last``)."""
        self._drive(self._state, self._last_ref)
        return self.last.velocity_mps

    def sense(self, encoder_counts: int, interrupters: int, laser_range_mm: int, laser_status: int,
              laser_new: bool, motor_force_n: float) -> int:
        """Second half: the stepped plant's readings (clock, reflexes, SAMPLE). Returns the TX bytes waiting."""
        return self._sense(self._state, encoder_counts, interrupters, laser_range_mm, laser_status, laser_new,
                           motor_force_n, self._last_ref)

    def command(self, seq: int, velocity_mps: float, enable: bool) -> int:
        """A COMMAND's fields without the frame (velocity at host precision). Returns the TX bytes waiting."""
        return self._command(self._state, seq % (1 << 32), velocity_mps, 1 if enable else 0)

    def take_tx(self) -> bytes:
        """Every byte the core queued for the host since the last call (whole frames)."""
        n = self._tx_read(self._state, self._tx, TX_READ_BYTES)
        return self._tx.raw[:n] if n else b""

    def status(self) -> FwStatus:
        st = FwStatus()
        self._lib.fwh_status(self._state, ctypes.byref(st))
        return st


@cache
def _load(defines: tuple[tuple[str, str], ...]) -> FirmwareLibrary:
    return FirmwareLibrary(build_library(dict(defines)))


def load_library(defines: dict[str, str] | None = None) -> FirmwareLibrary:
    """The C core as a loaded library (built at first use; one per set of ``defines`` per process)."""
    return _load(tuple(sorted((defines or {}).items())))
