"""SimulatedPlant's integrator: RK4 at 1 kHz against a 20 kHz reference, plus energy and sanity checks.

The accuracy test gives the reference the *same* discrete drive (its PI law evaluated every 1 ms, the force
held in between), so it isolates the integrator; a second test also runs the drive at 20 kHz. Holding the
1 kHz run's force open-loop is no reference: stick-slip events land on different steps, and without the
servo's feedback the resulting ~1 mN·s impulse differences drift both magnets together by ~0.3 mm.
"""

from __future__ import annotations

import math

import pytest
from magrehab.contracts.config import load_platform
from magrehab.drivers.sim.plant import SimulatedPlant
from magrehab.estimation.model import PlatformModel

RATE_HZ = 1000.0
REFERENCE_SUBSTEPS = 20  # 20 kHz
DURATION_S = 4.0
SPEED_MPS = 0.022  # 15 RPM
HAND_FORCE_N = 2.0  # amplitude of a 0.7 Hz push
HAND_FREQ_HZ = 0.7
INTEGRATOR_ACCURACY_M = 10e-6  # DESIGN.md §6 found ~4 µm; measured ~1.2 µm
WHOLE_PLANT_ACCURACY_M = 50e-6  # a faster drive loop is a (slightly) different controller; measured ~18 µm


def _velocity(t_s: float) -> float:
    """Back and forth: 1 s out, 1 s back, repeated."""
    return SPEED_MPS if int(t_s) % 2 == 0 else -SPEED_MPS


def _hand(t_s: float) -> float:
    return HAND_FORCE_N * math.sin(2 * math.pi * HAND_FREQ_HZ * t_s)


def _compare(reference_servo_at_1khz: bool) -> tuple[float, float, float]:
    """Max |x1|, |x2|, |offset| differences between the 1 kHz plant and a 20 kHz reference."""
    params = load_platform()
    plant = SimulatedPlant(params, hand_load_kg=0.5, physics_rate_hz=RATE_HZ)
    ref = SimulatedPlant(params, hand_load_kg=0.5, physics_rate_hz=RATE_HZ * REFERENCE_SUBSTEPS)
    if reference_servo_at_1khz:
        # The same discrete drive (its PI law every 1 ms, force held): only the integrator differs.
        ctrl = SimulatedPlant(params, hand_load_kg=0.5, physics_rate_hz=RATE_HZ)
        ctrl.state = ref.state
        held = {"force": 0.0}
        ref._servo = lambda _sp: held["force"]
    n = int(DURATION_S * RATE_HZ)
    max_x1, max_x2, max_d, moved = 0.0, 0.0, 0.0, 0.0
    for i in range(n):
        t = i / RATE_HZ
        hand, v = _hand(t), _velocity(t)
        plant.step(v, hand)
        if reference_servo_at_1khz:
            held["force"] = ctrl._servo(v)
        for _ in range(REFERENCE_SUBSTEPS):
            ref.step(v, hand)
        max_x1 = max(max_x1, abs(plant.state.x1_m - ref.state.x1_m))
        max_x2 = max(max_x2, abs(plant.state.x2_m - ref.state.x2_m))
        max_d = max(max_d, abs(plant.offset_m - ref.offset_m))
        moved = max(moved, abs(plant.state.x1_m - params.rail.home_m))
    assert moved > 0.015  # it really moved
    return max_x1, max_x2, max_d


def test_rk4_1khz_matches_20khz_reference() -> None:
    """Integrator accuracy: same 1 kHz drive, physics at 1 kHz vs 20 kHz (measured ~1.2 µm on x2)."""
    x1, x2, d = _compare(reference_servo_at_1khz=True)
    print(f"\nintegrator (same drive): max |x1 err| {x1 * 1e6:.2f} um, |x2 err| {x2 * 1e6:.2f} um, "
          f"|offset err| {d * 1e6:.2f} um")
    assert x2 < INTEGRATOR_ACCURACY_M and x1 < INTEGRATOR_ACCURACY_M and d < INTEGRATOR_ACCURACY_M


def test_whole_plant_1khz_vs_20khz() -> None:
    """Integrator plus the drive's discrete PI run at 20 kHz too (measured ~18 µm on x2, 11 µm offset)."""
    x1, x2, d = _compare(reference_servo_at_1khz=False)
    print(f"\nwhole plant (drive at 20 kHz too): max |x1 err| {x1 * 1e6:.2f} um, |x2 err| {x2 * 1e6:.2f} um, "
          f"|offset err| {d * 1e6:.2f} um")
    assert x2 < WHOLE_PLANT_ACCURACY_M and d < WHOLE_PLANT_ACCURACY_M


def _coupling_energy_j(model: PlatformModel, offset_m: float, steps: int = 2000) -> float:
    """U(D) = ∫0^D F(s) ds (Simpson), the coupling's potential energy."""
    h = offset_m / steps
    s = model.coupling.force(0.0) + model.coupling.force(offset_m)
    for k in range(1, steps):
        s += (4 if k % 2 else 2) * model.coupling.force(k * h)
    return s * h / 3


def test_free_oscillation_dissipates_energy() -> None:
    """Motor off, no hand: released with an offset, the coupled pair rings down and never gains energy."""
    params = load_platform()
    plant = SimulatedPlant(params, hand_load_kg=0.5)
    plant._servo = lambda _sp: 0.0
    plant.state.x1_m += 0.002
    m = plant.model

    def energy() -> float:
        s = plant.state
        return 0.5 * m.m1_kg * s.v1_mps**2 + 0.5 * m.m2_kg * s.v2_mps**2 + _coupling_energy_j(m, s.x1_m - s.x2_m)

    e0 = energy()
    momentum0 = 0.0
    prev = e0
    for i in range(2000):
        plant.step(0.0, 0.0)
        if i % 10 == 0:
            e = energy()
            assert e <= prev + 1e-7 * e0
            prev = e
    assert prev < 0.5 * e0
    s = plant.state
    # Momentum only changes through friction: bounded by the impulse of the friction forces.
    momentum = m.m1_kg * s.v1_mps + m.m2_kg * s.v2_mps
    assert abs(momentum - momentum0) < 2.0 * (m.top_friction.static_n + 0.1) * 2.0


def test_stuck_top_magnet_stays_put_under_small_force() -> None:
    params = load_platform()
    plant = SimulatedPlant(params, hand_load_kg=0.5)
    x2 = plant.state.x2_m
    small = 0.5 * plant.model.top_friction.static_n
    for _ in range(1000):
        plant.step(0.0, small)
    # The hand's push is shared with the coupling; below breakaway the top magnet barely creeps.
    assert abs(plant.state.x2_m - x2) < plant.model.critical_offset_m


def test_servo_tracks_velocity() -> None:
    params = load_platform()
    plant = SimulatedPlant(params, hand_load_kg=0.5)
    for _ in range(500):
        plant.step(SPEED_MPS, 0.0)
    assert plant.state.v1_mps == pytest.approx(SPEED_MPS, rel=0.01)
    assert abs(plant.offset_m) < plant.model.critical_offset_m
