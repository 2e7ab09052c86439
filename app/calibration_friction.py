"""The top magnet's friction level (``magrehab calibrate``): eq. 3 with eq. 7's balance, while moving."""

from __future__ import annotations

import math

import numpy as np
from magrehab.app.calibration_data import MOVING_MPS, CalibrationResult, Estimate, Prepared
from magrehab.app.calibration_fits import fit_robust
from magrehab.contracts.config import PlatformParams

FRICTION_CORRELATION_S = 5.0
"""How long a participant's push stays correlated with itself (components down to 0.1 Hz; strokes last
6-20 s): the friction level's σ counts the samples as independent only this far apart."""
FRICTION_RELAXED_RMS_N = 1.0
"""Friction comes only from recordings whose force the friction model explains to this RMS (a relaxed
participant): a pushing session's level is biased by whatever part of the push followed the strokes (3 N
of push leaves ~3 N RMS; a relaxed session 0.04 N)."""
FRICTION_MAX_REL_SIGMA = 0.15
"""The friction level is reported (and written) only when known to this relative standard error."""


def fit_friction(preps: list[Prepared], params: PlatformParams, result: CalibrationResult) -> None:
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

        q, qs, e = fit_robust(res, np.array([1.0, 0.0, 0.0]), 3)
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
