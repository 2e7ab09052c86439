"""`evaluate --believe-plant`: magrehab believes the scenario's true plant (what a perfect calibration writes),
the plant itself unchanged: the figures no calibration can beat, to tell mismatch from the detector's floor."""

import json
import subprocess
from pathlib import Path

from magrehab.app.evaluation import evaluate
from magrehab.contracts.config import load_platform
from magrehab.contracts.paths import DEFAULT_PROTOCOL

from tests.support import ROOT

MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
TRAVEL = """
name = "travel-plus-2pc"
seed = 4
duration_s = 12.0
protocol = "{protocol}"

[participant]
hand_load_kg = 0.5
voluntary_force_n = 1.0

[plant]
travel_per_rev = 1.02
"""


def test_believing_the_plant_leaves_nothing_to_adapt_and_the_plant_as_it_is(tmp_path: Path):
    f = tmp_path / "travel-plus-2pc.toml"
    f.write_text(TRAVEL.format(protocol=ROOT / "protocols" / "paper-25rpm.toml"))
    params = load_platform()
    mismatched = evaluate(params, [f], None, DEFAULT_PROTOCOL)["scenarios"][0]
    believed = evaluate(params, [f], None, DEFAULT_PROTOCOL, believe_plant=True)["scenarios"][0]
    # With the file's travel, the encoder's x1 is 2 % short and the adapter scales it up; with the plant's
    # travel believed there is nothing to learn.
    assert mismatched["adaptation"]["travel_scale"] > 1.01
    assert abs(believed["adaptation"]["travel_scale"] - 1.0) < 0.002
    assert believed["rmse_coupled_m"]["sensor"]["x1"] < mismatched["rmse_coupled_m"]["sensor"]["x1"]
    # The simulated plant is the same: the same participant moved over the same rail.
    assert believed["samples"] == mismatched["samples"]


def test_believe_plant_and_a_calibration_together_is_one_line_exit_2(tmp_path: Path):
    f = tmp_path / "c.toml"
    f.write_text("[drive]\ntravel_per_rev_m = 0.09\n")
    p = subprocess.run([str(MAGREHAB), "evaluate", str(ROOT / "scenarios" / "nominal.toml"), "--calibration", str(f),
                        "--believe-plant", "--json"], capture_output=True, text=True, timeout=180)
    assert p.returncode == 2 and "--believe-plant" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert json.dumps(p.stdout) == '""'
