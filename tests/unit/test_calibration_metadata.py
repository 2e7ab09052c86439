"""A recording says which calibration magrehab believed: the viz node's session metadata holds it."""

import json
from types import SimpleNamespace

from magrehab.viz.mapping import DisplayLimits
from magrehab.viz.session_meta import session_metadata

LIMITS = DisplayLimits(0.0035, 0.002, 13.8, 11.7)


def _ns(calibration=None):
    return SimpleNamespace(platform=None, participant="p", sim=True, protocol=None, scenario=None,
                           calibration=calibration)


def test_the_session_metadata_records_the_calibration_applied(tmp_path):
    cal = tmp_path / "cal.toml"
    cal.write_text("[magnet]\nenergy_constant_n_per_m2 = 39.5\n[drive]\ntravel_per_rev_m = 0.0889\n")
    meta = json.loads(json.dumps(session_metadata(_ns(cal), "s1", "id", LIMITS)))
    assert meta["calibration"]["path"] == str(cal)
    assert meta["calibration"]["overrides"] == {"magnet.energy_constant_n_per_m2": 39.5,
                                                "drive.travel_per_rev_m": 0.0889}
    assert "[drive]" in meta["calibration"]["toml"]


def test_without_a_calibration_the_metadata_says_none():
    meta = session_metadata(_ns(), "s1", "id", LIMITS)
    assert meta["calibration"] == {"path": "", "toml": "", "overrides": {}}
