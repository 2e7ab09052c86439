"""Online adaptation of the slow parameters a real platform gets wrong: bounded, and only while observable.

The estimator's model is the platform file's. A real platform differs (docs/detection.md, "Mismatch"), and
four slow parameters matter to the estimates:

- encoder travel per revolution (the scale of x1): the laser's x2 plus the estimated offset against the
  encoder's raw x1; while coupled and the reading consistent; bounds ±5 %.
- coupling strength (a gain on the force law, so on the peak force): the laser's offset against the bottom
  magnet's force balance (reverse regression, offset on force: unbiased by the laser's noise); while coupled,
  moving and the force below half the peak; and never below what the coupling has been seen to hold (the
  peak is at least the largest force held); bounds 0.6–1.4 ×.
- friction level (Coulomb + Stribeck magnitude, the hand's normal load included): the sensorless filter's
  disturbance force against the direction of motion; while coupled and moving; bounds 0.3–3 ×.
- hand load (top mass): from the friction level, read as the normal load (the friction coefficients taken
  as the file's): the inertia it adds is too small next to a hand's push to be seen directly (0.5 kg at the
  trajectory's 0.18 m/s² is 0.09 N against pushes of 1–3 N); bounds 0–5 kg.

Each is a least-squares estimate with a prior worth a few observations at the platform file's value and
a long memory (forgetting), clamped to its bounds, and adopted only once it differs from the file's value by
more than ``adopt_sigma`` of its own standard error (so noise never drags a correct parameter around).
``model()`` is the platform model with the adapted values: the estimator hands it to both filters, so the
sensorless one keeps a calibration learned while the laser saw. The adapted peak force goes to the
watchdog, which never lets its limits rise above the model's.

Pure: fed by the estimator on device samples; no I/O, no clock.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from magrehab.estimation.model import PlatformModel, StribeckFriction


@dataclass(frozen=True)
class AdaptationTuning:
    enabled: bool = True
    # Travel per revolution: a belt's pitch is within a few % of nominal; a fit outside ±5 % is a wrong file.
    travel_bound: float = 0.05
    # Prior: worth this many laser readings at the nominal scale (so the first, noisy readings move it little).
    travel_prior_readings: float = 10.0
    # Readings farther than this many laser σ from the current fit are outliers (multipath), not scale.
    travel_gate_sigma: float = 4.0
    # ... but while the fit is young the prior may be this far off (±5 % of 0.6 m = 3 cm): widen the gate.
    travel_gate_min_m: float = 0.012
    # A fit replaces the file's value only when it is this many of its standard errors away from it; from
    # then on it is used as fitted. The laser's 2 mm over 300 readings at 0.3 m is ±0.04 % of scale, that is
    # ±0.12 mm at the rail's middle: an unneeded "correction" of a correct file would cost that much.
    adopt_sigma: float = 4.0
    # Memory: ~2 minutes of laser readings (the scale does not change during a session).
    memory_readings: float = 4000.0
    # Coupling gain (k in F = k·F_model(D)): bounds, and used only while its relative σ is below this.
    gain_bounds: tuple[float, float] = (0.6, 1.4)
    gain_max_rel_sigma: float = 0.1
    gain_prior_readings: float = 50.0  # the prior's worth, in laser readings at 1 N of force
    # The small-offset regression only holds below this fraction of the model's peak force.
    gain_force_fraction: float = 0.5
    # The peak is at least the force held, and only the least of it over this window counts (a single noisy
    # reading is not a held force; a spasm rises in ~70 ms). That least of 3 reads ~5 % low (the force
    # balance's read-out noise), so it counts × 1.05: the force held itself. At 0.95 the believed peak sat
    # below the force a stronger coupling held, and the sensorless filter slid past its peak onto the parted
    # branch (plate × 0.9 holding a 19 N spasm: 5.6 mm of x2 error, coupled x2 0.66 × the follow baseline).
    held_force_margin: float = 1.05
    held_force_window_samples: int = 3
    # Friction level and hand load: bounds; "moving" is |v| above this (the Stribeck regime, not sticking).
    friction_bounds: tuple[float, float] = (0.3, 3.0)
    hand_load_bounds_kg: tuple[float, float] = (0.0, 5.0)
    moving_speed_mps: float = 0.005
    # Disturbance regression's memory in samples (~30 s at 200 Hz), its prior weight (samples' worth).
    disturbance_memory_samples: float = 6000.0
    friction_prior_samples: float = 400.0
    # The hand's push is the regression's noise: up to 3 N RMS, with components down to 0.1 Hz, so correlated
    # over ~5 s (1000 samples at 200 Hz). Counted as if each sample were independent (0.3 s, as before), a
    # push that happened to follow the strokes drove the level to its bounds on 10 of 12 paper participants.
    push_rms_n: float = 3.0
    push_correlation_samples: float = 1000.0
    # The sensorless filter's model is rebuilt when a value moved by more than this (relative).
    rebuild_threshold: float = 0.01


class _Ls1:
    """Scalar least squares y ≈ θ·x with a prior (θ0 worth ``w0`` of x² = 1) and exponential forgetting."""

    def __init__(self, theta0: float, w0: float, memory: float) -> None:
        self.sxx = w0
        self.sxy = w0 * theta0
        self.syy = w0 * theta0 * theta0
        self.n = 0.0
        self._forget = 1.0 - 1.0 / memory

    def add(self, x: float, y: float) -> None:
        f = self._forget
        self.sxx = f * self.sxx + x * x
        self.sxy = f * self.sxy + x * y
        self.syy = f * self.syy + y * y
        self.n = f * self.n + 1.0

    @property
    def theta(self) -> float:
        return self.sxy / self.sxx

    def sigma(self, noise_sigma: float) -> float:
        return noise_sigma / math.sqrt(self.sxx)


class _Ls3:
    """Least squares y ≈ θ·φ, three parameters, with a Gaussian prior (θ0, weights ``w0``) and exponential
    forgetting. The normal equations in scalars (their six distinct sums, as numpy's ``f·S + φφᵀ`` would give
    them) and solved by cofactors: one call costs what one numpy call did (3×3 at a laser reading)."""

    def __init__(self, theta0: tuple[float, float, float], w0: tuple[float, float, float], memory: float) -> None:
        self.s00, self.s11, self.s22 = w0
        self.s01 = self.s02 = self.s12 = 0.0
        self.b0, self.b1, self.b2 = (w * t for w, t in zip(w0, theta0, strict=True))
        self._forget = 1.0 - 1.0 / memory

    def add(self, phi: tuple[float, float, float], y: float) -> None:
        f = self._forget
        v0, v1, v2 = phi
        self.s00, self.s01, self.s02 = f * self.s00 + v0 * v0, f * self.s01 + v0 * v1, f * self.s02 + v0 * v2
        self.s11, self.s12, self.s22 = f * self.s11 + v1 * v1, f * self.s12 + v1 * v2, f * self.s22 + v2 * v2
        self.b0, self.b1, self.b2 = f * self.b0 + v0 * y, f * self.b1 + v1 * y, f * self.b2 + v2 * y

    def _cofactors(self) -> tuple[float, float, float, float, float, float, float]:
        """The adjugate's six distinct entries (S is symmetric) and the determinant."""
        s00, s01, s02, s11, s12, s22 = self.s00, self.s01, self.s02, self.s11, self.s12, self.s22
        c00, c01, c02 = s11 * s22 - s12 * s12, s02 * s12 - s01 * s22, s01 * s12 - s02 * s11
        c11, c12, c22 = s00 * s22 - s02 * s02, s01 * s02 - s00 * s12, s00 * s11 - s01 * s01
        return c00, c01, c02, c11, c12, c22, s00 * c00 + s01 * c01 + s02 * c02

    @property
    def theta(self) -> tuple[float, float, float]:
        c00, c01, c02, c11, c12, c22, det = self._cofactors()
        b0, b1, b2 = self.b0, self.b1, self.b2
        return ((c00 * b0 + c01 * b1 + c02 * b2) / det, (c01 * b0 + c11 * b1 + c12 * b2) / det,
                (c02 * b0 + c12 * b1 + c22 * b2) / det)

    def sigma(self, noise_sigma: float, index: int) -> float:
        c00, _, _, c11, _, c22, det = self._cofactors()
        return noise_sigma * math.sqrt((c00, c11, c22)[index] / det)


