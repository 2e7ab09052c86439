"""Figures shared by ``magrehab evaluate`` (in-process runs) and ``magrehab report`` (recordings): pure.

Why one file: the paper's RMSE table and the detachment rows must mean the same thing whether they come from
a simulation run in one process or from a recorded session's truth, so both use these definitions:

* **coupled**: the true |x1 − x2| below the critical offset and more than ``COUPLED_SETTLE_S`` after it was
  last above (a detachment and its recapture are not what an estimator of a coupled platform is judged on);
* **a true detachment** (episode): from the first sample past the critical offset until the magnets have been
  together again for ``COUPLED_SETTLE_S`` (the armrest swinging over the bottom magnet while recaptured is
  the same one), or until the supervisor declared them re-attached: a crossing after that is a new one;
* **a detection** counts for an episode if it comes at most ``DETECTION_EARLY_S`` before the true crossing
  or at most ``DETECTION_LATE_S`` after the magnets are back together; any other detection is false.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

COUPLED_SETTLE_S = 1.0
FILTERS = ("sensor", "sensorless", "fused")
DETECTION_EARLY_S = 0.05
DETECTION_LATE_S = 1.0


@dataclass
class RmseAccumulator:
    """Running sums of squared errors, ``table()`` in the ``evaluate --json`` shape."""

    n: int = 0
    sums: dict[str, float] = field(default_factory=dict)

    def add(self, key: str, err: float) -> None:
        self.sums[key] = self.sums.get(key, 0.0) + err * err

    def value(self, key: str) -> float | None:
        return math.sqrt(self.sums[key] / self.n) if self.n else None

    def table(self) -> dict[str, dict[str, float | None]]:
        out: dict[str, dict[str, float | None]] = {
            f: {"x1": self.value(f"{f}.x1"), "x2": self.value(f"{f}.x2")} for f in FILTERS}
        out["follow_baseline"] = {"x2": self.value("follow_baseline.x2")}
        return out


@dataclass
class CoupledTracker:
    """Feed the truth sample by sample: whether it counts as coupled, and the true detachment episodes."""

    critical_offset_m: float
    reattachments_s: list[float] = field(default_factory=list)
    """Device times the supervisor declared the magnets re-attached (``reattached`` adds one as it happens)."""
    episodes: list[list] = field(default_factory=list)
    """[true crossing s, last sample past the critical offset s, laser blocked at any time, deepest past the
    critical offset m] per episode: a graze of 0.05 mm and a parting of 6 cm are both detachments."""
    last_detached_s: float = -math.inf

    def reattached(self, t_s: float) -> None:
        self.reattachments_s.append(t_s)

    def step(self, t_s: float, true_offset_m: float, laser_blocked: bool) -> bool:
        """True if this sample is a coupled one (counts in ``rmse_coupled_m``)."""
        if abs(true_offset_m) >= self.critical_offset_m:
            last = self.episodes[-1][1] if self.episodes else -math.inf
            if last < t_s - COUPLED_SETTLE_S or any(last < r < t_s for r in self.reattachments_s):
                self.episodes.append([t_s, t_s, False, 0.0])
            ep = self.episodes[-1]
            ep[1] = t_s
            ep[2] = ep[2] or laser_blocked
            ep[3] = max(ep[3], abs(true_offset_m) - self.critical_offset_m)
            self.last_detached_s = t_s
        return t_s - self.last_detached_s > COUPLED_SETTLE_S


def match_detachments(episodes: list[list], detections_s: list[float], reattachments_s: list[float],
                      faults_s: list[float] = (), fault_spans_s: list[tuple[float, float]] = ()) -> dict:
    """Rows ``{true_s, detected_s, reattached_s, laser_blocked, fault_s, depth_mm}`` per episode, and the false
    detections. ``depth_mm``: how far the true offset went past the critical offset (a graze: ≤ 1 mm).

    ``fault_s``: the first fault latch in the episode's detection window (``faults_s``: device times of the
    latches), else the latch of a fault still latched at the crossing (``fault_spans_s``: (latched, left) device
    times, left inf if never), or None: a fault stops the motor, the safe outcome when the top position is not
    known."""
    used: set[int] = set()
    rows = []
    for start, end, blocked, deepest_m in episodes:
        hit = next((i for i, d in enumerate(detections_s)
                    if i not in used and start - DETECTION_EARLY_S <= d <= end + DETECTION_LATE_S), None)
        detected = None if hit is None else detections_s[hit]
        if hit is not None:
            used.add(hit)
        reattached = None if detected is None else next((r for r in reattachments_s if r >= detected), None)
        rows.append({"true_s": round(start, 6), "detected_s": None if detected is None else round(detected, 6),
                     "reattached_s": None if reattached is None else round(reattached, 6),
                     "laser_blocked": blocked,
                     "fault_s": next((round(f, 6) for f in sorted(faults_s)
                                      if start - DETECTION_EARLY_S <= f <= end + DETECTION_LATE_S),
                                     next((round(a, 6) for a, b in fault_spans_s if a <= start <= b), None)),
                     "depth_mm": round(deepest_m * 1000, 3)})
    false_s = [round(d, 6) for i, d in enumerate(detections_s) if i not in used]
    return {"detachments": rows, "false_detachments": len(false_s), "false_detections_s": false_s}
