"""The paper's nonlinear model of the magnetically coupled platform (eqs. 1–8, Table I).

State ``[x1_m, v1_mps, x2_m, v2_mps]``: bottom magnet (motor-driven slider) and top magnet (armrest).
Offset ``D = x1 − x2``. Inputs: the motor force on the bottom magnet and an external (hand) force on the top.

The coupling force of eqs. 1–2 peaks at the *critical offset* and then, as written, turns back through zero
at ~6.4 mm — which is not physical: the real lateral force decays towards zero as the magnets part. Past the
peak we continue with ``F = sgn(D)·Fp/(1+u²)²``, ``u = (|D|−Dp)/L``, which matches the formula's value,
slope (zero) and curvature at the peak and decays like two dipoles (∝ 1/D⁴). ``L`` is computed from the
curvature, so the continuation has no free parameter. Peak force and critical offset are derived here,
never typed in anywhere else.

Everything is scalar ``math`` (no numpy): the simulated platform calls it ~4000 times per simulated second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from magrehab.contracts.config import PlatformParams

# Bisection on the force slope: 200 halvings of a ~1 cm bracket is far below float resolution.
_PEAK_SEARCH_ITERATIONS = 200


@dataclass(frozen=True)
class CouplingForce:
    """Lateral force of the bottom magnet on the top one as a function of the offset D = x1 − x2."""

    gain_n: float  # π·Kd·R⁴/2 · A, the small-offset amplitude of eq. 2 (N)
    a_per_m2: float  # A of eq. 1 (1/m²)
    separation_m: float  # d
    peak_offset_m: float  # Dp: critical offset, where the force peaks
    peak_force_n: float  # Fp
    tail_length_m: float  # L of the continuation past the peak

    @classmethod
    def from_params(cls, params: PlatformParams) -> CouplingForce:
        m = params.magnet
        d, h = m.separation_m, m.thickness_m
        a = 1.0 / d**2 + 1.0 / (d + 2 * h) ** 2 - 2.0 / (d + h) ** 2
        if a <= 0:
            raise ValueError("magnet geometry gives A <= 0: no attractive coupling")
        gain = math.pi * m.energy_constant_n_per_m2 * m.radius_m**4 / 2.0 * a
        zero_crossing_m = math.sqrt(1.0 / (1.5 * a))
        lo, hi = 0.0, zero_crossing_m
        for _ in range(_PEAK_SEARCH_ITERATIONS):
            mid = 0.5 * (lo + hi)
            if _formula_slope(gain, a, d, mid) > 0:
                lo = mid
            else:
                hi = mid
        dp = 0.5 * (lo + hi)
        fp = _formula(gain, a, d, dp)
        curvature = _formula_curvature(gain, a, d, dp)
        tail = math.sqrt(-4.0 * fp / curvature)
        return cls(gain_n=gain, a_per_m2=a, separation_m=d, peak_offset_m=dp, peak_force_n=fp,
                   tail_length_m=tail)

    @property
    def stiffness_n_per_m(self) -> float:
        """dF/dD at zero offset: the coupling's spring constant while well attached."""
        return self.slope(0.0)

    def force(self, offset_m: float) -> float:
        """Force on the top magnet (N), positive towards +x when the bottom magnet is ahead (D > 0)."""
        ad = abs(offset_m)
        if ad <= self.peak_offset_m:
            return _formula(self.gain_n, self.a_per_m2, self.separation_m, offset_m)
        u = (ad - self.peak_offset_m) / self.tail_length_m
        f = self.peak_force_n / (1.0 + u * u) ** 2
        return f if offset_m > 0 else -f

    def slope(self, offset_m: float) -> float:
        """dF/dD (N/m): continuous everywhere, zero at ±critical offset."""
        ad = abs(offset_m)
        if ad <= self.peak_offset_m:
            return _formula_slope(self.gain_n, self.a_per_m2, self.separation_m, offset_m)
        u = (ad - self.peak_offset_m) / self.tail_length_m
        return -4.0 * self.peak_force_n * u / (self.tail_length_m * (1.0 + u * u) ** 3)

    def offset_for_force(self, force_n: float) -> float | None:
        """The attached-branch offset (|D| ≤ Dp) that produces ``force_n``; None beyond the peak."""
        if abs(force_n) > self.peak_force_n:
            return None
        target = abs(force_n)
        lo, hi = 0.0, self.peak_offset_m
        for _ in range(_PEAK_SEARCH_ITERATIONS):
            mid = 0.5 * (lo + hi)
            if self.force(mid) < target:
                lo = mid
            else:
                hi = mid
        d = 0.5 * (lo + hi)
        return d if force_n >= 0 else -d


def _formula(gain: float, a: float, d: float, x: float) -> float:
    return gain * (1.0 - 1.5 * x * x * a) * math.atan(x / d)


def _formula_slope(gain: float, a: float, d: float, x: float) -> float:
    g = 1.0 - 1.5 * a * x * x
    return gain * (-3.0 * a * x * math.atan(x / d) + g * d / (d * d + x * x))


def _formula_curvature(gain: float, a: float, d: float, x: float) -> float:
    g, g1, g2 = 1.0 - 1.5 * a * x * x, -3.0 * a * x, -3.0 * a
    den = d * d + x * x
    h, h1, h2 = math.atan(x / d), d / den, -2.0 * d * x / den**2
    return gain * (g2 * h + 2.0 * g1 * h1 + g * h2)


