"""A simulation scenario: who sits at the platform, how the simulated world differs from the model, what happens.

A scenario file (TOML, format in docs/scenarios.md) names a seed, the participant (hand load, voluntary
force), multiplicative model-mismatch factors for the plant, sensor noise levels, spasms and laser
blockages. Loading validates every key, type and range, so a wrong file gives one line naming the file,
the key path and what was expected (``UserInputError``). The simulated platform is deterministic given
the scenario: same file, same bytes on the serial line.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from magrehab.contracts.config import (
    DriveParams,
    FrictionParams,
    MagnetParams,
    MassParams,
    MotorParams,
    PlatformParams,
    is_finite_number,
    read_toml,
)
from magrehab.contracts.errors import UserInputError

# Model mismatch is "the real platform is within ±50 % of the platform file"; beyond that it is a
# different platform, not a mismatch.
PLANT_FACTOR_MIN = 0.5
PLANT_FACTOR_MAX = 1.5

# Platform sections whose parameters describe the physical plant (the rest is firmware, limits, geometry
# of the sensors: not the world's physics).
PLANT_SECTIONS = ("magnet", "friction", "mass", "motor", "drive")

_SECTION_CLASSES: dict[str, type] = {"magnet": MagnetParams, "friction": FrictionParams, "mass": MassParams,
                                     "motor": MotorParams, "drive": DriveParams}

# Friendly names (the paper's symbols, Table I) for the dotted platform keys.
PLANT_ALIASES: dict[str, str] = {
    "Kd": "magnet.energy_constant_n_per_m2",
    "d": "magnet.separation_m",
    "h": "magnet.thickness_m",
    "R": "magnet.radius_m",
    "m1": "mass.bottom_kg",
    "m2": "mass.top_carriage_kg",
    "b1": "friction.bottom_viscous_ns_per_m",
    "mu_c2": "friction.top_kinetic_coeff",
    "mu_s2": "friction.top_static_coeff",
    "vs": "friction.stribeck_velocity_mps",
    "Kv": "friction.top_viscous_ns_per_m",
    "travel_per_rev": "drive.travel_per_rev_m",
}

# Ranges: a participant's resting hand and forearm (0–5 kg) and voluntary push (0–20 N RMS) cover adults;
# spasms up to 100 N and 5 s; sensor noise bounded to what still is the same kind of sensor.
HAND_LOAD_RANGE_KG = (0.0, 5.0)
VOLUNTARY_FORCE_RANGE_N = (0.0, 20.0)
ARM_DAMPING_RANGE_NS_PER_M = (0.0, 100.0)
PERTURBATION_FORCE_RANGE_N = (-100.0, 100.0)
PERTURBATION_DURATION_RANGE_S = (0.001, 5.0)
SCENARIO_DURATION_RANGE_S = (0.001, 86_400.0)
EVENT_TIME_RANGE_S = (0.0, 86_400.0)
LASER_BLOCK_DURATION_RANGE_S = (0.001, 86_400.0)
SENSOR_RANGES: dict[str, tuple[float, float, str]] = {
    "laser_noise_m": (0.0, 0.05, "m"),
    "laser_outlier_probability": (0.0, 1.0, "1"),
    "force_noise_fraction": (0.0, 0.5, "1"),
    "force_noise_n": (0.0, 5.0, "N"),
}
# Sensor key → the platform parameter it overrides (absolute value, not a factor).
SENSOR_TARGETS: dict[str, str] = {
    "laser_noise_m": "laser.noise_m",
    "laser_outlier_probability": "laser.outlier_probability",
    "force_noise_fraction": "motor.force_noise_fraction",
    "force_noise_n": "motor.force_noise_n",
}


@dataclass(frozen=True)
class Perturbation:
    """A spasm: a smooth half-sine force pulse on the top magnet; the sign of force_n is its direction."""

    at_s: float
    force_n: float
    duration_s: float


@dataclass(frozen=True)
class LaserBlock:
    """Something (a sleeve, a hand) between the laser and the top magnet for a while."""

    at_s: float
    duration_s: float


@dataclass(frozen=True)
class Participant:
    hand_load_kg: float | None = None  # None: the platform's nominal hand load
    voluntary_force_n: float = 0.0  # RMS of the band-limited voluntary push
    arm_damping_ns_per_m: float | None = None  # None: magrehab.drivers.sim.patient's documented default


@dataclass(frozen=True)
class Scenario:
    """Everything that makes one simulated run what it is; the default is a quiet, nominal run."""

    name: str = "default"
    seed: int = 0
    duration_s: float | None = None
    participant: Participant = field(default_factory=Participant)
    plant_factors: tuple[tuple[str, float], ...] = ()  # ("section.key", factor), sorted
    sensors: tuple[tuple[str, float], ...] = ()  # (sensor key, absolute value), sorted
    perturbations: tuple[Perturbation, ...] = ()
    laser_blocks: tuple[LaserBlock, ...] = ()
    # Trajectory protocol this participant runs (a path, relative to the scenario file); None: the caller's.
    protocol: str | None = None
    path: str = ""

    def world_params(self, params: PlatformParams) -> PlatformParams:
        """The true parameters of the simulated world: factors applied, sensor noise overridden."""
        world = params.scaled(dict(self.plant_factors))
        for key, value in self.sensors:
            section, name = SENSOR_TARGETS[key].split(".")
            world = dataclasses.replace(world, **{section: dataclasses.replace(getattr(world, section),
                                                                               **{name: value})})
        return world


_TOP_KEYS = {"name", "seed", "duration_s", "protocol", "participant", "plant", "sensors", "perturbation", "laser_block"}


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; any problem is one UserInputError line."""
    p = Path(path)
    doc = read_toml(p, "scenario")
    _no_unknown(p, "", doc, _TOP_KEYS)
    name = _required(p, "name", doc)
    if not isinstance(name, str) or not name.strip():
        raise UserInputError(f"{p}: name: expected a non-empty string, got {name!r}")
    seed = _required(p, "seed", doc)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise UserInputError(f"{p}: seed: expected a non-negative integer, got {seed!r}")
    duration = doc.get("duration_s")
    if duration is not None:
        duration = _number(p, "duration_s", duration, SCENARIO_DURATION_RANGE_S, "s")
    protocol = doc.get("protocol")
    if protocol is not None and (not isinstance(protocol, str) or not protocol.strip()):
        raise UserInputError(f"{p}: protocol: expected a protocol file path (string), got {protocol!r}")
    return Scenario(
        name=name, seed=seed, duration_s=duration, protocol=protocol,
        participant=_participant(p, _table(p, "participant", doc.get("participant", {}))),
        plant_factors=_plant(p, _table(p, "plant", doc.get("plant", {}))),
        sensors=_sensors(p, _table(p, "sensors", doc.get("sensors", {}))),
        perturbations=tuple(_perturbation(p, i, t) for i, t in enumerate(_array(p, "perturbation", doc))),
        laser_blocks=tuple(_laser_block(p, i, t) for i, t in enumerate(_array(p, "laser_block", doc))),
        path=str(p),
    )


