"""The dual estimator closed around the simulated firmware core: laser-block switching, recapture, determinism."""

import pytest
from magrehab.app.evaluation import run_scenario
from magrehab.contracts.paths import PROTOCOLS_DIR
from magrehab.contracts.units import encoder_x1_m, laser_x2_m
from magrehab.drivers.protocol import Command, Sample
from magrehab.drivers.sim.firmware import SimulatedFirmware
from magrehab.drivers.sim.plant import PlantState
from magrehab.drivers.sim.scenario import LaserBlock, Participant, Scenario
from magrehab.estimation.estimator import SENSOR, SENSORLESS, DualEstimator, EstimatorInput
from magrehab.scheduler.protocol_file import load_protocol
from magrehab.scheduler.trajectory import TrajectoryScheduler

BLOCK_AT_S, BLOCK_FOR_S = 6.0, 4.0


def _run(params, scenario, seconds):
    """Closed loop: firmware core → estimator → scheduler → COMMAND; yields (t, estimate, truth)."""
    proto = load_protocol(PROTOCOLS_DIR / "short-demo.toml", params)
    fw = SimulatedFirmware(params, scenario)
    fw.plant.state = PlantState(proto.start_m, 0.0, proto.start_m, 0.0)
    sched = TrajectoryScheduler(proto, params)
    est = DualEstimator(params)
    n = 0
    out = []
    for _ in range(round(seconds * params.firmware.physics_rate_hz)):
        for m in fw.tick():
            if not isinstance(m, Sample):
                continue
            n += 1
            x1 = encoder_x1_m(params, m.encoder_counts)
            e = est.step(EstimatorInput(m.seq, m.device_time_us, x1, laser_x2_m(params, m.laser_range_mm),
                                        m.laser_status, m.laser_seq, m.motor_force_n))
            sp = sched.step(m.device_time_us * 1e-6, x1)
            fw.handle(Command(n, sp.velocity_mps, True))
            out.append((m.device_time_us * 1e-6, e, fw.truth()))
    return out


@pytest.fixture(scope="module")
def blocked_run(params):
    sc = Scenario(name="block", seed=11, participant=Participant(hand_load_kg=1.0, voluntary_force_n=2.0),
                  laser_blocks=(LaserBlock(BLOCK_AT_S, BLOCK_FOR_S),))
    return _run(params, sc, 14.0)


def test_blocking_switches_fused_to_sensorless_within_100ms_without_a_jump(blocked_run):
    before = [e for t, e, _ in blocked_run if BLOCK_AT_S - 2.0 < t < BLOCK_AT_S]
    assert all(e.mode == SENSOR for e in before[-50:])
    switch = next(((t, i) for i, (t, e, _) in enumerate(blocked_run) if t >= BLOCK_AT_S and e.mode == SENSORLESS))
    t_switch, i = switch
    assert t_switch - BLOCK_AT_S <= 0.100
    now = blocked_run[i][1]
    # The switch itself moves x2 from one filter's estimate to the other's, on the same sample.
    jump = abs(now.sensor.x2_m - now.sensorless.x2_m)
    assert jump <= 3 * now.fused.sigma[2]
    during = [e for t, e, _ in blocked_run if t_switch <= t < BLOCK_AT_S + BLOCK_FOR_S]
    assert all(e.mode == SENSORLESS for e in during)
    assert {e.laser_health for e in during} <= {"invalid", "stale"}


def test_unblocking_switches_back_once_consistent(blocked_run):
    end = BLOCK_AT_S + BLOCK_FOR_S
    back = next(t for t, e, _ in blocked_run if t >= end and e.mode == SENSOR)
    # Five consistent readings at 33 Hz: ~150 ms, never instantly, never seconds.
    assert 0.1 <= back - end <= 0.5
    after = [(e, tr) for t, e, tr in blocked_run if back <= t]
    assert all(e.mode == SENSOR for e, _ in after)
    worst = max(abs(e.fused.x2_m - tr.x2_m) for e, tr in after)
    assert worst < 0.5e-3


def test_sensorless_tracks_through_the_block(blocked_run):
    errs = [abs(e.sensorless.x2_m - tr.x2_m) for t, e, tr in blocked_run if t > 1.0]
    assert max(errs) < 0.6e-3
    rms = (sum(x * x for x in errs) / len(errs)) ** 0.5
    base = (sum((tr.x1_m - tr.x2_m) ** 2 for t, _, tr in blocked_run if t > 1.0) / len(errs)) ** 0.5
    assert rms < 0.6 * base


