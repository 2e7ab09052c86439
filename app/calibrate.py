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
Jacobian, or the jackknife over 8 blocks of the recording when larger. The scale is shrunk towards the file's,
d·max(0, 1 − σ²/d²) (within 1 σ: the file's, not written): a 5 mm laser knows it to 0.025–0.04 % only (0.1 mm
at the rail's middle), and a correct file "corrected" by 2–4 σ gave coupled x2 0.20–0.35 mm. Readings within 2 s of
a parting (a run of readings out of the gate) and above 0.8 of the fitted peak are left out: inside the gate
they sit farther from x1 than the attached branch explains, and pulled k low. s is known to 0.01–0.03 %. k
from the offsets is information-poor: F/K ≈ 0.2–0.6 mm against 2–5 mm per reading gives σ(k) 4–15 % at 2 mm
and 10–45 % at 5 mm from 2 minutes; it is the start and the fallback.

**Kd: the stuck phases** (app/calibration_stuck.py). While static friction (eq. 3 at v2 = 0) holds the top magnet, x2
is fixed and the transmitted force follows the encoder along eq. 2, ``F = k·F_file(s·x1 − c)``, whatever the
hand and friction do: at reversals and whenever the push holds the armrest against a slow stroke. A phase is
found from the samples (the force's rate equals the coupling's slope times v1; none within 2 s of a parting)
and each (40–700 ms) gives k to a few % from the 0.1 N force read-out. No laser noise enters, so 5 mm lasers
with 10 % outliers do as well as 2 mm ones. Kd is written when ≥ 3 phases give σ ≤ 5 % and agree with the
laser's k (4 σ); else when 2 phases and the laser's k, agreeing, give σ ≤ 5 % together (inverse-variance);
else the laser's k at σ ≤ 5 %; else refused. Unseen sessions of protocols/calibration.toml
(write_mismatch_family seeds 7301, 5519, 8803, 2468, 9137; kd, laser, combo, travel, mass, friction, hand;
140): Kd written in 118, all within 10 % (−7.2 to +7.7 %, mean −0.7 %), refused in 22: 18 whose session a
fault ended at ~23 s (a spasm under a laser block), 4 full ones with 1–4 phases (a light hand's low static
friction, friction or combo at 0.7–0.85); travel within 0.09 % (the file's kept in 74 of the 100 at 1.0);
`evaluate` of each with the calibration: coupled x2 ≤ 0.15 mm in 138 (0.5–0.6 mm for travel ±2 % without;
0.16 and 0.32 mm: 5 mm lasers whose scale came 2.5 and 3.7 σ off; the fit unshrunk: 137). Three phases at
least (the former rule) wrote Kd in 106. Five phases all of 40–65 ms read 0.76 ± 0.03 for 1.0 (a 5 mm laser's
0.67 ± 0.10 agreed): short phases may hold a creeping slip; not solved.
A light hand's stuck phases are short: more reversals (4 mm at 3 RPM) did not give more. On a real platform
a compliant belt between motor and slider would add in series.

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
from pathlib import Path

import numpy as np
from magrehab.app.calibration_data import (
    LASER_GAIN_BOUNDS,
    MOVING_MPS,
    CalibrationInput,
    CalibrationResult,
    Estimate,
    prepare,
    read_calibration_inputs,
)
from magrehab.app.calibration_fits import fit_mixture, jackknife_sigma, near_partings
from magrehab.app.calibration_friction import fit_friction
from magrehab.app.calibration_stuck import (
    STICK_COMBINED_MIN_RUNS,
    STICK_LASER_AGREEMENT_SIGMA,
    STICK_MIN_RUNS,
    fit_stuck,
)
from magrehab.contracts.config import PlatformParams
from magrehab.contracts.errors import UserInputError
from magrehab.estimation.model import CouplingForce

__all__ = ["CalibrationInput", "CalibrationResult", "calibrate", "read_calibration_inputs", "render_text",
           "write_overrides"]

MIN_LASER_READINGS = 300
"""Fewer new valid laser readings than this (~9 s at 33 Hz) cannot fit scale, offset, lag and gain."""
MIN_FORCE_SPREAD_N = 1.0
"""Standard deviation of the transmitted force below this: the coupling's gain is not excited."""
COUPLED_GATE_M = 0.03
"""A laser reading farther than this from the encoder's x1 is a detachment, not coupling. Outliers closer are
left to the robust fit and its inlier cut, which are symmetric about the model: a tight gate about x1 (1 cm)
kept more outliers on the x1 side of an offset top magnet, shrank the offsets and put Kd +5–10 % high."""
FORCE_FRACTION = 0.8
"""Readings whose transmitted force exceeds this fraction of the fitted peak are left out (near parting)."""
FORCE_CUT_ITERATIONS = 3
KD_MAX_REL_SIGMA = 0.05
"""Kd known to less than this relative standard error, or it is not written: within 10 % at 2 σ."""


def calibrate(inputs: list[CalibrationInput], params: PlatformParams) -> CalibrationResult:
    """Identify Kd and the travel per revolution from recordings made with the laser."""
    if not inputs:
        raise UserInputError("calibrate: no recordings given")
    preps = [prepare(i, params) for i in inputs]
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
    x1l, v1l, fl, x2l, tl = [], [], [], [], []
    parted_s = 0.0
    for p in preps:
        i = p.laser_idx
        ftr = p.force[i] - m1 * p.a1[i] - b1 * p.v1[i]
        near = np.abs(p.x2_laser - p.x1[i]) < COUPLED_GATE_M
        keep = near & ~near_partings(p.t[i], ~near)
        p.parted = near_partings(p.t[i], ~near, p.t)  # the samples too, for the stuck phases
        parted_s += float(np.sum(near & ~keep)) / params.laser.rate_hz
        x1l.append(p.x1[i][keep])
        v1l.append(p.v1[i][keep])
        fl.append(ftr[keep])
        x2l.append(p.x2_laser[keep])
        tl.append(p.t[i][keep] + (tl[-1][-1] + 1.0 if tl and len(tl[-1]) else 0.0))  # recordings one after another
    x1a, v1a, fa, x2a, ta = (np.concatenate(z) for z in (x1l, v1l, fl, x2l, tl))

    def offset(force_n: np.ndarray, gain: float) -> np.ndarray:
        return np.interp(force_n / gain, f_grid, d_grid)

    # Near the peak the attached branch is steep and a parting begins: readings above FORCE_FRACTION of the
    # peak are left out, the peak being the fitted coupling's (the file's first, then the fit's: a 0.7 × Kd
    # platform's peak is 0.7 × the file's, and its readings at 0.8-1.0 of the true peak are partings).
    gain = 1.0
    for _ in range(FORCE_CUT_ITERATIONS):
        ok = np.abs(fa) < FORCE_FRACTION * gain * coupling.peak_force_n
        x1c, v1c, fc, x2c, tc = x1a[ok], v1a[ok], fa[ok], x2a[ok], ta[ok]
        if len(x2c) < MIN_LASER_READINGS:
            raise UserInputError(f"{inputs[0].name}: {len(x2c)} laser readings while coupled, at least "
                                 f"{MIN_LASER_READINGS} needed")

        def laser_res(q2: np.ndarray, mask: np.ndarray | None, x1c=x1c, v1c=v1c, fc=fc, x2c=x2c) -> np.ndarray:
            s, k, tau = q2
            r = s * x1c - offset(fc, k) - tau * v1c - x2c
            return r if mask is None else r[mask]

        lo, hi = LASER_GAIN_BOUNDS
        q2, q2s, res, noise = fit_mixture(laser_res, np.array([1.0, gain, 0.0]), 3, COUPLED_GATE_M,
                                           ([0.9, lo, -1.0], [1.1, hi, 1.0]))
        if abs(q2[1] / gain - 1.0) < 0.02:
            break
        gain = float(q2[1])
    travel = params.drive.travel_per_rev_m
    kd = params.magnet.energy_constant_n_per_m2
    stuck = fit_stuck(preps, params, float(q2[0]), float(q2[1]), float(q2s[1]), STICK_COMBINED_MIN_RUNS)
    result.extra["stuck_runs"] = stuck[2]
    result.extra["laser_gain"] = {"value": float(q2[1]), "uncertainty": float(q2s[1])}
    k_held: float | None = None  # a Kd written from the stuck phases: the scale is refitted with it held
    disagree = abs(stuck[0] - q2[1]) > STICK_LASER_AGREEMENT_SIGMA * math.hypot(stuck[1], q2s[1])
    if stuck[2] >= STICK_MIN_RUNS and stuck[1] / stuck[0] < KD_MAX_REL_SIGMA and disagree:
        result.refused.append(
            f"{inputs[0].name}: Kd from the stuck phases ({stuck[0]:.3g} ± {stuck[1]:.2g} × the file's) and from "
            f"the laser ({q2[1]:.3g} ± {q2s[1]:.2g}) disagree: not written; run protocols/calibration.toml again")
    elif stuck[2] >= STICK_MIN_RUNS and stuck[1] / stuck[0] < KD_MAX_REL_SIGMA:
        result.parameters["magnet.energy_constant_n_per_m2"] = Estimate(stuck[0] * kd, stuck[1] * kd, kd)
        k_held = float(stuck[0])
    elif stuck[2] >= STICK_COMBINED_MIN_RUNS and not disagree and _combined_rel_sigma(stuck, q2[1], q2s[1]) < \
            KD_MAX_REL_SIGMA:
        # Too few phases alone (a light hand's low static friction slips sooner), but with the laser's k, which
        # they agree with, known well enough: the two independent estimates, weighted by their σ.
        w_s, w_l = stuck[1] ** -2, float(q2s[1]) ** -2
        k_both = (w_s * stuck[0] + w_l * float(q2[1])) / (w_s + w_l)
        result.parameters["magnet.energy_constant_n_per_m2"] = Estimate(k_both * kd, (w_s + w_l) ** -0.5 * kd, kd)
        k_held = float(k_both)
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
    fun, q_final, n_final, bounds = laser_res, q2, 3, ([0.9, lo, -1.0], [1.1, hi, 1.0])
    if k_held is not None:
        # The laser's scale and lag again, the gain held at the written one (the laser's own trades with the
        # scale: a 5 mm laser's wandered to 4.5 ± 6.8 and put the travel 0.04 % off, x2 0.19 mm).
        k_sigma = result.parameters["magnet.energy_constant_n_per_m2"].uncertainty / kd

        def fixed_res(q: np.ndarray, mask: np.ndarray | None, k_held: float = k_held) -> np.ndarray:
            return laser_res(np.array([q[0], k_held, q[1]]), mask)

        qf, qfs, res, noise = fit_mixture(fixed_res, np.array([q2[0], q2[2]]), 2, COUPLED_GATE_M)
        q2, q2s = np.array([qf[0], k_held, qf[1]]), np.array([qfs[0], k_sigma, qfs[1]])
        fun, q_final, n_final, bounds = fixed_res, qf, 2, (-np.inf, np.inf)
    travel_sigma = max(float(q2s[0]), jackknife_sigma(fun, q_final, n_final, COUPLED_GATE_M, tc, 0, bounds))
    # Shrunk towards the file's (positive-part James–Stein): d·max(0, 1 − σ²/d²); within 1 σ, the file's.
    d = float(q2[0]) - 1.0
    shrink = max(0.0, 1.0 - (travel_sigma / d) ** 2) if d else 0.0
    result.parameters["drive.travel_per_rev_m"] = Estimate((1.0 + d * shrink) * travel, travel_sigma * travel, travel)
    result.extra["travel_fit"] = float(q2[0])
    if shrink == 0.0:
        result.agrees_with_file.append("drive.travel_per_rev_m")
    _laser_noise(params, noise, float(len(x2c)), result)
    fit_friction(preps, params, result)
    result.residual_rms_m = float(math.sqrt(float(res @ res) / len(res)))
    result.laser_readings = len(res)
    result.extra.update({"laser_lag_s": float(q2[2]), "parted_s": parted_s, **noise})
    return result


def _combined_rel_sigma(stuck: tuple[float, float, int], laser_gain: float, laser_sigma: float) -> float:
    """Relative σ of the stuck phases' and the laser's k combined (inverse-variance), inf when either is not."""
    if not (math.isfinite(stuck[1]) and stuck[1] > 0 and laser_sigma > 0):
        return math.inf
    w_s, w_l = stuck[1] ** -2, laser_sigma ** -2
    return (w_s + w_l) ** -0.5 / ((w_s * stuck[0] + w_l * laser_gain) / (w_s + w_l))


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
        if key in result.parameters and key not in result.agrees_with_file:
            sec, name = key.split(".", 1)
            e = result.parameters[key]
            by_section.setdefault(sec, []).append(f"{name} = {e.value!r}  # ± {e.uncertainty:.3g}, file {e.nominal!r}")
    text = "# magrehab calibrate: overrides of platform-file keys (use with --calibration)\n"
    for sec, lines in by_section.items():
        text += f"\n[{sec}]\n" + "\n".join(lines) + "\n"
    kept = [k for k in result.agrees_with_file if k in result.parameters]
    if kept:
        text += "\n# identified, within 1 σ of the file's: not written\n" + "".join(
            f"# {k} = {result.parameters[k].value!r}  # ± {result.parameters[k].uncertainty:.3g}\n" for k in kept)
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
        kept = "  agrees with the file: not written" if key in result.agrees_with_file else ""
        print(f"{key:36s} {e.value:12.6g} ± {e.uncertainty:.3g}   (file {e.nominal:g}){kept}")
    print(f"laser residual RMS {result.residual_rms_m * 1e3:.3f} mm over {result.laser_readings} readings, "
          f"laser lag {result.extra.get('laser_lag_s', 0.0) * 1e3:.1f} ms")
    lv = result.extra.get("friction_level")
    if lv and "friction.top_kinetic_coeff" not in result.parameters:
        print(f"friction not identified: level {lv['value']:.2f} ± {lv['uncertainty']:.2f} × the file's "
              "(a recording with the participant relaxed is needed: protocols/calibration.toml)")
    print("masses not identified: at the patient acceleration limit their inertia is below the force read-out's "
          "and the friction's uncertainty (the file's values are kept)")
