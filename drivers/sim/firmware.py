"""The simulated platform's device: the shipped firmware's C core driving the Python physics, in device time.

``SimulatedFirmware`` owns the simulated world (SimulatedPlant, SensorSuite, PatientModel) and, once per
control tick (``firmware.physics_rate_hz``), runs the firmware's C core (firmware/core, loaded by
magrehab.drivers.sim.firmware_core) in two halves around the physics step: the core slews the host's
clamped command into this tick's set-point, the drive steps with it, then the core gets the sensors read
from the new state, runs the reflexes and, every 1/sample_rate, sends a SAMPLE (the host build computes
velocities in double, so the figures do not depend on float32 rounding). Host bytes go to the core as they arrive
(``receive``); everything it sends comes out of ``tick()``. No I/O, no wall clock: the shell
(drivers/sim/simulated.py) paces ``tick()`` to real time and moves the bytes, so the same scenario and the
same incoming bytes give the same outgoing bytes, bit for bit.

The reflexes (the lowest safety layer, DESIGN.md §3.3) are therefore exactly the Arduino's, as specified in
docs/protocol.md §7: end stop and command timeout both stop the set-point at once and latch until RESET.
Reflex stops bypass the slew limiter: the set-point drops to 0 and the drive's velocity loop brakes. With
the platform file's servo (kp 80 N·s/m against ~1.7 kg of coupled mass, τ ≈ 20 ms) the slider stops within
~50 ms and ~1.5 mm from the top speed — inside the end-stop interrupter, and the coupling holds (the top
magnet's kinetic energy at 0.088 m/s would stretch the ~6000 N/m coupling by ~1.3 mm, below the ~3.5 mm
critical offset; measured: 0.64 mm).
"""

from __future__ import annotations

import binascii
import math
import struct

import msgspec
from cobs import cobs
from magrehab.contracts.config import PlatformParams
from magrehab.drivers.protocol import (
    CRC_INIT,
    DELIMITER,
    FLAG_SIMULATED,
    PROTOCOL_VERSION,
    TYPE_COMMAND,
    Command,
    Message,
    Sample,
    decode_packet,
    encode,
)
from magrehab.drivers.sim.firmware_core import FirmwareLibrary, FwStatus, load_library
from magrehab.drivers.sim.patient import PatientModel
from magrehab.drivers.sim.plant import SimulatedPlant
from magrehab.drivers.sim.scenario import Scenario
from magrehab.drivers.sim.sensors import SensorSuite
from magrehab.drivers.sim.world_core import CompiledWorld, compiled_world_enabled

US_PER_S = 1_000_000
MS_PER_S = 1000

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


def host_frame(msg: Message) -> bytes:
    """``msg`` as the host would send it; a COMMAND the codec refuses (non-finite velocity) is built by hand."""
    if isinstance(msg, Command) and not math.isfinite(msg.velocity_mps):
        body = struct.pack("<BBIfB", TYPE_COMMAND, PROTOCOL_VERSION, msg.seq % (1 << 32), msg.velocity_mps,
                           1 if msg.enable else 0)
        return cobs.encode(body + struct.pack("<H", binascii.crc_hqx(body, CRC_INIT))) + DELIMITER
    return encode(msg)


