"""In-process evaluation: the simulated platform and the same cores the live nodes run, in one loop.

No Zenoh, no pty, no wall clock: the firmware core ticks at its physics rate; every SAMPLE goes through the
same conversion the driver does, the estimator core, the scheduler core, and the command the (minimal)
supervisor would send comes back to the firmware as a COMMAND — so the closed loop is the live one, only
deterministic and as fast as the CPU allows. The ground truth comes from the firmware core's
simulation-only ``truth()``.

RMSE is reported over the whole run and over coupled periods only: the true |x1 − x2| below the true plant's
critical offset and more than ``COUPLED_SETTLE_S`` after it was last above (a detachment and its recapture are not
what an estimator of a coupled platform is judged on). ``follow_baseline`` is the trivial "x2 = x1"
(the encoder's position), which any estimator must beat.
"""

from __future__ import annotations

import math
from pathlib import Path

from magrehab.app.metrics import CoupledTracker, match_detachments
from magrehab.app.metrics import RmseAccumulator as _Rmse
from magrehab.app.mismatch_figures import family_table
from magrehab.contracts.config import PlatformParams
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.units import encoder_x1_m_from, laser_x2_m_from
from magrehab.drivers.protocol import EVENT_END_STOP_HIT, Command, Event, Sample
from magrehab.drivers.sim.firmware import SimulatedFirmware
from magrehab.drivers.sim.plant import PlantState
from magrehab.drivers.sim.scenario import Scenario, load_scenario
from magrehab.estimation import jit
from magrehab.estimation.estimator import (
    DualEstimator,
    EstimatorInput,
    EstimatorOutput,
    EstimatorTuning,
)
from magrehab.scheduler.actions import apply_action
from magrehab.scheduler.protocol_file import TrajectoryProtocol, load_protocol
from magrehab.scheduler.trajectory import TrajectoryScheduler
from magrehab.supervisor.safety_states import State, Trigger
from magrehab.supervisor.supervisor_core import SetpointInput, SupervisorCore, SupervisorInput
from magrehab.supervisor.watchdog import SafetyLimits

# The RMSE keys in the order run_scenario computes the errors (metrics.FILTERS' names: a renamed filter
# fails loudly in RmseAccumulator.table()).
_ERROR_KEYS = ("sensor.x1", "sensor.x2", "sensorless.x1", "sensorless.x2", "fused.x1", "fused.x2",
               "follow_baseline.x2")

# After the protocol ends, keep running briefly so the last move's settling is part of the run.
END_MARGIN_S = 1.0
# Longest the run is extended, past the protocol's nominal end, waiting for the protocol to report done.
END_CAP_S = 30.0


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


