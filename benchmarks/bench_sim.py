"""CPU use of the simulated platform: the real `magrehab sim` subprocess at 1 kHz physics, 200 Hz and 1 kHz
samples, while this process reads the pty and sends 50 Hz commands like a host. Prints ONE JSON line.

CPU is read from /proc/<pid>/stat (utime + stime of the sim process) over a window that starts after the
process is up, so interpreter start-up is not counted. The baseline, in the same run, is the pure firmware
core run flat out in this process: its CPU seconds per device second is the floor the shell adds to.
Target (issue): ≤ 15 % of one core at 200 Hz samples.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import serial

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from magrehab.contracts.config import load_platform  # noqa: E402
from magrehab.drivers.protocol import Command, FrameDecoder, Sample, encode  # noqa: E402
from magrehab.drivers.sim.firmware import SimulatedFirmware  # noqa: E402

MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
WARMUP_S = 1.0
WINDOW_S = 10.0
COMMAND_PERIOD_S = 0.02
SPEED_MPS = 0.022  # 15 RPM
REVERSE_PERIOD_S = 4.0
CORE_TICKS = 20_000
TARGET_CPU_FRACTION_200HZ = 0.15
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime (fields 14, 15)


def measure_sim(rate_hz: int) -> dict:
    proc = subprocess.Popen([str(MAGREHAB), "sim", "--rate", str(rate_hz)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        device = proc.stdout.readline().split("device ", 1)[1].strip()
        port = serial.Serial(device, 1_000_000, timeout=0)
        decoder = FrameDecoder()
        seq, n_samples, cpu0, wall0 = 0, 0, None, None
        start = time.monotonic()
        next_cmd = start
        while True:
            now = time.monotonic()
            if cpu0 is None and now - start >= WARMUP_S:
                cpu0, wall0, n_samples = _cpu_s(proc.pid), now, 0
            if wall0 is not None and now - wall0 >= WINDOW_S:
                cpu1, wall1 = _cpu_s(proc.pid), now
                break
            if now >= next_cmd:
                seq += 1
                v = SPEED_MPS if int((now - start) / REVERSE_PERIOD_S) % 2 == 0 else -SPEED_MPS
                port.write(encode(Command(seq, v, True)))
                next_cmd += COMMAND_PERIOD_S
            n_samples += sum(isinstance(m, Sample) for m in decoder.feed(port.read(port.in_waiting or 1)))
            time.sleep(0.002)
        port.close()
        return {"cpu_fraction": (cpu1 - cpu0) / (wall1 - wall0), "samples_per_s": n_samples / (wall1 - wall0),
                "crc_errors": decoder.stats.crc_errors}
    finally:
        proc.terminate()
        proc.wait(5)


def measure_core(rate_hz: float) -> float:
    """CPU seconds per device second of the pure core (ticks + encoding), flat out."""
    import dataclasses

    params = load_platform()
    params = dataclasses.replace(params, firmware=dataclasses.replace(params.firmware, sample_rate_hz=rate_hz))
    fw = SimulatedFirmware(params)
    t0 = time.process_time()
    for i in range(CORE_TICKS):
        if i % 20 == 0:
            fw.handle(Command(i, SPEED_MPS if (i // 4000) % 2 == 0 else -SPEED_MPS, True))
        for m in fw.tick():
            encode(m)
    return (time.process_time() - t0) / (CORE_TICKS / params.firmware.physics_rate_hz)


def main() -> None:
    result: dict = {"bench": "sim_cpu", "physics_rate_hz": 1000, "window_s": WINDOW_S}
    for rate in (200, 1000):
        sim = measure_sim(rate)
        core = measure_core(float(rate))
        result[f"sim_cpu_fraction_{rate}hz"] = round(sim["cpu_fraction"], 4)
        result[f"sim_samples_per_s_{rate}hz"] = round(sim["samples_per_s"], 1)
        result[f"core_cpu_fraction_{rate}hz"] = round(core, 4)
        result[f"sim_over_core_ratio_{rate}hz"] = round(sim["cpu_fraction"] / core, 2)
    result["target_cpu_fraction_200hz"] = TARGET_CPU_FRACTION_200HZ
    result["meets_target"] = result["sim_cpu_fraction_200hz"] <= TARGET_CPU_FRACTION_200HZ
    sys.stdout.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
