"""The simulated world stepped in C (firmware/host/sim_world.c), the fast path of ``SimulatedFirmware``.

Per physics tick the Python world (plant.py, patient.py, sensors.py and two ctypes calls into the firmware
core) costs ~15 µs; ``sw_run`` does the same ticks in C, operation for operation, until the core has bytes
to send: one call per SAMPLE. Python keeps what it owns: the parameters (read once from the Python objects,
so there is one set of them), the random numbers (numpy blocks, drawn in the order the Python path draws
them), the spasm and laser-block lists, and the plant's state, handed in and out at every call (so a state
set from outside, as the evaluation does at the start, is the one stepped). The patient's and the sensors'
running state is copied back into the Python objects after every call (the noise blocks' position aside).
tests/unit/test_sim_world.py holds both paths to the same bytes, the same truth and the same objects' state.

``MAGREHAB_JIT=0`` selects the Python path (no compiled kernels anywhere).
"""

from __future__ import annotations

import ctypes
import os
import struct

import numpy as np
from magrehab.contracts.device import LASER_PHASE_FAIL, LASER_SIGNAL_FAIL, LASER_VALID
from magrehab.drivers.sim import patient as patient_mod
from magrehab.drivers.sim import sensors as sensors_mod
from magrehab.drivers.sim.patient import PatientModel
from magrehab.drivers.sim.plant import SimulatedPlant
from magrehab.drivers.sim.sensors import LaserReading, SensorSuite

COMPONENTS_MAX = 8  # SW_COMPONENTS_MAX
INTERRUPTERS = 5  # SW_INTERRUPTERS
SW_TX_WAITING, SW_NEED_NOISE = 1, 2

_D, _I = ctypes.c_double, ctypes.c_int64
_PTR = ctypes.c_void_p


def compiled_world_enabled() -> bool:
    """False when ``MAGREHAB_JIT=0``: the pure-Python path everywhere."""
    return os.environ.get("MAGREHAB_JIT", "1").strip() != "0"


STATE_OUT_DOUBLES = ("x1", "v1", "x2", "v2", "integral", "motor_force_n", "time_s", "hand_force_n", "force_reading_n",
                     "next_laser_s", "next_force_s", "posture_m", "tense_until_s")
_STATE_IN = struct.Struct("<5d")  # x1, v1, x2, v2, integral
_STATE_OUT = struct.Struct(f"<{len(STATE_OUT_DOUBLES)}dqQ7q")  # ... ticks, now_us, stop ... laser_count
TX_BYTES = 4096  # more than the core's 256-byte ring


class SwWorld(ctypes.Structure):
    """sw_world_t (firmware/host/sim_world.c): every field 8 bytes wide."""

    _fields_ = (
        *((n, _D) for n in ("rate_hz", "dt_s", "kp", "ki", "force_limit_n", "rail_length_m", "stick_band_mps",
                            "gain", "a", "d", "dp", "fp", "tail", "fk", "dfs", "vs", "kv", "fs", "visc1", "m1",
                            "m2")),
        ("vol_w", _D * COMPONENTS_MAX), ("vol_ph", _D * COMPONENTS_MAX), ("vol_a", _D * COMPONENTS_MAX),
        ("n_components", _I),
        *((n, _D) for n in ("arm_damping", "spasm_stiffness", "spasm_damping", "spasm_settle_s", "spasm_relax_s",
                            "m_per_count", "laser_period_s", "laser_position_m", "laser_noise_mm", "outlier_p",
                            "outlier_spread_mm", "max_range_mm", "force_period_s", "force_fraction",
                            "force_floor_n", "half_width_m")),
        *((n, _I) for n in ("laser_invalid_range_mm", "laser_valid", "laser_phase_fail", "laser_signal_fail")),
        ("interrupter_m", _D * INTERRUPTERS),
        ("prune_period_ticks", _I),
        *((n, _D) for n in STATE_OUT_DOUBLES),
        ("ticks", _I), ("now_us", ctypes.c_uint64), ("stop", _I), ("tx_len", _I), ("truth_laser_blocked", _I),
        *((n, _I) for n in ("has_posture", "laser_range_mm", "laser_status", "laser_count", "pending_laser",
                            "pending_force")),
        ("tx", _PTR), ("tx_cap", _I),
        ("normal", _PTR), ("uniform", _PTR),
        *((n, _I) for n in ("normal_n", "normal_i", "uniform_n", "uniform_i")),
        ("spasms", _PTR), ("blocks", _PTR), ("n_spasms", _I), ("n_blocks", _I),
    )


