"""Sample → estimate latency across processes on loopback, beside a raw Zenoh ping-pong in the same run.

A real simulated session (`magrehab session start --sim`) runs at 200 Hz and then 1 kHz; an observer node
joins it and, for every seq, takes the time from the driver receiving the sample (``Sample.host_rx_ns``, wall
clock of this machine) to the observer receiving its estimate: driver → estimator → observer, two hops plus
the estimator's work. The baseline is bench_bus's raw 64-byte ping-pong (also two hops) measured in this run.
Prints ONE JSON line; p50/p99 in ms; estimator coverage (estimates per sample) as a check.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_bus import measure  # noqa: E402
from magrehab.contracts.bus import BusConfig, Node  # noqa: E402
from magrehab.contracts.keys import SessionKeys  # noqa: E402
from magrehab.contracts.messages import Estimate, Sample  # noqa: E402
from magrehab.contracts.session_credentials import join_auth  # noqa: E402

MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
RUN_S = 20.0
WARMUP_S = 3.0


def _quantiles_ms(values_ns: list[int]) -> dict[str, float]:
    v = sorted(values_ns)
    if not v:
        return {"p50": None, "p99": None, "n": 0}
    return {"p50": round(v[len(v) // 2] / 1e6, 3), "p99": round(v[min(len(v) - 1, int(len(v) * 0.99))] / 1e6, 3),
            "n": len(v)}


def run_once(rate_hz: int, run_dir: Path) -> dict:
    session = f"bench-{uuid.uuid4().hex[:6]}"
    proc = subprocess.Popen([str(MAGREHAB), "session", "start", "--sim", "--rate", str(rate_hz), "--duration",
                             f"{RUN_S:g}", "--no-status", "--session", session, "--run-dir", str(run_dir / session),
                             "--viewer", "none", "--record", str(run_dir / f"{session}.rrd")],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    rx: dict[int, int] = {}
    lat: list[int] = []
    samples = estimates = 0
    try:
        first = proc.stdout.readline()
        info = json.loads(Path(first.split(" endpoints ", 1)[1].strip()).read_text())
        keys = SessionKeys(session)
        node = Node(BusConfig.joiner(tuple(info["endpoints"].values()),
                                     auth=join_auth(run_dir / session, keys)), keys, "bench")
        t_start = time.monotonic()

        def on_sample(s: Sample) -> None:
            nonlocal samples
            samples += 1
            rx[s.seq] = s.host_rx_ns

        def on_estimate(e: Estimate) -> None:
            nonlocal estimates
            now = time.time_ns()
            estimates += 1
            t0 = rx.pop(e.seq, None)
            if t0 is not None and time.monotonic() - t_start > WARMUP_S:
                lat.append(now - t0)

        with node:
            node.subscribe(keys.sample, Sample, on_sample)
            node.subscribe(keys.estimate, Estimate, on_estimate)
            while proc.poll() is None:
                node.poll(0.05)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=15)
    out = _quantiles_ms(lat)
    out["estimates_per_sample"] = round(estimates / samples, 5) if samples else None
    return out


def main() -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        result = {"bench": "sample_to_estimate_latency"}
        for rate in (200, 1000):
            result[f"{rate}hz"] = run_once(rate, Path(tmp))
        raw = measure("ours")
        result["raw_zenoh_pingpong_ms"] = {"p50": round(raw["p50_us"] / 1000, 3), "p99": round(raw["p99_us"] / 1000, 3)}
        raw_p50 = result["raw_zenoh_pingpong_ms"]["p50"]
        for rate in ("200hz", "1000hz"):
            if result[rate]["p50"]:
                result[f"ratio_{rate}_p50_to_raw_p50"] = round(result[rate]["p50"] / raw_p50, 2)
        print(json.dumps(result))


if __name__ == "__main__":
    main()
