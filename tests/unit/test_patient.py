"""The simulated participant: a spasm is a bounded excursion about the posture, not a free flight."""

import pytest
from magrehab.contracts.config import load_platform
from magrehab.drivers.protocol import Command
from magrehab.drivers.sim.firmware import SimulatedFirmware
from magrehab.drivers.sim.scenario import Participant, Perturbation, Scenario


@pytest.mark.parametrize("force_n", [20.0, -30.0])
def test_spasm_detaches_travels_about_ten_cm_and_is_recaptured(force_n):
    params = load_platform()
    sc = Scenario(name="s", seed=4, participant=Participant(hand_load_kg=1.0),
                  perturbations=(Perturbation(at_s=1.0, force_n=force_n, duration_s=0.3),))
    fw = SimulatedFirmware(params, sc)
    x0 = fw.plant.state.x2_m
    excursion, detached_seen, n = 0.0, False, 0
    for i in range(5000):  # 5 s, motor holding position (zero-velocity heartbeats)
        if i % 5 == 0:
            n += 1
            fw.handle(Command(n, 0.0, True))
        fw.tick()
        excursion = max(excursion, abs(fw.plant.state.x2_m - x0))
        truth = fw.truth()
        detached_seen = detached_seen or bool(truth and truth.detached)
    assert detached_seen
    assert 0.02 < excursion < 0.20
    assert not fw.truth().detached  # pulled back over the bottom magnet and recaptured
