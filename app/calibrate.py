"""``magrehab calibrate``: identify the platform's parameters from recorded sessions (a fit of eqs 1–8).

Only what a real platform records is used: the encoder's counts (x1 at the platform file's scale), the laser's
range while valid (x2), the motor's force reading; never a simulator's truth entities.

**Travel per revolution, laser lag and noise: laser against encoder** (eqs 1–2 and 6), every new valid laser
reading while coupled: ``x2_laser = s·x1_enc − D(F/k) − τ·v1``, with F the transmitted force of the bottom
magnet's balance (eq. 6: ``f_motor − m1·a1 − b1·v1``; v1, a1 from the encoder by a Savitzky–Golay filter),
D(·) the inverse of eq. 2 on its attached branch, k the coupling gain relative to the file's (Kd enters eq. 2
as a factor), τ the laser's lag; the mount is the file's ``laser.position_m``. Maximum likelihood under the
laser's own noise model (least_squares, EM weights: Gaussian readings plus outliers even over the coupled
gate; σ and the fraction estimated, reported as comments: REPORTED_ONLY_KEYS). σ from the weighted
Jacobian. Readings within 2 s of a parting (a run of readings out of the gate) and above 0.8 of the fitted
peak are left out: inside the gate they sit farther from x1 than the attached branch explains, and pulled k
low. s is known to ~0.01 %. k from the offsets is information-poor: F/K ≈ 0.2–0.6 mm against 2–5 mm per
reading gives σ(k) 4–15 % at 2 mm and 10–45 % at 5 mm from 2 minutes; it is the start and the fallback.

**Kd: the stuck phases** (``_fit_stuck``). While static friction (eq. 3 at v2 = 0) holds the top magnet, x2
is fixed and the transmitted force follows the encoder along eq. 2, ``F = k·F_file(s·x1 − c)``, whatever the
hand and friction do: at reversals and whenever the push holds the armrest against a slow stroke. A phase is
found from the samples (the force's rate equals the coupling's slope times v1; none within 2 s of a parting)
and each (40–700 ms) gives k to a few % from the 0.1 N force read-out. No laser noise enters, so 5 mm lasers
with 10 % outliers do as well as 2 mm ones. Kd is written when ≥ 3 phases give σ ≤ 5 % and agree with the
laser's k (4 σ); else the laser's k at σ ≤ 5 %; else refused. Unseen sessions of protocols/calibration.toml
(write_mismatch_family seeds 7301, 5519, 8803; kd, laser, combo, travel, mass, friction, hand; 48): Kd
written in 38, all within 10 % (−7.9 to +2.0 %, mean −1.5 %), refused in 10 (0–4 phases: a light hand's
low static friction under a strong push, or a spasm under a laser block latching a fault at ~23 s);
travel within 0.05 %; `evaluate` of each with the calibration: coupled x2 ≤ 0.15 mm in 45 (above: two
with Kd refused, and one at 0.42 mm that is 0.45 without it). A light hand's stuck phases are short: more
reversals (4 mm at 3 RPM) did not give more. On a real platform a compliant belt between motor and slider
would add in series.

**Friction level** (eq. 3 with eq. 7's top-magnet balance), per recording, every sample while moving:
``F − m_top·a1 = f·friction(v1) + b·v1 + c``; ``f`` scales ``friction.top_kinetic_coeff`` and
``top_static_coeff`` together (below the Stribeck velocity they cannot be told apart; the file's hand load
stands for the participant's), ``b`` takes the arm's damping. Reported only when known to 15 % from a
recording with the participant relaxed. On the non-stop 5-34 RPM protocol a simulated relaxed participant
read 9.6 % high (1 % on the former 10-30 RPM one with dwells): not understood yet.

**Not identified: the masses.** In a stuck phase m2 does not enter, and m1·a1 (≤ 0.1 N at the patients'
0.2 m/s², constant over a phase) trades with the phase's own c; while moving, a push of a few N hides the
0.36 N of inertia, and relaxed the top magnet's stick-slip at the ramps leaves more than that unexplained
(M came out 9–28 % low). The file's masses are kept and the text output says so.

k is read as a stiffness: a plate other than the file's ``magnet.separation_m`` changes the stiffness and the
peak differently (d × 0.9: stiffness × 1.42, peak × 1.26), which a Kd cannot hold. Measure the plate first.

A recording that cannot be calibrated from is refused in one line (UserInputError → exit 2): no laser, too
little motion, too few coupled readings. A parameter the recordings do not excite (no force read-out, too
few stuck phases and the laser's k above 5 %, the two disagreeing) is refused in one line on stderr and not
written; the rest stands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from magrehab.contracts.config import PlatformParams
from magrehab.contracts.errors import UserInputError
from magrehab.estimation.model import CouplingForce

MIN_LASER_READINGS = 300
"""Fewer new valid laser readings than this (~9 s at 33 Hz) cannot fit scale, offset, lag and gain."""
MIN_TRAVEL_M = 0.1
"""The encoder must span this much rail: the travel per revolution is a slope over x1."""
MIN_FORCE_SPREAD_N = 1.0
"""Standard deviation of the transmitted force below this: the coupling's gain is not excited."""
COUPLED_GATE_M = 0.03
"""A laser reading farther than this from the encoder's x1 is a detachment, not coupling. Outliers closer are
left to the robust fit and its inlier cut, which are symmetric about the model: a tight gate about x1 (1 cm)
kept more outliers on the x1 side of an offset top magnet, shrank the offsets and put Kd +5–10 % high."""
FORCE_FRACTION = 0.8
"""Readings whose transmitted force exceeds this fraction of the fitted peak are left out (near parting)."""
FORCE_CUT_ITERATIONS = 3
LASER_GAIN_BOUNDS = (0.4, 2.5)
"""The laser fit's coupling gain stays within these × the file's (the scenarios' ±50 %, a plate's × 1.42)."""
PARTING_RUN = 3
"""This many laser readings out of the coupled gate within PARTING_WINDOW_S: a parting (outliers seldom
leave the gate: they spread ±3 cm about the top magnet; a parted armrest stays out for tenths of a second)."""
PARTING_WINDOW_S = 0.3
PARTING_MARGIN_S = 2.0
"""Readings this close to a parting are left out: the force builds to the peak over ~1 s before, and the
recapture settles over ~1 s after."""
SMOOTH_S = 0.1
"""Savitzky–Golay window for x1's velocity/acceleration and the force (long enough for 37 µm counts)."""
MOVING_MPS = 0.005
INLIER_SIGMA = 4.0
MIXTURE_ITERATIONS = 6
KD_MAX_REL_SIGMA = 0.05
"""Kd known to less than this relative standard error, or it is not written: within 10 % at 2 σ."""


