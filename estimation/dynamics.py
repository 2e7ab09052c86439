"""The one implementation of the paper's equations 1–3 and 6–8: scalar closed forms with ``math``.

Everything that evaluates the physics calls this module: ``model.py`` (the documented model and its derived
limits), ``ekf.py`` (the estimator's prediction and transition Jacobian) and ``drivers/sim/plant.py`` (the
simulated world). Nothing here uses numpy: at 5×5 and below, numpy's per-call overhead costs more than the
arithmetic, and the plant calls it ~4000 times per simulated second.

- Eqs. 1–2, the coupling force ``F(D)``, ``D = x1 − x2``: ``gain·(1 − 1.5·A·D²)·atan(D/d)`` up to the critical
  offset ``Dp`` where it peaks; past it the documented continuation ``sgn(D)·Fp/(1+u²)²``, ``u = (|D|−Dp)/L``
  (same value, zero slope and curvature at the peak, decays like two dipoles). ``coupling_peak`` derives
  ``Dp``, ``Fp`` and ``L`` from the geometry: no free parameter.
- Eq. 3, Stribeck friction of the top magnet: Coulomb + Stribeck peak at rest + viscous, exact sign (the
  plant) or with ``sgn(v)`` smoothed by ``tanh(v/smoothing)`` (the estimator, differentiable).
- Eqs. 6–8, the 2-DOF dynamics: ``SmoothedDynamics`` (smoothed friction, an external force on the top
  magnet, an optional velocity decay: the estimator's model, with its analytic Jacobian) and
  ``StickSlipDynamics`` (exact friction with Karnopp sticking: the simulated plant). Both integrate with the
  same RK4 step, ``rk4``.

The factories return closures over plain floats (the fastest call Python has). Each expression keeps the
operation order the code has always used, so results are bit for bit those of the previous copies: the
estimator's accelerations multiply by ``1/m`` and the plant's divide by ``m``, as each did before
(tests/unit/test_dynamics.py holds them to agree within 1e-12 over the operating range).
"""

from __future__ import annotations

import math
from collections.abc import Callable

Scalar = Callable[[float], float]
Accel = Callable[[float, float, float, float, float, float, float], tuple[float, float]]

PEAK_SEARCH_ITERATIONS = 200
"""Bisection on the force slope: 200 halvings of a ~1 cm bracket is far below float resolution."""


# ---- eqs. 1–2: the coupling force ----------------------------------------------------------------------------

def coupling_a_per_m2(separation_m: float, thickness_m: float) -> float:
    """A of eq. 1 (1/m²) for two discs of thickness h at gap d."""
    d, h = separation_m, thickness_m
    return 1.0 / d**2 + 1.0 / (d + 2 * h) ** 2 - 2.0 / (d + h) ** 2


def coupling_gain_n(energy_constant_n_per_m2: float, radius_m: float, a_per_m2: float) -> float:
    """π·Kd·R⁴/2 · A: the small-offset amplitude of eq. 2 (N)."""
    return math.pi * energy_constant_n_per_m2 * radius_m**4 / 2.0 * a_per_m2


def formula(gain: float, a: float, d: float, x: float) -> float:
    """Eq. 2 as written (valid up to the peak)."""
    return gain * (1.0 - 1.5 * x * x * a) * math.atan(x / d)


def formula_slope(gain: float, a: float, d: float, x: float) -> float:
    g = 1.0 - 1.5 * a * x * x
    return gain * (-3.0 * a * x * math.atan(x / d) + g * d / (d * d + x * x))


def formula_curvature(gain: float, a: float, d: float, x: float) -> float:
    g, g1, g2 = 1.0 - 1.5 * a * x * x, -3.0 * a * x, -3.0 * a
    den = d * d + x * x
    h, h1, h2 = math.atan(x / d), d / den, -2.0 * d * x / den**2
    return gain * (g2 * h + 2.0 * g1 * h1 + g * h2)


