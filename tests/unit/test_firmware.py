"""The firmware core: reflexes, clamping, determinism, laser blockage, a detaching spasm."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import pytest
from magrehab.drivers.protocol import (
    EVENT_COMMAND_REJECTED,
    EVENT_END_STOP_HIT,
    EVENT_RESET_DONE,
    EVENT_TIMEOUT_STOP,
    FLAG_COMMAND_CLAMPED,
    FLAG_END_STOP_LATCHED,
    FLAG_MOTOR_ENABLED,
    FLAG_SIMULATED,
    FLAG_TIMEOUT_STOP,
    LASER_SIGNAL_FAIL,
    LASER_VALID,
    REJECT_STOP_LATCHED,
    Command,
    Event,
    Hello,
    Reset,
    Sample,
    encode,
)
from magrehab.drivers.sim.firmware import SimulatedFirmware
from magrehab.drivers.sim.scenario import LaserBlock, Participant, Scenario, load_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
COMMAND_PERIOD_TICKS = 20  # 50 Hz commands at 1 kHz physics


class Run:
    """Drive a firmware core for a while with a velocity law, collecting everything it sends."""

    def __init__(self, fw: SimulatedFirmware) -> None:
        self.fw, self.out, self.seq = fw, [], 0

    def command(self, v: float, enable: bool = True) -> None:
        self.seq += 1
        self.fw.handle(Command(self.seq, v, enable))

    def ticks(self, n: int, velocity: Callable[[SimulatedFirmware], float | None] | None = None) -> list:
        new = []
        for _ in range(n):
            if velocity is not None and self.fw.ticks % COMMAND_PERIOD_TICKS == 0:
                v = velocity(self.fw)
                if v is not None:
                    self.command(v)
            new.extend(self.fw.tick())
        self.out.extend(new)
        return new


def samples(msgs):
    return [m for m in msgs if isinstance(m, Sample)]


def events(msgs, code):
    return [m for m in msgs if isinstance(m, Event) and m.code == code]


def test_hello_then_samples_at_rate(params) -> None:
    fw = SimulatedFirmware(params)
    r = Run(fw)
    out = r.ticks(1000)
    assert isinstance(out[0], Hello) and out[0].sample_rate_hz == 200 and out[0].command_timeout_ms == 250
    ss = samples(out)
    assert len(ss) == 200 and [s.seq for s in ss] == list(range(200))
    assert {s.device_time_us % 5000 for s in ss} == {0}
    assert all(s.flags & FLAG_SIMULATED and not s.flags & FLAG_MOTOR_ENABLED for s in ss)
    fast = dataclasses.replace(params, firmware=dataclasses.replace(params.firmware, sample_rate_hz=1000.0))
    assert len(samples(Run(SimulatedFirmware(fast)).ticks(1000))) == 1000


def test_timeout_stop_within_timeout_plus_one_tick(params) -> None:
    fw = SimulatedFirmware(params)
    r = Run(fw)
    r.ticks(100, lambda f: 0.03)
    last_cmd_us = fw.now_us
    r.command(0.03)
    out = r.ticks(500)
    ev = events(out, EVENT_TIMEOUT_STOP)
    assert len(ev) == 1
    tick_us = 1_000_000 / params.firmware.physics_rate_hz
    assert ev[0].device_time_us - last_cmd_us <= params.firmware.command_timeout_s * 1e6 + tick_us
    assert ev[0].device_time_us - last_cmd_us > params.firmware.command_timeout_s * 1e6
    assert fw.setpoint_mps == 0.0 and abs(fw.plant.state.v1_mps) < 1e-3
    after = [s for s in samples(out) if s.device_time_us >= ev[0].device_time_us]
    assert all(s.flags & FLAG_TIMEOUT_STOP and not s.flags & FLAG_MOTOR_ENABLED for s in after)
    # Latched (docs/protocol.md §7): a resumed heartbeat is refused until RESET; after it, commands move again.
    r.command(0.01)
    out = r.ticks(10)
    assert events(out, EVENT_COMMAND_REJECTED)[0].arg0 == REJECT_STOP_LATCHED
    assert samples(out)[-1].flags & FLAG_TIMEOUT_STOP and fw.setpoint_mps == 0.0
    fw.handle(Reset(r.seq + 1))
    r.seq += 1
    r.command(0.01)
    s = samples(r.ticks(10))[-1]
    assert not s.flags & FLAG_TIMEOUT_STOP and s.flags & FLAG_MOTOR_ENABLED and s.command_seq == r.seq


def test_end_stop_stops_and_latches_until_reset(params) -> None:
    fw = SimulatedFirmware(params)
    r = Run(fw)
    out = r.ticks(6000, lambda f: -params.motor.max_speed_mps)
    hit = events(out, EVENT_END_STOP_HIT)
    assert len(hit) == 1 and hit[0].arg0 == 0
    lo = params.rail.end_stops_m[0]
    hw = params.rail.interrupter_half_width_m
    assert abs(fw.plant.state.x1_m - lo) < hw  # stopped on the interrupter, not on the frame
    assert abs(fw.plant.state.v1_mps) < 1e-3
    assert samples(out)[-1].flags & FLAG_END_STOP_LATCHED
    rejected = events(out, EVENT_COMMAND_REJECTED)
    assert rejected and all(e.arg0 == REJECT_STOP_LATCHED for e in rejected)
    # Still latched: moving away is refused too until RESET.
    x = fw.plant.state.x1_m
    r.ticks(500, lambda f: 0.02)
    assert abs(fw.plant.state.x1_m - x) < 1e-4
    fw.handle(Reset(77))
    out = r.ticks(10)
    assert any(isinstance(m, Hello) for m in out)
    assert events(out, EVENT_RESET_DONE)[0].arg0 == 77
    assert not samples(out)[-1].flags & FLAG_END_STOP_LATCHED
    r.ticks(1000, lambda f: 0.02)
    assert fw.plant.state.x1_m > x + 0.01 and not fw.end_stop_latched


def test_high_end_stop(params) -> None:
    fw = SimulatedFirmware(params)
    out = Run(fw).ticks(6000, lambda f: params.motor.max_speed_mps)
    assert events(out, EVENT_END_STOP_HIT)[0].arg0 == 4


def test_clamp_and_slew(params) -> None:
    fw = SimulatedFirmware(params)
    r = Run(fw)
    r.command(1.0)
    out = r.ticks(20)
    assert fw.target_mps == pytest.approx(params.motor.max_speed_mps, rel=1e-7)  # the C core's float32
    assert samples(out)[-1].flags & FLAG_COMMAND_CLAMPED
    assert fw.setpoint_mps == pytest.approx(20 * params.motor.max_accel_mps2 / params.firmware.physics_rate_hz)
    # Within the speed limit: flagged while the slew limiter holds the set-point back, not once it is there.
    r.command(-0.01)
    assert samples(r.ticks(5))[-1].flags & FLAG_COMMAND_CLAMPED
    r.command(-0.01)
    out = r.ticks(40)
    assert fw.setpoint_mps == pytest.approx(-0.01) and not samples(out)[-1].flags & FLAG_COMMAND_CLAMPED
    r.command(0.05, enable=False)
    r.ticks(300)
    assert fw.setpoint_mps == 0.0 and not fw.enabled


def _bytes(fw: SimulatedFirmware, seconds: float) -> bytes:
    r = Run(fw)
    n = int(seconds * fw.params.firmware.physics_rate_hz)
    r.ticks(n, lambda f: 0.022 if (f.ticks // 4000) % 2 == 0 else -0.022)
    return b"".join(encode(m) for m in r.out)


def test_deterministic_bit_for_bit(params) -> None:
    s = load_scenario(SCENARIOS / "spasm.toml")
    a = _bytes(SimulatedFirmware(params, s), 20.0)
    b = _bytes(SimulatedFirmware(params, s), 20.0)
    assert a == b and len(a) > 100_000
    other = dataclasses.replace(s, seed=s.seed + 1)
    assert _bytes(SimulatedFirmware(params, other), 20.0) != a


def test_laser_blocked_status_invalid(params) -> None:
    s = Scenario(laser_blocks=(LaserBlock(at_s=1.0, duration_s=1.0),))
    fw = SimulatedFirmware(params, s)
    ss = samples(Run(fw).ticks(3000))
    def status(t_s):
        return [x.laser_status for x in ss if abs(x.device_time_us / 1e6 - t_s) < 0.2]
    assert set(status(0.7)) == {LASER_VALID}
    assert set(status(1.5)) == {LASER_SIGNAL_FAIL}
    assert set(status(2.5)) == {LASER_VALID}
    # Fault-injection methods.
    fw.block_laser()
    Run(fw).ticks(100)
    assert fw.sensors.laser.status == LASER_SIGNAL_FAIL and fw.truth().laser_blocked
    fw.unblock_laser()
    Run(fw).ticks(100)
    assert fw.sensors.laser.status == LASER_VALID and not fw.truth().laser_blocked
    fw.block_laser(0.05)
    Run(fw).ticks(200)
    assert fw.sensors.laser.status == LASER_VALID


def test_spasm_detaches_in_nominal_run(params) -> None:
    fw = SimulatedFirmware(params, load_scenario(SCENARIOS / "nominal.toml"))
    r = Run(fw)
    r.ticks(2000, lambda f: 0.022)
    truths = []
    def collect(n):
        for _ in range(n):
            if fw.ticks % COMMAND_PERIOD_TICKS == 0:
                r.command(0.022)
            if any(isinstance(m, Sample) for m in fw.tick()):
                truths.append(fw.truth())
    collect(500)
    assert not any(t.detached for t in truths)
    critical = fw.plant.model.critical_offset_m
    fw.spasm(25.0, 0.3)
    truths.clear()
    collect(400)
    assert max(abs(t.offset_m) for t in truths) > critical
    assert any(t.detached for t in truths)


def test_voluntary_push_alone_stays_attached(params) -> None:
    fw = SimulatedFirmware(params, Scenario(participant=Participant(voluntary_force_n=3.0), seed=5))
    r = Run(fw)
    worst = 0.0
    for _ in range(100):
        r.ticks(100, lambda f: 0.022 if (f.ticks // 4000) % 2 == 0 else -0.022)
        worst = max(worst, abs(fw.truth().offset_m))
    assert worst < fw.plant.model.critical_offset_m
