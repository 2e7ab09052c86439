"""A parting the supervisor acted on measures the coupling: the watchdog's limit (pre-alarm, blind load)
follows its crest down (supervisor/detachment_evidence.py), never above the model's or the adapted peak."""

from magrehab.contracts.config import load_platform
from magrehab.estimation.model import PlatformModel
from magrehab.supervisor.detachment_evidence import DetachmentEvidence

MODEL = PlatformModel.from_params(load_platform())
PEAK_N, CRITICAL_M = MODEL.peak_force_n, MODEL.critical_offset_m
DT_S = 0.005  # 200 Hz estimates


def _parting(ev: DetachmentEvidence, crest_n: float, t0: int = 0) -> tuple[int, str | None]:
    """A rise to ``crest_n``, held 20 ms, then a tail at 20/s: the confirmation and the sample count used."""
    forces = [0.3 * PEAK_N] * 200 + [0.3 * PEAK_N + (crest_n - 0.3 * PEAK_N) * k / 20 for k in range(20)]
    forces += [crest_n] * 4 + [crest_n / (1 + (20.0 * k * DT_S) ** 2) ** 2 for k in range(1, 40)]
    kinds = []
    for i, f in enumerate(forces):
        kinds.append(ev.step(round((t0 + i) * DT_S * 1e6), f, "ok", None).confirmed)
    return t0 + len(forces), next((k for k in kinds if k), None)


def test_a_parting_of_a_coupling_weaker_than_the_model_lowers_the_limit_to_its_crest():
    ev = DetachmentEvidence(PEAK_N, CRITICAL_M)
    assert ev.limit_n == PEAK_N
    weak_n = 0.75 * PEAK_N  # a thicker plate: the real coupling parts at 3/4 of the model's peak
    n, kind = _parting(ev, weak_n)
    assert kind == "collapse"
    assert ev.limit_n == PEAK_N  # a confirmation alone (one while the magnets are already apart) teaches nothing
    ev.learn_parting()  # the supervisor acted on it: running → recovering
    assert weak_n <= ev.limit_n <= 1.06 * weak_n
    # The estimator's adapted peak (still the model's) does not raise it back; a lower one still lowers it.
    ev.set_limit(PEAK_N)
    assert ev.limit_n <= 1.06 * weak_n
    ev.set_limit(0.7 * PEAK_N)
    assert ev.limit_n == 0.7 * PEAK_N
    # The pre-alarm now fires at 0.7 of the parting's crest, not of the model's peak.
    ev.set_limit(PEAK_N)
    assert ev.step(round(n * DT_S * 1e6), 0.75 * weak_n, "ok", None).prealarm


def test_a_parting_at_the_models_peak_leaves_the_limit_at_the_model():
    ev = DetachmentEvidence(PEAK_N, CRITICAL_M)
    _, kind = _parting(ev, 1.2 * PEAK_N)  # a stronger coupling: never above the model's
    assert kind == "collapse"
    ev.learn_parting()
    assert ev.limit_n == PEAK_N
    ev.set_limit(1.3 * PEAK_N)
    assert ev.limit_n == PEAK_N


def test_a_reset_keeps_what_the_parting_measured():
    ev = DetachmentEvidence(PEAK_N, CRITICAL_M)
    _parting(ev, 0.8 * PEAK_N)
    ev.learn_parting()
    learned = ev.limit_n
    ev.reset()  # a re-attachment: the same magnets, the same plate
    ev.set_limit(PEAK_N)
    assert ev.limit_n == learned < PEAK_N


def _forces(crest_n: float) -> list[float]:
    forces = [0.3 * PEAK_N] * 200 + [0.3 * PEAK_N + (crest_n - 0.3 * PEAK_N) * k / 20 for k in range(20)]
    return forces + [crest_n] * 4 + [crest_n / (1 + (20.0 * k * DT_S) ** 2) ** 2 for k in range(1, 40)]


def test_the_supervisor_learns_from_the_parting_it_acts_on_only():
    """Through the supervisor core: the parting that sends it from running to recovering sets the limit; one
    confirmed while the magnets are already apart (recovering) does not lower it further."""
    from magrehab.supervisor.supervisor_core import SetpointInput, SupervisorCore, SupervisorInput
    from magrehab.supervisor.watchdog import SafetyLimits

    core = SupervisorCore(load_platform(), SafetyLimits(PEAK_N, CRITICAL_M))
    sp = SetpointInput(0.02, False)

    def feed(forces, i0, offset_m=1e-4):
        states = []
        for i, f in enumerate(forces, start=i0):
            step = core.step(SupervisorInput(seq=i, device_time_us=round(i * DT_S * 1e6), x1_m=0.3,
                                             coupling_force_n=f, laser_health="ok", sensor_x2_m=0.3 - offset_m,
                                             sensor_x2_sigma_m=2e-4, sensor_offset_m=offset_m,
                                             fused_offset_sigma_m=2e-4, peak_force_n=PEAK_N), sp)
            states.append(str(step.state))
        return states, i0 + len(forces)

    weak_n = 0.75 * PEAK_N
    states, i = feed(_forces(weak_n), 0)
    assert "recovering" in states
    learned = core.watchdog.evidence.limit_n
    assert weak_n <= learned <= 1.06 * weak_n
    # The armrest swinging past the bottom magnet while recovering, its force confirmed again: not a peak.
    states, _ = feed(_forces(0.68 * PEAK_N), i, offset_m=3 * CRITICAL_M)
    assert "running" not in states and "warning" not in states
    assert core.watchdog.evidence.limit_n == learned