def coupling_peak(gain: float, a: float, d: float) -> tuple[float, float, float]:
    """(Dp, Fp, L): critical offset, peak force and the continuation's length, derived from eq. 2."""
    zero_crossing_m = math.sqrt(1.0 / (1.5 * a))
    lo, hi = 0.0, zero_crossing_m
    for _ in range(PEAK_SEARCH_ITERATIONS):
        mid = 0.5 * (lo + hi)
        if formula_slope(gain, a, d, mid) > 0:
            lo = mid
        else:
            hi = mid
    dp = 0.5 * (lo + hi)
    fp = formula(gain, a, d, dp)
    curvature = formula_curvature(gain, a, d, dp)
    return dp, fp, math.sqrt(-4.0 * fp / curvature)


def coupling_force_fn(gain: float, a: float, d: float, dp: float, fp: float, tail: float) -> Scalar:
    """F(D) (N) on the top magnet, positive towards +x when the bottom magnet is ahead (D > 0)."""
    atan = math.atan

    def force(offset: float) -> float:
        ad = abs(offset)
        if ad <= dp:
            return gain * (1.0 - 1.5 * offset * offset * a) * atan(offset / d)
        u = (ad - dp) / tail
        f = fp / (1.0 + u * u) ** 2
        return f if offset > 0 else -f

    return force


def coupling_offset_fn(gain: float, a: float, d: float, dp: float) -> Scalar:
    """The attached-branch offset ``0 ≤ D ≤ Dp`` where eq. 2 gives ``force_n`` (≤ Fp): its inverse, bit for bit
    the bisection of [0, Dp] (``bisect_offset``) for ~8 force evaluations instead of ``PEAK_SEARCH_ITERATIONS``.

    Eq. 2 is concave and increasing on [0, Dp], so Newton from ``force_n / F'(0)`` (left of the root) climbs to
    the root ``r`` without overshooting. The bisection is then run as it always was, halving the same brackets,
    but each midpoint farther than ``margin`` from ``r`` is placed by its side of ``r`` (which is what F
    there compared with ``force_n`` says, the error of F and of ``r`` being far below the margin): only the
    last few midpoints evaluate F, so the same comparisons, the same pair of adjacent floats, the same answer.
    It stops once the bracket is two adjacent floats (the remaining halvings change nothing). Near the peak,
    where the slope vanishes and the margin would not hold, it is the bisection itself.
    """
    atan = math.atan
    a15, dd = 1.5 * a, d * d
    k0 = gain / d  # F'(0)
    flat = 0.05 * k0  # below this slope the root is ill-conditioned (near the peak): plain bisection

    def offset(force_n: float) -> float:
        x = force_n / k0
        slope = k0
        for _ in range(30):
            xx = x * x
            g = 1.0 - a15 * xx
            at = atan(x / d)
            slope = gain * (-3.0 * a * x * at + g * d / (dd + xx))
            if slope < flat:
                return bisect_offset(gain, a, d, dp, force_n)
            step = (force_n - gain * g * at) / slope
            x += step
            if not -1e-13 * x < step < 1e-13 * x:
                continue
            break
        else:
            return bisect_offset(gain, a, d, dp, force_n)
        # F's rounding (a few ulps of F) and Newton's last step, in offset, with a wide safety factor.
        margin = 256.0 * (abs(force_n) * 2.3e-16 / slope + abs(x) * 2.3e-16) + 1e-300
        below, above = x - margin, x + margin
        lo, hi = 0.0, dp
        for _ in range(PEAK_SEARCH_ITERATIONS):
            mid = 0.5 * (lo + hi)
            if mid in (lo, hi):
                break  # adjacent floats: every further halving gives this bracket again
            if mid < below:
                lo = mid
            elif mid > above:
                hi = mid
            elif gain * (1.0 - 1.5 * mid * mid * a) * atan(mid / d) < force_n:  # coupling_force_fn's expression
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    return offset


def bisect_offset(gain: float, a: float, d: float, dp: float, force_n: float) -> float:
    """``coupling_offset_fn``'s reference: bisection of [0, Dp] on eq. 2, ``PEAK_SEARCH_ITERATIONS`` halvings."""
    lo, hi = 0.0, dp
    for _ in range(PEAK_SEARCH_ITERATIONS):
        mid = 0.5 * (lo + hi)
        if gain * (1.0 - 1.5 * mid * mid * a) * math.atan(mid / d) < force_n:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def coupling_slope_fn(gain: float, a: float, d: float, dp: float, fp: float, tail: float) -> Scalar:
    """dF/dD (N/m): continuous everywhere, zero at ±Dp."""

    def slope(offset: float) -> float:
        ad = abs(offset)
        if ad <= dp:
            return formula_slope(gain, a, d, offset)
        u = (ad - dp) / tail
        return -4.0 * fp * u / (tail * (1.0 + u * u) ** 3)

    return slope


