"""The platform file: complete, with provenance, and every kind of mistake gives one precise line."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
from magrehab.contracts.config import default_platform_path, load_platform
from magrehab.contracts.errors import UserInputError

SHIPPED = default_platform_path().read_text()


def test_every_parameter_has_unit_and_provenance():
    p = load_platform()
    assert len(p.sources) >= 40
    for key, source in p.sources.items():
        assert source.startswith(("paper", "assumed:", "standard", "VL53L0X")), key


def test_derived_conveniences():
    p = load_platform()
    assert p.rpm_to_mps(15) == pytest.approx(0.022, rel=0.01)  # paper: 15 RPM ≈ 2.2 cm/s
    assert p.mps_to_rpm(p.rpm_to_mps(25)) == pytest.approx(25)
    assert p.rail.end_stops_m == (0.02, 0.68)
    lo, hi = p.rail.soft_limits_m
    assert hi - lo >= 0.60  # 60 cm of travel inside the soft limits


def _write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "platform.toml"
    f.write_text(text)
    return f


@pytest.mark.parametrize(("edit", "pattern"), [
    (lambda s: s.replace("[limits]", "[limits]\nbogus = { value = 1, unit = \"m\", source = \"x\" }"),
     r"unknown key limits\.bogus"),
    (lambda s: s + "\n[extra]\n", r"unknown section \[extra\]"),
    (lambda s: s.replace('separation_m = { value = 0.007', 'separation_m = { value = "0.007"'),
     r"magnet\.separation_m: expected a number \(m\)"),
    (lambda s: s.replace('counts_per_rev = { value = 2400', 'counts_per_rev = { value = 2400.5'),
     r"encoder\.counts_per_rev: expected an integer"),
    (lambda s: s.replace('bottom_kg = { value = 0.4', 'bottom_kg = { value = -1.0'),
     r"mass\.bottom_kg: expected a value in \(0\.0, 50\.0\] kg, got -1\.0"),
    (lambda s: s.replace('rate_hz = { value = 33.0, unit = "Hz"', 'rate_hz = { value = 33.0, unit = "kHz"'),
     r"laser\.rate_hz: expected unit 'Hz', got 'kHz'"),
    (lambda s: s.replace("[0.02, 0.185, 0.35, 0.515, 0.68]", "[0.02, 0.35, 0.68]"),
     r"rail\.photo_interrupters_m: expected a list of 5 numbers"),
    (lambda s: re.sub(r"home_m = \{ value = 0.35", "home_m = { value = 0.01", s),
     r"rail\.home_m: expected a position inside the soft limits"),
    (lambda s: s.replace("[magnet]", "[magnet\n"), r"invalid TOML"),
    (lambda s: re.sub(r"thickness_m = .*\n", "", s), r"missing key magnet\.thickness_m"),
])
def test_bad_platform_file_is_one_clear_error(tmp_path, edit, pattern):
    f = _write(tmp_path, edit(SHIPPED))
    with pytest.raises(UserInputError) as e:
        load_platform(f)
    msg = str(e.value)
    assert str(f) in msg
    assert re.search(pattern, msg), msg
    assert "\n" not in msg


def test_missing_file(tmp_path):
    with pytest.raises(UserInputError, match="platform file not found"):
        load_platform(tmp_path / "nope.toml")


def test_cli_reports_bad_platform_in_one_line_exit_2(tmp_path):
    f = _write(tmp_path, SHIPPED.replace("[limits]", "[limits]\nbogus = 3"))
    exe = Path(sys.executable).parent / "magrehab"
    r = subprocess.run([str(exe), "characterize", "static", "--platform", str(f)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "limits.bogus" in lines[0]


@pytest.mark.parametrize("argv", [["characterize", "static", "--bogus"], ["characterize", "nope"],
                                  ["characterize", "static", "--platform", "/nonexistent/platform.toml"]])
def test_cli_bad_flag_or_path_is_one_line_exit_2(argv):
    exe = Path(sys.executable).parent / "magrehab"
    r = subprocess.run([str(exe), *argv], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.startswith("magrehab: error:")
