"""One source per equation: the estimator's and the plant's dynamics are the same equations 1–3 and 6–8.

``estimation/dynamics.py`` is the only implementation; the two assemblies of eqs. 6–8 differ where the
physics does (smoothed vs exact friction with sticking) and in one rounding (the estimator multiplies by
1/m, the plant divides by m, as each always did). Over the operating range they agree to 1e-9.
"""

import itertools
import math

import numpy as np
import pytest
from magrehab.drivers.sim.plant import SimulatedPlant
from magrehab.estimation.dynamics import bisect_offset, coupling_offset_fn, rk4
from magrehab.estimation.ekf import CouplingEKF, EkfTuning
from magrehab.estimation.model import PlatformModel

SMOOTHING = 2e-3
OFFSETS_M = (-0.02, -0.006, -0.0035, -0.001, -1e-5, 0.0, 2e-4, 0.002, 0.0036, 0.01, 0.03)
SPEEDS_MPS = (-0.2, -0.05, 0.05, 0.088, 0.3)  # |v2| ≫ smoothing: tanh(v/s) is ±1 to the last bit
FORCES_N = (-40.0, -3.0, 0.0, 1.5, 25.0)


@pytest.fixture(scope="module")
def model(params):
    return PlatformModel.from_params(params, hand_load_kg=1.0)


def test_coupling_force_is_the_papers_eq_2_up_to_the_peak_and_the_continuation_past_it(params, model):
    """An independent transcription of eqs. 1–2 (numpy) and of the documented continuation."""
    m = params.magnet
    d, h = m.separation_m, m.thickness_m
    a = 1 / d**2 + 1 / (d + 2 * h) ** 2 - 2 / (d + h) ** 2
    x = np.linspace(-model.critical_offset_m, model.critical_offset_m, 401)
    paper = np.pi * m.energy_constant_n_per_m2 * m.radius_m**4 / 2 * a * (1 - 1.5 * a * x**2) * np.arctan(x / d)
    ours = np.array([model.coupling.force(v) for v in x])
    np.testing.assert_allclose(ours, paper, rtol=1e-9, atol=1e-12)
    c = model.coupling
    for off in (0.004, 0.008, 0.03):
        u = (off - c.peak_offset_m) / c.tail_length_m
        assert c.force(off) == pytest.approx(c.peak_force_n / (1 + u * u) ** 2, rel=1e-12)
        assert c.force(-off) == -c.force(off)


def test_estimator_and_plant_accelerations_agree_over_the_operating_range(model, params):
    smooth = model.smoothed(SMOOTHING)
    plant = model.stick_slip(params.friction.stick_velocity_mps)
    worst = 0.0
    for off, v1, v2, u, ext in itertools.product(OFFSETS_M, SPEEDS_MPS, SPEEDS_MPS, FORCES_N, FORCES_N):
        x1 = 0.3
        ea1, ea2 = smooth.accelerations(x1, v1, x1 - off, v2, u, ext, 0.0)
        pa1, pa2 = plant.accelerations(x1, v1, x1 - off, v2, u, ext, 0.0)
        scale1 = max(abs(pa1), 1.0)  # relative to the size of the terms, 1 m/s² at least
        scale2 = max(abs(pa2), 1.0)
        worst = max(worst, abs(ea1 - pa1) / scale1, abs(ea2 - pa2) / scale2)
    assert worst < 1e-9


def test_estimator_and_plant_rk4_steps_agree(model, params):
    smooth = model.smoothed(SMOOTHING)
    plant = model.stick_slip(params.friction.stick_velocity_mps)
    for off, v2, u, ext in itertools.product(OFFSETS_M, SPEEDS_MPS, FORCES_N, FORCES_N):
        x1, v1, h = 0.3, 0.02, 1e-3
        e = smooth.step(x1, v1, x1 - off, v2, u, ext, 0.0, h)
        p = plant.step(x1, v1, x1 - off, v2, u, ext, h)
        for a, b in zip(e, p, strict=True):
            assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12), (off, v2, u, ext)


def test_the_ekf_prediction_is_the_shared_rk4_step(model):
    tuning = EkfTuning()
    f = CouplingEKF(model, tuning, 0.3, 0.2991)
    f.x[1, 0], f.x[3, 0], f.x[4, 0] = 0.02, 0.021, 0.7
    f._dt_s, f._motor_force_n = 0.005, 2.0
    f.predict_x()
    expected = model.smoothed(tuning.friction_smoothing_mps).step(0.3, 0.02, 0.2991, 0.021, 2.0, 0.7, 0.0, 0.005)
    assert tuple(f.x[:4, 0].tolist()) == expected  # bit for bit: the EKF calls the one implementation
    assert f.x[4, 0] == 0.7


