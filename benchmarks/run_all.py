"""`make bench`: run every benchmarks/bench_*.py, collect their one-line JSON results into one document.

Writes benchmarks/results.json (and prints it) with machine information. Each benchmark compares against a
baseline measured in the same run (ratios), because this machine is shared and noisy.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
# Per-benchmark wall-clock cap: one stuck benchmark must not hang the suite.
TIMEOUT_S = 300
# Arguments that keep `make bench` within 10 minutes on 2 cores (each script's own default may be longer).
ARGS: dict[str, list[str]] = {
    "bench_driver": ["--duration", "30"],
    "bench_closed_loop": ["--duration", "15"],
}


def _ms(stats: dict | None) -> dict[str, float | None] | None:
    """{p50_us, p99_us, p99_9_us} → {p50, p99, p999} in milliseconds."""
    if not stats:
        return None
    return {k: (None if stats.get(f"{k2}_us") is None else round(stats[f"{k2}_us"] / 1000, 4))
            for k, k2 in (("p50", "p50"), ("p99", "p99"), ("p999", "p99_9"))}


def summary(results: dict[str, dict]) -> dict[str, object]:
    """The headline figures (issue 6's keys), each taken from the benchmark that measures it."""
    loop = results.get("bench_closed_loop", {})
    driver = results.get("bench_driver", {})
    sustained = driver.get("rate_hz_requested") if driver.get("bus_seq_gaps") == 0 else None
    cpu = {
        "sim_200hz": results.get("bench_sim", {}).get("sim_cpu_fraction_200hz"),
        "sim_1000hz": results.get("bench_sim", {}).get("sim_cpu_fraction_1000hz"),
        "driver_1000hz": None if driver.get("driver_cpu_pct") is None else driver["driver_cpu_pct"] / 100,
        "estimator_200hz": results.get("bench_estimator", {}).get("estimator_cpu_fraction_200hz"),
        "estimator_1000hz": results.get("bench_estimator", {}).get("estimator_cpu_fraction_1000hz"),
        **{f"viz_{k.removeprefix('viz_node_cpu_fraction_')}": v for k, v in results.get("bench_viz", {}).items()
           if k.startswith("viz_node_cpu_fraction_")},
    }
    return {
        "closed_loop_latency_ms": {r: _ms(loop.get(r, {}).get("closed_loop")) for r in ("200hz", "1000hz")},
        "closed_loop_latency_isolated_ms": {r: _ms(loop.get(r, {}).get("isolated", {}).get("closed_loop"))
                                            for r in ("200hz", "1000hz")},
        # The loop's per-sample work paced at the sample period against back to back (what the host adds).
        "loop_cycle_us": {k: results.get("bench_loop_cycle", {}).get(k) for k in ("back_to_back", "paced_5ms",
                                                                                   "paced_1ms")},
        "session_cpu_cores": {f"{d}_{r}": loop.get(r, {}).get(d, {}).get("cpu_cores")
                              for r in ("200hz", "1000hz") for d in ("composed", "isolated")},
        "zenoh_roundtrip_ms": {r: _ms(loop.get(r, {}).get("raw_zenoh_3hop")) for r in ("200hz", "1000hz")},
        # The highest rate measured without a sequence gap (the simulated platform tops out at its 1 kHz physics).
        "max_sustained_rate_hz": sustained,
        "replay_speed_x": results.get("bench_replay", {}).get("replay_speed_x"),
        "replay_total_speed_x_60s": results.get("bench_replay", {}).get("total_speed_x_60s"),
        "estimator_node_import_s": results.get("bench_startup", {}).get("estimator_node_import_s"),
        "evaluate_speed_x": results.get("bench_evaluate", {}).get("evaluate_speed_x"),
        "cpu_fraction_per_process": cpu,
        "ekf_step_us": {k: results.get("bench_estimator", {}).get(k)
                        for k in ("ekf_step_us", "minimal_numpy_step_us", "ratio_ours_to_minimal",
                                  "dual_step_us_200hz", "ratio_dual_step_to_minimal")},
        # The Arduino Mega build (bench_firmware: avr-size, and its control tick under simavr vs 16000 cycles).
        "firmware": {k: results.get("bench_firmware", {}).get(k)
                     for k in ("flash_bytes", "ram_bytes", "tick_cycles_max", "budget_cycles_per_tick",
                               "tick_budget_fraction", "uart_fraction_1000hz")},
        # The floor under every latency above: how late this host alone makes 1 kHz deadlines (its freezes).
        "host_freeze": {k: results.get("bench_host_freeze", {}).get(k)
                        for k in ("implied_p99_ms", "deadlines_late_over_5ms", "frozen_share_over_5ms",
                                  "longest_freeze_ms")},
    }


def main() -> int:
    results: dict[str, object] = {}
    failures = 0
    for bench in sorted(HERE.glob("bench_*.py")):
        t0 = time.monotonic()
        try:
            r = subprocess.run([sys.executable, str(bench), *ARGS.get(bench.stem, [])], capture_output=True,
                               text=True, timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            results[bench.stem] = {"error": f"timed out after {TIMEOUT_S} s"}
            failures += 1
            continue
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        if r.returncode != 0 or not lines:
            tail = (r.stderr.strip().splitlines() or ["no output"])[-1]
            results[bench.stem] = {"error": f"exit {r.returncode}: {tail}"}
            failures += 1
            continue
        entry = json.loads(lines[-1])
        entry["wall_s"] = round(time.monotonic() - t0, 1)
        results[bench.stem] = entry
    doc = {
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "cpus": os.cpu_count(), "processor": platform.processor() or platform.machine()},
        "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **summary({k: v for k, v in results.items() if isinstance(v, dict)}),
        "benchmarks": results,
    }
    text = json.dumps(doc, indent=2)
    (HERE / "results.json").write_text(text + "\n")
    print(text)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