def _participant(p: Path, t: dict[str, Any]) -> Participant:
    _no_unknown(p, "participant.", t, {"hand_load_kg", "voluntary_force_n", "arm_damping_ns_per_m"})
    load = t.get("hand_load_kg")
    damping = t.get("arm_damping_ns_per_m")
    return Participant(
        hand_load_kg=None if load is None else _number(p, "participant.hand_load_kg", load, HAND_LOAD_RANGE_KG,
                                                       "kg"),
        voluntary_force_n=_number(p, "participant.voluntary_force_n", t.get("voluntary_force_n", 0.0),
                                  VOLUNTARY_FORCE_RANGE_N, "N RMS"),
        arm_damping_ns_per_m=None if damping is None else _number(
            p, "participant.arm_damping_ns_per_m", damping, ARM_DAMPING_RANGE_NS_PER_M, "N*s/m"),
    )


def _plant_keys() -> set[str]:
    """Every plant parameter that may take a factor: the float fields of the plant sections."""
    return {f"{section}.{f.name}" for section in PLANT_SECTIONS for f in dataclasses.fields(_SECTION_CLASSES[section])
            if f.metadata.get("kind") is float}


def _flatten(prefix: str, t: dict[str, Any]) -> list[tuple[str, Any]]:
    """Nested tables, dotted keys and quoted "a.b" keys all become ("a.b", value)."""
    out: list[tuple[str, Any]] = []
    for k, v in t.items():
        dotted = f"{prefix}{k}"
        if isinstance(v, dict):
            out.extend(_flatten(dotted + ".", v))
        else:
            out.append((dotted, v))
    return out


