"""The estimator core: the paper's two EKFs side by side, and the fused estimate the rest of the system uses.

- ``sensor``: encoder + laser (gated by ``LaserHealth``); reset to the laser when it has rejected it for long
  (the magnets detached and the model lost the top magnet). With a laser much noisier than the file says
  (``LaserNoiseTracker``), a parting it believes just after a crossing near the peak is undone on the force
  where the laser agrees: such a laser cannot tell that parting from a hold. So is one after which the
  coupling held ≥ 10 % more force than the peak it was modelled on (the adapter raised it), where the laser's
  reading is nearer the attached branch than the parted estimate: the model's peak was low, not the magnets
  apart.
- ``sensorless``: encoder only; the offset is observed through the bottom magnet's force balance.
- ``fused``: the sensor-based filter while the laser is healthy, the sensorless one otherwise.

Pure: one ``step(EstimatorInput)`` per device sample, device time only, no I/O — the same core runs live, in
replay and in the in-process evaluation, so the same samples always give the same estimates, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from magrehab.contracts.config import PlatformParams
from magrehab.estimation import ekf_storage
from magrehab.estimation.adaptation import AdaptationTuning, ParameterAdapter
from magrehab.estimation.ekf import DIST, V1, V2, X1, X2, CouplingEKF, EkfTuning
from magrehab.estimation.health import LASER_STATUS_VALID, LaserHealth, LaserHealthTuning
from magrehab.estimation.jit import kernels as jit_kernels
from magrehab.estimation.laser_noise import LaserNoiseTracker, LaserNoiseTuning
from magrehab.estimation.model import PlatformModel

SENSOR, SENSORLESS = "sensor", "sensorless"


class EstimatorInput(NamedTuple):
    """What the estimator needs from one device sample (already in SI units). A named tuple, as the outputs:
    immutable, and built once per sample at a third of a frozen dataclass's cost."""

    seq: int
    device_time_us: int
    x1_m: float  # encoder position, at the centre of its count
    laser_x2_m: float  # laser reading converted to the top magnet's position (meaningless unless valid)
    laser_status: int
    laser_seq: int
    motor_force_n: float


class FilterOutput(NamedTuple):
    """One filter's estimate (a named tuple: immutable, and built twice per sample at a third of a frozen
    dataclass's cost)."""

    x1_m: float
    v1_mps: float
    x2_m: float
    v2_mps: float
    disturbance_n: float
    sigma: tuple[float, ...]
    innovation: tuple[float, ...]  # (encoder, laser) of this step; 0 where no measurement
    test_ratio: tuple[float, ...]  # (encoder, laser)
    detached: bool


class EstimatorOutput(NamedTuple):
    seq: int
    device_time_us: int
    mode: str  # which filter ``fused`` is, "sensor" or "sensorless"
    sensor: FilterOutput
    sensorless: FilterOutput
    fused: FilterOutput
    laser_health: str
    offset_m: float
    offset_sigma_m: float
    coupling_force_n: float  # the coupling force as seen through the bottom magnet's force balance
    resets: int = 0
    # Online adaptation (magrehab.estimation.adaptation): the coupling's peak force as adapted (never used
    # above the model's by the watchdog) and the encoder's travel-per-revolution scale.
    peak_force_n: float = math.nan
    travel_scale: float = 1.0