def run_scenario(params: PlatformParams, scenario: Scenario, protocol: TrajectoryProtocol,
                 estimator_tuning: EstimatorTuning | None = None, believed: PlatformParams | None = None,
                 record: list | None = None) -> dict:
    """Run one scenario closed-loop, return its figures (the ``evaluate --json`` per-scenario object).

    ``believed``: the parameters magrehab's cores use (a calibration applied); the simulated plant stays
    ``params`` × the scenario's ``[plant]`` factors. ``record``: when given, every device Sample is appended.
    """
    fw = SimulatedFirmware(params, scenario)
    params = believed or params  # from here on: what magrehab believes
    start = protocol.start_m
    fw.plant.state = PlantState(start, 0.0, start, 0.0)  # the session put the armrest at the start
    scheduler = TrajectoryScheduler(protocol, params)
    estimator = DualEstimator(params, estimator_tuning)
    supervisor = SupervisorCore(params, SafetyLimits(estimator.model.peak_force_n, estimator.model.critical_offset_m))
    end_stop_hits = 0
    duration_s = scenario.duration_s or protocol.nominal_duration_s(params) + END_MARGIN_S
    sample_period_s = 1.0 / params.firmware.sample_rate_hz
    whole, coupled = _Rmse(), _Rmse()
    max_switch_jump_sigma = 0.0
    prev_mode: str | None = None
    mode_switches = 0
    command_seq = 0
    samples = 0
    # "True" detachment: past the *true* plant's critical offset (the scenario's mismatch applied), not the
    # believed one; definitions shared with `magrehab report`.
    tracker = CoupledTracker(fw.plant.model.critical_offset_m)
    n_ticks = round(duration_s * params.firmware.physics_rate_hz)
    # Without a fixed duration, run until the protocol is done (its last move may settle late), within a cap.
    cap_ticks = n_ticks if scenario.duration_s else round((duration_s + END_CAP_S) * params.firmware.physics_rate_hz)
    protocol_done = False
    ticks = 0
    # The per-sample work, bound once (the loop runs ~50 000 times per scenario); the squared errors summed
    # as RmseAccumulator.add would, in the same order, one float per _ERROR_KEYS entry.
    w0 = w1 = w2 = w3 = w4 = w5 = w6 = c0 = c1 = c2 = c3 = c4 = c5 = c6 = 0.0
    n_whole = n_coupled = 0
    advance, estimate, schedule, supervise = fw.advance, estimator.step, scheduler.step, supervisor.step
    handle, truth_of, coupled_step = fw.handle, fw.truth, tracker.step
    reattached = Trigger.REATTACHED
    # the platform's unit constants, read once
    m_per_count, laser_at_m = params.encoder_m_per_count, params.laser.position_m
    while ticks < cap_ticks and not (protocol_done and ticks >= n_ticks):
        # The ticks up to the next thing the firmware sends, in one call (the same as one tick() at a time).
        ran, sent = advance((min(cap_ticks, n_ticks) if protocol_done else cap_ticks) - ticks)
        ticks += ran
        for msg in sent:
            if type(msg) is not Sample:
                if isinstance(msg, Event) and msg.code == EVENT_END_STOP_HIT:
                    end_stop_hits += 1
                continue
            samples += 1
            if record is not None:
                record.append(msg)
            t_us = msg.device_time_us
            t_s = t_us * 1e-6
            x1 = encoder_x1_m_from(m_per_count, msg.encoder_counts)
            x2_laser = laser_x2_m_from(laser_at_m, msg.laser_range_mm)
            est = estimate(EstimatorInput(msg.seq, t_us, x1, x2_laser, msg.laser_status, msg.laser_seq,
                                          msg.motor_force_n))
            sp = schedule(t_s, x1)
            protocol_done = protocol_done or sp.done
            step = supervise(supervisor_input(est, msg.flags), SetpointInput(sp.velocity_mps, sp.done))
            if step.transitions and any(tr.trigger == reattached for tr in step.transitions):
                tracker.reattached(t_s)  # a crossing after this is a new detachment
            for action, from_m in step.scheduler_actions:
                apply_action(scheduler, action, from_m)  # as the scheduler node does
            command_seq += 1
            handle(Command(command_seq, step.command.velocity_mps, step.command.enable))
            truth = truth_of()
            assert truth is not None
            tx1, tx2 = truth.x1_m, truth.x2_m
            is_coupled = coupled_step(t_s, tx1 - tx2, truth.laser_blocked)
            sen, sel, fus = est.sensor, est.sensorless, est.fused
            e0, e1, e2, e3 = sen.x1_m - tx1, sen.x2_m - tx2, sel.x1_m - tx1, sel.x2_m - tx2
            e4, e5, e6 = fus.x1_m - tx1, fus.x2_m - tx2, x1 - tx2
            n_whole += 1
            w0, w1, w2, w3, w4, w5, w6 = (w0 + e0 * e0, w1 + e1 * e1, w2 + e2 * e2, w3 + e3 * e3, w4 + e4 * e4,
                                          w5 + e5 * e5, w6 + e6 * e6)
            if is_coupled:
                n_coupled += 1
                c0, c1, c2, c3, c4, c5, c6 = (c0 + e0 * e0, c1 + e1 * e1, c2 + e2 * e2, c3 + e3 * e3, c4 + e4 * e4,
                                              c5 + e5 * e5, c6 + e6 * e6)
            if prev_mode is not None and est.mode != prev_mode:
                # The jump a switch makes: the two filters' x2 on the same sample, in the new one's σ.
                mode_switches += 1
                if is_coupled:
                    jump = abs(est.sensor.x2_m - est.sensorless.x2_m) / max(est.fused.sigma[2], 1e-9)
                    max_switch_jump_sigma = max(max_switch_jump_sigma, jump)
            prev_mode = est.mode
    whole_sums, coupled_sums = (w0, w1, w2, w3, w4, w5, w6), (c0, c1, c2, c3, c4, c5, c6)
    for acc, n, sums in ((whole, n_whole, whole_sums), (coupled, n_coupled, coupled_sums)):
        acc.n = n
        if n:
            acc.sums = dict(zip(_ERROR_KEYS, sums, strict=True))
    return {
        "name": scenario.name,
        "path": scenario.path,
        "protocol": protocol.name,
        "duration_s": round(ticks / params.firmware.physics_rate_hz, 6),
        "samples": samples,
        "sample_period_s": sample_period_s,
        "coupled_fraction": coupled.n / whole.n if whole.n else 0.0,
        "rmse_m": whole.table(),
        "rmse_coupled_m": coupled.table(),
        "mode_switches": mode_switches,
        "max_switch_jump_sigma": max_switch_jump_sigma,  # over switches while coupled
        "laser_resets": estimator.resets,
        "adaptation": estimator.adapter.figures(),
        **safety_figures(supervisor, tracker.episodes),
        "end_stop_hits": end_stop_hits,
        "final_state": str(supervisor.state),
    }


