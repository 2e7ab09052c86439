"""`magrehab evaluate`: the paper's Table II on simulated participants, shipped and unseen.

Thresholds are the issue's: coupled x2 RMSE ≤ 0.15 mm for sensor and sensorless in every scenario, the
sensorless summary ≤ 0.6 × the follow-baseline's, x1 ≤ 0.05 mm.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from magrehab.contracts.paths import SCENARIOS_DIR
from magrehab.drivers.sim.scenario_gen import write_family

EXE = str(Path(sys.executable).parent / "magrehab")
X2_LIMIT_M = 0.15e-3
X1_LIMIT_M = 0.05e-3


def _evaluate(*args: str) -> dict:
    r = subprocess.run([EXE, "evaluate", *args, "--jobs", "2", "--json"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _check_table_ii(result: dict) -> None:
    for sc in result["scenarios"]:
        c = sc["rmse_coupled_m"]
        for f in ("sensor", "sensorless", "fused"):
            assert c[f]["x2"] <= X2_LIMIT_M, (sc["name"], f, c[f]["x2"])
            assert c[f]["x1"] <= X1_LIMIT_M, (sc["name"], f, c[f]["x1"])
        assert sc["coupled_fraction"] > 0.5, sc["name"]
    s = result["summary"]["rmse_coupled_m"]
    assert s["sensorless"]["x2"] <= 0.6 * s["follow_baseline"]["x2"]
    assert s["sensor"]["x2"] <= 0.6 * s["follow_baseline"]["x2"]


@pytest.fixture(scope="module")
def paper12():
    return _evaluate(str(SCENARIOS_DIR / "paper-12"))


def test_paper12_meets_table_ii(paper12):
    assert len(paper12["scenarios"]) == 12
    _check_table_ii(paper12)
    for sc in paper12["scenarios"]:
        assert sc["duration_s"] > 200  # ~4 minute trials, as in the paper
        assert set(sc["rmse_m"]) == {"sensor", "sensorless", "fused", "follow_baseline"}


def test_unseen_participants_meet_table_ii(tmp_path):
    write_family(tmp_path, 4, seed=777, prefix="unseen", blocked_every=2)
    for f in tmp_path.glob("*.toml"):  # the generator's protocol paths are relative to scenarios/<dir>/
        f.write_text(f.read_text().replace("../../protocols/", str(SCENARIOS_DIR.parent / "protocols") + "/"))
    _check_table_ii(_evaluate(str(tmp_path)))


def test_same_scenario_twice_gives_identical_json(tmp_path):
    sc = tmp_path / "short.toml"
    sc.write_text('name = "short"\nseed = 9\nduration_s = 8.0\n[participant]\nvoluntary_force_n = 2.0\n'
                  "[[laser_block]]\nat_s = 3.0\nduration_s = 1.0\n")
    a = subprocess.run([EXE, "evaluate", str(sc), "--json"], capture_output=True, text=True, timeout=120)
    b = subprocess.run([EXE, "evaluate", str(sc), "--json"], capture_output=True, text=True, timeout=120)
    assert a.returncode == 0 and a.stdout == b.stdout


@pytest.mark.parametrize("make", [
    lambda d: [str(d / "missing.toml")],
    lambda d: [str(d)],  # an empty directory
    lambda d: [_write(d / "bad.toml", 'name = "x"\nseed = 1\nbogus = 2\n')],
    lambda d: [_write(d / "bad.toml", 'name = "x"\nseed = "one"\n')],
    lambda d: [_write(d / "ok.toml", 'name = "x"\nseed = 1\n'), "--protocol", str(d / "nope.toml")],
    lambda d: [_write(d / "ok.toml", 'name = "x"\nseed = 1\n'), "--protocol",
               _write(d / "p.toml", 'name = "p"\n[[step]]\nkind = "move"\nto_m = 9.0\nspeed_rpm = 10\n')],
])
def test_bad_input_is_one_line_exit_2(tmp_path, make):
    r = subprocess.run([EXE, "evaluate", *make(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stdout
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def _write(path: Path, text: str) -> str:
    path.write_text(text)
    return str(path)