def _plant(p: Path, t: dict[str, Any]) -> tuple[tuple[str, float], ...]:
    allowed = _plant_keys()
    factors: dict[str, float] = {}
    for key, value in _flatten("", t):
        target = PLANT_ALIASES.get(key, key)
        if target not in allowed:
            raise UserInputError(
                f"{p}: plant.{key}: unknown plant parameter, expected a float key of sections "
                f"{', '.join(PLANT_SECTIONS)} (section.key) or an alias ({', '.join(sorted(PLANT_ALIASES))})")
        if target in factors:
            raise UserInputError(f"{p}: plant.{key}: {target} given twice (key and alias)")
        factors[target] = _number(p, f"plant.{key}", value, (PLANT_FACTOR_MIN, PLANT_FACTOR_MAX), "factor")
    return tuple(sorted(factors.items()))


def _sensors(p: Path, t: dict[str, Any]) -> tuple[tuple[str, float], ...]:
    _no_unknown(p, "sensors.", t, set(SENSOR_RANGES))
    out = []
    for key, value in sorted(t.items()):
        lo, hi, unit = SENSOR_RANGES[key]
        out.append((key, _number(p, f"sensors.{key}", value, (lo, hi), unit)))
    return tuple(out)


def _perturbation(p: Path, i: int, t: Any) -> Perturbation:
    where = f"perturbation[{i}]"
    t = _table(p, where, t)
    _no_unknown(p, where + ".", t, {"at_s", "force_n", "duration_s"})
    return Perturbation(
        at_s=_number(p, f"{where}.at_s", _required(p, f"{where}.at_s", t, "at_s"), EVENT_TIME_RANGE_S, "s"),
        force_n=_number(p, f"{where}.force_n", _required(p, f"{where}.force_n", t, "force_n"),
                        PERTURBATION_FORCE_RANGE_N, "N"),
        duration_s=_number(p, f"{where}.duration_s", _required(p, f"{where}.duration_s", t, "duration_s"),
                           PERTURBATION_DURATION_RANGE_S, "s"),
    )


def _laser_block(p: Path, i: int, t: Any) -> LaserBlock:
    where = f"laser_block[{i}]"
    t = _table(p, where, t)
    _no_unknown(p, where + ".", t, {"at_s", "duration_s"})
    return LaserBlock(
        at_s=_number(p, f"{where}.at_s", _required(p, f"{where}.at_s", t, "at_s"), EVENT_TIME_RANGE_S, "s"),
        duration_s=_number(p, f"{where}.duration_s", _required(p, f"{where}.duration_s", t, "duration_s"),
                           LASER_BLOCK_DURATION_RANGE_S, "s"),
    )


def _no_unknown(p: Path, prefix: str, t: dict[str, Any], allowed: set[str]) -> None:
    extra = sorted(set(t) - allowed)
    if extra:
        raise UserInputError(f"{p}: {prefix}{extra[0]}: unknown key, expected one of {sorted(allowed)}")


def _required(p: Path, where: str, t: dict[str, Any], key: str | None = None) -> Any:
    key = where if key is None else key
    if key not in t:
        raise UserInputError(f"{p}: {where}: missing required key")
    return t[key]


def _table(p: Path, where: str, t: Any) -> dict[str, Any]:
    if not isinstance(t, dict):
        raise UserInputError(f"{p}: {where}: expected a table, got {t!r}")
    return t


def _array(p: Path, where: str, doc: dict[str, Any]) -> list[Any]:
    value = doc.get(where, [])
    if not isinstance(value, list):
        raise UserInputError(f"{p}: {where}: expected an array of tables ([[{where}]]), got {value!r}")
    return value


def _number(p: Path, where: str, value: Any, rng: tuple[float, float], unit: str) -> float:
    lo, hi = rng
    if not is_finite_number(value):
        raise UserInputError(f"{p}: {where}: expected a number in [{lo}, {hi}] ({unit}), got {value!r}")
    if not lo <= value <= hi:
        raise UserInputError(f"{p}: {where}: expected a value in [{lo}, {hi}] ({unit}), got {value!r}")
    return float(value)