def test_recapture_resyncs_a_filter_that_lost_the_top_magnet(params):
    """Sensorless filter believing the magnets 3 cm apart; the bottom magnet then feels ~2 N of coupling."""
    est = DualEstimator(params)
    x1 = 0.30
    est.step(EstimatorInput(0, 0, x1, 0.0, 2, 0, 0.0))
    est.sensorless.ekf.x[2, 0] = x1 - 0.03
    est.sensorless.ekf.detached = True
    t_us = 0
    for k in range(1, 40):
        t_us += 5000
        out = est.step(EstimatorInput(k, t_us, x1, 0.0, 2, 0, 2.0))
    assert not out.sensorless.detached
    assert abs(x1 - out.sensorless.x2_m) < model_critical(params)
    assert est.resets >= 1


def model_critical(params):
    return DualEstimator(params).model.critical_offset_m


def test_evaluate_is_deterministic(params):
    proto = load_protocol(PROTOCOLS_DIR / "short-demo.toml", params)
    sc = Scenario(name="det", seed=5, duration_s=6.0, participant=Participant(voluntary_force_n=2.5),
                  laser_blocks=(LaserBlock(2.0, 1.0),))
    assert run_scenario(params, sc, proto) == run_scenario(params, sc, proto)


def test_outputs_built_by_position_carry_each_field_in_its_place(params):
    """EstimatorOutput and the evaluation's SupervisorInput are built positionally (once per sample): each field
    must hold what its name says, checked against the filters and the estimator themselves."""
    from magrehab.app.evaluation import supervisor_input

    est = DualEstimator(params)
    x1 = encoder_x1_m(params, 1000)
    for seq in range(1, 40):
        e = est.step(EstimatorInput(seq, seq * 5000, x1, x1 - 0.001, 0, seq // 6, 0.3))
    assert (e.seq, e.device_time_us) == (39, 39 * 5000)
    assert e.mode == est.mode and e.laser_health == est.health.state and e.resets == est.resets
    fused_ekf = (est.sensor if e.mode == SENSOR else est.sensorless).ekf
    assert e.fused == (e.sensor if e.mode == SENSOR else e.sensorless)
    assert e.offset_m == e.fused.x1_m - e.fused.x2_m and e.offset_sigma_m == fused_ekf.offset_sigma_m
    assert e.coupling_force_n == est._force_balance_n
    assert (e.peak_force_n, e.travel_scale) == (est.adapter.peak_force_n, est.adapter.travel_scale)
    for out, f in ((e.sensor, est.sensor), (e.sensorless, est.sensorless)):
        assert out == f.output()  # the compiled read-out gives the Python read-out's numbers
    s = supervisor_input(e, 7)
    assert s._asdict() == {"seq": 39, "device_time_us": 39 * 5000, "x1_m": e.fused.x1_m,
                           "coupling_force_n": e.coupling_force_n, "laser_health": e.laser_health,
                           "sensor_x2_m": e.sensor.x2_m, "sensor_x2_sigma_m": e.sensor.sigma[2],
                           "sensor_offset_m": e.sensor.x1_m - e.sensor.x2_m, "fused_offset_sigma_m": e.offset_sigma_m,
                           "device_flags": 7, "peak_force_n": e.peak_force_n,
                           "laser_innovation_m": e.sensor.innovation[1]}


def test_a_parting_on_a_too_low_peak_is_undone_when_the_coupling_holds_more(params):
    """A coupling 30 % stronger than the model holds a spasm at ~16 N against the model's 13.8 N peak.

    The model saturates there, so the sensor-based filter's offset runs past the critical one; with a
    healthy 2 mm laser it used to stay parted, free, for ~50 ms (3.5 mm off the truth). The held force
    raised the adapted peak since that parting: the filter recaptures on the force where the laser agrees."""
    from magrehab.drivers.sim.scenario import Perturbation

    sc = Scenario(name="strong", seed=3, participant=Participant(voluntary_force_n=1.0),
                  plant_factors=(("magnet.energy_constant_n_per_m2", 1.3),),
                  perturbations=(Perturbation(3.0, -17.0, 0.3),))
    run = _run(params, sc, 5.0)
    assert max(abs(e.coupling_force_n) for _, e, _ in run) > DualEstimator(params).model.peak_force_n
    true_critical_m = SimulatedFirmware(params, sc).plant.model.critical_offset_m
    assert max(abs(tr.x1_m - tr.x2_m) for _, _, tr in run) < 0.8 * true_critical_m  # the truth stays coupled
    assert sum(e.sensor.detached for _, e, _ in run) <= 3
    assert max(abs(e.sensor.x2_m - tr.x2_m) for _, e, tr in run) < 2e-3
