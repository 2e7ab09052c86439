"""The compiled world (firmware/host/sim_world.c via drivers/sim/world_core.py) against the Python one, bit for bit.

Both paths must send the same frames and give the same truth at every tick, through spasms and laser blocks of the
scenario and injected at run time, commands in both directions, an end-stop approach, and ``advance`` (ticks
batched up to the next frame) as well as ``tick`` one at a time.
"""

from __future__ import annotations

import pytest
from magrehab.contracts.config import load_platform
from magrehab.drivers.protocol import Command, Sample
from magrehab.drivers.sim.firmware import SimulatedFirmware
from magrehab.drivers.sim.scenario import load_scenario

from tests.support import ROOT

PARAMS = load_platform()
TICKS = 12_000
SCENARIOS = ("spasm.toml", "laser-block.toml", "mismatch/mismatch-combo-02.toml", "paper-12/participant-02.toml")


def _run(scenario, compiled: bool, batched: bool, inject: bool = True) -> tuple[list, tuple]:
    fw = SimulatedFirmware(PARAMS, scenario, compiled=compiled)
    injections = {2000: lambda: fw.spasm(25.0, 0.2), 4000: lambda: fw.block_laser(0.4), 4200: fw.unblock_laser,
                  6000: lambda: fw.block_laser(None), 6500: fw.unblock_laser, 8000: lambda: fw.spasm(-30.0, 0.3)}
    if not inject:
        injections = {}
    out: list = []
    seq = ticks = 0
    while ticks < TICKS:
        upto = min([k for k in injections if k > ticks] + [TICKS])
        ran, sent = fw.advance(upto - ticks) if batched else (1, fw.tick())
        ticks += ran
        if ticks in injections:
            injections[ticks]()
        for msg in sent:
            out.append((ticks, msg))
            if isinstance(msg, Sample):
                out.append(fw.truth())
                seq += 1
                # out and back, fast enough to reach the high end stop's interrupter on the way out
                fw.handle(Command(seq, 0.06 if (ticks // 6000) % 2 == 0 else -0.06, True))
    s, p, laser = fw.plant.state, fw.patient, fw.sensors.laser
    return out, (s.x1_m, s.v1_mps, s.x2_m, s.v2_mps, fw.plant.motor_force_n, fw.plant._integral_mps_s, fw.now_us,
                 fw.ticks, fw._next_laser_s, fw._next_force_s, p._posture_m, p._tense_until_s, laser.range_mm,
                 laser.status, laser.seq, fw.sensors._laser_count)


@pytest.mark.parametrize("name", SCENARIOS)
def test_compiled_world_sends_the_python_worlds_bytes_and_truth(name: str) -> None:
    scenario = load_scenario(ROOT / "scenarios" / name)
    reference = _run(scenario, compiled=False, batched=False)
    assert sum(isinstance(m, tuple) and isinstance(m[1], Sample) for m in reference[0]) == TICKS // 5
    for batched in (False, True):
        assert _run(scenario, compiled=True, batched=batched) == reference, f"compiled, batched={batched}"
    assert _run(scenario, compiled=False, batched=True) == reference


def test_injections_reach_the_compiled_world() -> None:
    """Not a vacuous equality: the injected spasm and blockage change what the compiled world does."""
    scenario = load_scenario(ROOT / "scenarios" / "paper-12" / "participant-02.toml")
    with_inj, _ = _run(scenario, compiled=True, batched=True)
    without, _ = _run(scenario, compiled=True, batched=True, inject=False)
    truths = [t for t in with_inj if not isinstance(t, tuple)], [t for t in without if not isinstance(t, tuple)]
    assert any(a.laser_blocked for a in truths[0]) and not any(b.laser_blocked for b in truths[1])
    assert max(abs(a.hand_force_n - b.hand_force_n) for a, b in zip(*truths, strict=True)) > 10.0


def test_jit_off_selects_the_python_world(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MAGREHAB_JIT", "0")
    assert SimulatedFirmware(PARAMS)._world is None
    monkeypatch.delenv("MAGREHAB_JIT")
    assert SimulatedFirmware(PARAMS)._world is not None
