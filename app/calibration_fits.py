"""Robust fits for ``magrehab calibrate``: a soft-L1 fit refitted on its inliers, the laser's noise model as
a Gaussian-plus-outliers mixture (EM), and where the magnets parted (readings to leave out)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

PARTING_RUN = 3
"""This many laser readings out of the coupled gate within PARTING_WINDOW_S: a parting (outliers seldom
leave the gate: they spread ±3 cm about the top magnet; a parted armrest stays out for tenths of a second)."""
PARTING_WINDOW_S = 0.3
PARTING_MARGIN_S = 2.0
"""Readings this close to a parting are left out: the force builds to the peak over ~1 s before, and the
recapture settles over ~1 s after."""
INLIER_SIGMA = 4.0
MIXTURE_ITERATIONS = 6


def fit_robust(fun: Any, x0: np.ndarray, n_params: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust fit, then a plain refit on the inliers: (solution, its σ, inlier residuals)."""
    from scipy.optimize import least_squares

    r0 = fun(x0, None)
    scale = max(1.4826 * float(np.median(np.abs(r0 - np.median(r0)))), 1e-12)
    rob = least_squares(lambda p: fun(p, None), x0, loss="soft_l1", f_scale=scale, x_scale="jac")
    r = fun(rob.x, None)
    sig = 1.4826 * float(np.median(np.abs(r)))
    mask = np.abs(r) < INLIER_SIGMA * max(sig, 1e-12)
    fit = least_squares(lambda p: fun(p, mask), rob.x, x_scale="jac")
    res = fit.fun
    dof = max(len(res) - n_params, 1)
    s2 = float(res @ res) / dof
    jtj = fit.jac.T @ fit.jac
    cov = np.linalg.pinv(jtj) * s2
    return fit.x, np.sqrt(np.maximum(np.diag(cov), 0.0)), res


def fit_mixture(fun: Any, x0: np.ndarray, n_params: int, window_m: float, bounds: Any = (-np.inf, np.inf)
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, float]]:
    """Maximum likelihood under the laser's own noise model: Gaussian readings plus a fraction of outliers
    spread evenly over the coupled gate (multipath), by EM: each reading weighs its probability of being
    Gaussian, σ and the outlier fraction are re-estimated, and ``least_squares`` refits on the weighted
    residuals. A hard cut at a few σ keeps the outliers that fall near the model at full weight and drops the
    Gaussian tail; the weights do neither. σ of the solution: the weighted Jacobian at the solution,
    ``cov = inv(JᵀWJ)·σ²``. Returns (solution, σ, weighted inlier residuals, noise figures)."""
    from scipy.optimize import least_squares

    r0 = fun(x0, None)
    scale = max(1.4826 * float(np.median(np.abs(r0 - np.median(r0)))), 1e-12)
    q = least_squares(lambda p: fun(p, None), x0, loss="soft_l1", f_scale=scale, x_scale="jac", bounds=bounds).x
    r = fun(q, None)
    sigma = max(1.4826 * float(np.median(np.abs(r))), 1e-6)
    outlier_fraction = 0.05
    density = 1.0 / (2.0 * window_m)  # outliers: even over the gate's width
    w = np.ones_like(r)
    for _ in range(MIXTURE_ITERATIONS):
        g = (1.0 - outlier_fraction) * np.exp(-0.5 * (r / sigma) ** 2) / (math.sqrt(2.0 * math.pi) * sigma)
        w = g / (g + outlier_fraction * density)
        outlier_fraction = min(max(1.0 - float(np.mean(w)), 1e-4), 0.5)
        sigma = max(math.sqrt(float(np.sum(w * r * r)) / float(np.sum(w))), 1e-6)
        sw = np.sqrt(w)
        fit = least_squares(lambda p, sw=sw: sw * fun(p, None), q, x_scale="jac", bounds=bounds)
        q = fit.x
        r = fun(q, None)
    dof = max(float(np.sum(w)) - n_params, 1.0)
    s2 = float(np.sum(w * r * r)) / dof
    cov = np.linalg.pinv(fit.jac.T @ fit.jac) * s2
    keep = w > 0.5
    return q, np.sqrt(np.maximum(np.diag(cov), 0.0)), r[keep], {"laser_sigma_m": math.sqrt(s2),
                                                                 "outlier_fraction": outlier_fraction}


JACKKNIFE_BLOCKS = 8
"""Blocks of the recording (~15 s of 2 minutes) left out in turn for the jackknife σ."""


def jackknife_sigma(fun: Any, q: np.ndarray, n_params: int, window_m: float, t_s: np.ndarray,
                    index: int, bounds: Any = (-np.inf, np.inf)) -> float:
    """σ of ``q[index]`` from refits leaving out one of JACKKNIFE_BLOCKS consecutive blocks of the readings in
    turn (delete-a-group jackknife): errors that persist over seconds (the push's, the model's near a spasm)
    are not independent from reading to reading as the Jacobian's σ takes them. On 5 mm lasers the travel's
    errors scattered ~2× that σ."""
    edges = np.quantile(t_s, np.linspace(0.0, 1.0, JACKKNIFE_BLOCKS + 1))
    block = np.clip(np.searchsorted(edges, t_s, side="right") - 1, 0, JACKKNIFE_BLOCKS - 1)
    values = []
    for b in range(JACKKNIFE_BLOCKS):
        keep = block != b

        def sub(p: np.ndarray, mask: np.ndarray | None, keep=keep) -> np.ndarray:
            r = fun(p, None)[keep]
            return r if mask is None else r[mask]

        values.append(float(fit_mixture(sub, q, n_params, window_m, bounds)[0][index]))
    v = np.array(values)
    n = len(v)
    return float(math.sqrt((n - 1) / n * float(np.sum((v - v.mean()) ** 2))))


def near_partings(t_s: np.ndarray, out_of_gate: np.ndarray, at_s: np.ndarray | None = None) -> np.ndarray:
    """Which of ``at_s`` (default: the readings' times ``t_s``) lie within PARTING_MARGIN_S of a parting:
    PARTING_RUN or more readings out of the coupled gate within PARTING_WINDOW_S of each other (a lone
    outlier is not one).

    Around a parting the offset passes the attached branch's reach (the force at the peak, the magnets
    apart, the recapture): inside the gate those readings sit farther from x1 than any force on the
    attached branch explains, and pulled Kd low (−1.6 % ± 0.6 over 30 noise draws of one session with
    a parting; −0.4 ± 0.6 without it)."""
    at = t_s if at_s is None else at_s
    bad = np.flatnonzero(out_of_gate)
    if len(bad) < PARTING_RUN:
        return np.zeros(len(at), dtype=bool)
    tb = t_s[bad]
    count = (np.searchsorted(tb, tb + PARTING_WINDOW_S, side="right")
             - np.searchsorted(tb, tb - PARTING_WINDOW_S, side="left"))
    partings = tb[count >= PARTING_RUN]
    if not len(partings):
        return np.zeros(len(at), dtype=bool)
    j = np.clip(np.searchsorted(partings, at), 1, len(partings))
    nearest = np.minimum(np.abs(at - partings[j - 1]), np.abs(at - partings[np.minimum(j, len(partings) - 1)]))
    return nearest < PARTING_MARGIN_S
