"""`magrehab calibrate` on unseen seeds and mismatches: Kd and travel errors, coupled x2 with the calibration.

Each case: a 2-minute simulated run of protocols/calibration.toml (participant pushing 3 N RMS) on a plant with
Kd × k and travel per rev × t; the device samples only go to ``calibrate``; then the same scenario is evaluated
with magrehab believing the result. ~1 min of CPU per case.

    .venv/bin/python scripts/calibration_check.py [SEED,KD,TRAVEL ...]
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
from magrehab.app.calibrate import CalibrationInput, calibrate
from magrehab.app.evaluation import run_scenario
from magrehab.contracts.calibration import apply_calibration
from magrehab.contracts.config import load_platform
from magrehab.drivers.driver_core import sample_to_bus
from magrehab.drivers.sim.scenario import load_scenario
from magrehab.scheduler.protocol_file import load_protocol

ROOT = Path(__file__).resolve().parent.parent
CASES = ("21,1.2,0.985", "33,0.75,1.015", "47,1.0,1.0", "58,0.9,0.98", "15,0.8,1.01")
WRITTEN = ("drive.travel_per_rev_m", "magnet.energy_constant_n_per_m2")


def check(seed: int, kd: float, travel: float) -> str:
    params = load_platform()
    protocol = load_protocol(ROOT / "protocols" / "calibration.toml", params)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "s.toml"
        path.write_text(f'name = "check"\nseed = {seed}\nduration_s = 120.0\n[participant]\nhand_load_kg = 0.6\n'
                        f"voluntary_force_n = 3.0\n[plant]\nKd = {kd}\ntravel_per_rev = {travel}\n")
        scenario = load_scenario(path)
    raw: list = []
    plain = run_scenario(params, scenario, protocol, record=raw)
    bus = [sample_to_bus(params, m, 0) for m in raw]
    columns = {f: np.array([getattr(b, f) for b in bus]) for f in bus[0].__struct_fields__}
    result = calibrate([CalibrationInput(f"seed {seed}", columns)], params)
    believed = apply_calibration(params, result.overrides(WRITTEN))  # what `calibrate --out` writes
    calibrated = run_scenario(params, scenario, protocol, believed=believed)
    k = result.parameters["magnet.energy_constant_n_per_m2"]
    t = result.parameters["drive.travel_per_rev_m"]
    kd_err = k.value / (params.magnet.energy_constant_n_per_m2 * kd) - 1
    tr_err = t.value / (params.drive.travel_per_rev_m * travel) - 1
    x2 = [max(r["rmse_coupled_m"][f]["x2"] for f in ("sensor", "sensorless", "fused")) for r in (plain, calibrated)]
    return (f"| {seed} | {kd} | {travel} | {kd_err * 100:+.1f} % (σ {k.uncertainty / k.value * 100:.1f} %) | "
            f"{tr_err * 100:+.3f} % | {x2[0] * 1e3:.3f} | {x2[1] * 1e3:.3f} | {len(calibrated['faults'])} |")


if __name__ == "__main__":
    print("| seed | Kd × | travel × | Kd error | travel error | coupled x2 mm, file | calibrated | faults |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for case in sys.argv[1:] or CASES:
        s, k, t = case.split(",")
        print(check(int(s), float(k), float(t)), flush=True)
