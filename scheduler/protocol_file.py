"""Protocol files: the operator's trajectory (TOML) loaded into a validated, frozen, SI-unit protocol.

RPM exists only here, at the edge: a move may give ``speed_rpm`` or ``speed_mps`` and both become
m/s through the platform's travel per revolution. Any mistake is one ``UserInputError`` line naming
the file, the key path (``step[3].to_m``, steps counted from 0) and what was expected. The format is
documented in docs/protocols.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

from magrehab.contracts.config import PlatformParams, is_finite_number, read_toml
from magrehab.contracts.errors import UserInputError
from magrehab.scheduler.motion_profile import planning_accel_mps2, rest_to_rest_duration_s

MAX_DWELL_S = 600.0
"""Longest dwell accepted (s): a rest of more than ten minutes inside one trajectory is a typo
(milliseconds or a missing decimal point), not a protocol; pause the session instead."""

MAX_REPEAT = 1000
"""Most repetitions accepted (1): even the shortest useful stroke repeated a thousand times is hours
of exercise, so a larger count is a typo."""

_TOP_KEYS = ("name", "repeat", "start_m", "step")
_MOVE_KEYS = ("kind", "to_m", "speed_rpm", "speed_mps")
_DWELL_KEYS = ("kind", "duration_s")


@dataclass(frozen=True)
class MoveStep:
    """Go to ``to_m`` at ``speed_mps`` (cruise speed; the profile ramps up and stops at the target)."""

    to_m: float
    speed_mps: float


@dataclass(frozen=True)
class DwellStep:
    """Hold still for ``duration_s``."""

    duration_s: float


Step = MoveStep | DwellStep


@dataclass(frozen=True)
class TrajectoryProtocol:
    """A validated trajectory: ``steps`` run in order, ``repeat`` times, starting at ``start_m``."""

    name: str
    repeat: int
    start_m: float
    steps: tuple[Step, ...]
    path: str

    def _positions(self) -> list[tuple[float, Step]]:
        """Each step of the whole run with the position it starts from."""
        out: list[tuple[float, Step]] = []
        x_m = self.start_m
        for _ in range(self.repeat):
            for step in self.steps:
                out.append((x_m, step))
                if isinstance(step, MoveStep):
                    x_m = step.to_m
        return out

    @property
    def total_distance_m(self) -> float:
        """Distance the bottom magnet travels over the whole run (m)."""
        return sum(abs(s.to_m - x) for x, s in self._positions() if isinstance(s, MoveStep))

    def nominal_duration_s(self, params: PlatformParams) -> float:
        """Duration of the whole run with the scheduler's profile, if never paused (s)."""
        accel = planning_accel_mps2(params.limits.max_accel_mps2)
        total = 0.0
        for x, s in self._positions():
            if isinstance(s, MoveStep):
                total += rest_to_rest_duration_s(s.to_m - x, s.speed_mps, accel)
            else:
                total += s.duration_s
        return total


def load_protocol(path: str | Path, params: PlatformParams) -> TrajectoryProtocol:
    """Read and validate a protocol file against the platform's soft limits and speed limit."""
    p = Path(path)
    return parse_protocol(read_toml(p, "protocol"), p, params)


def parse_protocol(doc: dict[str, Any], path: str | Path, params: PlatformParams) -> TrajectoryProtocol:
    """Validate an already-parsed protocol document; ``path`` only names it in error messages."""
    v = _Validator(Path(path), params)
    v.no_unknown_keys(doc, "", _TOP_KEYS)
    if "name" not in doc:
        raise UserInputError(f"{v.path}: name: missing key, expected a non-empty string")
    name = doc["name"]
    if not isinstance(name, str) or not name.strip():
        v.fail("name", "a non-empty string", name)
    repeat = doc.get("repeat", 1)
    if not isinstance(repeat, int) or isinstance(repeat, bool) or not 1 <= repeat <= MAX_REPEAT:
        v.fail("repeat", f"an integer in [1, {MAX_REPEAT}]", repeat)
    start_m = v.position(doc, "start_m", "", default=params.rail.home_m)
    steps_raw = doc.get("step")
    if steps_raw is None:
        raise UserInputError(f"{v.path}: missing key step: expected at least one [[step]] table")
    if not isinstance(steps_raw, list) or not all(isinstance(s, dict) for s in steps_raw):
        v.fail("step", "an array of [[step]] tables", steps_raw)
    if not steps_raw:
        raise UserInputError(f"{v.path}: step: expected at least one [[step]] table, got none")
    steps = tuple(v.step(s, f"step[{i}]") for i, s in enumerate(steps_raw))
    return TrajectoryProtocol(name=name.strip(), repeat=repeat, start_m=start_m, steps=steps, path=str(path))


