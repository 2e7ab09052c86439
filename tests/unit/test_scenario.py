"""Scenario files: the shipped ones load, every kind of mistake is one precise UserInputError line."""

from __future__ import annotations

from pathlib import Path

import pytest
from magrehab.contracts.config import load_platform
from magrehab.contracts.errors import UserInputError
from magrehab.drivers.sim.scenario import PLANT_ALIASES, Scenario, load_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("name", ["nominal", "spasm", "laser-block"])
def test_shipped_scenarios_load(name: str) -> None:
    s = load_scenario(SCENARIOS / f"{name}.toml")
    assert s.name == name
    s.world_params(load_platform())  # applies cleanly


def test_full_format(tmp_path: Path) -> None:
    p = _write(tmp_path, """
name = "x"
seed = 7
duration_s = 12
[participant]
hand_load_kg = 1.0
voluntary_force_n = 3
arm_damping_ns_per_m = 8
[plant]
Kd = 0.9
m1 = 1.2
"friction.top_static_coeff" = 1.1
magnet.radius_m = 1.05
[plant.mass]
top_carriage_kg = 0.8
[sensors]
laser_noise_m = 0.001
force_noise_n = 0.1
[[perturbation]]
at_s = 1
force_n = -20
duration_s = 0.2
[[laser_block]]
at_s = 2
duration_s = 3
""")
    s = load_scenario(p)
    assert s.seed == 7 and s.duration_s == 12.0
    assert s.participant.voluntary_force_n == 3.0 and s.participant.arm_damping_ns_per_m == 8.0
    assert dict(s.plant_factors) == {"magnet.energy_constant_n_per_m2": 0.9, "mass.bottom_kg": 1.2,
                                     "friction.top_static_coeff": 1.1, "magnet.radius_m": 1.05,
                                     "mass.top_carriage_kg": 0.8}
    assert s.perturbations[0].force_n == -20.0 and s.laser_blocks[0].duration_s == 3.0
    base = load_platform()
    world = s.world_params(base)
    assert world.magnet.energy_constant_n_per_m2 == pytest.approx(0.9 * base.magnet.energy_constant_n_per_m2)
    assert world.mass.bottom_kg == pytest.approx(1.2 * base.mass.bottom_kg)
    assert world.laser.noise_m == 0.001 and world.motor.force_noise_n == 0.1
    assert world.laser.outlier_probability == base.laser.outlier_probability


def test_aliases_point_at_real_float_keys() -> None:
    base = load_platform()
    for target in PLANT_ALIASES.values():
        section, key = target.split(".")
        assert isinstance(getattr(getattr(base, section), key), float)


def test_default_scenario_is_the_platform() -> None:
    assert Scenario().world_params(load_platform()) == load_platform()


@pytest.mark.parametrize(("text", "expected"), [
    ('name = "x"\nseed = 1\ncolour = 3', "colour: unknown key"),
    ('seed = 1', "name: missing required key"),
    ('name = "x"\nseed = "one"', "seed: expected a non-negative integer"),
    ('name = "x"\nseed = 1\n[participant]\nhand_load_kg = 9', "hand_load_kg: expected a value in [0.0, 5.0]"),
    ('name = "x"\nseed = 1\n[participant]\nvoluntary_force_n = "a"', "voluntary_force_n: expected a number"),
    ('name = "x"\nseed = 1\n[participant]\nhand = 1', "participant.hand: unknown key"),
    ('name = "x"\nseed = 1\n[plant]\nKd = 2.0', "plant.Kd: expected a value in [0.5, 1.5]"),
    ('name = "x"\nseed = 1\n[plant]\n"laser.noise_m" = 1.0', "plant.laser.noise_m: unknown plant parameter"),
    ('name = "x"\nseed = 1\n[plant]\nKd = 1.0\n"magnet.energy_constant_n_per_m2" = 1.0', "given twice"),
    ('name = "x"\nseed = 1\n[sensors]\nlaser_noise_m = 1.0', "sensors.laser_noise_m: expected a value in"),
    ('name = "x"\nseed = 1\n[sensors]\nnoise = 1.0', "sensors.noise: unknown key"),
    ('name = "x"\nseed = 1\n[[perturbation]]\nat_s = 1\nforce_n = 5', "perturbation[0].duration_s: missing"),
    ('name = "x"\nseed = 1\n[[perturbation]]\nat_s = 1\nforce_n = true\nduration_s = 1',
     "perturbation[0].force_n: expected a number"),
    ('name = "x"\nseed = 1\n[[laser_block]]\nat_s = -1\nduration_s = 1', "laser_block[0].at_s: expected a value"),
    ('name = "x"\nseed = 1\nperturbation = 3', "perturbation: expected an array of tables"),
    ('name = "x"\nseed = 1\nparticipant = 3', "participant: expected a table"),
    ('name = "x"\nseed = [', "invalid TOML"),
])
def test_bad_files_name_file_key_and_expectation(tmp_path: Path, text: str, expected: str) -> None:
    p = _write(tmp_path, text)
    with pytest.raises(UserInputError) as exc:
        load_scenario(p)
    msg = str(exc.value)
    assert str(p) in msg and expected in msg and "\n" not in msg


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(UserInputError, match="scenario file not found"):
        load_scenario(tmp_path / "nope.toml")


def test_protocol_key_is_a_path_string(tmp_path):
    ok = tmp_path / "ok.toml"
    ok.write_text('name = "a"\nseed = 1\nprotocol = "../protocols/paper-15rpm.toml"\n')
    assert load_scenario(ok).protocol == "../protocols/paper-15rpm.toml"
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "a"\nseed = 1\nprotocol = 15\n')
    with pytest.raises(UserInputError, match=r"protocol: expected a protocol file path"):
        load_scenario(bad)