# ---- eq. 3: Stribeck friction of the top magnet -------------------------------------------------------------

def friction_magnitude_fn(kinetic_n: float, static_n: float, stribeck_mps: float) -> Scalar:
    """Coulomb + Stribeck part at speed |v| (N), without the sign."""
    exp = math.exp

    def magnitude(speed_mps: float) -> float:
        r = speed_mps / stribeck_mps
        return kinetic_n + (static_n - kinetic_n) * exp(-r * r)

    return magnitude


def friction_force_fn(kinetic_n: float, static_n: float, stribeck_mps: float, viscous_ns_per_m: float) -> Scalar:
    """Friction opposing motion (N) with the exact sign, 0 at rest (the stick-slip plant)."""
    magnitude = friction_magnitude_fn(kinetic_n, static_n, stribeck_mps)

    def force(v_mps: float) -> float:
        if v_mps == 0.0:
            return 0.0
        c = magnitude(abs(v_mps))
        return (c if v_mps > 0 else -c) + viscous_ns_per_m * v_mps

    return force


def smooth_friction_fn(kinetic_n: float, static_n: float, stribeck_mps: float, viscous_ns_per_m: float
                       ) -> Callable[[float, float], float]:
    """``(v, smoothing) ->`` friction with sgn(v) replaced by tanh(v/smoothing): the estimator's."""
    magnitude = friction_magnitude_fn(kinetic_n, static_n, stribeck_mps)
    tanh = math.tanh

    def force(v_mps: float, smoothing_mps: float) -> float:
        return magnitude(v_mps) * tanh(v_mps / smoothing_mps) + viscous_ns_per_m * v_mps

    return force


def smooth_friction_slope_fn(kinetic_n: float, static_n: float, stribeck_mps: float, viscous_ns_per_m: float
                             ) -> Callable[[float, float], float]:
    """``(v, smoothing) ->`` d(smoothed friction)/dv (N·s/m)."""
    magnitude = friction_magnitude_fn(kinetic_n, static_n, stribeck_mps)
    exp, tanh = math.exp, math.tanh

    def slope(v_mps: float, smoothing_mps: float) -> float:
        r = v_mps / stribeck_mps
        mag = magnitude(v_mps)
        dmag = (static_n - kinetic_n) * exp(-r * r) * (-2.0 * r / stribeck_mps)
        t = tanh(v_mps / smoothing_mps)
        return dmag * t + mag * (1.0 - t * t) / smoothing_mps + viscous_ns_per_m

    return slope


# ---- eqs. 6–8: the 2-DOF dynamics ------------------------------------------------------------------------------

def rk4(acc: Accel, x1: float, v1: float, x2: float, v2: float, u: float, ext: float, decay: float, h: float
        ) -> tuple[float, float, float, float]:
    """One classical RK4 step of ``ẋ1 = v1, v̇1 = a1, ẋ2 = v2, v̇2 = a2`` with ``acc(x1, v1, x2, v2, u, ext,
    decay) -> (a1, a2)`` and the inputs held over the step."""
    a1, a2 = acc(x1, v1, x2, v2, u, ext, decay)
    hh = 0.5 * h
    v1b, v2b = v1 + hh * a1, v2 + hh * a2
    b1, b2 = acc(x1 + hh * v1, v1b, x2 + hh * v2, v2b, u, ext, decay)
    v1c, v2c = v1 + hh * b1, v2 + hh * b2
    c1, c2 = acc(x1 + hh * v1b, v1c, x2 + hh * v2b, v2c, u, ext, decay)
    v1d, v2d = v1 + h * c1, v2 + h * c2
    d1, d2 = acc(x1 + h * v1c, v1d, x2 + h * v2c, v2d, u, ext, decay)
    w = h / 6.0
    return (x1 + w * (v1 + 2 * v1b + 2 * v1c + v1d),
            v1 + w * (a1 + 2 * b1 + 2 * c1 + d1),
            x2 + w * (v2 + 2 * v2b + 2 * v2c + v2d),
            v2 + w * (a2 + 2 * b2 + 2 * c2 + d2))


