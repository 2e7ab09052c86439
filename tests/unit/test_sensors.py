"""Sensors: encoder quantisation, laser noise/outliers/status, interrupters, force noise; all seeded."""

from __future__ import annotations

import dataclasses
import math
import statistics

import pytest
from magrehab.drivers.protocol import LASER_PHASE_FAIL, LASER_SIGNAL_FAIL, LASER_VALID
from magrehab.drivers.sim.sensors import LASER_INVALID_RANGE_MM, SensorSuite


def test_encoder_floor(params) -> None:
    s = SensorSuite(params, 0)
    mpc = params.encoder_m_per_count
    assert s.encoder_counts(0.0) == 0
    assert s.encoder_counts(10.5 * mpc) == 10
    assert s.encoder_counts(-0.5 * mpc) == -1
    assert s.encoder_counts(params.rail.home_m) == math.floor(params.rail.home_m / mpc)


def test_interrupters(params) -> None:
    s = SensorSuite(params, 0)
    pos, hw = params.rail.photo_interrupters_m, params.rail.interrupter_half_width_m
    assert s.interrupters(pos[0]) == 0b00001
    assert s.interrupters(pos[4] + 0.9 * hw) == 0b10000
    assert s.interrupters(pos[2] - 0.9 * hw) == 0b00100
    assert s.interrupters(pos[2] + 1.1 * hw) == 0
    assert s.interrupters(params.rail.home_m + 0.05) == 0


def test_laser_statistics(params) -> None:
    clean = dataclasses.replace(params, laser=dataclasses.replace(params.laser, outlier_probability=0.0))
    s = SensorSuite(clean, 1)
    x2 = 0.3
    true_mm = (x2 - params.laser.position_m) * 1000
    readings = [s.laser_reading(x2, False) for _ in range(5000)]
    assert all(r.status == LASER_VALID for r in readings)
    errs = [r.range_mm - true_mm for r in readings]
    assert abs(statistics.fmean(errs)) < 0.2
    assert statistics.pstdev(errs) == pytest.approx(params.laser.noise_m * 1000, rel=0.05)
    assert [r.seq for r in readings[:3]] == [1, 2, 3] and readings[-1].seq == 5000 % 256


def test_laser_outliers(params) -> None:
    quiet = dataclasses.replace(params, laser=dataclasses.replace(params.laser, noise_m=0.0, outlier_probability=0.5))
    s = SensorSuite(quiet, 2)
    true_mm = round((0.3 - params.laser.position_m) * 1000)
    off = [abs(s.laser_reading(0.3, False).range_mm - true_mm) for _ in range(2000)]
    frac = sum(o > 1 for o in off) / len(off)
    assert 0.4 < frac < 0.55
    assert max(off) <= params.laser.outlier_spread_m * 1000 + 1


def test_laser_blocked_and_out_of_range(params) -> None:
    s = SensorSuite(params, 3)
    r = s.laser_reading(0.3, True)
    assert (r.status, r.range_mm) == (LASER_SIGNAL_FAIL, LASER_INVALID_RANGE_MM)
    far = s.laser_reading(params.laser.max_range_m + 1.0, False)
    assert (far.status, far.range_mm) == (LASER_PHASE_FAIL, LASER_INVALID_RANGE_MM)


def test_force_noise(params) -> None:
    s = SensorSuite(params, 4)
    m = params.motor
    for f in (0.0, 10.0):
        errs = [s.motor_force_reading(f) - f for _ in range(5000)]
        assert statistics.pstdev(errs) == pytest.approx(m.force_noise_fraction * f + m.force_noise_n, rel=0.06)


def test_deterministic(params) -> None:
    a, b = SensorSuite(params, 9), SensorSuite(params, 9)
    ra = [(a.laser_reading(0.3, i % 7 == 0).range_mm, a.motor_force_reading(3.0)) for i in range(9000)]
    rb = [(b.laser_reading(0.3, i % 7 == 0).range_mm, b.motor_force_reading(3.0)) for i in range(9000)]
    assert ra == rb
    c = SensorSuite(params, 10)
    assert ra != [(c.laser_reading(0.3, i % 7 == 0).range_mm, c.motor_force_reading(3.0)) for i in range(9000)]
