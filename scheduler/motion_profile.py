"""Bounded-speed, bounded-acceleration 1-D motion plans (trapezoid, or triangle when short).

A plan is a few constant-acceleration segments that end at rest on a target. It is evaluated with
plain floats and a forward-moving cursor, because the scheduler samples it at up to 1 kHz and each
sample must cost microseconds. The same duration formula gives a protocol's nominal duration, so the
file's figures and the live run agree.
"""

from __future__ import annotations

import math
from typing import NamedTuple

PLAN_ACCEL_FRACTION = 0.9
"""Share of ``limits.max_accel_mps2`` a plan uses (1): the rest is headroom for the scheduler's position
correction, so the hard acceleration limit on the set-point rarely has to bind."""

POSITION_EPS_M = 1e-9
"""Distances below a nanometre are rounding noise, not motion (m)."""


def planning_accel_mps2(max_accel_mps2: float) -> float:
    """The acceleration plans are built with, from the platform's hard limit."""
    return max_accel_mps2 * PLAN_ACCEL_FRACTION


def rest_to_rest_duration_s(distance_m: float, speed_mps: float, accel_mps2: float) -> float:
    """Time of a move that starts and ends at rest: trapezoid, or triangle when too short to cruise."""
    d = abs(distance_m)
    if d <= POSITION_EPS_M:
        return 0.0
    if d >= speed_mps * speed_mps / accel_mps2:
        return d / speed_mps + speed_mps / accel_mps2
    return 2.0 * math.sqrt(d / accel_mps2)


class Segment(NamedTuple):
    """Constant acceleration from ``(x0_m, v0_mps)`` at ``t0_s`` until ``t1_s``."""

    t0_s: float
    x0_m: float
    v0_mps: float
    accel_mps2: float
    t1_s: float


class MotionPlan:
    """Segments that end at rest at ``end_m`` at ``end_s``; before ``t0`` and after the end it holds.

    ``cap_mps`` is the largest speed the plan reaches: the scheduler never lets a corrected set-point
    exceed it.
    """

    __slots__ = ("_cursor", "cap_mps", "end_m", "end_s", "segments", "start_m")

    def __init__(self, segments: tuple[Segment, ...], start_m: float, end_m: float, end_s: float,
                 cap_mps: float) -> None:
        self.segments = segments
        self.start_m = start_m
        self.end_m = end_m
        self.end_s = end_s
        self.cap_mps = cap_mps
        self._cursor = 0

    def at(self, t_s: float) -> tuple[float, float]:
        """Planned (position m, velocity m/s) at ``t_s``; cheapest when times do not go backwards."""
        if t_s >= self.end_s:
            return self.end_m, 0.0
        segs = self.segments
        i = self._cursor
        if i and t_s < segs[i].t0_s:
            i = 0
        last = len(segs) - 1
        while i < last and t_s >= segs[i].t1_s:
            i += 1
        self._cursor = i
        seg = segs[i]
        tau = t_s - seg.t0_s
        if tau <= 0.0:
            return seg.x0_m, seg.v0_mps
        return seg.x0_m + (seg.v0_mps + 0.5 * seg.accel_mps2 * tau) * tau, seg.v0_mps + seg.accel_mps2 * tau


class _Builder:
    """Appends constant-acceleration segments, tracking the state at the end of the last one."""

    def __init__(self, t_s: float, x_m: float, v_mps: float) -> None:
        self.t_s, self.x_m, self.v_mps = t_s, x_m, v_mps
        self.segments: list[Segment] = []

    def add(self, accel_mps2: float, duration_s: float) -> None:
        if duration_s <= 0.0:
            return
        self.segments.append(Segment(self.t_s, self.x_m, self.v_mps, accel_mps2, self.t_s + duration_s))
        self.x_m += (self.v_mps + 0.5 * accel_mps2 * duration_s) * duration_s
        self.v_mps += accel_mps2 * duration_s
        self.t_s += duration_s

    def brake(self, accel_mps2: float) -> None:
        """Decelerate to rest at ``accel_mps2``."""
        v = self.v_mps
        if v != 0.0:
            self.add(-math.copysign(accel_mps2, v), abs(v) / accel_mps2)
            self.v_mps = 0.0

    def plan(self, start_m: float, end_m: float, cap_mps: float) -> MotionPlan:
        return MotionPlan(tuple(self.segments), start_m, end_m, self.t_s, cap_mps)


def plan_stop(t0_s: float, x0_m: float, v0_mps: float, accel_mps2: float) -> MotionPlan:
    """Decelerate from ``v0_mps`` to rest at ``accel_mps2``, then hold where it stopped."""
    b = _Builder(t0_s, x0_m, v0_mps)
    b.brake(accel_mps2)
    return b.plan(x0_m, b.x_m, abs(v0_mps))


def plan_move(t0_s: float, x0_m: float, v0_mps: float, target_m: float, speed_mps: float,
              accel_mps2: float) -> MotionPlan:
    """Reach ``target_m`` at rest from ``(x0_m, v0_mps)`` with |v| ≤ max(speed, |v0|), |a| ≤ accel.

    If moving away from the target, or too fast to stop before it, brake to rest first and come back.
    A start faster than ``speed_mps`` (possible only after an external re-plan) slows to it first.
    """
    b = _Builder(t0_s, x0_m, v0_mps)
    a = accel_mps2
    dist = target_m - x0_m
    if v0_mps != 0.0 and (v0_mps * dist < 0.0 or v0_mps * v0_mps / (2.0 * a) > abs(dist) + POSITION_EPS_M):
        b.brake(a)
        dist = target_m - b.x_m
    if abs(dist) > POSITION_EPS_M:
        sign = 1.0 if dist > 0.0 else -1.0
        u = abs(b.v_mps)
        if u > speed_mps:
            b.add(-sign * a, (u - speed_mps) / a)
            u = speed_mps
        remaining = abs(target_m - b.x_m)
        peak = max(u, min(speed_mps, math.sqrt(a * remaining + 0.5 * u * u)))
        accel_d = (peak * peak - u * u) / (2.0 * a)
        decel_d = peak * peak / (2.0 * a)
        b.add(sign * a, (peak - u) / a)
        b.add(0.0, max(remaining - accel_d - decel_d, 0.0) / peak)
        b.add(-sign * a, peak / a)
    b.v_mps = 0.0
    return b.plan(x0_m, target_m, max(speed_mps, abs(v0_mps)))
