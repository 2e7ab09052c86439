"""Platform parameters: load ``platform.toml`` into typed, validated, frozen dataclasses.

Every parameter in the file is ``{ value, unit, source }``; the expected unit, type and range live
beside each field here, so a wrong file is rejected with one line naming the file, key and expectation.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from magrehab.contracts.errors import UserInputError


def _p(unit: str, lo: float | None = None, hi: float | None = None, *, kind: type = float,
       length: int | None = None, open_lo: bool = False) -> Any:
    """A parameter field: its unit, allowed range [lo, hi] (``open_lo`` makes lo exclusive) and kind."""
    return field(metadata={"unit": unit, "lo": lo, "hi": hi, "kind": kind, "length": length,
                           "open_lo": open_lo})


@dataclass(frozen=True)
class MagnetParams:
    separation_m: float = _p("m", 0.0, 0.1, open_lo=True)
    thickness_m: float = _p("m", 0.0, 0.1, open_lo=True)
    radius_m: float = _p("m", 0.0, 0.5, open_lo=True)
    energy_constant_n_per_m2: float = _p("N/m^2", 0.0, 1e4, open_lo=True)


@dataclass(frozen=True)
class FrictionParams:
    top_kinetic_coeff: float = _p("1", 0.0, 2.0)
    top_static_coeff: float = _p("1", 0.0, 2.0)
    stribeck_velocity_mps: float = _p("m/s", 0.0, 10.0, open_lo=True)
    top_viscous_ns_per_m: float = _p("N*s/m", 0.0, 100.0)
    bottom_viscous_ns_per_m: float = _p("N*s/m", 0.0, 100.0)
    stick_velocity_mps: float = _p("m/s", 0.0, 0.01, open_lo=True)


@dataclass(frozen=True)
class MassParams:
    bottom_kg: float = _p("kg", 0.0, 50.0, open_lo=True)
    top_carriage_kg: float = _p("kg", 0.0, 50.0, open_lo=True)
    nominal_hand_load_kg: float = _p("kg", 0.0, 10.0)
    gravity_mps2: float = _p("m/s^2", 9.0, 10.5)


@dataclass(frozen=True)
class MotorParams:
    force_limit_n: float = _p("N", 0.0, 1000.0, open_lo=True)
    velocity_kp_ns_per_m: float = _p("N*s/m", 0.0, 1e5, open_lo=True)
    velocity_ki_n_per_m: float = _p("N/m", 0.0, 1e7)
    max_speed_mps: float = _p("m/s", 0.0, 2.0, open_lo=True)
    max_accel_mps2: float = _p("m/s^2", 0.0, 100.0, open_lo=True)
    force_noise_fraction: float = _p("1", 0.0, 1.0)
    force_noise_n: float = _p("N", 0.0, 10.0)
    force_rate_hz: float = _p("Hz", 0.0, 1e5, open_lo=True)


@dataclass(frozen=True)
class DriveParams:
    travel_per_rev_m: float = _p("m", 0.0, 1.0, open_lo=True)


@dataclass(frozen=True)
class EncoderParams:
    counts_per_rev: int = _p("count", 1, 10_000_000, kind=int)


@dataclass(frozen=True)
class LaserParams:
    rate_hz: float = _p("Hz", 0.0, 1000.0, open_lo=True)
    noise_m: float = _p("m", 0.0, 0.1)
    outlier_probability: float = _p("1", 0.0, 1.0)
    outlier_spread_m: float = _p("m", 0.0, 1.0)
    position_m: float = _p("m", -2.0, 2.0)
    max_range_m: float = _p("m", 0.0, 10.0, open_lo=True)


@dataclass(frozen=True)
class RailParams:
    length_m: float = _p("m", 0.0, 5.0, open_lo=True)
    photo_interrupters_m: tuple[float, ...] = _p("m", 0.0, 5.0, kind=tuple, length=5)
    interrupter_half_width_m: float = _p("m", 0.0, 0.05, open_lo=True)
    soft_limit_margin_m: float = _p("m", 0.0, 0.5)
    home_m: float = _p("m", 0.0, 5.0)

    @property
    def end_stops_m(self) -> tuple[float, float]:
        """The outer two photo-interrupters: the firmware stops the motor there."""
        return self.photo_interrupters_m[0], self.photo_interrupters_m[-1]

    @property
    def soft_limits_m(self) -> tuple[float, float]:
        """Software travel limits, inside the end stops by the margin."""
        lo, hi = self.end_stops_m
        return lo + self.soft_limit_margin_m, hi - self.soft_limit_margin_m


@dataclass(frozen=True)
class FirmwareParams:
    physics_rate_hz: float = _p("Hz", 100.0, 100_000.0)
    sample_rate_hz: float = _p("Hz", 1.0, 10_000.0)
    command_timeout_s: float = _p("s", 0.0, 10.0, open_lo=True)
    baud: int = _p("baud", 300, 100_000_000, kind=int)


@dataclass(frozen=True)
class LimitParams:
    max_speed_mps: float = _p("m/s", 0.0, 2.0, open_lo=True)
    max_accel_mps2: float = _p("m/s^2", 0.0, 100.0, open_lo=True)


@dataclass(frozen=True)
class PlatformParams:
    """Every physical parameter of the platform (SI units), with where each value came from."""

    magnet: MagnetParams
    friction: FrictionParams
    mass: MassParams
    motor: MotorParams
    drive: DriveParams
    encoder: EncoderParams
    laser: LaserParams
    rail: RailParams
    firmware: FirmwareParams
    limits: LimitParams
    sources: dict[str, str] = field(default_factory=dict, compare=False, repr=False)
    path: str = field(default="", compare=False)

    @property
    def encoder_m_per_count(self) -> float:
        return self.drive.travel_per_rev_m / self.encoder.counts_per_rev

    def rpm_to_mps(self, rpm: float) -> float:
        return rpm * self.drive.travel_per_rev_m / 60.0

    def mps_to_rpm(self, speed_mps: float) -> float:
        return speed_mps * 60.0 / self.drive.travel_per_rev_m

    def scaled(self, factors: dict[str, float]) -> PlatformParams:
        """A copy with ``{"section.key": factor}`` multiplicative factors applied (model mismatch)."""
        sections = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name in _SECTIONS}
        for dotted, factor in factors.items():
            sec, key = dotted.split(".", 1)
            old = getattr(sections[sec], key)
            new = tuple(v * factor for v in old) if isinstance(old, tuple) else type(old)(old * factor)
            sections[sec] = dataclasses.replace(sections[sec], **{key: new})
        return dataclasses.replace(self, **sections)

    def as_dict(self) -> dict[str, dict[str, Any]]:
        """Plain values by section (for recordings' metadata and JSON reports)."""
        return {name: dataclasses.asdict(getattr(self, name)) for name in _SECTIONS}


_SECTIONS: dict[str, type] = {
    f.name: f.type for f in dataclasses.fields(PlatformParams) if f.name not in ("sources", "path")
}
_SECTION_TYPES = {
    "magnet": MagnetParams, "friction": FrictionParams, "mass": MassParams, "motor": MotorParams,
    "drive": DriveParams, "encoder": EncoderParams, "laser": LaserParams, "rail": RailParams,
    "firmware": FirmwareParams, "limits": LimitParams,
}


def default_platform_path() -> Path:
    return Path(str(resources.files("magrehab.platform").joinpath("platform.toml")))


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """Read a TOML file, turning a missing file or a syntax error into one clear UserInputError."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise UserInputError(f"{p}: {what} file not found") from None
    except IsADirectoryError:
        raise UserInputError(f"{p}: is a directory, expected a {what} TOML file") from None
    except OSError as e:
        raise UserInputError(f"{p}: cannot read {what} file: {e.strerror}") from None
    except ValueError as e:  # e.g. a path with a NUL byte (a scenario's protocol = "\u0000")
        raise UserInputError(f"{str(p)!r}: cannot read {what} file: {e}") from None
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise UserInputError(f"{p}: not UTF-8 text at byte {e.start}") from None
    except tomllib.TOMLDecodeError as e:
        raise UserInputError(f"{p}: invalid TOML: {e}") from None
    except RecursionError:  # arrays / inline tables nested ~1000 deep exhaust tomllib's recursive parser
        raise UserInputError(f"{p}: invalid TOML: nested too deeply") from None
    _check_depth(p, doc)
    return doc


MAX_TOML_DEPTH = 16
"""Deepest nesting of tables and arrays accepted in any file (the shipped formats need 3)."""


def _check_depth(p: Path, doc: dict[str, Any]) -> None:
    """Reject absurd nesting (``a.a.a…= 1`` parses fine) before anything recurses into it or repr()s it."""
    stack: list[tuple[Any, str, int]] = [(doc, "", 0)]
    while stack:
        node, where, depth = stack.pop()
        if depth > MAX_TOML_DEPTH:
            raise UserInputError(f"{p}: {where}: expected at most {MAX_TOML_DEPTH} levels of nested tables/arrays")
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for k, v in items:
            if isinstance(v, dict | list):
                key = f"{where}[{k}]" if isinstance(k, int) else f"{where}.{k}" if where else str(k)
                stack.append((v, key, depth + 1))


def _check_value(path: Path, key: str, meta: dict[str, Any], value: Any) -> Any:
    kind, lo, hi = meta["kind"], meta["lo"], meta["hi"]
    rng = f"in {'(' if meta['open_lo'] else '['}{lo}, {hi}]"
    if kind is tuple:
        n = meta["length"]
        if not isinstance(value, list) or len(value) != n or not all(is_finite_number(v) for v in value):
            raise UserInputError(f"{path}: {key}: expected a list of {n} numbers ({meta['unit']}), got {value!r}")
        items = tuple(float(v) for v in value)
        for v in items:
            _check_range(path, key, meta, v, rng)
        if list(items) != sorted(items):
            raise UserInputError(f"{path}: {key}: expected increasing positions, got {value!r}")
        return items
    if kind is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise UserInputError(f"{path}: {key}: expected an integer ({meta['unit']}) {rng}, got {value!r}")
        _check_range(path, key, meta, value, rng)
        return value
    if not is_finite_number(value):
        raise UserInputError(f"{path}: {key}: expected a number ({meta['unit']}) {rng}, got {value!r}")
    value = float(value)
    _check_range(path, key, meta, value, rng)
    return value


def is_finite_number(v: Any) -> bool:
    """An int or float (not a bool) that is finite as a float: ints beyond ±1.8e308 are not (OverflowError)."""
    if not isinstance(v, int | float) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _check_range(path: Path, key: str, meta: dict[str, Any], v: float, rng: str) -> None:
    lo, hi = meta["lo"], meta["hi"]
    if (lo is not None and (v < lo or (meta["open_lo"] and v == lo))) or (hi is not None and v > hi):
        raise UserInputError(f"{path}: {key}: expected a value {rng} {meta['unit']}, got {v!r}")


def load_platform(path: str | Path | None = None) -> PlatformParams:
    """Load and validate a platform file (default: the one shipped with the package)."""
    p = Path(path) if path is not None else default_platform_path()
    doc = read_toml(p, "platform")
    unknown = sorted(set(doc) - set(_SECTION_TYPES))
    if unknown:
        raise UserInputError(f"{p}: unknown section [{unknown[0]}], expected one of {sorted(_SECTION_TYPES)}")
    sections: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for name, cls in _SECTION_TYPES.items():
        table = doc.get(name)
        if not isinstance(table, dict):
            raise UserInputError(f"{p}: missing section [{name}]")
        fields_ = {f.name: f for f in dataclasses.fields(cls)}
        extra = sorted(set(table) - set(fields_))
        if extra:
            raise UserInputError(f"{p}: unknown key {name}.{extra[0]}, expected one of {sorted(fields_)}")
        values: dict[str, Any] = {}
        for key, f in fields_.items():
            dotted = f"{name}.{key}"
            entry = table.get(key)
            if entry is None:
                raise UserInputError(f"{p}: missing key {dotted}")
            if not isinstance(entry, dict) or set(entry) != {"value", "unit", "source"}:
                raise UserInputError(
                    f"{p}: {dotted}: expected an inline table {{ value, unit, source }}, got {entry!r}")
            if entry["unit"] != f.metadata["unit"]:
                raise UserInputError(
                    f"{p}: {dotted}: expected unit {f.metadata['unit']!r}, got {entry['unit']!r}")
            if not isinstance(entry["source"], str) or not entry["source"].strip():
                raise UserInputError(f"{p}: {dotted}: expected a non-empty source (paper ... or assumed: why)")
            values[key] = _check_value(p, dotted, dict(f.metadata), entry["value"])
            sources[dotted] = entry["source"]
        sections[name] = cls(**values)
    params = PlatformParams(**sections, sources=sources, path=str(p))
    _check_consistency(p, params)
    return params


def _check_consistency(p: Path, params: PlatformParams) -> None:
    """Cross-parameter rules a single range cannot express."""
    rail = params.rail
    if rail.photo_interrupters_m[-1] > rail.length_m:
        raise UserInputError(f"{p}: rail.photo_interrupters_m: expected positions within rail.length_m")
    lo, hi = rail.soft_limits_m
    if not lo < rail.home_m < hi:
        raise UserInputError(f"{p}: rail.home_m: expected a position inside the soft limits ({lo}, {hi}) m")
    if params.limits.max_speed_mps > params.motor.max_speed_mps:
        raise UserInputError(f"{p}: limits.max_speed_mps: expected at most motor.max_speed_mps")
    if params.firmware.sample_rate_hz > params.firmware.physics_rate_hz:
        raise UserInputError(f"{p}: firmware.sample_rate_hz: expected at most firmware.physics_rate_hz")
