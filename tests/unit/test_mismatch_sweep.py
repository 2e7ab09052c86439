"""The mismatch sweep (scenarios/mismatch, docs/detection.md): the detector and the adaptation on platforms
that are not the platform file. Deterministic in-process evaluate runs (~2–3 min of CPU in all)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from magrehab.app.mismatch_figures import family_of
from magrehab.contracts.paths import SCENARIOS_DIR
from magrehab.drivers.sim.scenario_gen import MISMATCH_FAMILIES, write_mismatch_family

EXE = str(Path(sys.executable).parent / "magrehab")


def test_the_committed_sweep_is_what_the_generator_writes(tmp_path):
    written = sorted(write_mismatch_family(tmp_path, seed=1414))
    shipped = sorted((SCENARIOS_DIR / "mismatch").glob("*.toml"))
    assert [p.name for p in written] == [p.name for p in shipped]
    for new, old in zip(written, shipped, strict=True):
        assert new.read_text() == old.read_text(), f"regenerate: python drivers/sim/scenario_gen.py ({old.name})"
    assert {family_of(p.stem) for p in written} == set(MISMATCH_FAMILIES)


@pytest.fixture(scope="module")
def sweep():
    r = subprocess.run([EXE, "evaluate", str(SCENARIOS_DIR / "mismatch"), "--jobs", "2", "--json"],
                       capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.slow
def test_no_true_detachment_is_missed(sweep):
    """Every true detachment is confirmed, or (laser blocked, top magnet unknown) a fault is latched."""
    fams = sweep["summary"]["families"]
    assert sum(f["detachments"] for f in fams.values()) >= 15
    assert all(f["missed"] == 0 for f in fams.values()), fams


@pytest.mark.slow
def test_most_confirmations_within_50_ms(sweep):
    fams = sweep["summary"]["families"]
    total = sum(f["detachments"] - f["safe_fault"] for f in fams.values())
    in_budget = sum(f["confirmed_in_budget"] for f in fams.values())
    assert in_budget >= 0.9 * total, fams
    assert max(f["worst_latency_s"] or 0.0 for f in fams.values()) <= 0.080


@pytest.mark.slow
def test_travel_per_rev_is_learned_from_the_laser(sweep):
    """±2 % travel per revolution: 7 mm of x1 error mid-rail; adapted, the estimates beat x2 = x1 by far."""
    for sc in sweep["scenarios"]:
        if family_of(sc["name"]) in ("travel", "combo"):
            base = sc["rmse_coupled_m"]["follow_baseline"]["x2"]
            for f in ("sensor", "sensorless", "fused"):
                assert sc["rmse_coupled_m"][f]["x2"] <= 0.3 * base, (sc["name"], f)
            assert abs(sc["adaptation"]["travel_scale"] - 1.0) > 0.01, sc["name"]


@pytest.mark.slow
def test_coupled_x2_beats_the_follow_baseline_outside_the_stiff_couplings(sweep):
    # docs/detection.md, "Limits": a thinner plate (× 0.9) moves the peak offset too, which a coupling gain
    # cannot fit; holding a spasm, the sensor-based filter takes the detached branch (measured 0.92).
    stiff = {"mismatch-plate-02"}
    for sc in sweep["scenarios"]:
        base = sc["rmse_coupled_m"]["follow_baseline"]["x2"]
        limit = 1.0 if sc["name"] in stiff else 0.6
        for f in ("sensor", "sensorless", "fused"):
            assert sc["rmse_coupled_m"][f]["x2"] <= limit * base, (sc["name"], f)
