"""The simulated plant: the paper's physics with stick-slip friction, a velocity-servo motor, RK4 at 1 kHz.

This is the "real world" of the simulated platform, so it uses the exact (non-smoothed) friction: the top
magnet sticks (Karnopp model) while |v2| is inside a tiny band and the applied force is below static
friction — smoothing sgn(v) with tanh instead would make the system too stiff for RK4 at 1 kHz
(DESIGN.md §6). The equations are the estimator's own (magrehab.estimation.dynamics, ``StickSlipDynamics``).
The motor is a PI velocity servo (the drive's own loop) with a force limit; its force is held constant over
a physics step (zero-order hold, as a drive updates its current loop).
"""

from __future__ import annotations

from dataclasses import dataclass

from magrehab.contracts.config import PlatformParams
from magrehab.estimation.model import PlatformModel


@dataclass
class PlantState:
    x1_m: float
    v1_mps: float
    x2_m: float
    v2_mps: float


class SimulatedPlant:
    """Bottom magnet driven by a velocity servo, top magnet coupled to it, a hand pushing on the top.

    ``params`` are the *true* parameters of the simulated world (scenario model mismatch already applied).
    """

    def __init__(self, params: PlatformParams, hand_load_kg: float, x0_m: float | None = None,
                 physics_rate_hz: float | None = None) -> None:
        self.params = params
        self.model = PlatformModel.from_params(params, hand_load_kg)
        self.dt_s = 1.0 / (physics_rate_hz or params.firmware.physics_rate_hz)
        x0 = params.rail.home_m if x0_m is None else x0_m
        self.state = PlantState(x0, 0.0, x0, 0.0)
        self.motor_force_n = 0.0
        self._integral_mps_s = 0.0
        self._stick_band_mps = params.friction.stick_velocity_mps
        # Eqs. 6–8 with exact friction (magrehab.estimation.dynamics, the estimator's equations too).
        self._dynamics = self.model.stick_slip(self._stick_band_mps)
        self._step, self._sticks = self._dynamics.step, self._dynamics.sticks
        self._rail_length_m = params.rail.length_m
        m = params.motor
        self._kp, self._ki, self._limit = m.velocity_kp_ns_per_m, m.velocity_ki_n_per_m, m.force_limit_n
        self.time_s = 0.0

    @property
    def offset_m(self) -> float:
        return self.state.x1_m - self.state.x2_m

    def _servo(self, velocity_setpoint_mps: float) -> float:
        err = velocity_setpoint_mps - self.state.v1_mps
        integral = self._integral_mps_s + err * self.dt_s
        force = self._kp * err + self._ki * integral
        if -self._limit < force < self._limit:
            self._integral_mps_s = integral  # conditional integration: no wind-up while saturated
            return force
        return self._limit if force > 0 else -self._limit

    def step(self, velocity_setpoint_mps: float, hand_force_n: float) -> PlantState:
        """Advance one physics step: servo update, then RK4 with the motor force held."""
        motor = self.motor_force_n = self._servo(velocity_setpoint_mps)
        s, h = self.state, self.dt_s
        x1, v1, x2, v2 = self._step(s.x1_m, s.v1_mps, s.x2_m, s.v2_mps, motor, hand_force_n, h)
        # Hard mechanical limits of the rail (the frame): a crash stop, not a control action.
        rail = self._rail_length_m
        if x1 < 0.0 or x1 > rail:
            x1, v1 = min(max(x1, 0.0), rail), 0.0
        if x2 < 0.0 or x2 > rail:
            x2, v2 = min(max(x2, 0.0), rail), 0.0
        band = self._stick_band_mps
        if -band < v2 < band and self._sticks(x1 - x2, hand_force_n):
            v2 = 0.0  # Karnopp: inside the band and below breakaway, the top magnet is at rest
        s.x1_m, s.v1_mps, s.x2_m, s.v2_mps = x1, v1, x2, v2
        self.time_s += h
        return s
