"""The Arduino firmware's logic as a pure core: physics, sensors and reflexes ticking in device time.

``SimulatedFirmware`` owns the simulated world (SimulatedPlant, SensorSuite, PatientModel) and does what the
real firmware does each control tick (``firmware.physics_rate_hz``): apply the host's velocity command
(clamped to ``motor.max_speed_mps``, slewed at ``motor.max_accel_mps2``), step the drive, read the sensors,
run the reflexes, and every 1/sample_rate emit a SAMPLE. No I/O, no wall clock: the shell
(drivers/sim/simulated.py) paces ``tick()`` to real time and moves the bytes, so the same scenario and the
same incoming messages give the same outgoing bytes, bit for bit.

Reflexes (the lowest safety layer, DESIGN.md §3.3):
- End stop: interrupter 0 (or 4) blocked while the set-point moves towards it → set-point 0 at once,
  EVENT_END_STOP_HIT, FLAG_END_STOP_LATCHED. Latched until RESET: meanwhile any COMMAND that asks for motion
  is refused (EVENT_COMMAND_REJECTED, REJECT_STOP_LATCHED); stop commands are accepted.
- Command timeout: the COMMAND stream is the host's heartbeat. No accepted COMMAND for longer than
  ``firmware.command_timeout_s`` while the motor is enabled → set-point 0 at once, EVENT_TIMEOUT_STOP,
  FLAG_TIMEOUT_STOP. It clears with the next accepted COMMAND (the heartbeat is back) or a RESET.
Reflex stops bypass the slew limiter: the set-point drops to 0 and the drive's velocity loop brakes. With
the platform file's servo (kp 80 N·s/m against ~1.7 kg of coupled mass, τ ≈ 20 ms) the slider stops within
~50 ms and ~1.5 mm from the top speed — inside the end-stop interrupter, and the coupling holds (the top
magnet's kinetic energy at 0.088 m/s would stretch the ~6000 N/m coupling by ~1.3 mm, below the ~3.5 mm
critical offset; measured: 0.64 mm).
"""

from __future__ import annotations

import math

import msgspec
from magrehab.contracts.config import PlatformParams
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
    INTERRUPTER_HIGH_END,
    INTERRUPTER_LOW_END,
    PROTOCOL_VERSION,
    REJECT_STOP_LATCHED,
    REJECT_VELOCITY_NOT_FINITE,
    Command,
    Event,
    Hello,
    Message,
    Reset,
    Sample,
)
from magrehab.drivers.sim.patient import PatientModel
from magrehab.drivers.sim.plant import SimulatedPlant
from magrehab.drivers.sim.scenario import Scenario
from magrehab.drivers.sim.sensors import SensorSuite

FIRMWARE_VERSION = (0, 1, 0)
"""major, minor, patch reported in HELLO by the simulated firmware."""

US_PER_S = 1_000_000
MS_PER_S = 1000
U32_MODULO = 1 << 32  # Sample.seq and command_seq are u32 on the wire

CLAMP_TOLERANCE = 1e-6
"""Relative: a set-point that is the speed limit rounded to float32 on the wire is not "clamped"."""

PRUNE_PERIOD_TICKS = 1000
"""Forget finished spasms and laser blocks once per simulated second: keeps each tick's loops short."""


class Truth(msgspec.Struct, frozen=True):
    """The simulated world's true state at one sample. SIMULATION ONLY: never goes into the serial stream."""

    device_time_us: int
    seq: int
    x1_m: float
    v1_mps: float
    x2_m: float
    v2_mps: float
    offset_m: float
    hand_force_n: float
    motor_force_n: float
    laser_blocked: bool
    detached: bool  # |offset| beyond the coupling's critical offset


