"""The bus messages of the estimator ↔ its core: one mapping, for the estimator node, the control loop and a replay.

Why a module of its own (not in nodes/estimator.py): the composed replay and the control loop need the
conversions, not the node shell and its bus (importing the node imports Zenoh).
"""

from __future__ import annotations

import math

from magrehab.contracts.config import PlatformParams
from magrehab.contracts.messages import Estimate, FilterState, Sample
from magrehab.contracts.units import laser_x2_m
from magrehab.estimation.estimator import EstimatorInput, EstimatorOutput, FilterOutput

MM_PER_M = 1000


def laser_position_m(params: PlatformParams, laser_range_m: float) -> float:
    """The top magnet's position from a bus laser range (``laser.position_m`` + range).

    The device reports whole millimetres and the driver sends ``range_mm / 1000``; recovering the integer and
    using ``magrehab.estimation.estimator.laser_x2_m`` makes the live estimates bit-identical to the in-process
    evaluation's (which reads the frames directly).
    """
    if not math.isfinite(laser_range_m):
        return math.nan
    return laser_x2_m(params, round(laser_range_m * MM_PER_M))


def estimator_input(params: PlatformParams, s: Sample) -> EstimatorInput:
    """The estimator's view of a bus sample: the laser range becomes the top magnet's position."""
    return EstimatorInput(seq=s.seq, device_time_us=s.device_time_us, x1_m=s.x1_m,
                          laser_x2_m=laser_position_m(params, s.laser_range_m), laser_status=s.laser_status,
                          laser_seq=s.laser_seq, motor_force_n=s.motor_force_n)


def filter_state(f: FilterOutput) -> FilterState:
    return FilterState(x1_m=f.x1_m, v1_mps=f.v1_mps, x2_m=f.x2_m, v2_mps=f.v2_mps, disturbance_n=f.disturbance_n,
                       sigma=list(f.sigma), innovation=list(f.innovation), test_ratio=list(f.test_ratio))


def estimate_message(out: EstimatorOutput) -> Estimate:
    """The bus message of one estimator output (stamped with its source sample's seq and device time)."""
    return Estimate(seq=out.seq, device_time_us=out.device_time_us, mode=out.mode,  # type: ignore[arg-type]
                    sensor=filter_state(out.sensor), sensorless=filter_state(out.sensorless),
                    fused=filter_state(out.fused), laser_health=out.laser_health,  # type: ignore[arg-type]
                    offset_m=out.offset_m, offset_sigma_m=out.offset_sigma_m,
                    coupling_force_n=out.coupling_force_n, peak_force_n=out.peak_force_n,
                    travel_scale=out.travel_scale)
