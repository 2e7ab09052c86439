"""Calibration files: overrides of platform-file keys (``magrehab calibrate --out``), applied to what magrehab
believes (estimator, watchdog, limits), never to a simulated plant.

Format: TOML with the platform file's sections and keys, plain values (SI units, as the platform file's)::

    [magnet]
    energy_constant_n_per_m2 = 39.7
    [drive]
    travel_per_rev_m = 0.08887

Each value is validated with the platform file's own unit/range rules; an unknown key is one clear line.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from magrehab.contracts.config import _SECTION_TYPES, PlatformParams, _check_value, read_toml
from magrehab.contracts.errors import UserInputError


def load_calibration(path: str | Path) -> dict[str, float]:
    """``{"section.key": value}`` from a calibration file (validated against the platform file's rules)."""
    p = Path(path)
    doc = read_toml(p, "calibration")
    out: dict[str, float] = {}
    sections = {f.name: f for f in dataclasses.fields(PlatformParams) if f.name not in ("sources", "path")}
    for sec, table in doc.items():
        if sec not in sections or not isinstance(table, dict):
            raise UserInputError(f"{p}: [{sec}]: expected a platform-file section ({', '.join(sections)})")
        fields = {f.name: f for f in dataclasses.fields(_SECTION_TYPES[sec])}
        for key, value in table.items():
            if key not in fields:
                raise UserInputError(f"{p}: {sec}.{key}: not a key of the platform file's [{sec}]")
            meta = dict(fields[key].metadata)
            out[f"{sec}.{key}"] = _check_value(p, f"{sec}.{key}", meta, value)
    return out


def apply_calibration(params: PlatformParams, overrides: dict[str, float]) -> PlatformParams:
    """A copy of ``params`` with the overrides' values (not factors) in place."""
    sections: dict[str, object] = {}
    for dotted, value in overrides.items():
        sec, key = dotted.split(".", 1)
        current = sections.get(sec, getattr(params, sec))
        sections[sec] = dataclasses.replace(current, **{key: value})  # type: ignore[type-var]
    return dataclasses.replace(params, **sections)  # type: ignore[arg-type]


def load_believed(params: PlatformParams, calibration: str | Path | None) -> PlatformParams:
    """``params`` with a calibration file applied (``params`` itself when there is none)."""
    return params if calibration is None else apply_calibration(params, load_calibration(calibration))

