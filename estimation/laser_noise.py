"""The laser's noise as it is, learned online from the coupled filter's laser innovations (pure).

The platform file's ``laser.noise_m`` is one sensor's figure; a real one (another unit, a duller armrest,
more ambient light) may be noisier, up to 5 mm with 10 % outliers in the mismatch sweep. Near the peak
force the coupled model barely constrains the offset, and noise alone can take the estimated offset past
the critical one while the coupling holds; a 5 mm laser cannot then tell that from a parting (the critical
offset is 3.5 mm), and the sensor-based filter's free top magnet followed its noise (±18 mm). Knowing the
laser is that noisy, the estimator lets the force decide (``DualEstimator._recapture``).

While coupled, a laser innovation is the reading's noise plus the filter's own x2 error: E[y²] = P22 + σ².
The median of |y| is robust to the outliers (a tenth of them moves it by ~13 %, upward) and to a short run
of a parting's innovations; a stochastic quantile tracker follows it with one multiply per reading (up by
``step`` when |y| is above it, down when below: it settles where half are above). σ is then median/0.674
with the filter's P22 taken out, never below the file's value and never above ``max_factor`` times it.
It is not used to weigh the readings: fused at its own σ, a 3.5-5 mm laser's readings moved the recoveries
after a parting (three more faults latched in the sweep), as app/calibrate.py found for coupled x2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# The median of |y| for y ~ N(0, s²) is this times s.
HALF_NORMAL_MEDIAN = 0.6744897501960817


@dataclass(frozen=True)
class LaserNoiseTuning:
    enabled: bool = True
    # Relative step of the median tracker per reading: ~160 readings (5 s at the laser's 33 Hz) to go from
    # 2 to 5 mm, and a ~10 % jitter once settled (√step of the median, roughly).
    step: float = 0.01
    # Bound: beyond 5× the file's value the laser is broken, not noisy (its health gate takes over).
    max_factor: float = 5.0


class LaserNoiseTracker:
    """``on_innovation(y, p22)`` per valid reading while coupled; ``sigma_m`` is the noise to fuse it with."""

    def __init__(self, nominal_sigma_m: float, tuning: LaserNoiseTuning | None = None) -> None:
        self.tuning = tuning or LaserNoiseTuning()
        self.nominal_sigma_m = nominal_sigma_m
        self.median_abs_m = HALF_NORMAL_MEDIAN * nominal_sigma_m
        self.sigma_m = nominal_sigma_m
        self._up = 1.0 + self.tuning.step

    def on_innovation(self, innovation_m: float, prior_var_m2: float) -> None:
        t = self.tuning
        if not t.enabled:
            return
        if abs(innovation_m) > self.median_abs_m:
            self.median_abs_m *= self._up
        else:
            self.median_abs_m /= self._up
        lo = HALF_NORMAL_MEDIAN * self.nominal_sigma_m
        self.median_abs_m = min(t.max_factor * lo, max(0.5 * lo, self.median_abs_m))
        seen = self.median_abs_m / HALF_NORMAL_MEDIAN
        sigma = math.sqrt(max(seen * seen - prior_var_m2, 0.0))
        self.sigma_m = min(t.max_factor * self.nominal_sigma_m, max(self.nominal_sigma_m, sigma))

    @property
    def var_m2(self) -> float:
        return self.sigma_m * self.sigma_m
