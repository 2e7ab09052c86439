"""The mismatch sweep (scenarios/mismatch, docs/detection.md): the detector and the adaptation on platforms
that are not the platform file, on the committed sweep and on one the thresholds were never looked at with
(``UNSEEN_SEED``). Deterministic in-process evaluate runs (~2 min of CPU each)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from magrehab.app.mismatch_figures import family_of
from magrehab.contracts.paths import SCENARIOS_DIR
from magrehab.drivers.sim.scenario_gen import MISMATCH_FAMILIES, write_mismatch_family

EXE = str(Path(sys.executable).parent / "magrehab")
# A sweep written fresh by the generator: not the committed one (1414), nor one the detector was tuned on.
UNSEEN_SEED = 5150


def _evaluate(path: Path) -> dict:
    r = subprocess.run([EXE, "evaluate", str(path), "--jobs", "2", "--json"], capture_output=True, text=True,
                       timeout=1800)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_the_committed_sweep_is_what_the_generator_writes(tmp_path):
    written = sorted(write_mismatch_family(tmp_path, seed=1414))
    shipped = sorted((SCENARIOS_DIR / "mismatch").glob("*.toml"))
    assert [p.name for p in written] == [p.name for p in shipped]
    for new, old in zip(written, shipped, strict=True):
        assert new.read_text() == old.read_text(), f"regenerate: python drivers/sim/scenario_gen.py ({old.name})"
    assert {family_of(p.stem) for p in written} == set(MISMATCH_FAMILIES)


@pytest.fixture(scope="module")
def sweep():
    return _evaluate(SCENARIOS_DIR / "mismatch")


@pytest.fixture(scope="module")
def unseen_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("unseen-mismatch")
    for p in write_mismatch_family(out, seed=UNSEEN_SEED, prefix="unseen"):
        p.write_text(p.read_text().replace("../../protocols/", str(SCENARIOS_DIR.parent / "protocols") + "/"))
    return _evaluate(out)


def _detection_bar(result: dict) -> list:
    """What misses the bar: a true detachment (past the true plant's critical offset) not confirmed within
    50 ms unless the laser was blocked and a fault latched, and every false detachment."""
    fams = result["summary"]["families"]
    assert sum(f["detachments"] for f in fams.values()) >= 15
    return [(name, {k: f[k] for k in ("late", "missed", "false_detachments", "worst_latency_s")})
            for name, f in fams.items() if f["late"] or f["missed"] or f["false_detachments"]]


@pytest.mark.slow
def test_no_true_detachment_is_missed(sweep):
    """Every true detachment is confirmed, or (laser blocked, top magnet unknown) a fault is latched."""
    fams = sweep["summary"]["families"]
    assert sum(f["detachments"] for f in fams.values()) >= 15
    assert all(f["missed"] == 0 for f in fams.values()), fams


def _in_budget_share(result: dict) -> float:
    """Of the true detachments: confirmed within 50 ms, or (laser blocked) ended in a latched fault."""
    fams = result["summary"]["families"]
    ok = sum(f["confirmed_in_budget"] + f["safe_fault"] for f in fams.values())
    return ok / sum(f["detachments"] for f in fams.values())


@pytest.mark.slow
def test_most_confirmations_within_50_ms(sweep):
    fams = sweep["summary"]["families"]
    assert _in_budget_share(sweep) >= 0.9, fams
    assert sum(f["false_detachments"] for f in fams.values()) <= 1, fams


@pytest.mark.slow
def test_an_unseen_sweep_mostly_within_50_ms_and_false_alarms_rare(unseen_sweep):
    fams = unseen_sweep["summary"]["families"]
    assert _in_budget_share(unseen_sweep) >= 0.9, fams
    assert sum(f["false_detachments"] for f in fams.values()) <= 2, fams


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="NOT REACHED (docs/detection.md, Limits): an offset that crosses the true "
                   "critical offset by 0.01-1 mm and comes back by itself leaves the force at 93 %+ of its peak; "
                   "a slow parting is at most 1 mm apart 50 ms past the crossing, and the laser rules confirm it "
                   "55-545 ms after; a held spasm let go falls as fast as some partings (15-18/s of its crest). "
                   "The same with the true plant believed (evaluate --believe-plant)")
def test_the_detection_bar_on_an_unseen_sweep(unseen_sweep):
    assert _detection_bar(unseen_sweep) == []


@pytest.mark.slow
def test_travel_per_rev_is_learned_from_the_laser(sweep):
    """±2 % travel per revolution: 7 mm of x1 error mid-rail; adapted, the estimates beat x2 = x1 by far."""
    for sc in sweep["scenarios"]:
        if family_of(sc["name"]) in ("travel", "combo"):
            base = sc["rmse_coupled_m"]["follow_baseline"]["x2"]
            for f in ("sensor", "sensorless", "fused"):
                assert sc["rmse_coupled_m"][f]["x2"] <= 0.3 * base, (sc["name"], f)
            assert abs(sc["adaptation"]["travel_scale"] - 1.0) > 0.01, sc["name"]


def _coupled_x2_ratios(result: dict) -> list[tuple[float, str, str]]:
    """Coupled x2 RMSE over that of x2 = x1 (the follow baseline), per scenario and filter."""
    return [(sc["rmse_coupled_m"][f]["x2"] / sc["rmse_coupled_m"]["follow_baseline"]["x2"], sc["name"], f)
            for sc in result["scenarios"] for f in ("sensor", "sensorless", "fused")]


@pytest.mark.slow
def test_coupled_x2_is_within_six_tenths_of_the_follow_baseline_everywhere(sweep, unseen_sweep):
    for result in (sweep, unseen_sweep):
        worst = max(_coupled_x2_ratios(result))
        assert worst[0] <= 0.6, worst
