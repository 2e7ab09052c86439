"""The paper's model: derived limits, the continuation past the peak, and the analytic Jacobians."""

import itertools
import math
import random

import pytest
from magrehab.contracts.config import load_platform
from magrehab.estimation.model import CouplingForce, PlatformModel


@pytest.fixture(scope="module")
def model(params):
    return PlatformModel.from_params(params, hand_load_kg=1.0)


def test_derived_peak_and_critical_offset_match_the_paper(model):
    # DESIGN.md §4: F peaks at about 13.8 N at D ≈ 3.5 mm.
    assert model.peak_force_n == pytest.approx(13.8, rel=0.05)
    assert model.critical_offset_m == pytest.approx(3.5e-3, rel=0.05)
    assert model.coupling.tail_length_m == pytest.approx(4.3e-3, rel=0.05)


def test_derived_limits_follow_the_parameters(params):
    stronger = CouplingForce.from_params(params.scaled({"magnet.energy_constant_n_per_m2": 1.2}))
    base = CouplingForce.from_params(params)
    assert stronger.peak_force_n == pytest.approx(1.2 * base.peak_force_n)
    farther = CouplingForce.from_params(params.scaled({"magnet.separation_m": 1.3}))
    assert farther.peak_offset_m > base.peak_offset_m
    assert farther.peak_force_n < base.peak_force_n


def test_force_is_odd_continuous_and_decays_past_the_peak(model):
    c = model.coupling
    dp = c.peak_offset_m
    for d in (1e-4, 1e-3, dp, 5e-3, 2e-2):
        assert c.force(-d) == pytest.approx(-c.force(d))
    eps = 1e-9
    assert c.force(dp + eps) == pytest.approx(c.force(dp - eps), abs=1e-6)
    assert c.slope(dp + eps) == pytest.approx(c.slope(dp - eps), abs=1e-2)
    # Past the peak: monotone decay towards zero, always attractive (no sign reversal at 6.4 mm).
    offsets = [dp + k * 1e-3 for k in range(1, 60)]
    forces = [c.force(d) for d in offsets]
    assert all(f > 0 for f in forces)
    assert all(a > b for a, b in itertools.pairwise(forces))
    assert c.force(0.05) < 0.01 * c.peak_force_n


def test_peak_is_the_maximum(model):
    c = model.coupling
    grid = [k * 1e-5 for k in range(1, 2000)]
    best = max(grid, key=c.force)
    assert best == pytest.approx(c.peak_offset_m, abs=1e-5)
    assert c.force(best) <= c.peak_force_n + 1e-9


def test_offset_for_force_inverts_the_attached_branch(model):
    c = model.coupling
    for f in (-12.0, -3.0, 0.0, 0.5, 7.0, 13.0):
        d = c.offset_for_force(f)
        assert abs(d) <= c.peak_offset_m
        assert c.force(d) == pytest.approx(f, abs=1e-9)
    assert c.offset_for_force(c.peak_force_n * 1.01) is None


def test_offset_for_force_stops_at_the_bisections_fixed_point_with_the_same_bits(model):
    """It leaves the bisection once a halving changes nothing: the very offset all its iterations give."""
    c = model.coupling

    def every_iteration(force_n: float) -> float:
        lo, hi = 0.0, c.peak_offset_m
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if c.force(mid) < abs(force_n) else (lo, mid)
        d = 0.5 * (lo + hi)
        return d if force_n >= 0 else -d

    rng = random.Random(7)
    forces = [0.0, -0.0, c.peak_force_n, -c.peak_force_n, 1e-300, 5e-324, *(rng.uniform(-1, 1) * c.peak_force_n
                                                                   for _ in range(300))]
    for f in forces:
        assert c.offset_for_force(f) == every_iteration(f)


@pytest.mark.parametrize("state", [
    (0.30, 0.02, 0.2995, 0.019),
    (0.30, -0.03, 0.3021, -0.031),
    (0.30, 0.0, 0.3050, 0.001),  # past the peak
    (0.30, 0.01, 0.2900, 0.0),
])
def test_state_jacobian_matches_finite_differences(model, state):
    smoothing = 2e-3
    jac = model.jacobian(state, smoothing)
    for j in range(4):
        h = 1e-7
        up = list(state)
        dn = list(state)
        up[j] += h
        dn[j] -= h
        fu = model.derivatives(tuple(up), 1.0, 0.5, smoothing)
        fd = model.derivatives(tuple(dn), 1.0, 0.5, smoothing)
        for i in range(4):
            numeric = (fu[i] - fd[i]) / (2 * h)
            assert jac[i][j] == pytest.approx(numeric, rel=1e-4, abs=1e-3), (i, j)


def test_input_jacobian_matches_finite_differences(model):
    state = (0.3, 0.01, 0.2998, 0.01)
    ij = model.input_jacobian()
    base = model.derivatives(state, 1.0, 0.5, 2e-3)
    dm = model.derivatives(state, 1.0 + 1e-3, 0.5, 2e-3)
    dh = model.derivatives(state, 1.0, 0.5 + 1e-3, 2e-3)
    for i in range(4):
        assert ij[i][0] == pytest.approx((dm[i] - base[i]) / 1e-3, abs=1e-6)
        assert ij[i][1] == pytest.approx((dh[i] - base[i]) / 1e-3, abs=1e-6)


def test_stribeck_friction_has_static_peak_and_viscous_tail(model):
    fr = model.top_friction
    assert fr.magnitude(0.0) == pytest.approx(fr.static_n)
    assert fr.magnitude(10.0) == pytest.approx(fr.kinetic_n)
    assert fr.force(-0.01) == pytest.approx(-fr.force(0.01))
    assert math.isclose(fr.force(0.0), 0.0)
    # normal load of armrest + hand, times the coefficients
    params = load_platform()
    normal = (params.mass.top_carriage_kg + 1.0) * params.mass.gravity_mps2
    assert fr.static_n == pytest.approx(params.friction.top_static_coeff * normal)