def transition_series(h: float, a: float, b: float, d: float, f: float, g: float) -> tuple[float, ...]:
    """``I + A + A²/2 + A³/6 + A⁴/24`` (exp(A) to RK4's order), row-major 5×5, for ``A = J·h`` of the
    estimator's five states (x1, v1, x2, v2, disturbance) in the only shape it has::

        [0  h  0  0  0]      a = ∂v̇1/∂x1·h = −∂v̇1/∂x2·h (the force depends on x1 − x2 only)
        [a  b −a  0  0]      b = ∂v̇1/∂v1·h
        [0  0  0  h  0]      d = ∂v̇2/∂x1·h = −∂v̇2/∂x2·h
        [d  0 −d  f  g]      f = ∂v̇2/∂v2·h,  g = ∂v̇2/∂disturbance·h
        [0  0  0  0  0]

    The matrix products expanded and their common terms shared (sympy's cse): ~100 scalar operations where
    four 5×5 products and their sums cost a dozen numpy calls. Equal to the series to ~1e-15 relative
    (tests/unit/test_dynamics.py), not bit for bit: the product's summation order differs from BLAS's.
    """
    ah, dh = a * h, d * h
    b4 = b + 4.0
    b12 = b * b4 + 12.0
    p = b12 - dh
    ah24 = ah / 24.0
    r00 = ah24 * (ah + p)
    bb = b * b12
    q = ah * (b + 2.0) / 12.0 + 1.0
    fb4 = f + b4
    hh = h * h
    ahh24 = a * hh / 24.0
    b24 = b / 24.0
    dh24 = dh / 24.0
    s = q - (f + 4.0) * dh24
    m12 = 12.0 - dh
    f12 = f * (f + 4.0) + 12.0
    fd = f12 - dh
    fa = ah + fd
    w = b * fb4 + fa
    z = fb4 * ah24
    y = d * ahh24 - 1.0
    ff = f * f12
    t = ff / 24.0 + 1.0 - dh * (f + 2.0) / 12.0
    u = z + t
    r10 = a * (b24 * p + s)
    r30 = d * u
    return (r00 + 1.0, h * (bb / 24.0 + q), -r00, -fb4 * ahh24, -g * ahh24,
            r10, b24 * (bb + 24.0) + ah24 * (b * (3.0 * b + 8.0) + ah + m12) + 1.0, -r10, -w * ah24, -g * z,
            dh24 * fa, d * fb4 * hh / 24.0, -dh24 * fd - y, h * t, g * h * fd / 24.0,
            r30, dh24 * w, -r30, f * (ff + 24.0) / 24.0 - dh24 * (f * (3.0 * f + 8.0) + m12) - y, g * t,
            0.0, 0.0, 0.0, 0.0, 1.0)


