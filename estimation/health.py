"""Laser health, the way mature estimators gate a sensor (PX4 EKF2, robot_localization; DESIGN.md §5).

Each new reading is checked in order: the VL53L0X range status (invalid → not used), then a Mahalanobis
gate on the innovation, reported as a *test ratio* ``y² / (gate² · S)`` (< 0.5 normal, > 1 rejected). No
reading for longer than the staleness timeout → predict-only ("stale"). Rejected continuously for longer than
``fail_after_s`` → "failed": the estimator resets the filter's top magnet to the laser, because by then the
sensor is more likely right than a model that has lost the magnet (a detachment). After any unhealthy
period the laser is "ok" again only after ``recover_after_readings`` consecutive accepted readings.
"""

from __future__ import annotations

from dataclasses import dataclass

OK, STALE, INVALID, REJECTED, FAILED = "ok", "stale", "invalid", "rejected", "failed"
LASER_STATUS_VALID = 0


@dataclass(frozen=True)
class LaserHealthTuning:
    gate_sigma: float = 5.0  # innovation gate in standard deviations
    stale_after_s: float = 0.1  # ~3 periods of the 33 Hz laser
    # Consecutive rejections before the laser counts as "rejected" (one outlier in 33 is not a failure).
    rejected_after_readings: int = 2
    fail_after_s: float = 0.15  # ~5 readings: far longer than an outlier burst (3 % each), short next to a detachment
    recover_after_readings: int = 5  # ~150 ms of consistent readings before the laser is trusted again


class LaserHealth:
    """Tracks the laser's health from its readings and their test ratios; pure, driven by device time."""

    def __init__(self, tuning: LaserHealthTuning | None = None) -> None:
        self.tuning = tuning or LaserHealthTuning()
        self.state = STALE  # nothing seen yet
        self.last_reading_s: float | None = None
        self.rejected_since_s: float | None = None
        self.consecutive_rejected = 0
        self.consecutive_accepted = 0
        self.test_ratio = 0.0
        self.readings = 0
        self.rejections = 0

    def test_ratio_of(self, innovation_m: float, innovation_var_m2: float) -> float:
        return innovation_m * innovation_m / (self.tuning.gate_sigma**2 * innovation_var_m2)

    def on_invalid(self, t_s: float) -> None:
        """A reading arrived with a non-valid range status (blocked, out of range)."""
        self.last_reading_s = t_s
        self.consecutive_accepted = 0
        self.state = INVALID

    def on_reading(self, t_s: float, test_ratio: float) -> bool:
        """A valid reading with its test ratio; returns True when the filter should fuse it."""
        self.last_reading_s = t_s
        self.readings += 1
        self.test_ratio = test_ratio
        if test_ratio > 1.0:
            self.rejections += 1
            self.consecutive_rejected += 1
            self.consecutive_accepted = 0
            if self.rejected_since_s is None:
                self.rejected_since_s = t_s
            if t_s - self.rejected_since_s >= self.tuning.fail_after_s:
                self.state = FAILED
            elif self.consecutive_rejected >= self.tuning.rejected_after_readings:
                self.state = REJECTED
            return False
        self.consecutive_rejected = 0
        self.rejected_since_s = None
        self.consecutive_accepted += 1
        if self.state == OK or self.consecutive_accepted >= self.tuning.recover_after_readings:
            self.state = OK
        return True

    def on_time(self, t_s: float) -> None:
        """Called every sample: a silent laser goes stale."""
        if self.last_reading_s is None or t_s - self.last_reading_s > self.tuning.stale_after_s:
            self.state = STALE
            self.consecutive_accepted = 0

    def acknowledge_reset(self) -> None:
        """The estimator re-initialised the filter at the laser: start trusting it again from scratch."""
        self.rejected_since_s = None
        self.consecutive_rejected = 0
        self.consecutive_accepted = 0
        self.state = REJECTED

    @property
    def healthy(self) -> bool:
        return self.state == OK