class CompiledWorld:
    """One ``SimulatedFirmware``'s plant, patient and sensors in C, ticking ``core_state`` (the core's memory)."""

    def __init__(self, lib: ctypes.CDLL, core_state: ctypes.Array, plant: SimulatedPlant, sensors: SensorSuite,
                 patient: PatientModel, rate_hz: float, prune_period_ticks: int) -> None:
        if lib.sw_sizeof() != ctypes.sizeof(SwWorld):
            raise RuntimeError(f"sw_world_t is {lib.sw_sizeof()} bytes in C, {ctypes.sizeof(SwWorld)} in "
                               "world_core.py (out of date)")
        self.plant, self.sensors, self.patient = plant, sensors, patient
        w = self.w = SwWorld()
        self._ref = ctypes.byref(w)
        self._core_state = core_state
        self._run = lib.sw_run
        self._run.argtypes, self._run.restype = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64], ctypes.c_int64
        self._rate_hz = rate_hz
        self._set_params(plant, sensors, patient, rate_hz, prune_period_ticks)
        w.has_posture = 0
        w.tense_until_s = -np.inf
        self._rng = sensors._noise._rng
        self._normal = self._uniform = np.empty(0)
        self._arrays: dict[str, np.ndarray] = {}  # the spasm and block arrays C points at
        laser = sensors.laser
        w.laser_range_mm, w.laser_status, w.laser_count = laser.range_mm, laser.status, sensors._laser_count
        self._tx = ctypes.create_string_buffer(TX_BYTES)
        w.tx, w.tx_cap = ctypes.addressof(self._tx), TX_BYTES
        self._memory = memoryview(w).cast("B")
        self._state_at = SwWorld.x1.offset

    def _set_params(self, plant: SimulatedPlant, sensors: SensorSuite, patient: PatientModel, rate_hz: float,
                    prune_period_ticks: int) -> None:
        w, model = self.w, plant.model
        w.rate_hz, w.dt_s = rate_hz, plant.dt_s
        w.kp, w.ki, w.force_limit_n = plant._kp, plant._ki, plant._limit
        w.rail_length_m, w.stick_band_mps = plant._rail_length_m, plant._stick_band_mps
        c = model.coupling
        w.gain, w.a, w.d = c.gain_n, c.a_per_m2, c.separation_m
        w.dp, w.fp, w.tail = c.peak_offset_m, c.peak_force_n, c.tail_length_m
        fr = model.top_friction
        w.fk, w.dfs, w.vs, w.kv, w.fs = (fr.kinetic_n, fr.static_n - fr.kinetic_n, fr.stribeck_velocity_mps,
                                         fr.viscous_ns_per_m, fr.static_n)
        w.visc1, w.m1, w.m2 = model.bottom_viscous_ns_per_m, model.m1_kg, model.m2_kg
        comps = patient._components
        if len(comps) > COMPONENTS_MAX:
            raise ValueError(f"the compiled world takes at most {COMPONENTS_MAX} voluntary components")
        for i, (om, ph, amp) in enumerate(comps):
            w.vol_w[i], w.vol_ph[i], w.vol_a[i] = om, ph, amp
        w.n_components = len(comps)
        w.arm_damping = patient.arm_damping_ns_per_m
        w.spasm_stiffness = patient_mod.SPASM_ARM_STIFFNESS_N_PER_M
        w.spasm_damping = patient_mod.SPASM_ARM_DAMPING_NS_PER_M
        w.spasm_settle_s, w.spasm_relax_s = patient_mod.SPASM_SETTLE_S, patient_mod.SPASM_RELAX_S
        s = sensors
        w.m_per_count, w.laser_period_s, w.laser_position_m = s.m_per_count, s.laser_period_s, s._laser_position_m
        w.laser_noise_mm, w.outlier_p, w.outlier_spread_mm = s._laser_noise_mm, s._outlier_p, s._outlier_spread_mm
        w.max_range_mm, w.force_period_s = s._max_range_mm, s.force_period_s
        w.force_fraction, w.force_floor_n, w.half_width_m = s._force_fraction, s._force_floor_n, s._half_width_m
        if len(s._interrupters_m) != INTERRUPTERS:
            raise ValueError(f"the compiled world has {INTERRUPTERS} photo-interrupters")
        for i, at_m in enumerate(s._interrupters_m):
            w.interrupter_m[i] = at_m
        w.laser_invalid_range_mm, w.laser_valid = sensors_mod.LASER_INVALID_RANGE_MM, LASER_VALID
        w.laser_phase_fail, w.laser_signal_fail = LASER_PHASE_FAIL, LASER_SIGNAL_FAIL
        w.prune_period_ticks = prune_period_ticks

    # ---- Python's lists, handed to C ----------------------------------------------------------------------

    def set_spasms(self, spasms: list) -> None:
        """The patient's spasm list (sorted by onset) as C steps it from now on."""
        arr = np.array([(s.at_s, s.force_n, s.duration_s) for s in spasms], dtype=np.float64).reshape(-1, 3)
        self._point("spasms", "n_spasms", arr)

    def set_laser_blocks(self, blocks: list[tuple[float, float]]) -> None:
        arr = np.array(blocks, dtype=np.float64).reshape(-1, 2)
        self._point("blocks", "n_blocks", arr)

    def _point(self, field: str, count: str, arr: np.ndarray) -> None:
        arr = self._arrays[field] = np.ascontiguousarray(arr)
        setattr(self.w, field, arr.ctypes.data)
        setattr(self.w, count, len(arr))

    def _refill(self) -> None:
        """Extend the noise blocks as the Python path would: a block drawn when the buffer runs dry, in the
        order of this tick's draws (laser: normal, uniform, uniform; force reading: normal)."""
        w, rng, block = self.w, self._rng, sensors_mod._NOISE_BLOCK
        parts = {"normal": [self._normal[w.normal_i:w.normal_n]], "uniform": [self._uniform[w.uniform_i:w.uniform_n]]}
        left = {"normal": w.normal_n - w.normal_i, "uniform": w.uniform_n - w.uniform_i}
        draws = (["normal", "uniform", "uniform"] if w.pending_laser else []) + (["normal"] if w.pending_force else [])
        for kind in draws:
            if left[kind] == 0:
                parts[kind].append(rng.standard_normal(block) if kind == "normal" else rng.random(block))
                left[kind] += block
            left[kind] -= 1
        self._normal = np.ascontiguousarray(np.concatenate(parts["normal"]))
        self._uniform = np.ascontiguousarray(np.concatenate(parts["uniform"]))
        w.normal, w.normal_n, w.normal_i = self._normal.ctypes.data, len(self._normal), 0
        w.uniform, w.uniform_n, w.uniform_i = self._uniform.ctypes.data, len(self._uniform), 0

    # ---- the ticks -------------------------------------------------------------------------------------------

    def run(self, max_ticks: int) -> tuple[bytes, bool]:
        """Up to ``max_ticks`` ticks, stopping after one that leaves bytes in the core's TX ring: (those bytes,
        whether the laser was blocked at that tick's device time). The plant's state goes in from ``plant``;
        everything the ticks changed goes back into the Python objects (``plant``, ``patient``, ``sensors``,
        and this object's ``ticks``, ``now_us``, ``ran`` and the firmware-level fields)."""
        w, plant, mem, at = self.w, self.plant, self._memory, self._state_at
        s = plant.state
        _STATE_IN.pack_into(mem, at, s.x1_m, s.v1_mps, s.x2_m, s.v2_mps, plant._integral_mps_s)
        ran = self._run(self._ref, self._core_state, max_ticks)
        while w.stop == SW_NEED_NOISE:
            self._refill()
            ran += self._run(self._ref, self._core_state, max_ticks - ran)
        patient, sensors = self.patient, self.sensors
        (s.x1_m, s.v1_mps, s.x2_m, s.v2_mps, plant._integral_mps_s, plant.motor_force_n, plant.time_s,
         self.hand_force_n, self.force_reading_n, self.next_laser_s, self.next_force_s, posture,
         patient._tense_until_s, self.ticks, self.now_us, _stop, tx_len, blocked, has_posture, laser_range_mm,
         laser_status, laser_count) = _STATE_OUT.unpack_from(mem, at)
        patient._posture_m = posture if has_posture else None
        laser = sensors.laser
        if laser_count != laser.seq or laser_status != laser.status or laser_range_mm != laser.range_mm:
            sensors._laser_count = laser_count
            sensors.laser = LaserReading(laser_range_mm, laser_status, laser_count)
        self.ran = ran
        return (self._tx[:tx_len] if tx_len else b""), bool(blocked)