class SmoothedDynamics:
    """Eqs. 6–8 with smoothed friction, the estimator's model.

    ``m1·a1 = u − F(D) − b1·v1``; ``m2·a2 = F(D) − Ff(v2) + ext − m2·decay·v2`` (``ext``: hand or disturbance
    force on the top magnet; ``decay`` (1/s): the detached armrest's velocity decay, 0 otherwise).
    """

    def __init__(self, force: Scalar, slope: Scalar, kinetic_n: float, static_n: float, stribeck_mps: float,
                 top_viscous_ns_per_m: float, bottom_viscous_ns_per_m: float, m1_kg: float, m2_kg: float,
                 smoothing_mps: float) -> None:
        self.smoothing_mps = smoothing_mps
        self.m1_kg, self.m2_kg = m1_kg, m2_kg
        friction = smooth_friction_fn(kinetic_n, static_n, stribeck_mps, top_viscous_ns_per_m)
        friction_slope = smooth_friction_slope_fn(kinetic_n, static_n, stribeck_mps, top_viscous_ns_per_m)
        visc1, inv_m1, inv_m2 = bottom_viscous_ns_per_m, 1.0 / m1_kg, 1.0 / m2_kg
        smooth = smoothing_mps

        def accelerations(x1: float, v1: float, x2: float, v2: float, u: float, ext: float, decay: float
                          ) -> tuple[float, float]:
            f = force(x1 - x2)
            return (u - f - visc1 * v1) * inv_m1, (f - friction(v2, smooth) + ext) * inv_m2 - decay * v2

        fk, dfs, vs, kv = kinetic_n, static_n - kinetic_n, stribeck_mps, top_viscous_ns_per_m
        exp, tanh = math.exp, math.tanh

        def step(x1: float, v1: float, x2: float, v2: float, u: float, ext: float, decay: float, h: float
                 ) -> tuple[float, float, float, float]:
            """``rk4(accelerations, ...)`` with the four evaluations written out: the same operations in the
            same order, so the same bits (tests/unit/test_dynamics.py), for a third of the calls."""
            f = force(x1 - x2)
            r = v2 / vs
            a1 = (u - f - visc1 * v1) * inv_m1
            a2 = (f - ((fk + dfs * exp(-r * r)) * tanh(v2 / smooth) + kv * v2) + ext) * inv_m2 - decay * v2
            hh = 0.5 * h
            v1b, v2b = v1 + hh * a1, v2 + hh * a2
            f = force((x1 + hh * v1) - (x2 + hh * v2))
            r = v2b / vs
            b1 = (u - f - visc1 * v1b) * inv_m1
            b2 = (f - ((fk + dfs * exp(-r * r)) * tanh(v2b / smooth) + kv * v2b) + ext) * inv_m2 - decay * v2b
            v1c, v2c = v1 + hh * b1, v2 + hh * b2
            f = force((x1 + hh * v1b) - (x2 + hh * v2b))
            r = v2c / vs
            c1 = (u - f - visc1 * v1c) * inv_m1
            c2 = (f - ((fk + dfs * exp(-r * r)) * tanh(v2c / smooth) + kv * v2c) + ext) * inv_m2 - decay * v2c
            v1d, v2d = v1 + h * c1, v2 + h * c2
            f = force((x1 + h * v1c) - (x2 + h * v2c))
            r = v2d / vs
            d1 = (u - f - visc1 * v1d) * inv_m1
            d2 = (f - ((fk + dfs * exp(-r * r)) * tanh(v2d / smooth) + kv * v2d) + ext) * inv_m2 - decay * v2d
            w = h / 6.0
            return (x1 + w * (v1 + 2 * v1b + 2 * v1c + v1d),
                    v1 + w * (a1 + 2 * b1 + 2 * c1 + d1),
                    x2 + w * (v2 + 2 * v2b + 2 * v2c + v2d),
                    v2 + w * (a2 + 2 * b2 + 2 * c2 + d2))

        def jacobian(x1: float, x2: float, v2: float) -> tuple[tuple[float, ...], ...]:
            """∂(ẋ1, v̇1, ẋ2, v̇2)/∂(x1, v1, x2, v2) with decay 0, analytic (row i = component i)."""
            k = slope(x1 - x2)
            c2 = friction_slope(v2, smooth)
            m1, m2 = m1_kg, m2_kg
            return (
                (0.0, 1.0, 0.0, 0.0),
                (-k / m1, -visc1 / m1, k / m1, 0.0),
                (0.0, 0.0, 0.0, 1.0),
                (k / m2, 0.0, -k / m2, -c2 / m2),
            )

        def transition(x1: float, x2: float, v2: float, h: float, decay: float, dist_gain: float
                       ) -> tuple[float, ...]:
            """The EKF's discrete transition over ``h``: ``transition_series`` of the Jacobian (with the
            detached decay on v̇2 and ``dist_gain`` = ∂v̇2/∂disturbance) times ``h``, row-major 5×5."""
            k = slope(x1 - x2)
            c2 = friction_slope(v2, smooth)
            return transition_series(h, -k / m1_kg * h, -visc1 / m1_kg * h, k / m2_kg * h,
                                     (-c2 / m2_kg - decay) * h, dist_gain * h)


        self.accelerations = accelerations
        self.step = step
        self.jacobian = jacobian
        self.transition = transition


