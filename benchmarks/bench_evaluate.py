"""Speed of `magrehab evaluate` as a multiple of real time, for one paper scenario on one core.

Prints ONE JSON line. Baselines in the same run: the simulated platform alone over the same device time (the
floor evaluate cannot go below: the world in C, ``firmware_only_speed_x``), so ``ratio_to_firmware_only`` says what
the estimator, scheduler and the closed loop add; and the same scenario with the world in Python
(``SimulatedFirmware(compiled=False)``, plant.py/patient.py/sensors.py: ``python_world_speed_x``,
``python_world_firmware_only_speed_x``), so ``compiled_world_gain`` says what the compiled world gives. Then a run
with each part timed (``share``: where the CPU goes, in % of that run; the timing itself adds ~1 µs per call). CPU
time (process_time), the fastest of ``--repeats`` runs of each (a shared host only ever adds time). Target:
evaluate ≥ 100× real time.

The EKF's numba kernels are loaded once per process (from numba's cache) before anything is timed, as an
evaluate of many scenarios loads them once: ``kernel_load_cpu_s`` is that cost, apart, and
``evaluate_speed_with_load_x`` the one scenario with it (a single-scenario evaluate's start-up).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from magrehab.app import evaluation  # noqa: E402
from magrehab.app.evaluation import run_scenario  # noqa: E402
from magrehab.contracts.config import load_platform  # noqa: E402
from magrehab.drivers.protocol import Command, Sample  # noqa: E402
from magrehab.drivers.sim.firmware import SimulatedFirmware  # noqa: E402
from magrehab.drivers.sim.scenario import load_scenario  # noqa: E402
from magrehab.estimation import jit  # noqa: E402
from magrehab.scheduler.protocol_file import load_protocol  # noqa: E402

SCENARIO = ROOT / "scenarios" / "paper-12" / "participant-02.toml"
PROTOCOL = ROOT / "protocols" / "paper-25rpm.toml"
PARTS = {"firmware": (SimulatedFirmware, ("tick", "advance", "handle")),
         "estimator": (evaluation.DualEstimator, ("step",)),
         "supervisor": (evaluation.SupervisorCore, ("step",)),
         "scheduler": (evaluation.TrajectoryScheduler, ("step",))}


def _shares(params, scenario, protocol) -> dict[str, float]:
    """One more run with the parts' methods wrapped in CPU timers; % of the run per part, the rest is the loop."""
    spent = dict.fromkeys(PARTS, 0.0)
    saved = []
    clock = time.process_time

    def timed(part, fn):
        def wrapper(*a, **k):
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                spent[part] += clock() - t0
        return wrapper

    for part, (cls, names) in PARTS.items():
        for name in names:
            saved.append((cls, name, getattr(cls, name)))
            setattr(cls, name, timed(part, getattr(cls, name)))
    try:
        t0 = clock()
        run_scenario(params, scenario, protocol)
        total = clock() - t0
    finally:
        for cls, name, fn in saved:
            setattr(cls, name, fn)
    out = {part: round(100 * s / total, 1) for part, s in spent.items()}
    out["loop"] = round(100 - sum(out.values()), 1)
    return out


def _firmware_only_cpu_s(params, scenario, device_s: float, compiled: bool) -> float:
    """The world alone, commanded once per SAMPLE as evaluate does (a slow constant velocity)."""
    fw = SimulatedFirmware(params, scenario, compiled=compiled)
    n_ticks = round(device_s * params.firmware.physics_rate_hz)
    ticks = seq = 0
    t0 = time.process_time()
    while ticks < n_ticks:
        ran, sent = fw.advance(n_ticks - ticks)
        ticks += ran
        for msg in sent:
            if isinstance(msg, Sample):
                seq += 1
                fw.handle(Command(seq, 0.02, True))
    return time.process_time() - t0


def _evaluate_cpu_s(params, scenario, protocol, compiled: bool) -> tuple[float, dict]:
    saved = evaluation.SimulatedFirmware
    evaluation.SimulatedFirmware = functools.partial(SimulatedFirmware, compiled=compiled)
    try:
        t0 = time.process_time()
        result = run_scenario(params, scenario, protocol)
        return time.process_time() - t0, result
    finally:
        evaluation.SimulatedFirmware = saved


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--device-seconds", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3, help="runs of each measurement; the fastest is reported")
    args = ap.parse_args()
    params = load_platform()
    scenario = dataclasses.replace(load_scenario(SCENARIO), duration_s=args.device_seconds)
    protocol = load_protocol(PROTOCOL, params)
    t0 = time.process_time()
    if jit.kernels() is None:
        raise SystemExit(f"the EKF kernels did not load: {jit.status().reason}")
    kernel_load_cpu_s = time.process_time() - t0

    repeats = max(1, args.repeats)
    runs = [_evaluate_cpu_s(params, scenario, protocol, compiled=True) for _ in range(repeats)]
    evaluate_cpu_s, result = min(runs, key=lambda r: r[0])
    if any(r[1] != result for r in runs):
        raise SystemExit("two runs of the same scenario gave different figures")
    python_runs = [_evaluate_cpu_s(params, scenario, protocol, compiled=False) for _ in range(repeats)]
    python_cpu_s = min(r[0] for r in python_runs)
    if any(r[1] != result for r in python_runs):
        raise SystemExit("the compiled and the Python world gave different figures")
    firmware_cpu_s = min(_firmware_only_cpu_s(params, scenario, args.device_seconds, compiled=True)
                         for _ in range(repeats))
    python_firmware_cpu_s = min(_firmware_only_cpu_s(params, scenario, args.device_seconds, compiled=False)
                                for _ in range(repeats))

    device_s = result["duration_s"]
    samples = result["samples"]
    print(json.dumps({
        "bench": "evaluate_speed",
        "scenario": SCENARIO.name,
        "device_s": device_s,
        "evaluate_speed_x": round(device_s / evaluate_cpu_s, 1),
        "repeats": repeats,
        "evaluate_us_per_sample": round(evaluate_cpu_s / samples * 1e6, 1),
        "kernel_load_cpu_s": round(kernel_load_cpu_s, 3),
        "evaluate_speed_with_load_x": round(device_s / (evaluate_cpu_s + kernel_load_cpu_s), 1),
        "firmware_only_speed_x": round(args.device_seconds / firmware_cpu_s, 1),
        "ratio_to_firmware_only": round(firmware_cpu_s / evaluate_cpu_s, 3),
        "python_world_speed_x": round(device_s / python_cpu_s, 1),
        "python_world_firmware_only_speed_x": round(args.device_seconds / python_firmware_cpu_s, 1),
        "compiled_world_gain": round(python_cpu_s / evaluate_cpu_s, 2),
        "share_pct": _shares(params, scenario, protocol),
        "target_x": 100,
    }))


if __name__ == "__main__":
    main()
