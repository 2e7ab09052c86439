"""Kd from the stuck phases (``magrehab calibrate``): while static friction holds the top magnet, the
transmitted force follows the encoder along eq. 2, with no laser noise in it."""

from __future__ import annotations

import math

import numpy as np
from magrehab.app.calibration_data import LASER_GAIN_BOUNDS, Prepared
from magrehab.contracts.config import PlatformParams
from magrehab.estimation.model import CouplingForce

STICK_MIN_SPEED_MPS = 0.002
"""Below this the force's rate (SG slope over 50 ms, ~3 N/s of noise) cannot tell K·v1 (8 N/s at 2 mm/s)."""
STICK_WINDOWS = (0.3, 0.25, 0.2, 0.2)
"""A sample is stuck while its force rate is within this fraction of K·v1 (the fit's K: the window narrows
as the fit converges). Where the top slips, the rate is the push's and the slip's, seldom K·v1 for long."""
STICK_START_WINDOW = 0.15
STICK_GAP = 2
"""Up to this many samples outside the window inside a run are bridged: the force rate's noise (±0.2-0.3 of
K·v1 at 3 mm/s) broke 50-200 ms phases into pieces shorter than STICK_MIN_RUN."""
STICK_GRID = np.exp(np.linspace(math.log(0.5), math.log(2.0), 29))
"""Gains tried for the start (the laser's estimate weighs in): the one with the most stuck samples."""
STICK_MIN_RUN = 8
"""Samples in a stuck run (40 ms), after STICK_TRIM at each end (where stick and slip meet)."""
STICK_TRIM = 2
STICK_MIN_SPAN_M = 1e-4
"""x1 must travel this much over a run (3 counts): the slope is over x1."""
STICK_MIN_RUNS = 3
STICK_COMBINED_MIN_RUNS = 2
"""Fewer phases than STICK_MIN_RUNS give k only together with the laser's (app/calibrate.py), at least this many."""
STICK_FORCE_FRACTION = 0.6
STICK_OUTLIER_FRACTION = 0.25
STICK_MIN_REL_SIGMA = 0.01
"""No phase knows k better than this (the coupling's shape, a1's smoothing): one long slip mistaken for a
phase, at 0.24 × with σ 0.003, outweighed ten phases at 0.85 ×."""
STICK_LASER_AGREEMENT_SIGMA = 4.0
"""The stuck phases' gain must agree with the laser's within this many combined σ, or Kd is refused: a
phase picked up where the magnets parted unseen (a spasm under a laser block) read 0.18 × for 0.85 ×."""


