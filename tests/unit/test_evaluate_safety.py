"""`magrehab evaluate` with the safety supervisor in the loop: spasms detected, recovered or faulted safely,
and no false alarm in hours of nominal use. Thresholds are the issue's."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from magrehab.contracts.paths import SCENARIOS_DIR
from magrehab.drivers.sim.patient import SPASM_SETTLE_S
from magrehab.drivers.sim.scenario import load_scenario
from magrehab.drivers.sim.scenario_gen import write_spasm_family

EXE = str(Path(sys.executable).parent / "magrehab")
JOBS = "2"


def _evaluate(path: Path) -> dict:
    r = subprocess.run([EXE, "evaluate", str(path), "--jobs", JOBS, "--json"], capture_output=True, text=True,
                       timeout=1800)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _check_spasms(result: dict) -> None:
    rows = [(sc, d) for sc in result["scenarios"] for d in sc["detachments"]]
    assert rows, "the spasm scenarios must detach the magnets"
    for sc, d in rows:
        assert d["detected_s"] is not None, (sc["name"], d)
        assert d["detected_s"] - d["true_s"] <= 0.050, (sc["name"], d)
    with_laser = [d for _, d in rows if not d["laser_blocked"]]
    quick = [d for d in with_laser if d["reattached_s"] is not None and d["reattached_s"] - d["true_s"] <= 3.0]
    assert len(quick) >= 0.9 * len(with_laser), [d for d in with_laser if d not in quick]
    for sc in result["scenarios"]:
        assert sc["end_stop_hits"] == 0, sc["name"]
        # The documented trade-off (docs/safety.md): a strong spasm the coupling only just holds may raise
        # a false alarm — during the spasm or while the tensed limb pulls back after it, never elsewhere.
        spasms = [(p.at_s, p.at_s + p.duration_s + SPASM_SETTLE_S) for p in load_scenario(sc["path"]).perturbations]
        for t in sc["false_detections_s"]:
            assert any(start <= t <= end for start, end in spasms), (sc["name"], t)
        unconfirmed = [d for d in sc["detachments"] if d["reattached_s"] is None]
        if unconfirmed:  # where re-attachment could not be confirmed: motor stopped, fault latched
            assert sc["final_state"] == "fault" and sc["faults"], sc["name"]
        else:
            assert sc["final_state"] in ("running", "done"), (sc["name"], sc["faults"])


def test_shipped_spasm_scenarios():
    result = _evaluate(SCENARIOS_DIR / "spasms")
    _check_spasms(result)
    blocked = [d for sc in result["scenarios"] for d in sc["detachments"] if d["laser_blocked"]]
    assert blocked and all(d["reattached_s"] is None for d in blocked)  # never recover to a guess


def test_unseen_spasm_scenarios(tmp_path):
    write_spasm_family(tmp_path, 6, seed=9001, prefix="unseen", duration_s=45.0, spasms=2, blocked_every=3)
    for f in tmp_path.glob("*.toml"):
        f.write_text(f.read_text().replace("../../protocols/", str(SCENARIOS_DIR.parent / "protocols") + "/"))
    _check_spasms(_evaluate(tmp_path))


@pytest.mark.slow
def test_no_false_detachment_in_48_nominal_four_minute_sessions():
    result = _evaluate(SCENARIOS_DIR / "nominal-48")
    assert len(result["scenarios"]) == 48
    for sc in result["scenarios"]:
        assert sc["duration_s"] >= 239
        assert sc["detachments"] == [], sc["name"]
        assert sc["false_detachments"] == 0, sc["name"]
        assert sc["faults"] == [], (sc["name"], sc["faults"])
        assert sc["end_stop_hits"] == 0
        assert sc["final_state"] == "done", sc["name"]
