"""Detachment watchdog: sees the magnets part through the coupling force felt by the bottom magnet.

Why not the estimated offset: at the force peak the slope is zero, so a force below the peak fits two
offsets, and the sensorless filter — which only sees the bottom magnet — stays on the attached branch
when the magnets part (DESIGN.md §6: "|D̂| > 3.5 mm" caught 0 of 16 detachments). What does show a
detachment is the force: it climbs towards the peak (a *pre-alarm*: slow the motor) and then collapses
within a few tens of milliseconds as the top magnet leaves (the *confirmation*). A hand's voluntary push
(≤ 1.5 Hz) never falls that fast from that high. A healthy laser seeing the offset past the critical one
confirms too. A force that stays high without collapsing is a patient resisting the motion, not a parting:
it keeps the warning (slower motion) on; a slow parting past the peak is left to the laser path.
Thresholds are fractions of the model's peak force and critical offset, derived from the
platform parameters (never typed in).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class SafetyLimits:
    """The model's derived limits (magrehab.estimation.model), handed to the supervisor through config/args."""

    peak_force_n: float
    critical_offset_m: float


@dataclass(frozen=True)
class WatchdogTuning:
    # Pre-alarm at 70 % of the model's peak: a platform 15 % weaker than the model still peaks above it.
    prealarm_fraction: float = 0.70
    # ... and clears below 60 % (hysteresis, so the warning does not chatter).
    prealarm_clear_fraction: float = 0.60
    # Confirmed when the force falls to 60 % of the peak it reached within this long after that peak. A
    # parting collapses at 100–450 N/s (the top magnet leaves at 4–50 cm/s); a voluntary push (≤ 1.5 Hz)
    # loses < 16 % in 60 ms. A strong spasm that the coupling only just holds can fade as fast as a slow
    # parting: we accept that rare false alarm (a short recovery that finds the magnets together) rather
    # than confirm a real parting late.
    collapse_fraction: float = 0.6
    collapse_window_s: float = 0.060
    # ... and only from a peak of at least 80 % of the model's: a real parting passes the coupling's peak
    # (≥ 0.85·Fp even on a platform 15 % weaker than the model), a resisting arm hovering at the pre-alarm
    # level does not.
    confirm_min_peak_fraction: float = 0.80
    # Laser path: a healthy sensor-based offset past the critical offset confirms by itself. It is what
    # sees an offset that passes the peak and comes back (the force is flat there and cannot tell); in
    # nominal use offsets stay below half the critical offset, so no margin is needed.
    laser_offset_factor: float = 1.0


@dataclass(frozen=True)
class WatchdogInput:
    device_time_us: int
    coupling_force_n: float  # seen through the bottom magnet (estimator)
    sensor_offset_m: float  # sensor-based filter's x1 − x2
    laser_healthy: bool


class DetachmentWatchdog:
    """``step`` per estimate → ("prealarm" | "prealarm_clear" | "detached" | None, reason)."""

    def __init__(self, limits: SafetyLimits, tuning: WatchdogTuning | None = None) -> None:
        self.limits = limits
        self.tuning = tuning or WatchdogTuning()
        t = self.tuning
        self.prealarm_n = t.prealarm_fraction * limits.peak_force_n
        self.clear_n = t.prealarm_clear_fraction * limits.peak_force_n
        self.armed = False
        self._peak_n = 0.0
        self._peak_us = 0
        self.detections = 0

    def reset(self) -> None:
        self.armed = False
        self._peak_n = 0.0

    def step(self, w: WatchdogInput) -> tuple[str | None, str]:
        f = abs(w.coupling_force_n)
        t = self.tuning
        if w.laser_healthy and abs(w.sensor_offset_m) > t.laser_offset_factor * self.limits.critical_offset_m:
            self.detections += 1
            self.reset()
            return "detached", (f"laser offset {w.sensor_offset_m * 1000:.1f} mm past the critical "
                                f"{self.limits.critical_offset_m * 1000:.2f} mm")
        if not math.isfinite(f):
            return None, ""
        if not self.armed:
            if f >= self.prealarm_n:
                self.armed = True
                self._peak_n, self._peak_us = f, w.device_time_us
                return "prealarm", f"coupling force {f:.1f} N ≥ {self.prealarm_n:.1f} N (pre-alarm)"
            return None, ""
        if f > self._peak_n:
            self._peak_n, self._peak_us = f, w.device_time_us
        since_peak_s = (w.device_time_us - self._peak_us) * 1e-6
        if (f <= t.collapse_fraction * self._peak_n and since_peak_s <= t.collapse_window_s
                and self._peak_n >= t.confirm_min_peak_fraction * self.limits.peak_force_n):
            peak = self._peak_n
            self.detections += 1
            self.reset()
            return "detached", f"coupling force collapsed {peak:.1f} → {f:.1f} N in {since_peak_s * 1000:.0f} ms"
        if f < self.clear_n and since_peak_s > t.collapse_window_s:  # fell slowly: a push, not a parting
            self.reset()
            return "prealarm_clear", f"coupling force back to {f:.1f} N"
        return None, ""