def fit_stuck(preps: list[Prepared], params: PlatformParams, scale: float, laser_gain: float,
               laser_sigma: float, min_runs: int = STICK_MIN_RUNS) -> tuple[float, float, int]:
    """Kd from the phases where static friction holds the top magnet (eq. 3 at v2 = 0): x2 is then fixed,
    so the transmitted force (eq. 6's balance, ``f_motor − m1·a1 − b1·v1``) follows the encoder exactly along
    eq. 2: ``F = k·F_file(s·x1 − c)``, one ``c`` per phase, whatever the hand and friction do. A stuck phase
    is found from what is recorded: the force's rate equals the coupling's slope times v1 (the top at rest).
    It comes at every reversal and whenever the push holds the armrest against a slow stroke: 5-30 phases of
    40-700 ms in 2 minutes, each giving k to a few %, from the 0.1 N force read-out, not the mm laser.

    Returns (k relative to the file's, its σ, phases). Phases more than STICK_OUTLIER_FRACTION from the
    median are left out; the rest weigh by their σ (at least STICK_MIN_REL_SIGMA), and the result's σ takes
    their scatter (Birge ratio ≥ 1)."""
    from scipy.optimize import least_squares
    from scipy.signal import savgol_filter

    coupling = CouplingForce.from_params(params)
    d_grid = np.linspace(-coupling.peak_offset_m, coupling.peak_offset_m, 4001)
    f_grid = np.array([coupling.force(float(d)) for d in d_grid])
    slope_grid = np.gradient(f_grid, d_grid)
    m1, b1 = params.mass.bottom_kg, params.friction.bottom_viscous_ns_per_m
    data = []
    for p in preps:
        dt = float(np.median(np.diff(p.t)))
        ftr = p.force_raw - m1 * p.a1 - b1 * p.v1
        win = max(5, round(0.05 / dt) | 1)
        data.append((p, ftr, savgol_filter(ftr, win, 1, deriv=1, delta=dt)))

    def runs_for(k: float, window: float) -> list[tuple[int, int, int]]:
        out = []
        for n, (p, ftr, fdot) in enumerate(data):
            slope = k * np.interp(np.interp(ftr / k, f_grid, d_grid), d_grid, slope_grid)
            rate = slope * p.v1 * scale
            ok = ((np.abs(p.v1) > STICK_MIN_SPEED_MPS) & (np.abs(fdot - rate) < window * np.abs(rate))
                  & (np.abs(ftr) < STICK_FORCE_FRACTION * k * coupling.peak_force_n))
            if p.parted is not None:
                ok &= ~p.parted
            idx = np.flatnonzero(ok)
            if len(idx) < 2:
                continue
            split = np.diff(idx) > 1 + STICK_GAP
            starts, ends = idx[np.r_[True, split]], idx[np.r_[split, True]]
            for a, b in zip(starts + STICK_TRIM, ends - STICK_TRIM, strict=True):
                if b - a + 1 >= STICK_MIN_RUN and np.ptp(p.x1[a:b + 1]) > STICK_MIN_SPAN_M:
                    out.append((n, int(a), int(b)))
        return out

    prior = max(laser_sigma, 0.1)
    score = [sum(b - a + 1 for _, a, b in runs_for(float(g), STICK_START_WINDOW))
             * math.exp(-0.5 * ((g - laser_gain) / prior) ** 2) for g in STICK_GRID]
    k = float(STICK_GRID[int(np.argmax(score))])
    gains: list[tuple[float, float]] = []
    for window in STICK_WINDOWS:
        runs = runs_for(k, window)
        gains = []
        for n, a, b in runs:
            p, ftr, _ = data[n]
            x, f = scale * p.x1[a:b + 1], ftr[a:b + 1]
            c0 = float(np.mean(x - np.interp(f / k, f_grid, d_grid)))

            def res(q: np.ndarray, x=x, f=f) -> np.ndarray:
                return q[0] * np.interp(x - q[1], d_grid, f_grid) - f

            fit = least_squares(res, np.array([k, c0]), loss="soft_l1", f_scale=0.3, x_scale="jac")
            dof = max(len(f) - 2, 1)
            cov = np.linalg.pinv(fit.jac.T @ fit.jac) * float(fit.fun @ fit.fun) / dof
            sd = math.sqrt(max(float(cov[0, 0]), 0.0))
            if fit.x[0] > 0 and sd > 0:
                gains.append((float(fit.x[0]), sd))
        if len(gains) < min_runs:
            return k, math.inf, len(gains)
        g = np.array(gains)
        g[:, 1] = np.maximum(g[:, 1], STICK_MIN_REL_SIGMA * g[:, 0])
        med = float(np.median(g[:, 0]))
        keep = np.abs(g[:, 0] / med - 1.0) < STICK_OUTLIER_FRACTION
        if keep.sum() < min_runs:
            return k, math.inf, int(keep.sum())
        g = g[keep]
        w = 1.0 / g[:, 1] ** 2
        k = min(max(float(np.sum(w * g[:, 0]) / np.sum(w)), LASER_GAIN_BOUNDS[0]), LASER_GAIN_BOUNDS[1])
    chi2 = float(np.sum(w * (g[:, 0] - k) ** 2)) / max(len(g) - 1, 1)
    return k, math.sqrt(1.0 / float(np.sum(w))) * max(1.0, math.sqrt(chi2)), len(g)
