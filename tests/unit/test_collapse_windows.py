"""The force rules' windows (supervisor/detachment_evidence.py, docs/detection.md): a parting's tail falls 35 %
within 40 ms of its crest and to 25 % within 75 ms at the slowest speed the rate rule admits; a held load let
go that takes longer is not a parting, however steep its fall at the end."""

from magrehab.contracts.config import load_platform
from magrehab.estimation.model import PlatformModel
from magrehab.supervisor.detachment_evidence import DetachmentEvidence

MODEL = PlatformModel.from_params(load_platform())
PEAK_N, CRITICAL_M = MODEL.peak_force_n, MODEL.critical_offset_m
DT_S = 0.005  # 200 Hz estimates


def _verdicts(forces_n, laser_health="ok"):
    ev = DetachmentEvidence(PEAK_N, CRITICAL_M)
    out = []
    for i, f in enumerate(forces_n):
        c = ev.step(round(i * DT_S * 1e6), f, laser_health, None).confirmed
        if c:
            out.append((i, c))
    return out


def _rise_and_hold(crest_n, hold_samples=20):
    """1 s at a moderate coupled force, a rise to ``crest_n``, held."""
    return [0.3 * PEAK_N] * 200 + [0.3 * PEAK_N + (crest_n - 0.3 * PEAK_N) * k / 20 for k in range(20)] \
        + [crest_n] * hold_samples


def _tail(rate_per_s, samples):
    """Past the peak at a constant relative speed: F = Fp / (1 + u²)², u = (w/L)·t."""
    return [PEAK_N / (1 + (rate_per_s * k * DT_S) ** 2) ** 2 for k in range(1, samples)]


def test_a_parting_at_a_typical_speed_collapses_within_the_window():
    """w/L = 20/s (partings of the sweep fall 15-66/s): 35 % down ~22 ms past the crest."""
    forces = _rise_and_hold(PEAK_N, hold_samples=4)
    crest = len(forces) - 1
    forces += _tail(20.0, 40)
    verdicts = _verdicts(forces)
    assert verdicts and verdicts[0][1] == "collapse", verdicts
    assert (verdicts[0][0] - crest) * DT_S <= 0.040


def test_a_held_load_eased_then_let_go_steeply_is_not_a_collapse():
    """Held at 0.9 Fp, eased off 5 % over 70 ms, then let go at 17.5/s (past the rate rule): from its last point
    within 3 % of the crest it loses 35 % in more than 40 ms, slower than a tail at the slowest parting."""
    crest_n = 0.9 * PEAK_N
    forces = _rise_and_hold(crest_n)
    forces += [crest_n * (1 - 0.05 * k / 14) for k in range(1, 15)]
    f = forces[-1]
    while f > 0.3 * PEAK_N:
        f = max(f - crest_n * 17.5 * DT_S, 0.3 * PEAK_N)
        forces.append(f)
    forces += [0.3 * PEAK_N] * 100
    assert _verdicts(forces) == []


def test_the_bottom_magnet_alone_within_75_ms_is_a_parting_later_is_a_load_let_go():
    """Laser blind: a fall to 20 % of the crest in 70 ms (10/s: no collapse) is the top mass gone; the same
    fall over 85 ms (a half-sine spasm of 0.2 s let go takes ≥ 84 ms) is not."""
    for fall_samples, parted in ((14, True), (17, False)):
        forces = _rise_and_hold(PEAK_N)
        forces += [PEAK_N * (1 - 0.8 * k / fall_samples) for k in range(1, fall_samples + 1)]
        forces += [0.2 * PEAK_N] * 60
        kinds = [c for _, c in _verdicts(forces, laser_health="invalid")]
        assert kinds == (["top_mass_gone"] if parted else []), (fall_samples, kinds)