class StickSlipDynamics:
    """Eqs. 6–8 with the exact friction and Karnopp sticking, the simulated plant's world.

    While |v2| is inside ``stick_band_mps`` and the applied force (coupling + hand) is below static friction,
    the top magnet does not accelerate; breaking away, friction is the static force. After a step, ``sticks``
    tells whether the top magnet is held at rest (Karnopp: inside the band and below breakaway, v2 = 0).
    """

    def __init__(self, force: Scalar, kinetic_n: float, static_n: float, stribeck_mps: float,
                 top_viscous_ns_per_m: float, bottom_viscous_ns_per_m: float, m1_kg: float, m2_kg: float,
                 stick_band_mps: float) -> None:
        friction = friction_force_fn(kinetic_n, static_n, stribeck_mps, top_viscous_ns_per_m)
        visc1, m1, m2, band, fs = bottom_viscous_ns_per_m, m1_kg, m2_kg, stick_band_mps, static_n

        def accelerations(x1: float, v1: float, x2: float, v2: float, motor: float, hand: float, _decay: float
                          ) -> tuple[float, float]:
            fc = force(x1 - x2)
            a1 = (motor - fc - visc1 * v1) / m1
            applied = fc + hand
            if -band < v2 < band:
                if -fs <= applied <= fs:
                    return a1, 0.0  # stuck: static friction balances whatever is applied
                fr = fs if applied > 0 else -fs  # breaking away
            else:
                fr = friction(v2)
            return a1, (applied - fr) / m2

        def sticks(offset_m: float, hand: float) -> bool:
            applied = force(offset_m) + hand
            return -fs <= applied <= fs

        fk, dfs, vs, kv = kinetic_n, static_n - kinetic_n, stribeck_mps, top_viscous_ns_per_m
        exp = math.exp

        def top_accel(applied: float, v2: float) -> float:
            """``accelerations``' second half (the top magnet's), given the applied force."""
            if -band < v2 < band:
                if -fs <= applied <= fs:
                    return 0.0
                fr = fs if applied > 0 else -fs
            elif v2 == 0.0:
                fr = 0.0
            else:
                r = abs(v2) / vs
                c = fk + dfs * exp(-r * r)
                fr = (c if v2 > 0 else -c) + kv * v2
            return (applied - fr) / m2

        def step(x1: float, v1: float, x2: float, v2: float, motor: float, hand: float, h: float
                 ) -> tuple[float, float, float, float]:
            """RK4 with the inputs held. The caller applies the rail's limits, then ``sticks`` (Karnopp).

            ``rk4(accelerations, ...)`` with the evaluations written out: the same operations in the same
            order, so the same bits (tests/unit/test_dynamics.py), for half the calls."""
            fc = force(x1 - x2)
            a1 = (motor - fc - visc1 * v1) / m1
            a2 = top_accel(fc + hand, v2)
            hh = 0.5 * h
            v1b, v2b = v1 + hh * a1, v2 + hh * a2
            fc = force((x1 + hh * v1) - (x2 + hh * v2))
            b1 = (motor - fc - visc1 * v1b) / m1
            b2 = top_accel(fc + hand, v2b)
            v1c, v2c = v1 + hh * b1, v2 + hh * b2
            fc = force((x1 + hh * v1b) - (x2 + hh * v2b))
            c1 = (motor - fc - visc1 * v1c) / m1
            c2 = top_accel(fc + hand, v2c)
            v1d, v2d = v1 + h * c1, v2 + h * c2
            fc = force((x1 + h * v1c) - (x2 + h * v2c))
            d1 = (motor - fc - visc1 * v1d) / m1
            d2 = top_accel(fc + hand, v2d)
            w = h / 6.0
            return (x1 + w * (v1 + 2 * v1b + 2 * v1c + v1d),
                    v1 + w * (a1 + 2 * b1 + 2 * c1 + d1),
                    x2 + w * (v2 + 2 * v2b + 2 * v2c + v2d),
                    v2 + w * (a2 + 2 * b2 + 2 * c2 + d2))

        self.accelerations = accelerations
        self.sticks = sticks
        self.step = step