class ParameterAdapter:
    """Tracks travel scale, coupling gain, friction level and hand load; see the module docstring."""

    def __init__(self, model: PlatformModel, laser_sigma_m: float, tuning: AdaptationTuning | None = None) -> None:
        self.tuning = t = tuning or AdaptationTuning()
        self.nominal = model
        self.laser_sigma_m = laser_sigma_m
        self.gain_laser_sigma_m = laser_sigma_m  # the estimator's learned laser noise (LaserNoiseTracker)
        # Travel: laser x2 + offset ≈ s·x1_raw; x normalised by 1 m so the prior's weight is in readings.
        self._travel = _Ls1(1.0, t.travel_prior_readings * 0.3**2, t.memory_readings)
        self.travel_scale = 1.0
        self._travel_adopted = False
        # Coupling: laser offset ≈ c·D_file(F) + τ·v1 + o (c = 1/k to first order; τ a lag between the laser's
        # and the encoder's instants, o what the mount and the scale leave): the lag and the offset, left out,
        # correlate with the force (friction and the arm's drag follow the motion) and pulled k 10-15 % low.
        self._coupling = model.coupling
        k0 = model.coupling.stiffness_n_per_m
        self._gain = _Ls3((1.0, 0.0, 0.0), (t.gain_prior_readings * (1.0 / k0) ** 2, 1e-4, 1.0), t.memory_readings)
        self.coupling_gain = 1.0
        self._gain_floor = 0.0
        self._recent_force_n: list[float] = []
        # Disturbance ≈ −(f − 1)·|friction_model|·sgn(v) − Δm·a2: two one-parameter fits.
        self._friction = _Ls1(0.0, t.friction_prior_samples, t.disturbance_memory_samples)
        self.friction_scale = 1.0
        self._friction_adopted = False
        self.hand_load_kg = model.hand_load_kg
        self._built = (1.0, 1.0, 1.0, model.hand_load_kg)
        self._model = model

    # -- observations ----------------------------------------------------------------------------------------
    def on_laser(self, x1_raw_m: float, laser_x2_m: float, offset_m: float, force_n: float, v1_mps: float,
                 coupled: bool) -> None:
        """A valid laser reading with the encoder's raw x1 and the filters' offset / force balance."""
        t = self.tuning
        if not (t.enabled and coupled) or abs(x1_raw_m) < 1e-3:
            return
        z = laser_x2_m + offset_m  # where the bottom magnet is, by the laser
        gate = max(t.travel_gate_sigma * self.laser_sigma_m, t.travel_gate_min_m * (self._travel.n < 100))
        if abs(z - self.travel_scale * x1_raw_m) > gate:
            return  # an outlier, or not coupled after all
        self._travel.add(x1_raw_m, z)
        lo, hi = 1.0 - t.travel_bound, 1.0 + t.travel_bound
        fit = self._travel.theta
        if self._travel_adopted or abs(fit - 1.0) > t.adopt_sigma * self._travel.sigma(self.laser_sigma_m / 0.3):
            self._travel_adopted = True
            self.travel_scale = min(hi, max(lo, fit))
        if abs(v1_mps) > t.moving_speed_mps and abs(force_n) < t.gain_force_fraction * self.nominal.peak_force_n:
            laser_offset = self.travel_scale * x1_raw_m - laser_x2_m
            d_file = self._coupling.offset_for_force(force_n)
            assert d_file is not None  # |force| is below half the peak
            self._gain.add((d_file, v1_mps, 1.0), laser_offset)
            c = self._gain.theta[0]
            if c > 0:
                k = 1.0 / c
                rel = self._gain.sigma(self.gain_laser_sigma_m, 0) / c
                if rel < t.gain_max_rel_sigma:
                    self.coupling_gain = min(t.gain_bounds[1], max(t.gain_bounds[0], self._gain_floor, k))

    def on_sample(self, v2_mps: float, disturbance_n: float, coupled: bool) -> None:
        """Every sample: the sensorless filter's top-magnet velocity and disturbance force."""
        t = self.tuning
        if not (t.enabled and coupled) or abs(v2_mps) < t.moving_speed_mps:
            return
        f_used = self._built[2]  # what the filter's model has now
        nominal_fr = self.nominal.top_friction
        # The filter's disturbance carries what its model's friction got wrong (and the hand's push, which
        # does not correlate with the direction of motion over a session): d ≈ −(f − f_used)·|F_nominal|·sgn(v).
        x = nominal_fr.magnitude(abs(v2_mps)) * (1.0 if v2_mps > 0 else -1.0)
        self._friction.add(x, -disturbance_n + (f_used - 1.0) * x)
        lo, hi = t.friction_bounds
        noise = t.push_rms_n * math.sqrt(t.push_correlation_samples)
        if self._friction_adopted or abs(self._friction.theta) > t.adopt_sigma * self._friction.sigma(noise):
            self._friction_adopted = True
            self.friction_scale = min(hi, max(lo, 1.0 + self._friction.theta))
        if self.friction_scale != 1.0:  # the normal load: (carriage + hand) · g · μ
            carriage = self.nominal.m2_kg - self.nominal.hand_load_kg
            lo_kg, hi_kg = t.hand_load_bounds_kg
            self.hand_load_kg = min(hi_kg, max(lo_kg, self.friction_scale * self.nominal.m2_kg - carriage))

    def on_force(self, force_n: float) -> None:
        """The coupling transmitted ``force_n`` (the bottom magnet's force balance): its peak is at least that.

        A coupling force cannot exceed the true peak, parted or not (a parting is the force failing to rise),
        so no "coupled" condition is needed: the least of the last few readings, times the noise margin, is a
        lower bound on the true peak. Raising the believed peak keeps the filters on the attached branch while
        a stronger-than-modelled coupling holds a spasm, with or without the laser.
        """
        t = self.tuning
        recent = self._recent_force_n
        recent.append(abs(force_n))
        if len(recent) > t.held_force_window_samples:
            del recent[0]
        floor = t.held_force_margin * min(recent) / self.nominal.peak_force_n
        if t.enabled and len(recent) == t.held_force_window_samples and floor > self.coupling_gain:
            self.coupling_gain = min(t.gain_bounds[1], floor)
            self._gain_floor = self.coupling_gain

    # -- read-out -----------------------------------------------------------------------------------------------
    @property
    def peak_force_n(self) -> float:
        return self.coupling_gain * self.nominal.peak_force_n

    def model(self) -> PlatformModel:
        """The platform model with the adapted values (rebuilt only when one moved by more than the threshold)."""
        now = (self.travel_scale, self.coupling_gain, self.friction_scale, self.hand_load_kg)
        if now == self._built:  # the usual case, nothing moved: the same answer as the test below, sooner
            return self._model
        if all(abs(a - b) <= self.tuning.rebuild_threshold * max(abs(b), 0.1) for a, b in zip(now, self._built,
                                                                                             strict=True)):
            return self._model
        self._built = now
        n = self.nominal
        c = n.coupling
        coupling = dataclasses.replace(c, gain_n=c.gain_n * self.coupling_gain,
                                       peak_force_n=c.peak_force_n * self.coupling_gain)
        fr = n.top_friction
        # The hand's normal load is in the friction level (from the disturbance they cannot be told apart).
        friction = StribeckFriction(kinetic_n=fr.kinetic_n * self.friction_scale,
                                    static_n=fr.static_n * self.friction_scale,
                                    stribeck_velocity_mps=fr.stribeck_velocity_mps,
                                    viscous_ns_per_m=fr.viscous_ns_per_m)
        m2 = n.m2_kg - n.hand_load_kg + self.hand_load_kg
        self._model = dataclasses.replace(n, coupling=coupling, top_friction=friction, m2_kg=m2,
                                          hand_load_kg=self.hand_load_kg)
        return self._model

    def figures(self) -> dict[str, float]:
        return {"travel_scale": self.travel_scale, "coupling_gain": self.coupling_gain,
                "friction_scale": self.friction_scale, "hand_load_kg": self.hand_load_kg}