class SimulatedFirmware:
    """The device: ``receive()``/``handle()`` host input, ``tick()`` once per physics step for what it sends.

    ``params`` are the platform file's (the firmware's configuration: rates, timeout, limits; the compiled
    limits in firmware/config.h are ceilings over them); the world's true physics and sensor noise are
    ``scenario.world_params(params)``. ``library`` is the C core to run (default: the shipped sources).
    ``compiled``: step the world in C (world_core.py; default unless ``MAGREHAB_JIT=0``), else in Python
    (plant.py, patient.py, sensors.py): the same bytes and the same truth either way.
    """

    def __init__(self, params: PlatformParams, scenario: Scenario | None = None,
                 library: FirmwareLibrary | None = None, compiled: bool | None = None) -> None:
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
        self._laser_blocks: list[tuple[float, float]] = sorted(
            (b.at_s, b.at_s + b.duration_s) for b in scenario.laser_blocks)
        self.library = library or load_library()
        cfg = self.library.default_config()
        cfg.tick_rate_hz = round(fw.physics_rate_hz)
        cfg.sample_rate_hz = round(fw.sample_rate_hz)
        cfg.command_timeout_ms = round(fw.command_timeout_s * MS_PER_S)
        cfg.extra_flags = FLAG_SIMULATED
        cfg.max_speed_mps = params.motor.max_speed_mps
        cfg.max_accel_mps2 = params.motor.max_accel_mps2
        cfg.counts_per_rev = params.encoder.counts_per_rev
        self.core = self.library.new_core(cfg)
        self.ticks = 0
        self.now_us = 0
        self._samples = 0
        self._next_laser_s = 0.0
        self._next_force_s = 0.0
        self._force_reading_n = 0.0
        self._hand_force_n = 0.0
        self._tx = bytearray(self.core.take_tx())  # HELLO at boot
        self._truth: Truth | None = None
        self._world: CompiledWorld | None = None
        self._truth_laser_blocked: bool | None = None  # the compiled world's, at its last tick
        if compiled is None:
            compiled = compiled_world_enabled()
        if compiled:
            self._world = CompiledWorld(self.core.lib, self.core.state_buffer, self.plant, self.sensors, self.patient,
                                        self._physics_rate_hz, PRUNE_PERIOD_TICKS)
            self._world.set_spasms(self.patient._spasms)
            self._world.set_laser_blocks(self._laser_blocks)

    # ---- incoming -------------------------------------------------------------------------------------

    def receive(self, data: bytes) -> None:
        """Host bytes at the current device time (the C core frames them); replies go out with ``tick()``."""
        self.core.receive(data)
        self._tx += self.core.take_tx()  # drained per call: a burst of replies never overflows the core's ring

    def handle(self, msg: Message) -> None:
        """A host message in process (tests and the evaluation): a COMMAND goes to the core's command handler
        with its velocity at host precision (no float32 wire rounding, as the reference model took it); any
        other message is framed as the host would send it."""
        if isinstance(msg, Command):
            if self.core.command(msg.seq, msg.velocity_mps, msg.enable):
                self._tx += self.core.take_tx()
            return
        self.receive(host_frame(msg))

    # ---- the core's state (from C) -----------------------------------------------------------------------

    def status(self) -> FwStatus:
        return self.core.status()

    @property
    def setpoint_mps(self) -> float:
        """The firmware's set-point now (0 at once after a reflex stop; the drive gets it next tick)."""
        return self.status().setpoint_mps

    @property
    def target_mps(self) -> float:
        """The host's velocity after the speed clamp (what the set-point slews towards)."""
        return self.status().target_mps

    @property
    def enabled(self) -> bool:
        return bool(self.status().enabled)

    @property
    def end_stop_latched(self) -> bool:
        return bool(self.status().end_stop_latched)

    @property
    def timeout_stop(self) -> bool:
        return bool(self.status().timeout_stop)

    @property
    def command_seq(self) -> int:
        return self.status().command_seq

    @property
    def rejected(self) -> int:
        """COMMANDs the firmware refused plus frames it could not accept (CRC, bad frame, overflow)."""
        c = self.status().counters
        return c.commands_rejected + c.crc_errors + c.bad_frames + c.overflows

    # ---- world faults (fault injection; SIMULATION ONLY) ------------------------------------------------

    def block_laser(self, duration_s: float | None = None) -> None:
        """Block the laser from now, for ``duration_s`` or until ``unblock_laser()``."""
        now_s = self.now_us / US_PER_S
        self._laser_blocks.append((now_s, math.inf if duration_s is None else now_s + duration_s))
        self._laser_blocks.sort()
        self._world_lists_changed()

    def unblock_laser(self) -> None:
        """End every blockage in progress now (scenario ones included); future ones still happen."""
        now_s = self.now_us / US_PER_S
        self._laser_blocks = [(a, now_s if a <= now_s < b else b) for a, b in self._laser_blocks]
        self._world_lists_changed()

    def spasm(self, force_n: float, duration_s: float) -> None:
        """A half-sine force pulse on the top magnet starting now (sign = direction)."""
        self.patient.spasm(self.now_us / US_PER_S, force_n, duration_s)
        self._world_lists_changed()

    def _world_lists_changed(self) -> None:
        """Hand the changed lists to the compiled world, pruned as the ticks would have (nothing ended counts)."""
        if self._world is None:
            return
        now_s = self.ticks / self._physics_rate_hz
        self.patient.prune(now_s)
        self._laser_blocks = [(a, b) for a, b in self._laser_blocks if b > now_s]
        self._world.set_spasms(self.patient._spasms)
        self._world.set_laser_blocks(self._laser_blocks)

    def laser_blocked(self, t_s: float | None = None) -> bool:
        t = self.now_us / US_PER_S if t_s is None else t_s
        return any(a <= t < b for a, b in self._laser_blocks)

    # ---- the tick -------------------------------------------------------------------------------------

    def tick(self) -> list[Message]:
        """One physics step; returns what the firmware sends during it (events, HELLO, maybe a SAMPLE).

        In process (tests, the evaluation) a SAMPLE carries this tick's force reading at host precision, as
        the reference model gave it; the frame on the wire (``tick_frames``) has it in float32.
        """
        frames = self.tick_frames()
        if not frames:  # most ticks send nothing
            return []
        return [msgspec.structs.replace(msg, motor_force_n=self._force_reading_n) if isinstance(msg, Sample)
                else msg for _, msg in frames]

    def advance(self, max_ticks: int) -> tuple[int, list[Message]]:
        """Physics steps until the firmware sends something, at most ``max_ticks`` (≥ 1): (steps run, what it
        sent in the last one, as ``tick()`` gives it). The same as calling ``tick()`` that many times, for one
        call into C per SAMPLE with the compiled world."""
        if self._world is None or self._tx:  # bytes already waiting go out with the next tick
            return 1, self.tick()
        ran = self._world_run(max_ticks)
        frames = self._frames()
        if not frames:
            return ran, []
        return ran, [msgspec.structs.replace(msg, motor_force_n=self._force_reading_n) if isinstance(msg, Sample)
                     else msg for _, msg in frames]

    def _world_run(self, max_ticks: int) -> int:
        world = self._world
        assert world is not None
        sent, self._truth_laser_blocked = world.run(max_ticks)
        self.ticks, self.now_us = world.ticks, world.now_us
        self._hand_force_n, self._force_reading_n = world.hand_force_n, world.force_reading_n
        self._next_laser_s, self._next_force_s = world.next_laser_s, world.next_force_s
        if sent:
            self._tx += sent
        return world.ran

    def tick_frames(self) -> list[tuple[bytes, Message]]:
        """One physics step; (frame bytes as sent, decoded message) for everything the firmware sends."""
        if self._world is not None:
            self._world_run(1)
            return self._frames()
        plant, core, sensors = self.plant, self.core, self.sensors
        rate_hz = self._physics_rate_hz
        state = plant.state
        hand_n = self._hand_force_n = self.patient.hand_force_n(self.ticks / rate_hz, state.x2_m, state.v2_mps)
        state = plant.step(core.drive(), hand_n)  # slewed now, as the reference model did
        ticks = self.ticks = self.ticks + 1
        now_s = ticks / rate_hz
        if ticks % PRUNE_PERIOD_TICKS == 0:
            self.patient.prune(now_s)
            self._laser_blocks = [(a, b) for a, b in self._laser_blocks if b > now_s]
        laser_new = now_s >= self._next_laser_s
        if laser_new:
            sensors.laser_reading(state.x2_m, self.laser_blocked(now_s))
            self._next_laser_s += sensors.laser_period_s
        if now_s >= self._next_force_s:
            self._force_reading_n = sensors.motor_force_reading(plant.motor_force_n)
            self._next_force_s += sensors.force_period_s
        x1 = state.x1_m
        laser = sensors.laser
        waiting = core.sense(sensors.encoder_counts(x1), sensors.interrupters(x1), laser.range_mm, laser.status,
                             laser_new, self._force_reading_n)
        self.now_us = core.last.now_us
        if waiting:
            self._tx += core.take_tx()
        return self._frames()

    def _frames(self) -> list[tuple[bytes, Message]]:
        """The bytes waiting, decoded; a SAMPLE records the truth of the state just stepped."""
        if not self._tx:
            return []
        data, self._tx = bytes(self._tx), bytearray()
        out: list[tuple[bytes, Message]] = []
        for part in data.split(DELIMITER)[:-1]:  # the core sends whole frames only
            msg = decode_packet(cobs.decode(part))
            if isinstance(msg, Sample):
                self._samples += 1
                self._record_truth(msg, self.plant.state)
            out.append((part + DELIMITER, msg))
        return out

    def _record_truth(self, sample: Sample, state) -> None:
        offset = state.x1_m - state.x2_m
        self._truth = Truth(sample.device_time_us, sample.seq, state.x1_m, state.v1_mps, state.x2_m, state.v2_mps,
                            offset, self._hand_force_n, self.plant.motor_force_n,
                            self.laser_blocked() if self._world is None else self._truth_laser_blocked,
                            abs(offset) > self._critical_offset_m)

    def truth(self) -> Truth | None:
        """The true world at the last SAMPLE (None before the first). SIMULATION ONLY."""
        return self._truth

    @property
    def device_time_s(self) -> float:
        return self.now_us / US_PER_S

    @property
    def next_sample_us(self) -> int:
        """Device time of the next SAMPLE (the core's schedule: floor(ticks · rate / tick rate) samples)."""
        tick = math.ceil((self._samples + 1) * self._physics_rate_hz / self._sample_rate_hz)
        return round(tick * US_PER_S / self._physics_rate_hz)