def supervisor_input(est: EstimatorOutput, device_flags: int) -> SupervisorInput:
    """The estimator core's output as the supervisor core takes it (the node does the same from the bus)."""
    s = est.sensor
    # positional, in SupervisorInput's field order (seq, device_time_us, x1_m, coupling_force_n, laser_health,
    # sensor_x2_m, sensor_x2_sigma_m, sensor_offset_m, fused_offset_sigma_m, device_flags, peak_force_n,
    # laser_innovation_m): a third cheaper than by keyword, once per sample
    return SupervisorInput(est.seq, est.device_time_us, est.fused.x1_m, est.coupling_force_n, est.laser_health,
                           s.x2_m, s.sigma[2], s.x1_m - s.x2_m, est.offset_sigma_m, device_flags, est.peak_force_n,
                           s.innovation[1])


def safety_figures(supervisor: SupervisorCore, episodes: list[list]) -> dict:
    """Match the supervisor's detections to the true detachments (offset past the critical offset)."""
    detections = [t.device_time_us * 1e-6 for t in supervisor.history if t.trigger == Trigger.DETACHED]
    reattachments = [t.device_time_us * 1e-6 for t in supervisor.history if t.trigger == Trigger.REATTACHED]
    latches = [t for t in supervisor.history if t.state == State.FAULT and t.previous != State.FAULT]
    faults = [t.reason for t in latches]
    faults_s = [t.device_time_us * 1e-6 for t in latches]
    left_s = [t.device_time_us * 1e-6 for t in supervisor.history
              if t.previous == State.FAULT and t.state != State.FAULT]
    spans = [(a, next((b for b in left_s if b > a), math.inf)) for a in faults_s]
    return {**match_detachments(episodes, detections, reattachments, faults_s, spans), "faults": faults,
            "transitions": len(supervisor.history)}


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
    out["families"] = family_table(results)
    return out


def _run_job(job: tuple[PlatformParams, Scenario, TrajectoryProtocol, PlatformParams | None]) -> dict:
    params, sc, proto, believed = job
    return run_scenario(params, sc, proto, believed=believed)


def evaluate(params: PlatformParams, paths: list[Path], protocol_path: Path | None,
             default_protocol: Path, jobs: int = 1, believed: PlatformParams | None = None,
             believe_plant: bool = False) -> dict:
    """Run every scenario; ``jobs`` > 1 runs them in that many processes (results identical, in order).

    ``believe_plant``: magrehab believes each scenario's true plant (the file × its ``[plant]`` factors; its
    ``[sensors]`` stay the file's, as `calibrate` writes no sensor noise): what a perfect calibration gives.
    """
    files = scenario_files(paths)
    scenarios = [load_scenario(f) for f in files]  # validate all before running any
    protocol_cache: dict[tuple[Path, tuple], TrajectoryProtocol] = {}

    def job(sc: Scenario) -> tuple[PlatformParams, Scenario, TrajectoryProtocol, PlatformParams | None]:
        belief = params.scaled(dict(sc.plant_factors)) if believe_plant else believed
        p = protocol_path or _scenario_protocol(sc) or default_protocol
        key = (p, sc.plant_factors if believe_plant else ())
        if key not in protocol_cache:
            protocol_cache[key] = load_protocol(p, belief or params)
        return params, sc, protocol_cache[key], belief

    work = [job(sc) for sc in scenarios]
    if jobs > 1 and len(work) > 1:
        import multiprocessing

        jit.kernels()  # loaded (or compiled) once, here: the forked workers inherit them rather than each loading
        with multiprocessing.get_context("fork").Pool(min(jobs, len(work))) as pool:
            results = pool.map(_run_job, work, chunksize=1)
    else:
        results = [_run_job(w) for w in work]
    return {"scenarios": results, "summary": summarize(results)}


def _scenario_protocol(sc: Scenario) -> Path | None:
    proto = getattr(sc, "protocol", None)
    if not proto:
        return None
    p = Path(proto)
    if not p.is_absolute():
        p = Path(sc.path).parent / p
    return p