@dataclass
class CalibrationInput:
    """One recording's sample columns (``messages.Sample`` field names) and where it came from."""

    name: str
    samples: dict[str, np.ndarray]


@dataclass
class Estimate:
    value: float
    uncertainty: float
    nominal: float


@dataclass
class CalibrationResult:
    parameters: dict[str, Estimate] = field(default_factory=dict)
    residual_rms_m: float = 0.0
    laser_readings: int = 0
    refused: list[str] = field(default_factory=list)
    """One line per parameter the recordings do not excite (not written; the CLI prints them on stderr)."""
    extra: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        """``--json``: exactly ``{"parameters": {"<section>.<key>": {value, uncertainty, nominal}}, "residual_rms_m"}``
        (the platform file's keys; what was not identified is not there: the text output says why)."""
        return {"parameters": {k: {"value": e.value, "uncertainty": e.uncertainty, "nominal": e.nominal}
                               for k, e in self.parameters.items()},
                "residual_rms_m": self.residual_rms_m}


def read_calibration_inputs(paths: list[Path]) -> list[CalibrationInput]:
    """The samples of each recording (a bad or foreign file: one UserInputError line)."""
    from magrehab.viz.recordings import check_rrd_header, read_recording

    out = []
    for p in paths:
        if not p.is_file():
            raise UserInputError(f"{p}: recording not found")
        check_rrd_header(p)
        try:
            rec = read_recording(p, kinds=("sample",))
        except UserInputError:
            raise
        except Exception as e:  # a corrupt file: one line, never a traceback
            raise UserInputError(f"{p}: cannot read recording: {e}") from None
        out.append(CalibrationInput(str(p), rec.samples))
    return out


