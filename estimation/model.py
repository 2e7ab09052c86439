"""The paper's nonlinear model of the magnetically coupled platform (eqs. 1–8, Table I).

State ``[x1_m, v1_mps, x2_m, v2_mps]``: bottom magnet (motor-driven slider) and top magnet (armrest).
Offset ``D = x1 − x2``. Inputs: the motor force on the bottom magnet and an external (hand) force on the top.

The coupling force of eqs. 1–2 peaks at the *critical offset* and then, as written, turns back through zero
at ~6.4 mm — which is not physical: the real lateral force decays towards zero as the magnets part. Past the
peak we continue with ``F = sgn(D)·Fp/(1+u²)²``, ``u = (|D|−Dp)/L``, which matches the formula's value,
slope (zero) and curvature at the peak and decays like two dipoles (∝ 1/D⁴). ``L`` is computed from the
curvature, so the continuation has no free parameter. Peak force and critical offset are derived here,
never typed in anywhere else.

The closed forms live in ``dynamics.py`` (the one implementation the estimator and the simulated plant call
too); this module binds them to the platform file's parameters.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from magrehab.contracts.config import PlatformParams
from magrehab.estimation import dynamics
from magrehab.estimation.dynamics import SmoothedDynamics, StickSlipDynamics


@dataclass(frozen=True)
class CouplingForce:
    """Lateral force of the bottom magnet on the top one as a function of the offset D = x1 − x2."""

    gain_n: float  # π·Kd·R⁴/2 · A, the small-offset amplitude of eq. 2 (N)
    a_per_m2: float  # A of eq. 1 (1/m²)
    separation_m: float  # d
    peak_offset_m: float  # Dp: critical offset, where the force peaks
    peak_force_n: float  # Fp
    tail_length_m: float  # L of the continuation past the peak
    # The closed forms of magrehab.estimation.dynamics, bound to the fields above.
    force: dynamics.Scalar = field(init=False, repr=False, compare=False)
    """Force on the top magnet (N), positive towards +x when the bottom magnet is ahead (D > 0)."""
    slope: dynamics.Scalar = field(init=False, repr=False, compare=False)
    """dF/dD (N/m): continuous everywhere, zero at ±critical offset."""
    _offset: dynamics.Scalar = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        shape = (self.gain_n, self.a_per_m2, self.separation_m, self.peak_offset_m, self.peak_force_n,
                 self.tail_length_m)
        object.__setattr__(self, "force", dynamics.coupling_force_fn(*shape))
        object.__setattr__(self, "slope", dynamics.coupling_slope_fn(*shape))
        object.__setattr__(self, "_offset", dynamics.coupling_offset_fn(*shape[:4]))

    @classmethod
    def from_params(cls, params: PlatformParams) -> CouplingForce:
        m = params.magnet
        d = m.separation_m
        a = dynamics.coupling_a_per_m2(d, m.thickness_m)
        if a <= 0:
            raise ValueError("magnet geometry gives A <= 0: no attractive coupling")
        gain = dynamics.coupling_gain_n(m.energy_constant_n_per_m2, m.radius_m, a)
        dp, fp, tail = dynamics.coupling_peak(gain, a, d)
        return cls(gain_n=gain, a_per_m2=a, separation_m=d, peak_offset_m=dp, peak_force_n=fp,
                   tail_length_m=tail)

    @property
    def stiffness_n_per_m(self) -> float:
        """dF/dD at zero offset: the coupling's spring constant while well attached."""
        return self.slope(0.0)

    def offset_for_force(self, force_n: float) -> float | None:
        """The attached-branch offset (|D| ≤ Dp) that produces ``force_n``; None beyond the peak."""
        if abs(force_n) > self.peak_force_n:
            return None
        d = self._offset(abs(force_n))
        return d if force_n >= 0 else -d


