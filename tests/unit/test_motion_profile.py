"""Bounded-acceleration motion plans: exact end points, continuity, bounds, and the duration formula."""

from __future__ import annotations

import itertools

import pytest
from magrehab.scheduler.motion_profile import MotionPlan, plan_move, plan_stop, rest_to_rest_duration_s

A_MPS2 = 0.18
TINY = 1e-12


def _samples(plan: MotionPlan, t0_s: float, dt_s: float = 1e-3) -> list[tuple[float, float, float]]:
    out = []
    t = t0_s
    while t <= plan.end_s + 10 * dt_s:
        x, v = plan.at(t)
        out.append((t, x, v))
        t += dt_s
    return out


def _check_bounds(plan: MotionPlan, t0_s: float, speed_mps: float) -> None:
    s = _samples(plan, t0_s)
    for (ta, xa, va), (tb, xb, vb) in itertools.pairwise(s):
        assert abs(vb - va) <= A_MPS2 * (tb - ta) + TINY
        assert abs(xb - xa) <= speed_mps * (tb - ta) + TINY
        assert abs(vb) <= speed_mps + TINY
    assert s[-1][1:] == (plan.end_m, 0.0)


@pytest.mark.parametrize(("x0_m", "target_m", "speed_mps"), [
    (0.2, 0.5, 0.022), (0.5, 0.2, 0.0367), (0.3, 0.302, 0.03), (0.3, 0.3, 0.03)])
def test_rest_to_rest_moves(x0_m, target_m, speed_mps):
    plan = plan_move(10.0, x0_m, 0.0, target_m, speed_mps, A_MPS2)
    assert plan.end_s - 10.0 == pytest.approx(rest_to_rest_duration_s(target_m - x0_m, speed_mps, A_MPS2))
    _check_bounds(plan, 10.0, speed_mps)
    if plan.segments:
        last = plan.segments[-1]
        tau = last.t1_s - last.t0_s
        assert last.x0_m + (last.v0_mps + 0.5 * last.accel_mps2 * tau) * tau == pytest.approx(target_m, abs=1e-12)


@pytest.mark.parametrize(("x0_m", "v0_mps", "target_m"), [
    (0.30, -0.02, 0.35),   # moving away: brake, then come back
    (0.34, 0.03, 0.341),   # too fast to stop in time: overshoot, brake, come back
    (0.30, 0.01, 0.40),    # already moving the right way: accelerate from v0
    (0.30, 0.045, 0.40),   # faster than the step's speed (external re-plan): slow down first
])
def test_moves_from_a_moving_start(x0_m, v0_mps, target_m):
    speed = 0.03
    plan = plan_move(0.0, x0_m, v0_mps, target_m, speed, A_MPS2)
    assert plan.at(0.0) == (x0_m, v0_mps)
    assert plan.end_m == target_m
    _check_bounds(plan, 0.0, max(speed, abs(v0_mps)))


def test_stop_brakes_at_the_given_acceleration():
    plan = plan_stop(1.0, 0.3, -0.036, A_MPS2)
    assert plan.end_s == pytest.approx(1.0 + 0.036 / A_MPS2)
    assert plan.end_m == pytest.approx(0.3 - 0.036**2 / (2 * A_MPS2))
    _check_bounds(plan, 1.0, 0.036)
