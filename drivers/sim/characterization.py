"""The paper's characterisation trials (section II.C), reproduced in the model and on the simulated plant.

Static trial: the bottom magnet is locked and a calibration weight pulls the top magnet sideways (a string
over a pulley, so the weight adds no normal load). While the top magnet creeps, static friction Fs opposes
the pull, so equilibrium is ``F(D) = W·g − Fs``; the magnets part when ``W·g > Fp + Fs``.

Dynamic trial: the bottom magnet travels 60 cm at 10, 20 and 30 RPM with calibration weights (0–1000 g)
resting on the armrest (they add mass and normal load); we report the max and RMS offset and whether the
offset ever passed the critical offset (detached).
"""

from __future__ import annotations

import math

from magrehab.contracts.config import PlatformParams
from magrehab.drivers.sim.plant import SimulatedPlant
from magrehab.estimation.model import PlatformModel, StribeckFriction
from rich.console import Console
from rich.table import Table

STATIC_LOADS_G = tuple(range(0, 2001, 100))
DYNAMIC_SPEEDS_RPM = (10.0, 20.0, 30.0)
DYNAMIC_WEIGHTS_G = (0.0, 200.0, 400.0, 600.0, 800.0, 1000.0)
DYNAMIC_TRAVEL_M = 0.60
# After the move ends, keep simulating this long so the settling offset is part of the trial.
DYNAMIC_SETTLE_S = 1.0


def static_trial(params: PlatformParams) -> dict:
    """Load → equilibrium offset, and the load at which the magnets detach (model, exact)."""
    model = PlatformModel.from_params(params, hand_load_kg=0.0)
    g = params.mass.gravity_mps2
    static_friction_n = StribeckFriction.for_top(params, hand_load_kg=0.0).static_n
    loads = []
    for load_g in STATIC_LOADS_G:
        pull_n = load_g / 1000.0 * g
        needed_n = max(0.0, pull_n - static_friction_n)
        offset = model.coupling.offset_for_force(needed_n)
        loads.append({"load_g": load_g, "pull_n": round(pull_n, 6), "offset_m": offset})
    detach_load_g = (model.peak_force_n + static_friction_n) / g * 1000.0
    return {
        "peak_force_n": model.peak_force_n,
        "critical_offset_m": model.critical_offset_m,
        "coupling_stiffness_n_per_m": model.coupling.stiffness_n_per_m,
        "static_friction_n": static_friction_n,
        "detach_load_g": detach_load_g,
        "loads": loads,
    }


def _velocity_profile(t_s: float, speed_mps: float, accel_mps2: float, travel_m: float) -> float:
    """Trapezoidal velocity for a straight move of ``travel_m`` starting at t = 0."""
    t_ramp = speed_mps / accel_mps2
    d_ramp = 0.5 * accel_mps2 * t_ramp**2
    if 2 * d_ramp > travel_m:  # triangular: never reaches the cruise speed
        t_ramp = math.sqrt(travel_m / accel_mps2)
        speed_mps = accel_mps2 * t_ramp
        t_cruise = 0.0
    else:
        t_cruise = (travel_m - 2 * d_ramp) / speed_mps
    if t_s < 0:
        return 0.0
    if t_s < t_ramp:
        return accel_mps2 * t_s
    if t_s < t_ramp + t_cruise:
        return speed_mps
    t_dec = t_s - t_ramp - t_cruise
    return max(0.0, speed_mps - accel_mps2 * t_dec)


def dynamic_run(params: PlatformParams, speed_rpm: float, weight_g: float) -> dict:
    """One 60 cm run on the stick-slip plant; offsets measured on the true states."""
    speed_mps = params.rpm_to_mps(speed_rpm)
    accel = params.limits.max_accel_mps2
    start_m = params.rail.soft_limits_m[0]
    plant = SimulatedPlant(params, hand_load_kg=weight_g / 1000.0, x0_m=start_m)
    critical = plant.model.critical_offset_m
    duration_s = DYNAMIC_TRAVEL_M / speed_mps + speed_mps / accel + DYNAMIC_SETTLE_S
    n = int(duration_s / plant.dt_s)
    max_abs, sum_sq, detached = 0.0, 0.0, False
    for i in range(n):
        v_cmd = _velocity_profile(i * plant.dt_s, speed_mps, accel, DYNAMIC_TRAVEL_M)
        plant.step(v_cmd, 0.0)
        off = abs(plant.offset_m)
        max_abs = max(max_abs, off)
        sum_sq += off * off
        detached = detached or off > critical
    return {"speed_rpm": speed_rpm, "speed_mps": speed_mps, "weight_g": weight_g,
            "max_offset_m": max_abs, "rms_offset_m": math.sqrt(sum_sq / n), "detached": detached,
            "travel_m": plant.state.x1_m - start_m}


def dynamic_trial(params: PlatformParams) -> dict:
    runs = [dynamic_run(params, s, w) for s in DYNAMIC_SPEEDS_RPM for w in DYNAMIC_WEIGHTS_G]
    model = PlatformModel.from_params(params)
    return {"critical_offset_m": model.critical_offset_m, "peak_force_n": model.peak_force_n,
            "travel_m": DYNAMIC_TRAVEL_M, "runs": runs}


def render_static_table(result: dict, console: Console | None = None) -> None:
    console = console or Console()
    table = Table(title="Static trial: bottom magnet locked, calibration load pulling the top magnet")
    table.add_column("load (g)", justify="right")
    table.add_column("pull (N)", justify="right")
    table.add_column("offset (mm)", justify="right")
    for row in result["loads"]:
        off = "detached" if row["offset_m"] is None else f"{row['offset_m'] * 1000:.3f}"
        table.add_row(str(row["load_g"]), f"{row['pull_n']:.2f}", off)
    console.print(table)
    console.print(f"peak coupling force {result['peak_force_n']:.2f} N at critical offset "
                  f"{result['critical_offset_m'] * 1000:.2f} mm; static friction {result['static_friction_n']:.2f} N; "
                  f"detaches above {result['detach_load_g']:.0f} g")


def render_dynamic_table(result: dict, console: Console | None = None) -> None:
    console = console or Console()
    table = Table(title=f"Dynamic trial: {result['travel_m'] * 100:.0f} cm travel with weights on the armrest")
    for col in ("speed (RPM)", "speed (cm/s)", "weight (g)", "max offset (mm)", "RMS offset (mm)", "detached"):
        table.add_column(col, justify="right")
    for r in result["runs"]:
        table.add_row(f"{r['speed_rpm']:.0f}", f"{r['speed_mps'] * 100:.2f}", f"{r['weight_g']:.0f}",
                      f"{r['max_offset_m'] * 1000:.3f}", f"{r['rms_offset_m'] * 1000:.3f}",
                      "yes" if r["detached"] else "no")
    console.print(table)
    console.print(f"critical offset {result['critical_offset_m'] * 1000:.2f} mm")
