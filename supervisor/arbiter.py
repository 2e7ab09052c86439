"""Command arbitration: the one place a motor velocity is decided, then clamped.

Source by state: the scheduler's set-point when running, reduced in warning, the recovery controller's
when recovering, zero otherwise. Then clamped in speed (``limits.max_speed_mps``), acceleration
(``limits.max_accel_mps2`` per device-time step: ``max_relative_target`` in LeRobot's terms) and travel
(soft limits inside the end stops: no velocity further out once there, and braking distance respected).
A pause ramps to zero within the acceleration limit; a fault, an emergency stop, idle and done command
zero with the motor disabled at once (the drive then brakes at its own limit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from magrehab.contracts.config import PlatformParams
from magrehab.supervisor.safety_states import MOTION_STATES, State


@dataclass(frozen=True)
class ArbiterTuning:
    warning_speed_factor: float = 0.5  # a pre-alarm halves the set-point


class ArbitratedCommand(NamedTuple):
    """One per sample: a named tuple (immutable, a third of a frozen dataclass's cost to build)."""

    velocity_mps: float
    enable: bool
    clamped: bool


class CommandArbiter:
    def __init__(self, params: PlatformParams, tuning: ArbiterTuning | None = None) -> None:
        self.tuning = tuning or ArbiterTuning()
        self.max_speed_mps = params.limits.max_speed_mps
        self.max_accel_mps2 = params.limits.max_accel_mps2
        self.soft_lo_m, self.soft_hi_m = params.rail.soft_limits_m
        self._last_v = 0.0
        self._last_us: int | None = None

    def decide(self, state: State, device_time_us: int, x1_m: float, setpoint_mps: float | None,
               recovery_mps: float | None) -> ArbitratedCommand:
        if state in (State.RUNNING, State.WARNING) and setpoint_mps is not None:
            want = setpoint_mps * (self.tuning.warning_speed_factor if state == State.WARNING else 1.0)
        elif state == State.RECOVERING and recovery_mps is not None:
            want = recovery_mps
        else:
            want = 0.0
        # Paused: ramp to zero with the acceleration limit (a gentle stop); latched/idle/done: stop now.
        enable = state in MOTION_STATES or state == State.PAUSED
        if not math.isfinite(want):
            want = 0.0
        # min(a, b) and max(a, b) are written out per sample as the builtins define them: a unless b is
        # smaller (larger), so the same values, signed zeros included.
        vmax = self.max_speed_mps
        v = want if want < vmax else vmax
        v = v if v > -vmax else -vmax
        clamped = v != want
        # Travel: never further out past a soft limit; brake early enough to stop at it.
        if math.isfinite(x1_m):
            room_hi, room_lo = self.soft_hi_m - x1_m, x1_m - self.soft_lo_m
            v_hi = math.sqrt(2 * self.max_accel_mps2 * (0.0 if room_hi < 0.0 else room_hi))
            v_lo = math.sqrt(2 * self.max_accel_mps2 * (0.0 if room_lo < 0.0 else room_lo))
            limited = v if v < v_hi else v_hi
            limited = limited if limited > -v_lo else -v_lo
            clamped = clamped or limited != v
            v = limited
        last_us = self._last_us
        if last_us is None:
            dt = 0.0
        else:
            dt = (device_time_us - last_us) * 1e-6
            dt = dt if dt > 0.0 else 0.0
        self._last_us = device_time_us
        if not enable:
            # Stops are immediate: the device and drive slew to zero at their own limits.
            self._last_v = 0.0
            return ArbitratedCommand(0.0, False, clamped)
        dv = self.max_accel_mps2 * dt
        last_v = self._last_v
        limited = v if v < last_v + dv else last_v + dv
        limited = limited if limited > last_v - dv else last_v - dv
        clamped = clamped or abs(limited - v) > 1e-12
        self._last_v = limited
        return ArbitratedCommand(limited, True, clamped)
