"""`magrehab replay FILE --speed max` end to end, start-up included, on a 60 s recording, as a multiple of real time.

Prints ONE JSON line. The recording: a fresh 60 s simulated session at 200 Hz (``magrehab session start --sim
--duration 60``, ~70 s; ``--recording FILE`` reuses one). Then, in the same run, the whole command is timed from
launch to exit (``time`` as a user sees it: imports, reading the file, the replay, writing OUT):

* ``total_speed_x``: the default, composed replay (one loop, its file writer beside it): device time /
  end-to-end wall time (target ≥ 50);
* ``isolated_total_speed_x``: ``--isolate`` (the replay node, estimator, supervisor and viz nodes over Zenoh),
  the baseline: ``ratio`` = composed / isolated;
* ``cpu_s``: CPU seconds of every process of each (a loaded machine shares its cores by process, so there the
  wall-clock ratio flatters the four processes of ``--isolate``): ``cpu_ratio`` = isolated / composed;
* ``estimator_core_speed_x``: the estimator core (``DualEstimator``) alone in this process on the same samples, the
  ceiling of any replay; ``estimator_share`` = its time / the composed replay's end-to-end time.

``replay_speed_x`` is the composed replay's own loop (its done line: first item to OUT closed), ``fixed_s`` what the
end-to-end time adds to it (start-up, reading, imports), ``total_speed_x_60s`` the end-to-end speed scaled to 60 s
of device time. ``startup_s``: the end-to-end time of a composed replay of the first 0.5 s only (imports, reading
the whole file, a small OUT), what any replay costs before its first sample.

Each deployment is timed ``--repeat`` times, alternating, and the best run is reported (``total_speed_x_median``:
the composed median): on a machine others share, the best is the closest to what the code itself costs.

Bytecode: every command runs with ``PYTHONPYCACHEPREFIX`` in the run's folder, filled by one untimed run of each
deployment first, as any installed package has its ``.pyc``. Without it a machine that sets
``PYTHONDONTWRITEBYTECODE`` compiles every magrehab module from source at each start (~0.06 s of a composed
replay); ``--no-bytecode`` measures that (``bytecode`` says which).

Run it at ``nice -n -10`` on a machine others load at nice 15 (kernel autogroup off), or the wall figures are theirs.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import statistics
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
from magrehab.viz.replay import REPLAYED_KINDS  # noqa: E402
from magrehab.viz.replay_inputs import read_replay_inputs  # noqa: E402

MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
PROTOCOL = ROOT / "protocols" / "paper-15rpm.toml"
RECORDING_S = 60


def make_recording(folder: Path, env: dict[str, str]) -> Path:
    """A fresh 60 s simulated session (composed, recording; no viewer)."""
    out = folder / "session-60s.rrd"
    subprocess.run([str(MAGREHAB), "session", "start", "--sim", "--duration", str(RECORDING_S), "--viewer", "none",
                    "--no-status", "--record", str(out), "--run-dir", str(folder / "run-session"),
                    "--protocol", str(PROTOCOL)], capture_output=True, text=True, env=env, timeout=600, check=False)
    if not out.exists():
        raise SystemExit(f"the 60 s session left no recording ({folder / 'run-session'})")
    return out


def estimator_s(samples: list) -> float:
    params = load_platform(None)
    est = DualEstimator(params)
    t0 = time.perf_counter()
    for s in samples:
        est.step(estimator_input(params, s))
    return time.perf_counter() - t0


def replay_run(recording: Path, folder: Path, env: dict[str, str], *extra: str) -> dict[str, float]:
    """One ``magrehab replay --speed max``: its done line's fields and the end-to-end wall time."""
    out = folder / f"out-{len(list(folder.glob('out-*')))}.rrd"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    r = subprocess.run([str(MAGREHAB), "replay", str(recording), "--speed", "max", "--record", str(out),
                        "--no-progress", "--run-dir", str(folder / f"run-{out.stem}"), *extra],
                       capture_output=True, text=True, env=env, timeout=900, check=False)
    total_s = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)  # every process of the replay (the launcher waits for its)
    cpu_s = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    done = next((ln for ln in r.stdout.splitlines() if " done " in ln), "")
    f = dict(re.findall(r"(\w+)=(\S+)", done))
    if r.returncode != 0 or not f or f.get("drained") != "True":
        raise SystemExit(f"replay {extra} failed ({r.returncode}): {r.stdout[-500:]} {r.stderr[-500:]}")
    return {"device_s": float(f["device_s"]), "loop_wall_s": float(f["wall_s"]), "speed_x": float(f["speed_x"]),
            "total_wall_s": total_s, "cpu_s": cpu_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", type=Path, help="A recording to replay (default: make a fresh 60 s one).")
    ap.add_argument("--repeat", type=int, default=3, help="Runs of each deployment, alternating; the best counts.")
    ap.add_argument("--no-bytecode", action="store_true",
                    help="Leave PYTHONDONTWRITEBYTECODE as it is (modules compiled from source at each start).")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        env = dict(os.environ, HOME=tmp)
        recording = args.recording or make_recording(folder, env)
        samples = read_replay_inputs(recording, REPLAYED_KINDS).sample_messages()
        if not args.no_bytecode:
            warm = dict(env, PYTHONPYCACHEPREFIX=str(folder / "pycache"))
            warm.pop("PYTHONDONTWRITEBYTECODE", None)
            for extra in ((), ("--isolate",)):  # untimed: writes the bytecode of what each imports
                replay_run(recording, folder, warm, "--to", "0.5", *extra)
            env["PYTHONPYCACHEPREFIX"] = warm["PYTHONPYCACHEPREFIX"]
        startup = replay_run(recording, folder, env, "--to", "0.5")
        runs: dict[str, list[dict[str, float]]] = {"composed": [], "isolated": []}
        for _ in range(max(1, args.repeat)):
            runs["composed"].append(replay_run(recording, folder, env))
            runs["isolated"].append(replay_run(recording, folder, env, "--isolate"))
        composed, isolated = (min(r, key=lambda x: x["total_wall_s"]) for r in runs.values())
        est_s = estimator_s(samples)
    device_s = composed["device_s"]
    total_x = device_s / composed["total_wall_s"]
    isolated_x = isolated["device_s"] / isolated["total_wall_s"]
    fixed_s = max(0.0, composed["total_wall_s"] - composed["loop_wall_s"])
    out = {"bench": "replay", "recording_s": round(device_s, 2), "samples": len(samples),
           "total_speed_x": round(total_x, 1), "total_wall_s": round(composed["total_wall_s"], 2),
           "isolated_total_speed_x": round(isolated_x, 1), "isolated_total_wall_s": round(isolated["total_wall_s"], 2),
           "ratio": round(total_x / isolated_x, 2), "cpu_s": round(composed["cpu_s"], 2),
           "isolated_cpu_s": round(isolated["cpu_s"], 2), "cpu_ratio": round(isolated["cpu_s"] / composed["cpu_s"], 2),
           "replay_speed_x": composed["speed_x"], "startup_s": round(startup["total_wall_s"], 2),
           "isolated_replay_speed_x": isolated["speed_x"], "fixed_s": round(fixed_s, 2),
           "total_speed_x_60s": round(60.0 / (fixed_s + 60.0 / composed["speed_x"]), 1),
           "estimator_core_speed_x": round(device_s / est_s, 1),
           "estimator_share": round(est_s / composed["total_wall_s"], 2),
           "total_speed_x_median": round(device_s / statistics.median(r["total_wall_s"] for r in runs["composed"]), 1),
           "repeat": len(runs["composed"]), "bytecode": not args.no_bytecode,
           "target_total_x_60s": 50, "cpu_count": os.cpu_count(), "load_1min": round(os.getloadavg()[0], 2)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
