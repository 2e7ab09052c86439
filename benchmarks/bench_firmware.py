"""The AVR firmware's footprint and its control tick in cycles, measured under simavr, against its budgets.

Builds firmware/build/magrehab.elf (and a 1 kHz-SAMPLE variant), reads flash and static RAM with avr-size,
and runs each under firmware/sim/fw_sim (real time) while a host on its pty moves the motor at 100 Hz
COMMANDs, then goes silent (the timeout stop). fw_sim reports the longest control tick (D13 high to low,
interrupts included) in CPU cycles; the budget is one tick period, 16 MHz / 1 kHz = 16000 cycles. The UART
figures are the bytes per second the SAMPLE stream needs at 200 Hz and 1 kHz against what the documented baud
carries (10 bits per byte, 8N1). Prints one JSON line. Needs `make firmware` (gcc-avr, simavr).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import serial
from magrehab.drivers.protocol import Command, Reset, encode

ROOT = Path(__file__).resolve().parent.parent
FIRMWARE = ROOT / "firmware"
F_CPU_HZ = 16_000_000
TICK_RATE_HZ = 1000
BAUD = 1_000_000
SAMPLE_FRAME_BYTES = 37  # SAMPLE packet 35 + COBS 1 + delimiter 1 (docs/protocol.md §1)
COMMAND_FRAME_BYTES = 15
MOVE_S = 2.0
SILENT_S = 0.6
COMMAND_PERIOD_S = 0.01


def _build(build_dir: Path, defs: str) -> Path:
    r = subprocess.run(["make", "-s", "-C", str(FIRMWARE), "all", "sim", f"BUILD={build_dir}", f"DEFS={defs}"],
                       capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise SystemExit(f"bench_firmware: build failed (make firmware installs the toolchain): {r.stderr.strip()}")
    return build_dir / "magrehab.elf"


def _size(elf: Path) -> tuple[int, int]:
    """(flash bytes, static RAM bytes): .text + .data, and .data + .bss (the stack comes on top)."""
    out = subprocess.run(["avr-size", "-A", str(elf)], capture_output=True, text=True, check=True).stdout
    sec = {p[0]: int(p[1]) for p in (ln.split() for ln in out.splitlines()) if len(p) >= 2 and p[1].isdigit()}
    return sec.get(".text", 0) + sec.get(".data", 0), sec.get(".data", 0) + sec.get(".bss", 0)


def _run_ticks(fw_sim: Path, elf: Path) -> dict:
    proc = subprocess.Popen([str(fw_sim), str(elf)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for _ in range(10):
        line = proc.stdout.readline()
        if line.startswith("fw_sim: device "):
            break
    port = serial.Serial(line.split("device ", 1)[1].strip(), BAUD, timeout=0)
    received = 0
    seq = 0
    end_move = time.monotonic() + MOVE_S
    while time.monotonic() < end_move:
        seq += 1
        port.write(encode(Command(seq, 0.05 if seq < 100 else -0.05, True)))
        received += len(port.read(4096))
        time.sleep(COMMAND_PERIOD_S)
    end = time.monotonic() + SILENT_S
    while time.monotonic() < end:
        received += len(port.read(4096))
        time.sleep(0.01)
    port.write(encode(Reset(seq + 1)))
    time.sleep(0.05)
    received += len(port.read(4096))
    port.close()
    proc.terminate()
    out, _ = proc.communicate(timeout=10)
    report = json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])
    report["bytes_received"] = received
    return report


def main() -> int:
    build = FIRMWARE / "build"
    elf = _build(build, "")
    elf_1k = _build(build / "sample-1khz", "-DFW_SAMPLE_RATE_HZ=1000u")
    flash, ram = _size(elf)
    runs = {"200hz": _run_ticks(build / "fw_sim", elf), "1000hz": _run_ticks(build / "fw_sim", elf_1k)}
    budget = F_CPU_HZ // TICK_RATE_HZ
    worst = max(r["tick_cycles_max"] for r in runs.values())
    available = BAUD // 10
    print(json.dumps({
        "bench": "firmware", "mcu": "atmega2560", "flash_bytes": flash, "flash_fraction": round(flash / 262_144, 4),
        "ram_bytes": ram, "ram_fraction": round(ram / 8192, 4),
        "tick_cycles_max": worst, "budget_cycles_per_tick": budget, "tick_budget_fraction": round(worst / budget, 3),
        **{f"tick_cycles_max_{k}": r["tick_cycles_max"] for k, r in runs.items()},
        **{f"tick_cycles_mean_{k}": r["tick_cycles_mean"] for k, r in runs.items()},
        "uart_baud": BAUD, "uart_bytes_per_s_available": available,
        **{f"uart_bytes_per_s_needed_{hz}hz": SAMPLE_FRAME_BYTES * hz for hz in (200, 1000)},
        **{f"uart_fraction_{hz}hz": round(SAMPLE_FRAME_BYTES * hz / available, 3) for hz in (200, 1000)},
        "uart_host_to_device_bytes_per_s_at_1khz_commands": COMMAND_FRAME_BYTES * 1000,
        "simulated_s": {k: r["sim_s"] for k, r in runs.items()},
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