@dataclass(frozen=True)
class EstimatorTuning:
    ekf: EkfTuning = field(default_factory=EkfTuning)
    laser: LaserHealthTuning = field(default_factory=LaserHealthTuning)
    # Sensorless re-sync after a recapture: a filter that believes the magnets apart, seeing this much
    # coupling force through the bottom magnet (well above the ~0.1 N read-out noise, below the top magnet's
    # static friction that a recapture must overcome), re-initialises the offset on the attached branch.
    recapture_force_n: float = 0.6
    # Low-pass time constant of the force balance (published as coupling_force_n): short, because the
    # supervisor's watchdog confirms a detachment from how fast this force collapses (≤ 50 ms budget).
    force_balance_tau_s: float = 0.005
    recapture_sigma_m: float = 1e-3
    # While the sensor-based filter believes the magnets apart, this many consecutive rejected laser
    # readings re-initialise it at the laser (instead of LaserHealthTuning.fail_after_s).
    detached_reset_after_readings: int = 2
    # A healthy laser's last reading must be this recent (1.5 periods of the 33 Hz laser), and this close (in
    # its σ), for the sensor-based filter to recapture on the force.
    recapture_laser_age_s: float = 0.045
    recapture_laser_sigma: float = 2.0
    # ... and only this soon after it parted: a false parting near the peak is undone while the force still
    # holds; later (a recovery) the laser's health and the supervisor decide, as before.
    recapture_laser_window_s: float = 0.1
    # ... and only with a laser this much noisier than the file says (LaserNoiseTracker): at 2 mm the laser
    # follows a free top magnet and a graze past the critical offset must stay a parting; at 3.5-5 mm against
    # the 3.5 mm critical offset it cannot tell a parting from a hold, and the free magnet follows its noise.
    noisy_laser_factor: float = 1.5
    # ... or once the adapter raised the coupling's peak on a held force, since the parting and by this factor
    # since the force was well below the peak: a graze past the critical offset holds the force near the peak,
    # and the force balance's own errors there (a 30 % mass error times a spasm's acceleration, with the 5 %
    # held-force margin) raise it a few percent.
    held_peak_rise: float = 1.1
    adaptation: AdaptationTuning = field(default_factory=AdaptationTuning)
    laser_noise: LaserNoiseTuning = field(default_factory=LaserNoiseTuning)


class _Filter:
    """One EKF plus the bookkeeping of its last innovations."""

    def __init__(self, model: PlatformModel, tuning: EkfTuning, x1_m: float, jit: bool,
                 storage: np.ndarray | None = None) -> None:
        self.ekf = CouplingEKF(model, tuning, x1_m, jit=jit, storage=storage)
        self.innovation = [0.0, 0.0]
        self.test_ratio = [0.0, 0.0]

    def output(self) -> FilterOutput:
        ekf = self.ekf
        x1, v1, x2, v2, dist = ekf.x.ravel().tolist()
        return FilterOutput(x1, v1, x2, v2, dist, ekf.sigma, tuple(self.innovation), tuple(self.test_ratio),
                            ekf.detached)

    def output_from(self, v: list[float], k: int) -> FilterOutput:
        """``output()`` from ``ekf_kernels.read_out``'s values for this filter (at ``k``): the same numbers."""
        return FilterOutput(v[k], v[k + 1], v[k + 2], v[k + 3], v[k + 4], tuple(v[k + 5:k + 10]),
                            tuple(self.innovation), tuple(self.test_ratio), self.ekf.detached)


