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


def main() -> int:
    results: dict[str, object] = {}
    failures = 0
    for bench in sorted(HERE.glob("bench_*.py")):
        t0 = time.monotonic()
        try:
            r = subprocess.run([sys.executable, str(bench)], capture_output=True, text=True, timeout=TIMEOUT_S)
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
        "benchmarks": results,
    }
    text = json.dumps(doc, indent=2)
    (HERE / "results.json").write_text(text + "\n")
    print(text)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