def _savgol(y: np.ndarray, dt: float, deriv: int) -> np.ndarray:
    from scipy.signal import savgol_filter

    win = max(5, round(SMOOTH_S / dt) | 1)
    return savgol_filter(y, win, 2, deriv=deriv, delta=dt, mode="interp")


@dataclass
class _Prepared:
    t: np.ndarray
    x1: np.ndarray
    v1: np.ndarray
    a1: np.ndarray
    force: np.ndarray
    force_raw: np.ndarray
    laser_idx: np.ndarray
    x2_laser: np.ndarray
    parted: np.ndarray | None = None
    """Samples near a parting (set by the laser fit): no stuck phase is looked for there."""


def _prepare(inp: CalibrationInput, params: PlatformParams) -> _Prepared:
    s = inp.samples
    need = ("device_time_us", "encoder_counts", "laser_range_m", "laser_valid", "laser_seq", "motor_force_n")
    missing = [k for k in need if k not in s]
    if missing or len(s.get("seq", ())) < 50:
        raise UserInputError(f"{inp.name}: no device samples to calibrate from (a session recording is needed)")
    t = s["device_time_us"].astype(float) * 1e-6
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        raise UserInputError(f"{inp.name}: sample times do not increase")
    x1 = (s["encoder_counts"].astype(float) + 0.5) * params.encoder_m_per_count
    if float(np.ptp(x1)) < MIN_TRAVEL_M:
        raise UserInputError(f"{inp.name}: the bottom magnet moved {np.ptp(x1) * 100:.1f} cm, at least "
                             f"{MIN_TRAVEL_M * 100:.0f} cm is needed (run protocols/calibration.toml)")
    v1, a1 = _savgol(x1, dt, 1), _savgol(x1, dt, 2)
    force = _savgol(s["motor_force_n"].astype(float), dt, 0)
    seq = s["laser_seq"].astype(np.int64)
    new = np.r_[True, np.diff(seq) != 0] & s["laser_valid"].astype(bool)
    idx = np.flatnonzero(new)
    x2 = params.laser.position_m + s["laser_range_m"].astype(float)[idx]
    return _Prepared(t, x1, v1, a1, force, s["motor_force_n"].astype(float), idx, x2)