class DualEstimator:
    """Runs the sensor-based and sensorless filters and chooses the fused estimate by laser health.

    ``jit``: use the compiled EKF kernels where numba is available (``magrehab.estimation.jit``); they are
    loaded here, when the estimator is built, not at its first sample."""

    def __init__(self, params: PlatformParams, tuning: EstimatorTuning | None = None,
                 hand_load_kg: float | None = None, jit: bool = True) -> None:
        self.params = params
        self.jit = jit and jit_kernels() is not None
        # Compiled: both filters' arrays in one vector (ekf_storage), so one kernel call steps both.
        self._kernels = jit_kernels() if self.jit else None
        self._storage = np.zeros(ekf_storage.DUAL_LEN) if self.jit else None
        k = self._kernels
        self._encoder_out = np.zeros(k.ENCODER_OUT_LEN if k is not None else 0)
        self._read_out = np.zeros(k.READ_OUT_LEN if k is not None else 0)
        self.tuning = tuning or EstimatorTuning()
        self.model = PlatformModel.from_params(params, hand_load_kg)
        self.health = LaserHealth(self.tuning.laser)
        self.encoder_var_m2 = params.encoder_m_per_count**2 / 12.0
        self.laser_var_m2 = params.laser.noise_m**2
        self.laser_noise = LaserNoiseTracker(params.laser.noise_m, self.tuning.laser_noise)
        self._encoder_gate = self.tuning.laser.gate_sigma
        self.sensor: _Filter | None = None
        self.sensorless: _Filter | None = None
        self._last_time_us: int | None = None
        self._last_laser_seq: int | None = None
        self._laser_reading: tuple[float, float] = (-math.inf, 0.0)  # (device time s, x2 m) of the last valid one
        self._sensor_parted_s: float | None = None  # since when the sensor-based filter believes the magnets apart
        self._sensor_parted_gain = 1.0  # the adapter's coupling gain when it parted
        self._calm_gain = 1.0  # ... and when it last was attached with the force well below the peak
        self._force_balance_n = 0.0
        self._prev_v1 = 0.0
        self.resets = 0
        self.mode = SENSORLESS
        self.adapter = ParameterAdapter(self.model, params.laser.noise_m, self.tuning.adaptation)

    def _init(self, x1_m: float) -> None:
        # At session start the armrest sits on the bottom magnet: both filters start coupled (x2 = x1).
        n, st = ekf_storage.FILTER_LEN, self._storage
        self.sensor = _Filter(self.model, self.tuning.ekf, x1_m, self.jit, None if st is None else st[:n])
        self.sensorless = _Filter(self.model, self.tuning.ekf, x1_m, self.jit, None if st is None else st[n:])

    def step(self, s: EstimatorInput) -> EstimatorOutput:
        if self.sensor is None or self._last_time_us is None:
            self._init(s.x1_m)
            dt = 0.0
        else:
            dt = (s.device_time_us - self._last_time_us) * 1e-6
        self._last_time_us = s.device_time_us
        t_s = s.device_time_us * 1e-6
        assert self.sensor is not None and self.sensorless is not None
        x1 = self.adapter.travel_scale * s.x1_m
        gate2 = self._encoder_gate**2
        kernels = self._kernels
        if kernels is not None and dt > 0:  # both filters' propagate_and_fuse_encoder, in one call
            sensor, sensorless = self.sensor, self.sensorless
            out = self._encoder_out
            kernels.dual_propagate_encoder(self._storage, out, dt, s.motor_force_n, sensor.ekf.detached,
                                           sensorless.ekf.detached, x1, self.encoder_var_m2)
            detached_a, y, var, detached_b, y_b, var_b = out.tolist()
            sensor.ekf.detached, sensorless.ekf.detached = detached_a != 0.0, detached_b != 0.0
            sensor.innovation, sensor.test_ratio = [y, 0.0], [y * y / (gate2 * var), 0.0]
            sensorless.innovation, sensorless.test_ratio = [y_b, 0.0], [y_b * y_b / (gate2 * var_b), 0.0]
        else:
            for f in (self.sensor, self.sensorless):
                y, var = f.ekf.propagate_and_fuse_encoder(dt, s.motor_force_n, x1, self.encoder_var_m2)  # at the prior
                f.innovation = [y, 0.0]
                f.test_ratio = [y * y / (gate2 * var), 0.0]
        self._laser(s, t_s)
        self._force_balance(s, dt)
        self._recapture(self.sensorless)
        if not self.health.healthy:  # without the laser the sensor-based filter re-finds the magnet the same way
            self._recapture(self.sensor)
        elif self.sensor.ekf.detached:  # with it, only just after it parted, where the laser puts the top magnet
            if self._sensor_parted_s is None:
                self._sensor_parted_s, self._sensor_parted_gain = t_s, self.adapter.coupling_gain
            noisy = self.laser_noise.sigma_m >= self.tuning.noisy_laser_factor * self.params.laser.noise_m
            # The coupling has since held more force than the peak this parting was modelled on (the adapter
            # raised it), and well above the peak believed while the force was low: the parting was the model's
            # too-low peak, not the magnets'.
            gain = self.adapter.coupling_gain
            held = gain > self._sensor_parted_gain and gain > self.tuning.held_peak_rise * self._calm_gain
            if (noisy or held) and t_s - self._sensor_parted_s <= self.tuning.recapture_laser_window_s:
                self._recapture(self.sensor, t_s, nearer_than_parted=not noisy)
        if not self.sensor.ekf.detached:
            self._sensor_parted_s = None
            if abs(self._force_balance_n) < 0.7 * self.model.peak_force_n:
                self._calm_gain = self.adapter.coupling_gain
        self._adapt()
        self.mode = SENSOR if self.health.healthy else SENSORLESS
        if kernels is not None:
            kernels.read_out(self._storage, self._read_out)
            v = self._read_out.tolist()
            sensor, sensorless = self.sensor.output_from(v, 0), self.sensorless.output_from(v, 11)
            offset_sigma_m = v[10] if self.mode == SENSOR else v[21]
        else:
            sensor, sensorless = self.sensor.output(), self.sensorless.output()
            offset_sigma_m = (self.sensor if self.mode == SENSOR else self.sensorless).ekf.offset_sigma_m
        fused = sensor if self.mode == SENSOR else sensorless
        adapter = self.adapter
        # positional, in the field order (seq, device_time_us, mode, sensor, sensorless, fused, laser_health,
        # offset_m, offset_sigma_m, coupling_force_n, resets, peak_force_n, travel_scale): cheaper than by keyword
        return EstimatorOutput(s.seq, s.device_time_us, self.mode, sensor, sensorless, fused, self.health.state,
                               fused.x1_m - fused.x2_m, offset_sigma_m, self._force_balance_n, self.resets,
                               adapter.peak_force_n, adapter.travel_scale)

    def _coupled(self) -> bool:
        """Both filters believe the magnets together and the force is well below the peak."""
        assert self.sensor is not None and self.sensorless is not None
        return (not self.sensor.ekf.detached and not self.sensorless.ekf.detached
                and abs(self._force_balance_n) < 0.7 * self.model.peak_force_n)

    def _adapt(self) -> None:
        """Feed the adaptation; hand its model to the filters when it changed."""
        assert self.sensor is not None and self.sensorless is not None
        item = self.sensorless.ekf.x.item
        coupled = not self.sensor.ekf.detached and not self.sensorless.ekf.detached
        self.adapter.on_sample(item(V2, 0), item(DIST, 0),
                               coupled and abs(self._force_balance_n) < 0.7 * self.model.peak_force_n)
        self.adapter.on_force(self._force_balance_n)
        m = self.adapter.model()
        if m is not self.sensorless.ekf.model:
            self.sensor.ekf.model = m
            self.sensorless.ekf.model = m

    def _laser_adapt(self, s: EstimatorInput) -> None:
        """A valid laser reading: the travel scale (and coupling gain) learn from it; x1 follows a new scale."""
        assert self.sensor is not None and self.sensorless is not None
        before = self.adapter.travel_scale
        st = self.sensorless.ekf.state
        self.adapter.on_laser(s.x1_m, s.laser_x2_m, st[X1] - st[X2], self._force_balance_n, st[V1], self._coupled())
        shift = (self.adapter.travel_scale - before) * s.x1_m
        if shift:
            for f in (self.sensor, self.sensorless):  # both magnets: the offset is unchanged
                f.ekf.x[X1, 0] += shift
                f.ekf.x[X2, 0] += shift

    def _laser(self, s: EstimatorInput, t_s: float) -> None:
        self.health.on_time(t_s)
        if s.laser_seq == self._last_laser_seq:
            return
        self._last_laser_seq = s.laser_seq
        if s.laser_status != LASER_STATUS_VALID:
            self.health.on_invalid(t_s)
            return
        self._laser_reading = (t_s, s.laser_x2_m)
        self._laser_adapt(s)
        f = self.sensor
        assert f is not None
        y, var = f.ekf.innovation(X2, s.laser_x2_m, self.laser_var_m2)
        ratio = self.health.test_ratio_of(y, var)
        f.innovation[1] = y
        f.test_ratio[1] = ratio
        if self._coupled():
            self.laser_noise.on_innovation(y, var - self.laser_var_m2)
            # The coupling gain's regression weighs the laser by its noise as it is: at the file's 2 mm a 5 mm
            # laser's gain looked known to 10 % and was adopted 27 % low. (Not the travel's: until the scale is
            # adopted its bias reads as noise, and at that σ a 2 % scale was adopted seconds later.)
            self.adapter.gain_laser_sigma_m = self.laser_noise.sigma_m
        if self.health.on_reading(t_s, ratio):
            f.ekf.update_laser(s.laser_x2_m, self.laser_var_m2)
        elif self.health.state == "failed" or (
                f.ekf.detached and self.health.consecutive_rejected >= self.tuning.detached_reset_after_readings):
            # A filter that knows it lost the magnet has no model authority left: the laser wins sooner.
            f.ekf.reset_top_to(s.laser_x2_m, self.params.laser.noise_m)
            self.health.acknowledge_reset()
            self.resets += 1

    def _force_balance(self, s: EstimatorInput, dt: float) -> None:
        """Coupling force seen through the bottom magnet: motor force minus its inertia and viscous drag."""
        assert self.sensorless is not None
        v1 = self.sensorless.ekf.x.item(V1, 0)
        if dt <= 0:
            self._prev_v1 = v1
            return
        a1 = (v1 - self._prev_v1) / dt
        self._prev_v1 = v1
        seen = s.motor_force_n - self.model.m1_kg * a1 - self.model.bottom_viscous_ns_per_m * v1
        alpha = dt / (self.tuning.force_balance_tau_s + dt)
        self._force_balance_n += alpha * (seen - self._force_balance_n)

    def _recapture(self, f: _Filter, laser_t_s: float | None = None, nearer_than_parted: bool = False) -> None:
        """A filter that lost the top magnet re-finds it once the bottom magnet feels the coupling again.

        ``laser_t_s``: the laser is healthy, and the top magnet is re-found only where its latest reading (no
        older than ``recapture_laser_age_s``) agrees, within ``recapture_laser_sigma`` of its noise: near the
        peak force the coupled model barely holds the offset, and noise alone can take it past the critical
        one while the coupling holds; a true parting moves the top magnet away from that branch.
        ``nearer_than_parted``: a laser as the file says picks the branch, its reading nearer the attached one
        than the parted estimate (a stronger coupling that held, then truly parted, must stay parted)."""
        if not f.ekf.detached or abs(self._force_balance_n) < self.tuning.recapture_force_n:
            return
        offset = f.ekf.model.coupling.offset_for_force(self._force_balance_n)
        if offset is None:
            return
        x1 = f.ekf.state[X1]
        if laser_t_s is not None:
            at_s, x2_m = self._laser_reading
            sigma = math.hypot(self.laser_noise.sigma_m, self.tuning.recapture_sigma_m)
            if laser_t_s - at_s > self.tuning.recapture_laser_age_s or abs(
                    x1 - offset - x2_m) > self.tuning.recapture_laser_sigma * sigma:
                return
            if nearer_than_parted and abs(x1 - offset - x2_m) >= abs(f.ekf.state[X2] - x2_m):
                return
        f.ekf.reset_top_to(x1 - offset, self.tuning.recapture_sigma_m)
        f.ekf.x[DIST, 0] = 0.0
        f.ekf.detached = False
        self.resets += 1