@dataclass(frozen=True)
class StribeckFriction:
    """Eq. 3 for the top magnet: Coulomb + Stribeck peak at rest + viscous; normal load in the coefficients."""

    kinetic_n: float  # Fc = μc·N
    static_n: float  # Fs = μs·N
    stribeck_velocity_mps: float
    viscous_ns_per_m: float
    magnitude: dynamics.Scalar = field(init=False, repr=False, compare=False)
    """Coulomb + Stribeck part at |v| (N), without the sign."""
    force: dynamics.Scalar = field(init=False, repr=False, compare=False)
    """Friction force opposing motion (N), with the exact sign: used by the stick-slip plant."""
    smooth_force: Callable[[float, float], float] = field(init=False, repr=False, compare=False)
    """``(v, smoothing)``: sgn(v) replaced by tanh(v/smoothing): differentiable, for the estimator."""
    smooth_slope: Callable[[float, float], float] = field(init=False, repr=False, compare=False)
    """``(v, smoothing)``: d smooth_force / dv (N·s/m)."""

    def __post_init__(self) -> None:
        c = (self.kinetic_n, self.static_n, self.stribeck_velocity_mps)
        object.__setattr__(self, "magnitude", dynamics.friction_magnitude_fn(*c))
        object.__setattr__(self, "force", dynamics.friction_force_fn(*c, self.viscous_ns_per_m))
        object.__setattr__(self, "smooth_force", dynamics.smooth_friction_fn(*c, self.viscous_ns_per_m))
        object.__setattr__(self, "smooth_slope", dynamics.smooth_friction_slope_fn(*c, self.viscous_ns_per_m))

    @classmethod
    def for_top(cls, params: PlatformParams, hand_load_kg: float) -> StribeckFriction:
        f = params.friction
        normal_n = (params.mass.top_carriage_kg + hand_load_kg) * params.mass.gravity_mps2
        return cls(kinetic_n=f.top_kinetic_coeff * normal_n, static_n=f.top_static_coeff * normal_n,
                   stribeck_velocity_mps=f.stribeck_velocity_mps, viscous_ns_per_m=f.top_viscous_ns_per_m)


@dataclass(frozen=True)
class PlatformModel:
    """The 2-DOF dynamics (eqs. 6–8) of one participant on one platform."""

    coupling: CouplingForce
    top_friction: StribeckFriction
    bottom_viscous_ns_per_m: float
    m1_kg: float
    m2_kg: float
    hand_load_kg: float
    _smoothed: dict[float, SmoothedDynamics] = field(default_factory=dict, init=False, repr=False, compare=False)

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

    def smoothed(self, smoothing_mps: float) -> SmoothedDynamics:
        """Eqs. 6–8 with tanh-smoothed friction (the estimator's model), for this smoothing."""
        dyn = self._smoothed.get(smoothing_mps)
        if dyn is None:
            fr = self.top_friction
            dyn = SmoothedDynamics(self.coupling.force, self.coupling.slope, fr.kinetic_n, fr.static_n,
                                   fr.stribeck_velocity_mps, fr.viscous_ns_per_m, self.bottom_viscous_ns_per_m,
                                   self.m1_kg, self.m2_kg, smoothing_mps)
            self._smoothed[smoothing_mps] = dyn
        return dyn

    def stick_slip(self, stick_band_mps: float) -> StickSlipDynamics:
        """Eqs. 6–8 with the exact friction and Karnopp sticking (the simulated plant's world)."""
        fr = self.top_friction
        return StickSlipDynamics(self.coupling.force, fr.kinetic_n, fr.static_n, fr.stribeck_velocity_mps,
                                 fr.viscous_ns_per_m, self.bottom_viscous_ns_per_m, self.m1_kg, self.m2_kg,
                                 stick_band_mps)

    def derivatives(self, state: tuple[float, float, float, float], motor_force_n: float,
                    hand_force_n: float, smoothing_mps: float) -> tuple[float, float, float, float]:
        """d/dt of the state with smoothed friction (eqs. 6–8 plus an external force on the top magnet)."""
        x1, v1, x2, v2 = state
        a1, a2 = self.smoothed(smoothing_mps).accelerations(x1, v1, x2, v2, motor_force_n, hand_force_n, 0.0)
        return v1, a1, v2, a2

    def jacobian(self, state: tuple[float, float, float, float], smoothing_mps: float
                 ) -> tuple[tuple[float, ...], ...]:
        """∂(derivatives)/∂state, 4×4, analytic (row i = derivative of component i)."""
        x1, _v1, x2, v2 = state
        return self.smoothed(smoothing_mps).jacobian(x1, x2, v2)

    def input_jacobian(self) -> tuple[tuple[float, float], ...]:
        """∂(derivatives)/∂[motor_force_n, hand_force_n], 4×2."""
        return ((0.0, 0.0), (1.0 / self.m1_kg, 0.0), (0.0, 0.0), (0.0, 1.0 / self.m2_kg))