def test_the_plant_step_is_the_shared_rk4_step(model, params):
    plant = SimulatedPlant(params, 1.0, x0_m=0.3)
    plant.state.v1_mps, plant.state.v2_mps, plant.state.x2_m = 0.02, 0.05, 0.2995
    motor = plant._servo(0.03)
    plant._integral_mps_s = 0.0
    expected = model.stick_slip(params.friction.stick_velocity_mps).step(0.3, 0.02, 0.2995, 0.05, motor, 0.4,
                                                                        plant.dt_s)
    s = plant.step(0.03, 0.4)
    assert (s.x1_m, s.v1_mps, s.x2_m, s.v2_mps) == expected


def test_jacobian_rows_are_the_models(model):
    j = model.jacobian((0.3, 0.01, 0.299, 0.02), SMOOTHING)
    k = model.coupling.slope(0.3 - 0.299)
    c2 = model.top_friction.smooth_slope(0.02, SMOOTHING)
    assert j[1] == (-k / model.m1_kg, -model.bottom_viscous_ns_per_m / model.m1_kg, k / model.m1_kg, 0.0)
    assert j[3] == (k / model.m2_kg, 0.0, -k / model.m2_kg, -c2 / model.m2_kg)


def test_the_written_out_rk4_steps_are_the_generic_rk4_bit_for_bit(model, params):
    """The estimator's and the plant's ``step`` inline ``rk4(accelerations, ...)``; same operations, same bits,
    on both branches of the force law, inside and outside the stick band, attached and with the decay."""
    smooth = model.smoothed(SMOOTHING)
    plant = model.stick_slip(params.friction.stick_velocity_mps)
    band = params.friction.stick_velocity_mps
    top_speeds = (*SPEEDS_MPS, 0.0, 1e-4, -0.5 * band, 0.9 * band, 1e-3, -3e-3)
    for off, v2, u, ext, decay in itertools.product(OFFSETS_M, top_speeds, FORCES_N, FORCES_N, (0.0, 5.0)):
        x1, v1, h = 0.3, -0.03, 1e-3
        assert smooth.step(x1, v1, x1 - off, v2, u, ext, decay, 5 * h) == rk4(
            smooth.accelerations, x1, v1, x1 - off, v2, u, ext, decay, 5 * h)
        if decay == 0.0:
            assert plant.step(x1, v1, x1 - off, v2, u, ext, h) == rk4(
                plant.accelerations, x1, v1, x1 - off, v2, u, ext, 0.0, h)



def _series(jh: np.ndarray) -> np.ndarray:
    a2 = jh @ jh
    return np.eye(5) + jh + a2 / 2 + a2 @ jh / 6 + a2 @ a2 / 24


@pytest.mark.parametrize("detached", [False, True])
def test_the_closed_form_transition_is_the_fourth_order_series(model, detached):
    """``transition_series`` is exp(J·h) to fourth order, written out: the matrix series to rounding."""
    smooth = model.smoothed(SMOOTHING)
    decay, gain = (5.0, 0.0) if detached else (0.0, 1.0 / model.m2_kg)
    for off, v2, h in itertools.product(OFFSETS_M, (*SPEEDS_MPS, 0.0, 1e-3), (1e-3, 5e-3)):
        x1 = 0.3
        rows = smooth.jacobian(x1, x1 - off, v2)
        jh = np.zeros((5, 5))
        jh[:4, :4] = rows
        jh[3, 3] -= decay
        jh[3, 4] = gain
        expected = _series(jh * h)
        ours = np.array(smooth.transition(x1, x1 - off, v2, h, decay, gain)).reshape(5, 5)
        np.testing.assert_allclose(ours, expected, rtol=1e-12, atol=1e-14 * np.abs(expected).max())


@pytest.mark.parametrize("gain_factor", [0.6, 1.0, 1.4])
def test_the_coupling_inverse_is_the_bisection_bit_for_bit(model, gain_factor):
    """Newton then the bisection's own brackets (coupling_offset_fn) end on the same float as the plain
    bisection of [0, Dp], over the whole attached branch: tiny forces, the working range, up to the peak."""
    c = model.coupling
    gain, fp = c.gain_n * gain_factor, c.peak_force_n * gain_factor
    inverse = coupling_offset_fn(gain, c.a_per_m2, c.separation_m, c.peak_offset_m)
    rng = np.random.default_rng(7)
    forces = np.concatenate([rng.uniform(0.0, fp, 1500), rng.uniform(0.0, 0.5 * fp, 1500),
                             10.0 ** rng.uniform(-14, 1, 500), fp * (1.0 - 10.0 ** rng.uniform(-15, -1, 300)),
                             [0.0, 1e-300, fp]])
    for f in forces.tolist():
        assert inverse(f) == bisect_offset(gain, c.a_per_m2, c.separation_m, c.peak_offset_m, f), f
