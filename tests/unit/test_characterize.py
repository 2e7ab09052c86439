"""The paper's characterisation trials through the real CLI (--json)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from magrehab.contracts.config import load_platform
from magrehab.drivers.sim.characterization import dynamic_run
from magrehab.drivers.sim.plant import SimulatedPlant

EXE = str(Path(sys.executable).parent / "magrehab")


def test_static_json_matches_the_paper():
    r = subprocess.run([EXE, "characterize", "static", "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["peak_force_n"] == pytest.approx(13.8, rel=0.05)
    assert out["critical_offset_m"] == pytest.approx(3.5e-3, rel=0.05)
    assert 1000 < out["detach_load_g"] < 1700  # paper: held 1000 g, detached completely at 1700 g
    by_load = {row["load_g"]: row["offset_m"] for row in out["loads"]}
    assert by_load[1000] is not None and 0 < by_load[1000] < out["critical_offset_m"]
    assert by_load[1700] is None
    held = [row["offset_m"] for row in out["loads"] if row["offset_m"] is not None]
    assert held == sorted(held)


def test_static_detach_load_agrees_with_the_stick_slip_plant():
    """Pull the top magnet with the bottom one held by the servo: holds just below, parts just above."""
    params = load_platform()
    detach_g = json.loads(subprocess.run([EXE, "characterize", "static", "--json"], capture_output=True,
                                         text=True, timeout=60).stdout)["detach_load_g"]
    g = params.mass.gravity_mps2
    for load_g, should_hold in ((detach_g * 0.97, True), (detach_g * 1.03, False)):
        plant = SimulatedPlant(params, hand_load_kg=0.0)
        critical = plant.model.critical_offset_m
        for i in range(3000):  # 3 s, the pull ramps up over the first second
            pull = -min(1.0, i / 1000) * load_g / 1000 * g
            plant.step(0.0, pull)
        held = abs(plant.offset_m) < critical
        assert held == should_hold, (load_g, plant.offset_m)


def test_dynamic_run_holds_1000g_and_heavier_weights_lag_more():
    params = load_platform()
    light = dynamic_run(params, 30.0, 0.0)
    heavy = dynamic_run(params, 30.0, 1000.0)
    assert not heavy["detached"]
    assert heavy["max_offset_m"] > light["max_offset_m"]
    assert heavy["travel_m"] == pytest.approx(0.60, abs=0.002)


def test_dynamic_json_shape():
    r = subprocess.run([EXE, "characterize", "dynamic", "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    runs = json.loads(r.stdout)["runs"]
    assert {(x["speed_rpm"], x["weight_g"]) for x in runs} >= {(10.0, 0.0), (20.0, 1000.0), (30.0, 1000.0)}
    for x in runs:
        assert set(x) >= {"speed_rpm", "weight_g", "max_offset_m", "rms_offset_m", "detached"}
        assert 0 <= x["rms_offset_m"] <= x["max_offset_m"]