class SimulatedFirmware:
    """The firmware core: ``handle()`` incoming messages, ``tick()`` once per physics step for outgoing ones.

    ``params`` are the platform file's (the firmware's configuration: rates, timeout, limits); the world's
    true physics and sensor noise are ``scenario.world_params(params)``.
    """

    def __init__(self, params: PlatformParams, scenario: Scenario | None = None) -> None:
        scenario = scenario or Scenario()
        self.params, self.scenario = params, scenario
        world = scenario.world_params(params)
        hand_load = scenario.participant.hand_load_kg
        hand_load = params.mass.nominal_hand_load_kg if hand_load is None else hand_load
        fw = params.firmware
        self._physics_rate_hz = fw.physics_rate_hz
        self.plant = SimulatedPlant(world, hand_load, physics_rate_hz=fw.physics_rate_hz)
        self.sensors = SensorSuite(world, scenario.seed)
        self.patient = PatientModel(scenario.participant, scenario.seed, scenario.perturbations)
        self._critical_offset_m = self.plant.model.critical_offset_m
        self._sample_rate_hz = fw.sample_rate_hz
        self._timeout_us = round(fw.command_timeout_s * US_PER_S)
        self._max_speed_mps = params.motor.max_speed_mps
        self._max_dv_per_tick_mps = params.motor.max_accel_mps2 / fw.physics_rate_hz
        self._end_low_m, self._end_high_m = params.rail.end_stops_m
        self._laser_blocks: list[tuple[float, float]] = sorted(
            (b.at_s, b.at_s + b.duration_s) for b in scenario.laser_blocks)
        self.ticks = 0
        self.now_us = 0
        self._samples = 0
        self._next_laser_s = 0.0
        self._next_force_s = 0.0
        self._force_reading_n = 0.0
        self._hand_force_n = 0.0
        self._pending: list[Message] = [self._hello()]  # HELLO at boot
        # Host-facing state.
        self.target_mps = 0.0  # commanded (clamped) velocity
        self.setpoint_mps = 0.0  # slewed set-point given to the drive
        self.enabled = False
        self.clamped = False
        self.end_stop_latched = False
        self.timeout_stop = False
        self.command_seq = 0
        self._last_command_us = 0
        self.rejected = 0
        self._truth: Truth | None = None

    # ---- incoming -------------------------------------------------------------------------------------

    def handle(self, msg: Message) -> None:
        """Apply a host message at the current device time; replies go out with the next ``tick()``."""
        if isinstance(msg, Command):
            self._command(msg)
        elif isinstance(msg, Reset):
            self._reset(msg)
        else:
            self.rejected += 1  # a device → host type sent to the device: ignored, counted

    def _command(self, cmd: Command) -> None:
        v = cmd.velocity_mps
        if not math.isfinite(v):
            self._reject(REJECT_VELOCITY_NOT_FINITE, cmd.seq)
            return
        moving = cmd.enable and v != 0.0
        if self.end_stop_latched and moving:
            self._reject(REJECT_STOP_LATCHED, cmd.seq)
            return
        self.clamped = abs(v) > self._max_speed_mps * (1.0 + CLAMP_TOLERANCE)
        v = max(-self._max_speed_mps, min(self._max_speed_mps, v))
        self.enabled = cmd.enable
        self.target_mps = v if cmd.enable else 0.0
        self.timeout_stop = False
        self.command_seq = cmd.seq % U32_MODULO
        self._last_command_us = self.now_us

    def _reject(self, reason: int, seq: int) -> None:
        self.rejected += 1
        self._pending.append(Event(self.now_us, EVENT_COMMAND_REJECTED, reason, seq % U32_MODULO))

    def _reset(self, msg: Reset) -> None:
        self.end_stop_latched = False
        self.timeout_stop = False
        self.enabled = False
        self.target_mps = 0.0
        self.clamped = False
        self._pending.append(Event(self.now_us, EVENT_RESET_DONE, msg.seq % U32_MODULO, 0))
        self._pending.append(self._hello())

    # ---- world faults (fault injection; SIMULATION ONLY) ------------------------------------------------

    def block_laser(self, duration_s: float | None = None) -> None:
        """Block the laser from now, for ``duration_s`` or until ``unblock_laser()``."""
        now_s = self.now_us / US_PER_S
        self._laser_blocks.append((now_s, math.inf if duration_s is None else now_s + duration_s))
        self._laser_blocks.sort()

    def unblock_laser(self) -> None:
        """End every blockage in progress now (scenario ones included); future ones still happen."""
        now_s = self.now_us / US_PER_S
        self._laser_blocks = [(a, now_s if a <= now_s < b else b) for a, b in self._laser_blocks]

    def spasm(self, force_n: float, duration_s: float) -> None:
        """A half-sine force pulse on the top magnet starting now (sign = direction)."""
        self.patient.spasm(self.now_us / US_PER_S, force_n, duration_s)

    def laser_blocked(self, t_s: float | None = None) -> bool:
        t = self.now_us / US_PER_S if t_s is None else t_s
        return any(a <= t < b for a, b in self._laser_blocks)

    # ---- the tick -------------------------------------------------------------------------------------

    def tick(self) -> list[Message]:
        """One physics step; returns what the firmware sends during it (events, HELLO, maybe a SAMPLE)."""
        out, self._pending = self._pending, []
        # Slew the set-point towards the target (reflex stops set it directly).
        dv = self.target_mps - self.setpoint_mps
        lim = self._max_dv_per_tick_mps
        self.setpoint_mps += lim if dv > lim else (-lim if dv < -lim else dv)
        plant = self.plant
        t_s = self.ticks / self._physics_rate_hz
        self._hand_force_n = self.patient.hand_force_n(t_s, plant.state.x2_m, plant.state.v2_mps)
        state = plant.step(self.setpoint_mps, self._hand_force_n)
        self.ticks += 1
        self.now_us = round(self.ticks * US_PER_S / self._physics_rate_hz)
        now_s = self.ticks / self._physics_rate_hz
        if self.ticks % PRUNE_PERIOD_TICKS == 0:
            self.patient.prune(now_s)
            self._laser_blocks = [(a, b) for a, b in self._laser_blocks if b > now_s]
        self._reflexes(state.x1_m, out)
        sensors = self.sensors
        if now_s >= self._next_laser_s:
            sensors.laser_reading(state.x2_m, self.laser_blocked(now_s))
            self._next_laser_s += sensors.laser_period_s
        if now_s >= self._next_force_s:
            self._force_reading_n = sensors.motor_force_reading(plant.motor_force_n)
            self._next_force_s += sensors.force_period_s
        if self.ticks * self._sample_rate_hz >= (self._samples + 1) * self._physics_rate_hz:
            out.append(self._sample(state))
        return out

    def _reflexes(self, x1_m: float, out: list[Message]) -> None:
        if self.enabled and not self.timeout_stop and self.now_us - self._last_command_us > self._timeout_us:
            self.timeout_stop = True
            self._stop()
            ms = (self.now_us - self._last_command_us) // (US_PER_S // MS_PER_S)
            out.append(Event(self.now_us, EVENT_TIMEOUT_STOP, ms, self.command_seq))
        if self.end_stop_latched:
            return
        mask = self.sensors.interrupters(x1_m)
        for index, towards in ((INTERRUPTER_LOW_END, self.setpoint_mps < 0.0),
                               (INTERRUPTER_HIGH_END, self.setpoint_mps > 0.0)):
            if towards and mask & (1 << index):
                self.end_stop_latched = True
                self._stop()
                out.append(Event(self.now_us, EVENT_END_STOP_HIT, index, self.sensors.encoder_counts(x1_m)))
                return

    def _stop(self) -> None:
        self.target_mps = 0.0
        self.setpoint_mps = 0.0

    def _flags(self) -> int:
        flags = FLAG_SIMULATED
        if self.enabled and not self.end_stop_latched and not self.timeout_stop:
            flags |= FLAG_MOTOR_ENABLED
        if self.end_stop_latched:
            flags |= FLAG_END_STOP_LATCHED
        if self.timeout_stop:
            flags |= FLAG_TIMEOUT_STOP
        if self.clamped:
            flags |= FLAG_COMMAND_CLAMPED
        return flags

    def _sample(self, state) -> Sample:
        seq = self._samples % U32_MODULO
        self._samples += 1
        laser = self.sensors.laser
        x1 = state.x1_m
        sample = Sample(self.now_us, seq, self.sensors.encoder_counts(x1), laser.range_mm, laser.status,
                        laser.seq, self.sensors.interrupters(x1), self._force_reading_n, self._flags(),
                        self.command_seq)
        offset = x1 - state.x2_m
        self._truth = Truth(self.now_us, seq, x1, state.v1_mps, state.x2_m, state.v2_mps, offset,
                            self._hand_force_n, self.plant.motor_force_n, self.laser_blocked(),
                            abs(offset) > self._critical_offset_m)
        return sample

    def truth(self) -> Truth | None:
        """The true world at the last SAMPLE (None before the first). SIMULATION ONLY."""
        return self._truth

    @property
    def device_time_s(self) -> float:
        return self.now_us / US_PER_S

    @property
    def next_sample_us(self) -> int:
        """Device time of the next SAMPLE: the shell sleeps until then."""
        tick = math.ceil((self._samples + 1) * self._physics_rate_hz / self._sample_rate_hz)
        return round(tick * US_PER_S / self._physics_rate_hz)

    def _hello(self) -> Hello:
        fw, (major, minor, patch) = self.params.firmware, FIRMWARE_VERSION
        return Hello(self.now_us, PROTOCOL_VERSION, major, minor, patch, round(fw.sample_rate_hz),
                     round(fw.command_timeout_s * MS_PER_S), self.params.encoder.counts_per_rev)
