"""LaserNoiseTracker: learns a noisier laser than the file's from innovations, robust to outliers."""

import numpy as np
from magrehab.estimation.laser_noise import LaserNoiseTracker


def _feed(tracker: LaserNoiseTracker, sigma_m: float, outliers: float, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(n):
        y = rng.normal(0.0, sigma_m)
        if rng.uniform() < outliers:
            y += rng.uniform(-0.03, 0.03)
        tracker.on_innovation(y, (0.2e-3) ** 2)


def test_learns_a_5mm_laser_with_outliers_from_a_2mm_file():
    t = LaserNoiseTracker(0.002)
    _feed(t, 0.005, 0.10, 2000, seed=1)
    assert 0.0045 < t.sigma_m < 0.0065  # the outliers bias it up by ~13 %, not more


def test_a_laser_as_the_file_says_stays_below_the_noisy_threshold():
    t = LaserNoiseTracker(0.002)
    seen = []
    for seed in range(3):
        _feed(t, 0.002, 0.03, 1000, seed=seed)
        seen.append(t.sigma_m)
    assert min(seen) >= 0.002  # never below the file's
    assert max(seen) < 1.5 * 0.002  # EstimatorTuning.noisy_laser_factor


def test_bounded_by_max_factor():
    t = LaserNoiseTracker(0.002)
    _feed(t, 0.5, 0.0, 3000, seed=2)
    assert t.sigma_m <= 5.0 * 0.002 + 1e-12