@dataclass(frozen=True)
class StribeckFriction:
    """Eq. 3 for the top magnet: Coulomb + Stribeck peak at rest + viscous; normal load in the coefficients."""

    kinetic_n: float  # Fc = μc·N
    static_n: float  # Fs = μs·N
    stribeck_velocity_mps: float
    viscous_ns_per_m: float

    @classmethod
    def for_top(cls, params: PlatformParams, hand_load_kg: float) -> StribeckFriction:
        f = params.friction
        normal_n = (params.mass.top_carriage_kg + hand_load_kg) * params.mass.gravity_mps2
        return cls(kinetic_n=f.top_kinetic_coeff * normal_n, static_n=f.top_static_coeff * normal_n,
                   stribeck_velocity_mps=f.stribeck_velocity_mps, viscous_ns_per_m=f.top_viscous_ns_per_m)

    def magnitude(self, speed_mps: float) -> float:
        """Coulomb + Stribeck part at |v| (N), without the sign."""
        r = speed_mps / self.stribeck_velocity_mps
        return self.kinetic_n + (self.static_n - self.kinetic_n) * math.exp(-r * r)

    def force(self, v_mps: float) -> float:
        """Friction force opposing motion (N), with the exact sign: used by the stick-slip plant."""
        if v_mps == 0.0:
            return 0.0
        c = self.magnitude(abs(v_mps))
        return (c if v_mps > 0 else -c) + self.viscous_ns_per_m * v_mps

    def smooth_force(self, v_mps: float, smoothing_mps: float) -> float:
        """sgn(v) replaced by tanh(v/smoothing): differentiable, for the estimator."""
        return self.magnitude(v_mps) * math.tanh(v_mps / smoothing_mps) + self.viscous_ns_per_m * v_mps

    def smooth_slope(self, v_mps: float, smoothing_mps: float) -> float:
        """d smooth_force / dv (N·s/m)."""
        r = v_mps / self.stribeck_velocity_mps
        mag = self.magnitude(v_mps)
        dmag = (self.static_n - self.kinetic_n) * math.exp(-r * r) * (-2.0 * r / self.stribeck_velocity_mps)
        t = math.tanh(v_mps / smoothing_mps)
        return dmag * t + mag * (1.0 - t * t) / smoothing_mps + self.viscous_ns_per_m


@dataclass(frozen=True)
class PlatformModel:
    """The 2-DOF dynamics (eqs. 6–8) of one participant on one platform."""

    coupling: CouplingForce
    top_friction: StribeckFriction
    bottom_viscous_ns_per_m: float
    m1_kg: float
    m2_kg: float
    hand_load_kg: float

    @classmethod
    def from_params(cls, params: PlatformParams, hand_load_kg: float | None = None) -> PlatformModel:
        load = params.mass.nominal_hand_load_kg if hand_load_kg is None else hand_load_kg
        return cls(coupling=CouplingForce.from_params(params),
                   top_friction=StribeckFriction.for_top(params, load),
                   bottom_viscous_ns_per_m=params.friction.bottom_viscous_ns_per_m,
                   m1_kg=params.mass.bottom_kg, m2_kg=params.mass.top_carriage_kg + load,
                   hand_load_kg=load)

    @property
    def critical_offset_m(self) -> float:
        return self.coupling.peak_offset_m

    @property
    def peak_force_n(self) -> float:
        return self.coupling.peak_force_n

    def derivatives(self, state: tuple[float, float, float, float], motor_force_n: float,
                    hand_force_n: float, smoothing_mps: float) -> tuple[float, float, float, float]:
        """d/dt of the state with smoothed friction (eqs. 6–8 plus an external force on the top magnet)."""
        x1, v1, x2, v2 = state
        fc = self.coupling.force(x1 - x2)
        a1 = (motor_force_n - fc - self.bottom_viscous_ns_per_m * v1) / self.m1_kg
        a2 = (fc - self.top_friction.smooth_force(v2, smoothing_mps) + hand_force_n) / self.m2_kg
        return v1, a1, v2, a2

    def jacobian(self, state: tuple[float, float, float, float], smoothing_mps: float
                 ) -> tuple[tuple[float, ...], ...]:
        """∂(derivatives)/∂state, 4×4, analytic (row i = derivative of component i)."""
        x1, _v1, x2, v2 = state
        k = self.coupling.slope(x1 - x2)
        b1, m1, m2 = self.bottom_viscous_ns_per_m, self.m1_kg, self.m2_kg
        c2 = self.top_friction.smooth_slope(v2, smoothing_mps)
        return (
            (0.0, 1.0, 0.0, 0.0),
            (-k / m1, -b1 / m1, k / m1, 0.0),
            (0.0, 0.0, 0.0, 1.0),
            (k / m2, 0.0, -k / m2, -c2 / m2),
        )

    def input_jacobian(self) -> tuple[tuple[float, float], ...]:
        """∂(derivatives)/∂[motor_force_n, hand_force_n], 4×2."""
        return ((0.0, 0.0), (1.0 / self.m1_kg, 0.0), (0.0, 0.0), (0.0, 1.0 / self.m2_kg))
