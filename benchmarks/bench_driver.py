"""Benchmark: the serial driver sustaining 1 kHz samples from the simulated platform onto the bus.

Starts ``magrehab sim --rate R``, the driver (``python -m magrehab.nodes.driver``) and, in this process, a
Zenoh node named ``supervisor`` that sends a back-and-forth command at 50 Hz and counts every sample. Prints
ONE JSON line: samples seen on the bus, sequence gaps (seen here and reported by the driver), the rate on the
bus in device time beside the simulator's own, driver and simulator CPU %, host receive → bus latency.

    .venv/bin/python benchmarks/bench_driver.py                 # 60 s
    .venv/bin/python benchmarks/bench_driver.py --duration 600  # the 10-minute run
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from magrehab.contracts import messages as bus  # noqa: E402
from magrehab.contracts.bus import BusConfig, Node, free_tcp_ports  # noqa: E402
from magrehab.contracts.keys import SessionKeys  # noqa: E402

COMMAND_PERIOD_S = 0.02
SPEED_MPS = 0.02
LOW_M, HIGH_M = 0.30, 0.40
WARMUP_S = 2.0
CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def percentile(values: list[int], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return float(s[min(len(s) - 1, int(q * len(s)))])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="measured seconds (default 60)")
    ap.add_argument("--rate", type=int, default=1000, help="simulator SAMPLE rate, Hz")
    args = ap.parse_args()
    session = f"bench{os.getpid()}"
    keys = SessionKeys(session)
    ports = dict(zip(("driver", "supervisor"), free_tcp_ports(2), strict=True))
    sim = subprocess.Popen([str(ROOT / ".venv/bin/magrehab"), "sim", "--rate", str(args.rate)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    device = sim.stdout.readline().split("device ", 1)[1].strip()
    dcfg = BusConfig.loopback_mesh(ports, "driver")
    driver = subprocess.Popen([sys.executable, "-m", "magrehab.nodes.driver", "--session", session, "--port", device,
                               "--listen", dcfg.listen[0], "--connect", ",".join(dcfg.connect)],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    driver.stdout.readline()
    node = Node(BusConfig.loopback_mesh(ports, "supervisor"), keys, "supervisor").open()
    st = {"n": 0, "gaps": 0, "last_seq": None, "first_us": None, "last_us": None, "x1": None, "lat": []}
    measuring = [False]
    status: list[bus.LinkStatus] = []

    def on_sample(s: bus.Sample) -> None:
        st["x1"] = s.x1_m
        if not measuring[0]:
            st["last_seq"] = s.seq
            return
        if st["last_seq"] is not None and s.seq != st["last_seq"] + 1:
            gap = (s.seq - st["last_seq"] - 1) % (1 << 32)
            st["gaps"] += gap
            sys.stderr.write(f"gap: {gap} samples before seq {s.seq} (device {s.device_time_us / 1e6:.3f} s, "
                             f"rx→here {(time.time_ns() - s.host_rx_ns) / 1e6:.1f} ms)\n")
        st["last_seq"] = s.seq
        st["n"] += 1
        st["first_us"] = s.device_time_us if st["first_us"] is None else st["first_us"]
        st["last_us"] = s.device_time_us
        if st["n"] % 10 == 0:
            st["lat"].append(time.time_ns() - s.host_rx_ns)

    node.subscribe(keys.sample, bus.Sample, on_sample)
    node.subscribe(keys.link_status, bus.LinkStatus, status.append)
    node.publisher(keys.command, bus.Command)
    direction, seq = 1.0, 0
    t_end = time.monotonic() + WARMUP_S + args.duration
    t_measure = time.monotonic() + WARMUP_S
    next_cmd = time.monotonic()
    cpu0 = None
    while time.monotonic() < t_end:
        now = time.monotonic()
        if not measuring[0] and now >= t_measure:
            measuring[0] = True
            cpu0 = (cpu_s(driver.pid), cpu_s(sim.pid), now)
        if now >= next_cmd:
            x1 = st["x1"]
            if x1 is not None:
                direction = -1.0 if x1 >= HIGH_M else (1.0 if x1 <= LOW_M else direction)
                seq += 1
                node.publish(keys.command, bus.Command(seq=seq, source_seq=0, device_time_us=0,
                                                       velocity_mps=direction * SPEED_MPS, enable=True))
            next_cmd += COMMAND_PERIOD_S
        node.poll(max(0.0, min(next_cmd, t_end) - time.monotonic()))
    cpu1 = (cpu_s(driver.pid), cpu_s(sim.pid), time.monotonic())
    last_status = status[-1] if status else None
    node.close()
    driver.send_signal(signal.SIGTERM)
    driver_rc = driver.wait(10)
    sim.send_signal(signal.SIGTERM)
    sim.wait(10)
    sim_err = sim.stderr.read()
    m = re.search(r"device time ([\d.]+) s after (\d+) samples \((\d+) frames dropped", sim_err)
    sim_rate = int(m.group(2)) / float(m.group(1)) if m else None
    wall = cpu1[2] - cpu0[2]
    span_s = (st["last_us"] - st["first_us"]) / 1e6 if st["n"] > 1 else 0.0
    print(json.dumps({
        "bench": "driver", "duration_s": args.duration, "rate_hz_requested": args.rate,
        "samples_on_bus": st["n"], "bus_seq_gaps": st["gaps"],
        "driver_seq_gaps": last_status.seq_gaps if last_status else None,
        "bus_rate_hz_device_time": round((st["n"] - 1) / span_s, 2) if span_s else None,
        "sim_rate_hz": round(sim_rate, 2) if sim_rate else None,
        "sim_frames_dropped_unread": int(m.group(3)) if m else None,
        "driver_cpu_pct": round(100 * (cpu1[0] - cpu0[0]) / wall, 1),
        "sim_cpu_pct": round(100 * (cpu1[1] - cpu0[1]) / wall, 1),
        "rx_to_bus_latency_us_p50": round(percentile(st["lat"], 0.5) / 1000, 1),
        "rx_to_bus_latency_us_p99": round(percentile(st["lat"], 0.99) / 1000, 1),
        "commands_sent_by_driver": last_status.commands_sent if last_status else None,
        "commands_rejected": last_status.commands_rejected if last_status else None,
        "stale_stops": last_status.stale_stops if last_status else None,
        "driver_exit_code": driver_rc,
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