class _Validator:
    """Per-file checks; every failure is one line: ``<file>: <key path>: expected ..., got ...``."""

    def __init__(self, path: Path, params: PlatformParams) -> None:
        self.path = path
        self.params = params

    def fail(self, key: str, expected: str, got: Any) -> NoReturn:
        self.fail_text(key, expected, repr(got))

    def fail_text(self, key: str, expected: str, got: str) -> NoReturn:
        raise UserInputError(f"{self.path}: {key}: expected {expected}, got {got}")

    def no_unknown_keys(self, table: dict[str, Any], prefix: str, allowed: tuple[str, ...]) -> None:
        for key in table:
            if key not in allowed:
                raise UserInputError(
                    f"{self.path}: {prefix}{key}: unknown key, expected one of {', '.join(allowed)}")

    def number(self, table: dict[str, Any], key: str, prefix: str, unit: str) -> float:
        if key not in table:
            raise UserInputError(f"{self.path}: {prefix}{key}: missing key, expected a number ({unit})")
        value = table[key]
        if not is_finite_number(value):
            self.fail(prefix + key, f"a finite number ({unit})", value)
        return float(value)

    def position(self, table: dict[str, Any], key: str, prefix: str, default: float | None = None) -> float:
        if key not in table and default is not None:
            return default
        x_m = self.number(table, key, prefix, "m")
        lo, hi = self.params.rail.soft_limits_m
        if not lo <= x_m <= hi:
            self.fail(prefix + key, f"a position within the soft limits [{lo:g}, {hi:g}] m", x_m)
        return x_m

    def step(self, table: dict[str, Any], prefix: str) -> Step:
        kind = table.get("kind")
        if kind is None:
            raise UserInputError(f"{self.path}: {prefix}.kind: missing key, expected \"move\" or \"dwell\"")
        if kind == "move":
            self.no_unknown_keys(table, prefix + ".", _MOVE_KEYS)
            return MoveStep(to_m=self.position(table, "to_m", prefix + "."), speed_mps=self.speed(table, prefix))
        if kind == "dwell":
            self.no_unknown_keys(table, prefix + ".", _DWELL_KEYS)
            duration_s = self.number(table, "duration_s", prefix + ".", "s")
            if not 0.0 < duration_s <= MAX_DWELL_S:
                self.fail(f"{prefix}.duration_s", f"a duration in (0, {MAX_DWELL_S:g}] s", duration_s)
            return DwellStep(duration_s=duration_s)
        self.fail(f"{prefix}.kind", "\"move\" or \"dwell\"", kind)

    def speed(self, table: dict[str, Any], prefix: str) -> float:
        """Exactly one of speed_rpm / speed_mps, positive and within limits.max_speed_mps; returns m/s."""
        given = [k for k in ("speed_rpm", "speed_mps") if k in table]
        if len(given) != 1:
            what = "both" if given else "neither"
            raise UserInputError(
                f"{self.path}: {prefix}: expected exactly one of speed_rpm or speed_mps, got {what}")
        key = given[0]
        p = self.params
        max_mps = p.limits.max_speed_mps
        limit = f"a speed > 0 and at most limits.max_speed_mps = {max_mps:g} m/s ({p.mps_to_rpm(max_mps):.4g} RPM)"
        if key == "speed_rpm":
            rpm = self.number(table, key, prefix + ".", "RPM")
            speed_mps = p.rpm_to_mps(rpm)
            if not 0.0 < speed_mps <= max_mps:
                self.fail_text(f"{prefix}.{key}", limit, f"{rpm:g} RPM = {speed_mps:.4g} m/s")
        else:
            speed_mps = self.number(table, key, prefix + ".", "m/s")
            if not 0.0 < speed_mps <= max_mps:
                self.fail(f"{prefix}.{key}", limit, speed_mps)
        return speed_mps
