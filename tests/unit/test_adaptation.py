"""Online adaptation (estimation/adaptation.py) on synthetic observations: what it learns, what it refuses.

Cheap and deterministic (seeded noise, no simulator): the closed-loop figures are in test_mismatch_sweep.py.
"""

import math

import numpy as np
import pytest
from magrehab.contracts.config import load_platform
from magrehab.contracts.messages import Estimate, FilterState
from magrehab.estimation.adaptation import ParameterAdapter
from magrehab.estimation.estimator import DualEstimator, EstimatorInput
from magrehab.estimation.model import PlatformModel
from magrehab.nodes.estimator import estimate_message
from magrehab.supervisor.supervisor_messages import supervisor_input

PARAMS = load_platform()
MODEL = PlatformModel.from_params(PARAMS)
LASER_SIGMA_M = PARAMS.laser.noise_m


def _adapter() -> ParameterAdapter:
    return ParameterAdapter(MODEL, LASER_SIGMA_M)


def test_a_held_force_raises_the_believed_peak_but_one_noisy_reading_does_not():
    a = _adapter()
    fp = MODEL.peak_force_n
    a.on_force(1.5 * fp)  # one reading: noise, not a held force
    for _ in range(5):
        a.on_force(0.3 * fp)
    assert a.coupling_gain == 1.0
    for _ in range(3):  # a stronger-than-modelled coupling holding 1.2 × the model's peak
        a.on_force(-1.2 * fp)
    margin = a.tuning.held_force_margin  # the peak is at least the force held: above it, not at it
    assert margin > 1.0
    assert a.coupling_gain == pytest.approx(margin * 1.2)
    assert a.model().peak_force_n == pytest.approx(margin * 1.2 * fp)
    for _ in range(3):
        a.on_force(3.0 * fp)
    assert a.coupling_gain == a.tuning.gain_bounds[1]  # bounded


def _laser_session(true_gain: float, lag_s: float, readings: int, seed: int = 3) -> ParameterAdapter:
    """Laser readings over strokes at 25 RPM with a pushing hand, the coupling ``true_gain`` × the model's."""
    rng = np.random.default_rng(seed)
    a = _adapter()
    coupling = MODEL.coupling
    for i in range(readings):
        t = i / 33.0
        v1 = 0.037 * (1.0 if (t // 8.0) % 2 == 0 else -1.0)
        # friction and the arm's drag follow the motion: the force correlates with v1
        force = 1.1 * math.copysign(1.0, v1) + 5.0 * v1 + 2.5 * math.sin(2 * math.pi * 0.37 * t + 1.0)
        offset = coupling.offset_for_force(force / true_gain)
        x1 = 0.35 + 0.15 * math.sin(2 * math.pi * t / 16.0)
        laser_x2 = x1 - offset - lag_s * v1 + rng.normal(0.0, LASER_SIGMA_M)
        a.on_laser(x1, laser_x2, offset, force, v1, coupled=True)
    return a


def test_the_coupling_gain_is_learned_from_the_laser_despite_a_lag_that_follows_the_motion():
    a = _laser_session(true_gain=0.8, lag_s=0.015, readings=8000)
    assert a.coupling_gain == pytest.approx(0.8, rel=0.05)
    assert a.travel_scale == 1.0  # the file's scale was right: not "corrected"


def test_a_correct_coupling_is_left_alone():
    a = _laser_session(true_gain=1.0, lag_s=0.0, readings=8000, seed=5)
    assert a.coupling_gain == pytest.approx(1.0, rel=0.05)


def test_friction_is_not_dragged_to_its_bounds_by_a_push():
    """A slow push is the friction regression's noise: with the file's friction true, nothing is adopted."""
    rng = np.random.default_rng(11)
    freqs, phases = rng.uniform(0.1, 1.5, 6), rng.uniform(0, 2 * math.pi, 6)
    a = _adapter()
    for i in range(200 * 240):
        t = i / 200.0
        v2 = 0.037 * (1.0 if (t // 8.0) % 2 == 0 else -1.0)
        push = 1.2 * float(np.sum(np.sin(2 * math.pi * freqs * t + phases)))
        a.on_sample(v2, disturbance_n=push, coupled=True)
    assert a.friction_scale == 1.0 and a.hand_load_kg == MODEL.hand_load_kg


def test_the_adapted_peak_goes_on_the_bus_to_the_supervisor():
    est = DualEstimator(PARAMS)
    out = est.step(EstimatorInput(seq=1, device_time_us=5000, x1_m=0.3, laser_x2_m=0.3, laser_status=0,
                                  laser_seq=0, motor_force_n=0.0))
    est.adapter.coupling_gain = 0.8
    msg = estimate_message(out)
    assert msg.peak_force_n == pytest.approx(MODEL.peak_force_n) and msg.travel_scale == 1.0
    assert supervisor_input(msg, 0).peak_force_n == msg.peak_force_n
    fs = FilterState(x1_m=0.0, v1_mps=0.0, x2_m=0.0, v2_mps=0.0, disturbance_n=0.0, sigma=[0.0] * 5,
                     innovation=[0.0, 0.0], test_ratio=[0.0, 0.0])
    old = Estimate(seq=1, device_time_us=1, mode="sensor", sensor=fs, sensorless=fs, fused=fs, laser_health="ok",
                   offset_m=0.0, offset_sigma_m=0.0, coupling_force_n=0.0)
    assert old.peak_force_n == 0.0  # a recording from before: "not known", the watchdog keeps the model's