def _fit(fun: Any, x0: np.ndarray, n_params: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def _fit_mixture(fun: Any, x0: np.ndarray, n_params: int, window_m: float, bounds: Any = (-np.inf, np.inf)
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


def _near_partings(t_s: np.ndarray, out_of_gate: np.ndarray, at_s: np.ndarray | None = None) -> np.ndarray:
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


def calibrate(inputs: list[CalibrationInput], params: PlatformParams) -> CalibrationResult:
    """Identify Kd and the travel per revolution from recordings made with the laser."""
    if not inputs:
        raise UserInputError("calibrate: no recordings given")
    preps = [_prepare(i, params) for i in inputs]
    for inp, p in zip(inputs, preps, strict=True):
        if len(p.laser_idx) < MIN_LASER_READINGS:
            raise UserInputError(f"{inp.name}: {len(p.laser_idx)} valid laser readings, at least "
                                 f"{MIN_LASER_READINGS} needed: travel per revolution and Kd need the laser")
    m, fr = params.mass, params.friction
    m1, b1 = m.bottom_kg, fr.bottom_viscous_ns_per_m
    coupling = CouplingForce.from_params(params)
    result = CalibrationResult()

    moving = np.concatenate([np.abs(p.v1) > MOVING_MPS for p in preps])
    if moving.sum() < 200:
        raise UserInputError(f"{inputs[0].name}: too little motion to calibrate (run protocols/calibration.toml)")

    # --- 2. laser against encoder through the coupling: travel per rev, coupling gain -------------------------
    d_grid = np.linspace(-coupling.peak_offset_m, coupling.peak_offset_m, 2001)
    f_grid = np.array([coupling.force(float(d)) for d in d_grid])
    x1l, v1l, fl, x2l = [], [], [], []
    parted_s = 0.0
    for p in preps:
        i = p.laser_idx
        ftr = p.force[i] - m1 * p.a1[i] - b1 * p.v1[i]
        near = np.abs(p.x2_laser - p.x1[i]) < COUPLED_GATE_M
        keep = near & ~_near_partings(p.t[i], ~near)
        p.parted = _near_partings(p.t[i], ~near, p.t)  # the samples too, for the stuck phases
        parted_s += float(np.sum(near & ~keep)) / params.laser.rate_hz
        x1l.append(p.x1[i][keep])
        v1l.append(p.v1[i][keep])
        fl.append(ftr[keep])
        x2l.append(p.x2_laser[keep])
    x1a, v1a, fa, x2a = (np.concatenate(z) for z in (x1l, v1l, fl, x2l))

    def offset(force_n: np.ndarray, gain: float) -> np.ndarray:
        return np.interp(force_n / gain, f_grid, d_grid)

    # Near the peak the attached branch is steep and a parting begins: readings above FORCE_FRACTION of the
    # peak are left out, the peak being the fitted coupling's (the file's first, then the fit's: a 0.7 × Kd
    # platform's peak is 0.7 × the file's, and its readings at 0.8-1.0 of the true peak are partings).
    gain = 1.0
    for _ in range(FORCE_CUT_ITERATIONS):
        ok = np.abs(fa) < FORCE_FRACTION * gain * coupling.peak_force_n
        x1c, v1c, fc, x2c = x1a[ok], v1a[ok], fa[ok], x2a[ok]
        if len(x2c) < MIN_LASER_READINGS:
            raise UserInputError(f"{inputs[0].name}: {len(x2c)} laser readings while coupled, at least "
                                 f"{MIN_LASER_READINGS} needed")

        def laser_res(q2: np.ndarray, mask: np.ndarray | None, x1c=x1c, v1c=v1c, fc=fc, x2c=x2c) -> np.ndarray:
            s, k, tau = q2
            r = s * x1c - offset(fc, k) - tau * v1c - x2c
            return r if mask is None else r[mask]

        lo, hi = LASER_GAIN_BOUNDS
        q2, q2s, res, noise = _fit_mixture(laser_res, np.array([1.0, gain, 0.0]), 3, COUPLED_GATE_M,
                                           ([0.9, lo, -1.0], [1.1, hi, 1.0]))
        if abs(q2[1] / gain - 1.0) < 0.02:
            break
        gain = float(q2[1])
    travel = params.drive.travel_per_rev_m
    kd = params.magnet.energy_constant_n_per_m2
    stuck = _fit_stuck(preps, params, float(q2[0]), float(q2[1]), float(q2s[1]))
    result.extra["stuck_runs"] = stuck[2]
    result.extra["laser_gain"] = {"value": float(q2[1]), "uncertainty": float(q2s[1])}
    disagree = abs(stuck[0] - q2[1]) > STICK_LASER_AGREEMENT_SIGMA * math.hypot(stuck[1], q2s[1])
    if stuck[2] >= STICK_MIN_RUNS and stuck[1] / stuck[0] < KD_MAX_REL_SIGMA and disagree:
        result.refused.append(
            f"{inputs[0].name}: Kd from the stuck phases ({stuck[0]:.3g} ± {stuck[1]:.2g} × the file's) and from "
            f"the laser ({q2[1]:.3g} ± {q2s[1]:.2g}) disagree: not written; run protocols/calibration.toml again")
    elif stuck[2] >= STICK_MIN_RUNS and stuck[1] / stuck[0] < KD_MAX_REL_SIGMA:
        result.parameters["magnet.energy_constant_n_per_m2"] = Estimate(stuck[0] * kd, stuck[1] * kd, kd)
        # The laser's scale and lag again, the gain held at the stuck phases' (the laser's own trades with
        # the scale: a 5 mm laser's wandered to 4.5 ± 6.8 and put the travel 0.04 % off, x2 0.19 mm).
        k_stuck = float(stuck[0])

        def fixed_res(q: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
            return laser_res(np.array([q[0], k_stuck, q[1]]), mask)

        qf, qfs, res, noise = _fit_mixture(fixed_res, np.array([q2[0], q2[2]]), 2, COUPLED_GATE_M)
        q2, q2s = np.array([qf[0], k_stuck, qf[1]]), np.array([qfs[0], stuck[1], qfs[1]])
    elif float(np.std(fc)) < MIN_FORCE_SPREAD_N:  # the others stand: travel and laser noise need no force
        result.refused.append(f"{inputs[0].name}: transmitted force spread {np.std(fc):.2f} N and {stuck[2]} "
                              f"stuck phases, at least {MIN_FORCE_SPREAD_N} N or {STICK_MIN_RUNS} are needed to "
                              "identify Kd: not written (run protocols/calibration.toml)")
    elif q2s[1] / q2[1] < KD_MAX_REL_SIGMA:
        result.parameters["magnet.energy_constant_n_per_m2"] = Estimate(float(q2[1] * kd), float(q2s[1] * kd), kd)
    else:
        result.refused.append(
            f"{inputs[0].name}: the coupling strength Kd is not excited ({stuck[2]} stuck phases"
            f"{f' giving {stuck[0]:.3g} ± {stuck[1]:.2g}' if math.isfinite(stuck[1]) else ''}, at least "
            f"{STICK_MIN_RUNS}; laser gain {q2[1]:.3g} ± {q2s[1]:.2g} × the file's; σ ≤ {KD_MAX_REL_SIGMA:.0%} "
            "needed): not written; run protocols/calibration.toml again (its reversals)")
    result.parameters["drive.travel_per_rev_m"] = Estimate(float(q2[0] * travel), float(q2s[0] * travel), travel)
    _laser_noise(params, noise, float(len(x2c)), result)
    _fit_friction(preps, params, result)
    result.residual_rms_m = float(math.sqrt(float(res @ res) / len(res)))
    result.laser_readings = len(res)
    result.extra.update({"laser_lag_s": float(q2[2]), "parted_s": parted_s, **noise})
    return result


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
STICK_FORCE_FRACTION = 0.6
STICK_OUTLIER_FRACTION = 0.25
STICK_MIN_REL_SIGMA = 0.01
"""No phase knows k better than this (the coupling's shape, a1's smoothing): one long slip mistaken for a
phase, at 0.24 × with σ 0.003, outweighed ten phases at 0.85 ×."""
STICK_LASER_AGREEMENT_SIGMA = 4.0
"""The stuck phases' gain must agree with the laser's within this many combined σ, or Kd is refused: a
phase picked up where the magnets parted unseen (a spasm under a laser block) read 0.18 × for 0.85 ×."""


def _fit_stuck(preps: list[_Prepared], params: PlatformParams, scale: float, laser_gain: float,
               laser_sigma: float) -> tuple[float, float, int]:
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
        if len(gains) < STICK_MIN_RUNS:
            return k, math.inf, len(gains)
        g = np.array(gains)
        g[:, 1] = np.maximum(g[:, 1], STICK_MIN_REL_SIGMA * g[:, 0])
        med = float(np.median(g[:, 0]))
        keep = np.abs(g[:, 0] / med - 1.0) < STICK_OUTLIER_FRACTION
        if keep.sum() < STICK_MIN_RUNS:
            return k, math.inf, int(keep.sum())
        g = g[keep]
        w = 1.0 / g[:, 1] ** 2
        k = min(max(float(np.sum(w * g[:, 0]) / np.sum(w)), LASER_GAIN_BOUNDS[0]), LASER_GAIN_BOUNDS[1])
    chi2 = float(np.sum(w * (g[:, 0] - k) ** 2)) / max(len(g) - 1, 1)
    return k, math.sqrt(1.0 / float(np.sum(w))) * max(1.0, math.sqrt(chi2)), len(g)



def _laser_noise(params: PlatformParams, noise: dict[str, float], readings: float, result: CalibrationResult) -> None:
    """The laser's own noise model, as the fit found it: what the estimator should weigh a reading by.

    σ includes what the model leaves unexplained (mm rounding, the force's smoothing), which is what a
    reading's error about the model is. The outlier fraction is of readings within the coupled gate.
    """
    lz = params.laser
    sigma, frac = noise["laser_sigma_m"], noise["outlier_fraction"]
    n = max(readings, 1.0)
    result.parameters["laser.noise_m"] = Estimate(sigma, sigma / math.sqrt(2.0 * n), lz.noise_m)
    result.parameters["laser.outlier_probability"] = Estimate(frac, math.sqrt(frac * (1.0 - frac) / n),
                                                              lz.outlier_probability)


FRICTION_CORRELATION_S = 5.0
"""How long a participant's push stays correlated with itself (components down to 0.1 Hz; strokes last
6-20 s): the friction level's σ counts the samples as independent only this far apart."""
FRICTION_RELAXED_RMS_N = 1.0
"""Friction comes only from recordings whose force the friction model explains to this RMS (a relaxed
participant): a pushing session's level is biased by whatever part of the push followed the strokes (3 N
of push leaves ~3 N RMS; a relaxed session 0.04 N)."""
FRICTION_MAX_REL_SIGMA = 0.15
"""The friction level is reported (and written) only when known to this relative standard error."""


def _fit_friction(preps: list[_Prepared], params: PlatformParams, result: CalibrationResult) -> None:
    """Eq. 3's level from the top magnet's balance: ``F − m_top·a1 = f·friction(v1) + b·v1 + c`` while moving.

    ``f`` scales the file's Coulomb and Stribeck terms together (at the protocol's speeds, below the Stribeck
    velocity, they cannot be told apart); ``b`` takes the arm's damping, ``c`` a steady push. A participant's
    voluntary push is noise here: with one, ``f`` is seldom known well enough and is then not reported.
    """
    from magrehab.estimation.model import StribeckFriction

    m, fr = params.mass, params.friction
    m_top = m.top_carriage_kg + m.nominal_hand_load_kg
    top = StribeckFriction.for_top(params, m.nominal_hand_load_kg)
    levels = []
    for p in preps:  # one fit per recording, combined by inverse variance (a pushing participant's is noisy)
        ftr = p.force - m.bottom_kg * p.a1 - fr.bottom_viscous_ns_per_m * p.v1
        keep = np.abs(p.v1) > MOVING_MPS
        y, v = (ftr - m_top * p.a1)[keep], p.v1[keep]
        r = np.abs(v) / top.stribeck_velocity_mps
        basis = (top.kinetic_n + (top.static_n - top.kinetic_n) * np.exp(-r * r)) * np.tanh(v / MOVING_MPS)

        def res(q: np.ndarray, mask: np.ndarray | None, basis=basis, v=v, y=y) -> np.ndarray:
            e = q[0] * basis + q[1] * v + q[2] - y
            return e if mask is None else e[mask]

        q, qs, e = _fit(res, np.array([1.0, 0.0, 0.0]), 3)
        # A slow push's residuals are correlated: the Jacobian's σ assumes independent samples.
        dt = float(np.median(np.diff(p.t)))
        rms = float(np.sqrt(np.mean(e * e))) if len(e) else math.inf
        levels.append((float(q[0]), float(qs[0]) * math.sqrt(max(1.0, FRICTION_CORRELATION_S / dt)), rms))
    relaxed = [lv for lv in levels if lv[2] < FRICTION_RELAXED_RMS_N]
    w = np.array([1.0 / max(sd, 1e-12) ** 2 for _, sd, _ in relaxed or levels])
    q = [float(np.sum(w * np.array([lv for lv, _, _ in relaxed or levels])) / np.sum(w))]
    qs = [float(1.0 / math.sqrt(float(np.sum(w))))]
    result.extra["friction_level"] = {"value": float(q[0]), "uncertainty": float(qs[0])}
    if relaxed and q[0] > 0 and qs[0] / q[0] < FRICTION_MAX_REL_SIGMA:
        for key in ("top_kinetic_coeff", "top_static_coeff"):
            nominal = getattr(fr, key)
            result.parameters[f"friction.{key}"] = Estimate(float(q[0] * nominal), float(qs[0] * nominal), nominal)


# Parameters written to the overrides file: those a calibration may change in what magrehab believes.
WRITTEN_KEYS = ("drive.travel_per_rev_m", "magnet.energy_constant_n_per_m2", "friction.top_kinetic_coeff",
                "friction.top_static_coeff")
REPORTED_ONLY_KEYS = ("laser.noise_m", "laser.outlier_probability")
"""Identified and written as comments, not applied: believing a 3.5–5 mm laser's own σ gave coupled x2 0.054–
0.078 mm against 0.042–0.043 with the file's 2 mm on spasm scenarios (the filter follows a spasm's offset
slower), and no better on quiet ones."""


def write_overrides(result: CalibrationResult, out: Path) -> None:
    """FILE.toml: platform-file keys with the identified values (see contracts/calibration.py)."""
    by_section: dict[str, list[str]] = {}
    for key in WRITTEN_KEYS:
        if key in result.parameters:
            sec, name = key.split(".", 1)
            e = result.parameters[key]
            by_section.setdefault(sec, []).append(f"{name} = {e.value!r}  # ± {e.uncertainty:.3g}, file {e.nominal!r}")
    text = "# magrehab calibrate: overrides of platform-file keys (use with --calibration)\n"
    for sec, lines in by_section.items():
        text += f"\n[{sec}]\n" + "\n".join(lines) + "\n"
    seen = [k for k in REPORTED_ONLY_KEYS if k in result.parameters]
    if seen:
        text += "\n# identified, not applied (app/calibrate.py REPORTED_ONLY_KEYS):\n" + "".join(
            f"# {k} = {result.parameters[k].value!r}  # ± {result.parameters[k].uncertainty:.3g}\n" for k in seen)
    try:
        out.write_text(text)
    except OSError as e:
        raise UserInputError(f"{out}: cannot write calibration: {e.strerror}") from None


def render_text(result: CalibrationResult) -> None:
    for key, e in result.parameters.items():
        print(f"{key:36s} {e.value:12.6g} ± {e.uncertainty:.3g}   (file {e.nominal:g})")
    print(f"laser residual RMS {result.residual_rms_m * 1e3:.3f} mm over {result.laser_readings} readings, "
          f"laser lag {result.extra.get('laser_lag_s', 0.0) * 1e3:.1f} ms")
    lv = result.extra.get("friction_level")
    if lv and "friction.top_kinetic_coeff" not in result.parameters:
        print(f"friction not identified: level {lv['value']:.2f} ± {lv['uncertainty']:.2f} × the file's "
              "(a recording with the participant relaxed is needed: protocols/calibration.toml)")
    print("masses not identified: at the patient acceleration limit their inertia is below the force read-out's "
          "and the friction's uncertainty (the file's values are kept)")
