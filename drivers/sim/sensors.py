"""The simulated platform's sensors: what the Arduino would read from the true state, noise and all.

- Encoder: quantised bottom-magnet position, ``counts = floor(x1 / m_per_count)``.
- VL53L0X laser at ``laser.rate_hz``: range in mm from the sensor to the top magnet with Gaussian noise and
  occasional outliers; a status code (VL53L0X RangeStatus); blocked → signal fail with the chip's 8190 mm.
- Five photo-interrupters: bit i set while the slider's flag is within half a width of interrupter i.
- Motor force (the EKF's input) read from the drive at ``motor.force_rate_hz`` with a fractional noise plus
  a floor.
Random numbers are drawn from one seeded numpy Generator in fixed blocks, so a run is deterministic and
cheap (a scalar draw from numpy costs more than the physics step).
"""

from __future__ import annotations

import math

import numpy as np
from magrehab.contracts.config import PlatformParams
from magrehab.drivers.protocol import INTERRUPTER_COUNT, LASER_PHASE_FAIL, LASER_SIGNAL_FAIL, LASER_VALID

LASER_INVALID_RANGE_MM = 8190
"""What the VL53L0X reports as the range when it has no valid measurement (signal fail, out of range)."""

LASER_SEQ_MODULO = 256
"""Sample.laser_seq is a u8: it counts laser measurements modulo 256."""

MM_PER_M = 1000.0
_NOISE_BLOCK = 4096  # draws per refill: amortises numpy's per-call cost
SENSOR_SEED_STREAM = 2  # a separate stream of the scenario's seed (see magrehab.drivers.sim.patient)


class _Noise:
    """Standard normal and uniform draws from a seeded Generator, handed out one by one from blocks."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._normal: list[float] = []
        self._uniform: list[float] = []

    def normal(self) -> float:
        if not self._normal:
            self._normal = self._rng.standard_normal(_NOISE_BLOCK).tolist()[::-1]
        return self._normal.pop()

    def uniform(self) -> float:
        """U[0, 1)."""
        if not self._uniform:
            self._uniform = self._rng.random(_NOISE_BLOCK).tolist()[::-1]
        return self._uniform.pop()


class LaserReading:
    __slots__ = ("range_mm", "seq", "status")

    def __init__(self, range_mm: int, status: int, seq: int) -> None:
        self.range_mm, self.status, self.seq = range_mm, status, seq


class SensorSuite:
    """Reads the sensors from the true state; each ``*_reading`` call is one measurement."""

    def __init__(self, params: PlatformParams, seed: int) -> None:
        self._noise = _Noise(np.random.default_rng([seed, SENSOR_SEED_STREAM]))
        self.m_per_count = params.encoder_m_per_count
        lz = params.laser
        self.laser_period_s = 1.0 / lz.rate_hz
        self._laser_position_m = lz.position_m
        self._laser_noise_mm = lz.noise_m * MM_PER_M
        self._outlier_p = lz.outlier_probability
        self._outlier_spread_mm = lz.outlier_spread_m * MM_PER_M
        self._max_range_mm = lz.max_range_m * MM_PER_M
        self.force_period_s = 1.0 / params.motor.force_rate_hz
        self._force_fraction = params.motor.force_noise_fraction
        self._force_floor_n = params.motor.force_noise_n
        self._interrupters_m = params.rail.photo_interrupters_m
        self._half_width_m = params.rail.interrupter_half_width_m
        self._interrupter_bits = tuple((1 << i, self._interrupters_m[i]) for i in range(INTERRUPTER_COUNT))
        self.laser = LaserReading(LASER_INVALID_RANGE_MM, LASER_SIGNAL_FAIL, 0)  # nothing measured yet
        self._laser_count = 0

    def encoder_counts(self, x1_m: float) -> int:
        return math.floor(x1_m / self.m_per_count)

    def interrupters(self, x1_m: float) -> int:
        """Bit mask, bit i = interrupter i blocked by the slider's flag."""
        mask = 0
        half_width = self._half_width_m
        for bit, at_m in self._interrupter_bits:
            if abs(x1_m - at_m) < half_width:
                mask |= bit
        return mask

    def laser_reading(self, x2_m: float, blocked: bool) -> LaserReading:
        """One VL53L0X measurement of the top magnet (becomes ``self.laser`` until the next one)."""
        self._laser_count = (self._laser_count + 1) % LASER_SEQ_MODULO
        # Draw the same numbers whatever the outcome, so a blockage does not shift later noise.
        gauss, coin, spread = self._noise.normal(), self._noise.uniform(), self._noise.uniform()
        if blocked:
            self.laser = LaserReading(LASER_INVALID_RANGE_MM, LASER_SIGNAL_FAIL, self._laser_count)
            return self.laser
        range_mm = (x2_m - self._laser_position_m) * MM_PER_M + self._laser_noise_mm * gauss
        if coin < self._outlier_p:
            range_mm += self._outlier_spread_mm * (2.0 * spread - 1.0)
        if range_mm < 0.0 or range_mm > self._max_range_mm:
            self.laser = LaserReading(LASER_INVALID_RANGE_MM, LASER_PHASE_FAIL, self._laser_count)
        else:
            self.laser = LaserReading(round(range_mm), LASER_VALID, self._laser_count)
        return self.laser

    def motor_force_reading(self, force_n: float) -> float:
        """The drive's force read-out: true force + N(0, fraction·|F| + floor)."""
        return force_n + (self._force_fraction * abs(force_n) + self._force_floor_n) * self._noise.normal()
