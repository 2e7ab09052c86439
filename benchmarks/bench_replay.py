"""Speed of `magrehab replay --speed max` as a multiple of real time, beside the estimator core's own speed.

Prints ONE JSON line. The replay runs the real processes (estimator, supervisor, viz recording, replay node)
over the committed sample (recordings/sample-spasm-laser.rrd, 200 Hz); its speed is device time over the
replay node's wall time from its first publish to the last sample's command (``speed_x`` of its done line;
the viz node writes its backlog after that, before the footer: ``total_wall_s`` includes it and the process
start-up). The ceiling, measured in the same run on the same samples: the estimator core
(``DualEstimator``) alone in this process. ``ratio`` = replay / ceiling.

End to end, start-up included: ``fixed_s`` (process start-up, imports, the viz node's backlog and teardown:
``total_wall_s`` less the replay node's own wall time) does not grow with the recording, so a 60 s
recording takes ``fixed_s + 60 / replay_speed_x``: ``total_speed_x_60s`` (target ≥ 50×).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from magrehab.contracts.config import load_platform  # noqa: E402
from magrehab.estimation.estimator import DualEstimator  # noqa: E402
from magrehab.nodes.estimator import estimator_input  # noqa: E402
from magrehab.viz.recordings import read_recording  # noqa: E402

SAMPLE = ROOT / "recordings" / "sample-spasm-laser.rrd"
MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"


def estimator_ceiling_x(samples: list, device_s: float) -> float:
    params = load_platform(None)
    est = DualEstimator(params)
    t0 = time.perf_counter()
    for s in samples:
        est.step(estimator_input(params, s))
    return device_s / (time.perf_counter() - t0)


def replay_run() -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.monotonic()
        r = subprocess.run([str(MAGREHAB), "replay", str(SAMPLE), "--speed", "max", "--record",
                            str(Path(tmp) / "out.rrd"), "--no-progress", "--run-dir", str(Path(tmp) / "run")],
                           capture_output=True, text=True, env=dict(os.environ, HOME=tmp), timeout=300, check=False)
        total = time.monotonic() - t0
    done = next((ln for ln in r.stdout.splitlines() if " done " in ln), "")
    f = dict(re.findall(r"(\w+)=(\S+)", done))
    if r.returncode != 0 or not f:
        raise SystemExit(f"replay failed ({r.returncode}): {r.stdout[-500:]} {r.stderr[-500:]}")
    return {"speed_x": float(f["speed_x"]), "wall_s": float(f["wall_s"]), "device_s": float(f["device_s"]),
            "samples_per_s": float(f["samples_per_s"]), "total_wall_s": round(total, 3)}


def main() -> None:
    rec = read_recording(SAMPLE)
    samples = rec.sample_messages()
    device_s = (samples[-1].device_time_us - samples[0].device_time_us) * 1e-6
    ceiling = estimator_ceiling_x(samples, device_s)
    rep = replay_run()
    fixed_s = max(0.0, rep["total_wall_s"] - rep["wall_s"])
    out = {"bench": "replay", "recording": SAMPLE.name, "samples": len(samples), "device_s": round(device_s, 3),
           "replay_speed_x": rep["speed_x"], "replay_samples_per_s": rep["samples_per_s"],
           "replay_total_wall_s": rep["total_wall_s"], "total_speed_x": round(device_s / rep["total_wall_s"], 2),
           "estimator_core_speed_x": round(ceiling, 1), "ratio": round(rep["speed_x"] / ceiling, 3),
           "fixed_s": round(fixed_s, 2), "total_speed_x_60s": round(60.0 / (fixed_s + 60.0 / rep["speed_x"]), 1),
           "target_x": 20, "target_total_x_60s": 50, "cpu_count": os.cpu_count(), "load_1min": os.getloadavg()[0]}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
