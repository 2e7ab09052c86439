"""In-process evaluation: the simulated platform and the same cores the live nodes run, in one loop.

No Zenoh, no pty, no wall clock: the firmware core ticks at its physics rate; every SAMPLE goes through the
same conversion the driver does, the estimator core, the scheduler core, and the command the (minimal)
supervisor would send comes back to the firmware as a COMMAND — so the closed loop is the live one, only
deterministic and as fast as the CPU allows. The ground truth comes from the firmware core's
simulation-only ``truth()``.

RMSE is reported over the whole run and over coupled periods only: the true |x1 − x2| below the critical
offset and more than ``COUPLED_SETTLE_S`` after it was last above (a detachment and its recapture are not
what an estimator of a coupled platform is judged on). ``follow_baseline`` is the trivial "x2 = x1"
(the encoder's position), which any estimator must beat.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from drivers.firmware import SimulatedFirmware
from drivers.plant import PlantState
from drivers.protocol import Command, Sample
from drivers.scenario import Scenario, load_scenario
from estimation.estimator import DualEstimator, EstimatorInput, encoder_x1_m, laser_x2_m
from supervisor.config import PlatformParams
from supervisor.errors import UserInputError
from supervisor.protocol_file import TrajectoryProtocol, load_protocol
from supervisor.scheduler import TrajectoryScheduler

COUPLED_SETTLE_S = 1.0
FILTERS = ("sensor", "sensorless", "fused")
# After the protocol ends, keep running briefly so the last move's settling is part of the run.
END_MARGIN_S = 1.0


@dataclass
class _Rmse:
    """Running sums of squared errors."""

    n: int = 0
    sums: dict[str, float] = field(default_factory=dict)

    def add(self, key: str, err: float) -> None:
        self.sums[key] = self.sums.get(key, 0.0) + err * err

    def value(self, key: str) -> float | None:
        return math.sqrt(self.sums[key] / self.n) if self.n else None

    def table(self) -> dict[str, dict[str, float | None]]:
        out: dict[str, dict[str, float | None]] = {
            f: {"x1": self.value(f"{f}.x1"), "x2": self.value(f"{f}.x2")} for f in FILTERS}
        out["follow_baseline"] = {"x2": self.value("follow_baseline.x2")}
        return out


def scenario_files(paths: list[Path]) -> list[Path]:
    """Expand directories into their ``*.toml`` files (sorted); a missing path is a UserInputError."""
    files: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(p.glob("*.toml"))
            if not found:
                raise UserInputError(f"{p}: no scenario files (*.toml) in this directory")
            files.extend(found)
        elif p.exists():
            files.append(p)
        else:
            raise UserInputError(f"{p}: scenario file or directory not found")
    return files


def run_scenario(params: PlatformParams, scenario: Scenario, protocol: TrajectoryProtocol) -> dict:
    """Run one scenario closed-loop, return its figures (the ``evaluate --json`` per-scenario object)."""
    fw = SimulatedFirmware(params, scenario)
    start = protocol.start_m
    fw.plant.state = PlantState(start, 0.0, start, 0.0)  # the session put the armrest at the start
    scheduler = TrajectoryScheduler(protocol, params)
    estimator = DualEstimator(params)
    duration_s = scenario.duration_s or protocol.nominal_duration_s(params) + END_MARGIN_S
    sample_period_s = 1.0 / params.firmware.sample_rate_hz
    whole, coupled = _Rmse(), _Rmse()
    last_detached_s = -math.inf
    max_switch_jump_sigma = 0.0
    prev_mode: str | None = None
    mode_switches = 0
    command_seq = 0
    samples = 0
    critical = estimator.model.critical_offset_m
    n_ticks = round(duration_s * params.firmware.physics_rate_hz)
    for _ in range(n_ticks):
        for msg in fw.tick():
            if not isinstance(msg, Sample):
                continue
            samples += 1
            t_s = msg.device_time_us * 1e-6
            x1 = encoder_x1_m(params, msg.encoder_counts)
            est = estimator.step(EstimatorInput(
                seq=msg.seq, device_time_us=msg.device_time_us, x1_m=x1,
                laser_x2_m=laser_x2_m(params, msg.laser_range_mm), laser_status=msg.laser_status,
                laser_seq=msg.laser_seq, motor_force_n=msg.motor_force_n))
            sp = scheduler.step(t_s, x1)
            command_seq += 1
            fw.handle(Command(command_seq, sp.velocity_mps, True))
            truth = fw.truth()
            assert truth is not None
            if abs(truth.x1_m - truth.x2_m) >= critical:
                last_detached_s = t_s
            is_coupled = t_s - last_detached_s > COUPLED_SETTLE_S
            for acc in (whole, coupled) if is_coupled else (whole,):
                acc.n += 1
                for name in FILTERS:
                    f = getattr(est, name)
                    acc.add(f"{name}.x1", f.x1_m - truth.x1_m)
                    acc.add(f"{name}.x2", f.x2_m - truth.x2_m)
                acc.add("follow_baseline.x2", x1 - truth.x2_m)
            if prev_mode is not None and est.mode != prev_mode:
                # The jump a switch makes: the two filters' x2 on the same sample, in the new one's σ.
                mode_switches += 1
                if is_coupled:
                    jump = abs(est.sensor.x2_m - est.sensorless.x2_m) / max(est.fused.sigma[2], 1e-9)
                    max_switch_jump_sigma = max(max_switch_jump_sigma, jump)
            prev_mode = est.mode
    return {
        "name": scenario.name,
        "path": scenario.path,
        "protocol": protocol.name,
        "duration_s": round(n_ticks / params.firmware.physics_rate_hz, 6),
        "samples": samples,
        "sample_period_s": sample_period_s,
        "coupled_fraction": coupled.n / whole.n if whole.n else 0.0,
        "rmse_m": whole.table(),
        "rmse_coupled_m": coupled.table(),
        "mode_switches": mode_switches,
        "max_switch_jump_sigma": max_switch_jump_sigma,  # over switches while coupled
        "laser_resets": estimator.resets,
    }


def summarize(results: list[dict]) -> dict:
    """Average each RMSE over the scenarios (None where no scenario had data)."""
    out: dict[str, dict] = {}
    for table in ("rmse_m", "rmse_coupled_m"):
        t: dict[str, dict[str, float | None]] = {}
        for name, axes in results[0][table].items():
            t[name] = {}
            for axis in axes:
                vals = [r[table][name][axis] for r in results if r[table][name][axis] is not None]
                t[name][axis] = sum(vals) / len(vals) if vals else None
        out[table] = t
    out["scenarios"] = len(results)
    return out


def evaluate(params: PlatformParams, paths: list[Path], protocol_path: Path | None,
             default_protocol: Path) -> dict:
    files = scenario_files(paths)
    scenarios = [load_scenario(f) for f in files]  # validate all before running any
    protocol_cache: dict[Path, TrajectoryProtocol] = {}

    def protocol_for(sc: Scenario) -> TrajectoryProtocol:
        p = protocol_path or _scenario_protocol(sc) or default_protocol
        if p not in protocol_cache:
            protocol_cache[p] = load_protocol(p, params)
        return protocol_cache[p]

    results = [run_scenario(params, sc, protocol_for(sc)) for sc in scenarios]
    return {"scenarios": results, "summary": summarize(results)}


def _scenario_protocol(sc: Scenario) -> Path | None:
    proto = getattr(sc, "protocol", None)
    if not proto:
        return None
    p = Path(proto)
    if not p.is_absolute():
        p = Path(sc.path).parent / p
    return p
