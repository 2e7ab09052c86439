"""Detachment watchdog: sees the magnets part through the coupling force felt by the bottom magnet, and the laser.

Why not the estimated offset: at the force peak the slope is zero, so a force below the peak fits two
offsets, and the sensorless filter — which only sees the bottom magnet — stays on the attached branch
when the magnets part (DESIGN.md §6: "|D̂| > 3.5 mm" caught 0 of 16 detachments). The detector is
magrehab.supervisor.detachment_evidence (docs/detection.md): evidence that holds whatever the real coupling's
strength — the force collapsing from its own recent maximum, the bottom magnet left moving alone, a run of
laser readings the filter's gate rejects, the laser's offset — with the model-based pre-alarm (slower
motion) as one input. Its limits follow the estimator's adapted peak force down, never above the model's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from magrehab.supervisor.detachment_evidence import DetachmentEvidence, EvidenceTuning


@dataclass(frozen=True)
class SafetyLimits:
    """The model's derived limits (magrehab.estimation.model), handed to the supervisor through config/args."""

    peak_force_n: float
    critical_offset_m: float


@dataclass(frozen=True)
class WatchdogTuning:
    # The detector's thresholds, and why each is what it is: magrehab.supervisor.detachment_evidence.
    evidence: EvidenceTuning = field(default_factory=EvidenceTuning)

    @property
    def prealarm_fraction(self) -> float:
        return self.evidence.prealarm_fraction


@dataclass(frozen=True)
class WatchdogInput:
    device_time_us: int
    coupling_force_n: float  # seen through the bottom magnet (estimator)
    sensor_offset_m: float  # sensor-based filter's x1 − x2
    laser_healthy: bool
    laser_health: str = ""  # the estimator's laser health ("" → "ok" or "stale" from laser_healthy)
    peak_force_n: float = math.nan  # the estimator's adapted peak (nan: the model's)
    laser_innovation_m: float = 0.0  # the sensor filter's laser innovation of this estimate (0: no reading)


class DetachmentWatchdog:
    """``step`` per estimate → ("prealarm" | "prealarm_clear" | "detached" | None, reason)."""

    def __init__(self, limits: SafetyLimits, tuning: WatchdogTuning | None = None) -> None:
        self.limits = limits
        self.tuning = tuning or WatchdogTuning()
        self.evidence = DetachmentEvidence(limits.peak_force_n, limits.critical_offset_m, self.tuning.evidence)
        self.warning = False
        self.detections = 0
        self.last_evidence = ""

    @property
    def prealarm_n(self) -> float:
        return self.tuning.evidence.prealarm_fraction * self.evidence.limit_n

    @property
    def clear_n(self) -> float:
        return self.tuning.evidence.prealarm_clear_fraction * self.evidence.limit_n

    @property
    def armed(self) -> bool:
        return self.evidence.armed

    def reset(self) -> None:
        self.warning = False
        self.evidence.reset()

    def step(self, w: WatchdogInput) -> tuple[str | None, str]:
        return self.check(w.device_time_us, w.coupling_force_n, w.sensor_offset_m, w.laser_healthy, w.laser_health,
                          w.peak_force_n, w.laser_innovation_m)

    def check(self, device_time_us: int, coupling_force_n: float, sensor_offset_m: float, laser_healthy: bool,
              laser_health: str = "", peak_force_n: float = math.nan, laser_innovation_m: float = 0.0
              ) -> tuple[str | None, str]:
        """``step`` with the input's fields as arguments (the supervisor core's per-sample call: no record built)."""
        f = abs(coupling_force_n)
        self.evidence.set_limit(peak_force_n)
        health = laser_health or ("ok" if laser_healthy else "stale")
        ev = self.evidence.step(device_time_us, coupling_force_n, health,
                                sensor_offset_m if laser_healthy else None, laser_innovation_m)
        if ev.confirmed:
            self.detections += 1
            self.last_evidence = ev.confirmed
            self.warning = False
            return "detached", ev.reason
        if not self.warning and ev.prealarm:
            self.warning = True
            return "prealarm", f"coupling force {f:.1f} N ≥ {self.prealarm_n:.1f} N (pre-alarm)"
        if self.warning and math.isfinite(f) and f < self.clear_n:  # a push
            self.warning = False
            return "prealarm_clear", f"coupling force back to {f:.1f} N"
        return None, ""
