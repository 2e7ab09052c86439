"""The recorded signals ``magrehab calibrate`` fits (app/calibrate.py): each recording's samples, x1 and its
derivatives smoothed, the transmitted force, the new valid laser readings; and what a calibration finds."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from magrehab.contracts.config import PlatformParams
from magrehab.contracts.errors import UserInputError

MIN_TRAVEL_M = 0.1
"""The encoder must span this much rail: the travel per revolution is a slope over x1."""
LASER_GAIN_BOUNDS = (0.4, 2.5)
"""The laser fit's coupling gain stays within these × the file's (the scenarios' ±50 %, a plate's × 1.42)."""
SMOOTH_S = 0.1
"""Savitzky–Golay window for x1's velocity/acceleration and the force (long enough for 37 µm counts)."""
MOVING_MPS = 0.005



@dataclass
class CalibrationInput:
    """One recording's sample columns (``messages.Sample`` field names) and where it came from."""

    name: str
    samples: dict[str, np.ndarray]


@dataclass
class Estimate:
    value: float
    uncertainty: float
    nominal: float


@dataclass
class CalibrationResult:
    parameters: dict[str, Estimate] = field(default_factory=dict)
    residual_rms_m: float = 0.0
    laser_readings: int = 0
    refused: list[str] = field(default_factory=list)
    """One line per parameter the recordings do not excite (not written; the CLI prints them on stderr)."""
    agrees_with_file: list[str] = field(default_factory=list)
    """Keys identified, but within their uncertainty of the file's value: reported, not written."""
    extra: dict[str, Any] = field(default_factory=dict)

    def overrides(self, keys: tuple[str, ...]) -> dict[str, float]:
        """The values to write of ``keys`` (identified, and not agreeing with the file's)."""
        return {k: self.parameters[k].value for k in keys if k in self.parameters and k not in self.agrees_with_file}

    def as_json(self) -> dict[str, Any]:
        """``--json``: exactly ``{"parameters": {"<section>.<key>": {value, uncertainty, nominal}}, "residual_rms_m"}``
        (the platform file's keys; what was not identified is not there: the text output says why)."""
        return {"parameters": {k: {"value": e.value, "uncertainty": e.uncertainty, "nominal": e.nominal}
                               for k, e in self.parameters.items()},
                "residual_rms_m": self.residual_rms_m}


def read_calibration_inputs(paths: list[Path]) -> list[CalibrationInput]:
    """The samples of each recording (a bad or foreign file: one UserInputError line)."""
    from magrehab.viz.recordings import check_rrd_header, read_recording

    out = []
    for p in paths:
        if not p.is_file():
            raise UserInputError(f"{p}: recording not found")
        check_rrd_header(p)
        try:
            rec = read_recording(p, kinds=("sample",))
        except UserInputError:
            raise
        except Exception as e:  # a corrupt file: one line, never a traceback
            raise UserInputError(f"{p}: cannot read recording: {e}") from None
        out.append(CalibrationInput(str(p), rec.samples))
    return out


def savgol(y: np.ndarray, dt: float, deriv: int) -> np.ndarray:
    from scipy.signal import savgol_filter

    win = max(5, round(SMOOTH_S / dt) | 1)
    return savgol_filter(y, win, 2, deriv=deriv, delta=dt, mode="interp")



@dataclass
class Prepared:
    t: np.ndarray
    x1: np.ndarray
    v1: np.ndarray
    a1: np.ndarray
    force: np.ndarray
    force_raw: np.ndarray
    laser_idx: np.ndarray
    x2_laser: np.ndarray
    parted: np.ndarray | None = None
    """Samples near a parting (set by the laser fit): no stuck phase is looked for there."""


def prepare(inp: CalibrationInput, params: PlatformParams) -> Prepared:
    s = inp.samples
    need = ("device_time_us", "encoder_counts", "laser_range_m", "laser_valid", "laser_seq", "motor_force_n")
    missing = [k for k in need if k not in s]
    if missing or len(s.get("seq", ())) < 50:
        raise UserInputError(f"{inp.name}: no device samples to calibrate from (a session recording is needed)")
    t = s["device_time_us"].astype(float) * 1e-6
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise UserInputError(f"{inp.name}: sample times do not increase")
    x1 = (s["encoder_counts"].astype(float) + 0.5) * params.encoder_m_per_count
    if float(np.ptp(x1)) < MIN_TRAVEL_M:
        raise UserInputError(f"{inp.name}: the bottom magnet moved {np.ptp(x1) * 100:.1f} cm, at least "
                             f"{MIN_TRAVEL_M * 100:.0f} cm is needed (run protocols/calibration.toml)")
    v1, a1 = savgol(x1, dt, 1), savgol(x1, dt, 2)
    force = savgol(s["motor_force_n"].astype(float), dt, 0)
    seq = s["laser_seq"].astype(np.int64)
    new = np.r_[True, np.diff(seq) != 0] & s["laser_valid"].astype(bool)
    idx = np.flatnonzero(new)
    x2 = params.laser.position_m + s["laser_range_m"].astype(float)[idx]
    return Prepared(t, x1, v1, a1, force, s["motor_force_n"].astype(float), idx, x2)
