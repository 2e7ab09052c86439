"""P-controller recovery after a detachment (the paper's Fig. 9): bring the bottom magnet under the top one.

Three phases, all in device time:
1. ``locate`` — motor held at zero for at least ``min_locate_s`` (the estimator needs that long to notice
   the laser disagrees with its model and re-acquire the top magnet from it) and until the top magnet's
   position is known well enough: the laser is healthy and the sensor-based filter's σ(x2) is small.
   Without it we never "recover" to a guess: after ``locate_timeout_s`` the recovery fails (the supervisor
   latches a fault). Losing the laser for longer than ``lost_grace_s`` later fails it too.
2. ``approach`` — velocity = Kp · (x2 − x1), limited to the recovery speed.
3. ``hold`` — re-attached once the offset stays inside the band (a fraction of the critical offset) and the
   coupling force is back below the pre-alarm level for ``hold_s``. Then the scheduler re-plans from where
   the magnets are and the session resumes.
The whole recovery fails after ``timeout_s``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RecoveryTuning:
    kp_per_s: float = 3.0  # proportional gain: 1 cm of offset → 3 cm/s
    max_speed_mps: float = 0.05  # recovery speed limit (also clamped by the arbiter to limits.max_speed_mps)
    band_fraction: float = 0.5  # re-attached band: |offset| < 0.5 · critical offset (1.75 mm)
    hold_s: float = 0.2
    max_position_sigma_m: float = 3e-3  # the top magnet's position is "known" when σ(x2) is below this
    min_locate_s: float = 0.3  # estimator: 0.15 s of rejections → reset to the laser → 5 consistent readings
    locate_timeout_s: float = 1.0  # the laser must re-acquire the top magnet within this
    # The laser may be "rejected" for a moment while recapturing (the estimator re-acquires it in ~0.25 s:
    # two rejections, then five consistent readings): tolerated this long while approaching.
    lost_grace_s: float = 0.35
    timeout_s: float = 5.0


@dataclass(frozen=True)
class RecoveryInput:
    device_time_us: int
    x1_m: float
    x2_m: float  # sensor-based estimate of the top magnet
    x2_sigma_m: float
    laser_healthy: bool
    coupling_force_n: float


@dataclass(frozen=True)
class RecoveryOutput:
    velocity_mps: float
    phase: str
    reattached: bool
    failed: bool
    reason: str


class RecoveryController:
    def __init__(self, critical_offset_m: float, prealarm_force_n: float, tuning: RecoveryTuning | None = None):
        self.tuning = tuning or RecoveryTuning()
        self.band_m = self.tuning.band_fraction * critical_offset_m
        self.prealarm_force_n = prealarm_force_n
        self.phase = "idle"
        self._start_us = 0
        self._in_band_since_us: int | None = None
        self._unknown_since_us: int | None = None

    def start(self, device_time_us: int) -> None:
        self.phase = "locate"
        self._start_us = device_time_us
        self._in_band_since_us = None
        self._unknown_since_us = None

    def step(self, r: RecoveryInput) -> RecoveryOutput:
        t = self.tuning
        elapsed_s = (r.device_time_us - self._start_us) * 1e-6
        known = r.laser_healthy and r.x2_sigma_m <= t.max_position_sigma_m
        if elapsed_s > t.timeout_s:
            return self._fail(f"re-attachment not confirmed within {t.timeout_s:.1f} s")
        why = "laser unavailable" if not r.laser_healthy else f"σ(x2) {r.x2_sigma_m * 1000:.1f} mm too large"
        if self.phase == "locate":
            if known and elapsed_s >= t.min_locate_s:
                self.phase = "approach"
            elif elapsed_s > t.locate_timeout_s:
                return self._fail(f"top magnet position not known well enough ({why})")
            else:
                return RecoveryOutput(0.0, "locate", False, False, "waiting for the laser to locate the armrest")
        if not known:
            if self._unknown_since_us is None:
                self._unknown_since_us = r.device_time_us
            if (r.device_time_us - self._unknown_since_us) * 1e-6 > t.lost_grace_s:
                return self._fail(f"top magnet position lost during recovery ({why})")
            self._in_band_since_us = None
            return RecoveryOutput(0.0, self.phase, False, False, "laser briefly unavailable")
        self._unknown_since_us = None
        offset = r.x2_m - r.x1_m
        if abs(offset) < self.band_m and abs(r.coupling_force_n) < self.prealarm_force_n:
            if self._in_band_since_us is None:
                self._in_band_since_us = r.device_time_us
            if (r.device_time_us - self._in_band_since_us) * 1e-6 >= t.hold_s:
                self.phase = "idle"
                return RecoveryOutput(0.0, "hold", True, False,
                                      f"re-attached: offset {abs(offset) * 1000:.2f} mm for {t.hold_s:.1f} s")
            self.phase = "hold"
        else:
            self._in_band_since_us = None
            self.phase = "approach"
        v = max(-t.max_speed_mps, min(t.max_speed_mps, t.kp_per_s * offset))
        return RecoveryOutput(v, self.phase, False, False, "")

    def _fail(self, reason: str) -> RecoveryOutput:
        self.phase = "idle"
        return RecoveryOutput(0.0, "failed", False, True, reason)
