"""The laser-innovation rule of the detector (supervisor/detachment_evidence.py, docs/detection.md): a run of
laser readings on the parting's side of the coupled model, in the robust σ of the recent ones, confirms a
slow parting the force alone reads as a load let go; noise, outliers and a held load do not."""

import random

from magrehab.contracts.config import load_platform
from magrehab.contracts.messages import Estimate
from magrehab.estimation.estimator import DualEstimator
from magrehab.estimation.model import PlatformModel
from magrehab.supervisor.detachment_evidence import DetachmentEvidence
from magrehab.supervisor.safety_states import State
from magrehab.supervisor.supervisor_core import SupervisorCore, SupervisorInput
from magrehab.supervisor.supervisor_messages import supervisor_input
from magrehab.supervisor.watchdog import SafetyLimits

MODEL = PlatformModel.from_params(load_platform())
PEAK_N, CRITICAL_M = MODEL.peak_force_n, MODEL.critical_offset_m
DT_US = 5000  # 200 Hz estimates
LASER_EVERY = 6  # 33 Hz laser readings


def _run(forces_n, innovations_m, ev=None):
    """Feed the detector; ``innovations_m[i]`` is used on every LASER_EVERY-th estimate. Returns the verdicts."""
    ev = ev or DetachmentEvidence(PEAK_N, CRITICAL_M)
    out = []
    for i, f in enumerate(forces_n):
        y = innovations_m[i] if i % LASER_EVERY == 0 else 0.0
        out.append((i, ev.step(i * DT_US, f, "ok", 0.0, y).confirmed))
    return [(i, c) for i, c in out if c]


def _noise(rng, n, sigma_m=0.002, outliers=0.0):
    return [rng.uniform(-0.05, 0.05) if rng.random() < outliers else rng.gauss(0.0, sigma_m) for _ in range(n)]


def _held_then(n_before, after):
    """2 s of a moderate coupled force, a rise to a crest at 0.7 Fp (armed), then ``after``."""
    rise = [0.3 * PEAK_N + 0.4 * PEAK_N * k / 20 for k in range(20)]
    return [0.3 * PEAK_N] * n_before + rise + after


def test_a_slow_parting_is_confirmed_by_the_run_of_innovations():
    """The top magnet left behind at 2 cm/s: the laser reads it farther back each reading (negative innovation
    for a positive force), and the force slides down the tail slowly (no collapse)."""
    rng = random.Random(7)
    n_before = 400
    fall = [0.7 * PEAK_N * (1 - 0.01 * k) for k in range(60)]  # 1 %/sample: 2/s, far below the collapse's 15/s
    forces = _held_then(n_before, fall)
    start = n_before + 20
    innovations = _noise(rng, len(forces))
    for i in range(start, len(forces)):
        innovations[i] -= 0.02 * (i - start) * DT_US * 1e-6 * 4  # the excess grows 8 cm/s · t (model lag)
    verdicts = _run(forces, innovations)
    assert verdicts and verdicts[0][1] == "laser_innovations", verdicts
    assert verdicts[0][0] - start <= 30  # ≤ 150 ms


def test_the_same_run_on_the_other_side_or_with_the_force_held_is_not_a_parting():
    rng = random.Random(7)
    n_before = 400
    held = [0.7 * PEAK_N] * 60
    start = n_before + 20
    for forces, sign in ((_held_then(n_before, held), -1.0),
                         (_held_then(n_before, [0.7 * PEAK_N * (1 - 0.01 * k) for k in range(60)]), 1.0)):
        innovations = _noise(rng, len(forces))
        for i in range(start, len(forces)):
            innovations[i] += sign * 0.08 * (i - start) * DT_US * 1e-6
        assert _run(forces, innovations) == []


def test_noise_and_outliers_alone_never_confirm():
    """Spasms held and let go slowly (armed, the force falling 30 %) over laser noise of 2 and 5 mm with 10 %
    outliers: the robust scale keeps the rule quiet (400 episodes)."""
    rng = random.Random(11)
    for sigma_m in (0.002, 0.005):
        ev = DetachmentEvidence(PEAK_N, CRITICAL_M)
        episode = [0.3 * PEAK_N] * 100 + [0.72 * PEAK_N] * 20 + [0.72 * PEAK_N * (1 - 0.005 * k) for k in range(80)]
        forces = episode * 200
        assert _run(forces, _noise(rng, len(forces), sigma_m, outliers=0.1), ev) == []


def test_every_deployment_hands_the_innovation_to_the_supervisor():
    """The bus mapping (supervisor node, control and replay cycles) and the in-process one carry it."""
    from magrehab.app.evaluation import supervisor_input as in_process
    from magrehab.estimation.estimator import EstimatorInput
    from magrehab.nodes.estimator_messages import estimate_message

    params = load_platform()
    est = DualEstimator(params)
    out = None
    for i in range(40):
        out = est.step(EstimatorInput(seq=i, device_time_us=i * DT_US, x1_m=0.3, laser_x2_m=0.305,
                                      laser_status=0, laser_seq=i // LASER_EVERY, motor_force_n=0.0))
        if out.sensor.innovation[1]:
            break
    assert out is not None and out.sensor.innovation[1] != 0.0
    bus = estimate_message(out)
    assert isinstance(bus, Estimate)
    assert supervisor_input(bus, 0).laser_innovation_m == out.sensor.innovation[1]
    assert in_process(out, 0).laser_innovation_m == out.sensor.innovation[1]


def test_the_core_confirms_a_parting_from_the_innovations():
    core = SupervisorCore(load_platform(), SafetyLimits(PEAK_N, CRITICAL_M))
    rng = random.Random(3)
    n_before = 400
    forces = _held_then(n_before, [0.7 * PEAK_N * (1 - 0.01 * k) for k in range(60)])
    innovations = _noise(rng, len(forces))
    for i in range(n_before + 20, len(forces)):
        innovations[i] -= 0.08 * (i - n_before - 20) * DT_US * 1e-6
    triggers = []
    for i, f in enumerate(forces):
        y = innovations[i] if i % LASER_EVERY == 0 else 0.0
        step = core.step(SupervisorInput(seq=i, device_time_us=i * DT_US, x1_m=0.3, coupling_force_n=f,
                                         laser_health="ok", sensor_x2_m=0.3, sensor_x2_sigma_m=1e-4,
                                         sensor_offset_m=0.0, fused_offset_sigma_m=1e-4, laser_innovation_m=y), None)
        triggers += [(t.trigger, t.reason) for t in step.transitions]
    detached = [r for t, r in triggers if t == "detached"]
    assert detached and "laser readings" in detached[0], triggers
    assert core.state == State.RECOVERING
