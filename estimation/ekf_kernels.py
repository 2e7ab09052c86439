"""CouplingEKF's per-sample arithmetic compiled by numba: one call predicts (RK4, F, Q, F·P·Fᵀ + Q), one fuses a
position. Imported only through ``magrehab.estimation.jit`` (it imports numba, ~0.3–0.6 s).

Each kernel writes in place into the filter's own filterpy arrays (``x``, ``P``, ``F``, ``Q``) and is the same
expressions, in the same order, as the pure-Python path (``ekf.py``'s ``predict_x`` / ``_process_noise`` /
``_update`` and ``dynamics.SmoothedDynamics``); ``**`` is libm's pow, as CPython's float power is. So x, F,
Q and the update are the same bits. ``F·P·Fᵀ`` is summed over k in order with fused multiply-adds, as numpy's
BLAS does on this machine's CPUs: P too is the same bits there, and within its last bits where a BLAS sums
otherwise (tests/unit/test_ekf_jit.py checks which, and holds both paths together). No kernel allocates.

The model and the tuning reach the kernels as one float64 vector (``constants``; indices ``C_*``), rebuilt
when the adaptation hands the filter a new model. ``cache=True``: compiled once per source version into
``__pycache__`` beside this file (or numba's user cache when that is not writable), loaded in later processes.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from magrehab.estimation import dynamics
from magrehab.estimation.ekf_storage import FILTER_LEN, N_CONSTANTS, S_C, S_F, S_P, S_Q, S_X
from numba import njit, types
from numba.extending import intrinsic

(C_GAIN, C_A, C_D, C_DP, C_FP, C_TAIL,  # coupling force, eqs. 1–2 and the continuation
 C_FK, C_DFS, C_VS, C_KV, C_SMOOTH,  # smoothed Stribeck friction of the top magnet, eq. 3
 C_VISC1, C_M1, C_M2, C_INV_M1, C_INV_M2, C_CRITICAL,  # masses, bottom drag, critical offset
 C_MAX_SUBSTEP, C_DECAY, C_FORCE_NOISE, C_FORCE_FRACTION, C_Q_BOTTOM, C_Q_TOP, C_Q_TOP_DETACHED, C_Q_DIST,
 C_VMAX, C_CAP, C_DIST_VAR0,  # EkfTuning's
 C_TWO, C_THREE) = range(N_CONSTANTS)  # exponents, read at run time: see _pow

_OPTIONS = {"cache": True, "nogil": True, "error_model": "numpy"}
_MATRIX = "float64[:, :]"
# The two entry points are compiled (or loaded from the cache) for these types at import: never in the loop.
PROPAGATE_SIGNATURE = f"boolean({_MATRIX}, {_MATRIX}, {_MATRIX}, {_MATRIX}, float64[:], float64, float64, boolean)"
UPDATE_SIGNATURE = f"UniTuple(float64, 2)({_MATRIX}, {_MATRIX}, int64, float64, float64, float64, boolean)"
DUAL_PROPAGATE_ENCODER_SIGNATURE = ("void(float64[::1], float64[::1], float64, float64, boolean, boolean, float64, "
                                    "float64)")
READ_OUT_SIGNATURE = "void(float64[::1], float64[::1])"
ENCODER_OUT_LEN = 6  # dual_propagate_encoder's results: per filter (detached 0/1, y, S)
READ_OUT_LEN = 22  # read_out's: per filter x (5), σ (5), offset σ
PROPAGATE_ENCODER_SIGNATURE = (f"Tuple((boolean, float64, float64))({_MATRIX}, {_MATRIX}, {_MATRIX}, {_MATRIX}, "
                               "float64[:], float64, float64, boolean, float64, float64)")


@intrinsic
def _fma(typingctx, a, b, c):
    """``a·b + c`` rounded once (``llvm.fma``): how numpy's BLAS sums a 5×5 product on an FMA machine."""
    signature = types.float64(a, b, c)

    def codegen(context, builder, sig, args):
        double = ir.DoubleType()
        fma = builder.module.declare_intrinsic("llvm.fma", [double], ir.FunctionType(double, [double] * 3))
        return builder.call(fma, [context.cast(builder, v, t, types.float64) for v, t in zip(args, sig.args,
                                                                                                strict=True)])

    return signature, codegen


@njit(**_OPTIONS)
def _force(c, offset):
    ad = abs(offset)
    if ad <= c[C_DP]:
        return c[C_GAIN] * (1.0 - 1.5 * offset * offset * c[C_A]) * math.atan(offset / c[C_D])
    u = (ad - c[C_DP]) / c[C_TAIL]
    f = c[C_FP] / math.pow(1.0 + u * u, c[C_TWO])
    return f if offset > 0 else -f


@njit(**_OPTIONS)
def _slope(c, offset):
    ad = abs(offset)
    if ad <= c[C_DP]:
        gain, a, d, x = c[C_GAIN], c[C_A], c[C_D], offset
        g = 1.0 - 1.5 * a * x * x
        return gain * (-3.0 * a * x * math.atan(x / d) + g * d / (d * d + x * x))
    tail = c[C_TAIL]
    u = (ad - c[C_DP]) / tail
    return -4.0 * c[C_FP] * u / (tail * math.pow(1.0 + u * u, c[C_THREE]))


@njit(**_OPTIONS)
def _friction_slope(c, v):
    vs, smooth = c[C_VS], c[C_SMOOTH]
    r = v / vs
    mag = c[C_FK] + c[C_DFS] * math.exp(-r * r)
    dmag = c[C_DFS] * math.exp(-r * r) * (-2.0 * r / vs)
    t = math.tanh(v / smooth)
    return dmag * t + mag * (1.0 - t * t) / smooth + c[C_KV]


@njit(**_OPTIONS)
def _a2(c, f, v2, ext, decay):
    r = v2 / c[C_VS]
    friction = (c[C_FK] + c[C_DFS] * math.exp(-r * r)) * math.tanh(v2 / c[C_SMOOTH]) + c[C_KV] * v2
    return (f - friction + ext) * c[C_INV_M2] - decay * v2


@njit(**_OPTIONS)
def _rk4(c, x1, v1, x2, v2, u, ext, decay, h):
    """``SmoothedDynamics.step``."""
    visc1, inv_m1 = c[C_VISC1], c[C_INV_M1]
    f = _force(c, x1 - x2)
    a1 = (u - f - visc1 * v1) * inv_m1
    a2 = _a2(c, f, v2, ext, decay)
    hh = 0.5 * h
    v1b, v2b = v1 + hh * a1, v2 + hh * a2
    f = _force(c, (x1 + hh * v1) - (x2 + hh * v2))
    b1 = (u - f - visc1 * v1b) * inv_m1
    b2 = _a2(c, f, v2b, ext, decay)
    v1c, v2c = v1 + hh * b1, v2 + hh * b2
    f = _force(c, (x1 + hh * v1b) - (x2 + hh * v2b))
    c1 = (u - f - visc1 * v1c) * inv_m1
    c2 = _a2(c, f, v2c, ext, decay)
    v1d, v2d = v1 + h * c1, v2 + h * c2
    f = _force(c, (x1 + h * v1c) - (x2 + h * v2c))
    d1 = (u - f - visc1 * v1d) * inv_m1
    d2 = _a2(c, f, v2d, ext, decay)
    w = h / 6.0
    return (x1 + w * (v1 + 2 * v1b + 2 * v1c + v1d),
            v1 + w * (a1 + 2 * b1 + 2 * c1 + d1),
            x2 + w * (v2 + 2 * v2b + 2 * v2c + v2d),
            v2 + w * (a2 + 2 * b2 + 2 * c2 + d2))


# The closed-form exp(J·h) of dynamics.py, the one the pure-Python path calls, compiled as it is.
_transition_series = njit(**_OPTIONS)(dynamics.transition_series)


@njit(**_OPTIONS)
def _transition(fm, c, x1, x2, v2, h, decay, dist_gain):
    """``SmoothedDynamics.transition`` → ``dynamics.transition_series``, written into F."""
    m1, m2 = c[C_M1], c[C_M2]
    k = _slope(c, x1 - x2)
    c2 = _friction_slope(c, v2)
    t = _transition_series(h, -k / m1 * h, -c[C_VISC1] / m1 * h, k / m2 * h, (-c2 / m2 - decay) * h,
                           dist_gain * h)
    for i in range(5):
        for j in range(5):
            fm[i, j] = t[5 * i + j]


@njit(**_OPTIONS)
def _dot_col(a, i, b, j):
    """``(a·b)[i, j]`` summed over k in order with fused multiply-adds: numpy's 5×5 dot on an FMA machine."""
    acc = 0.0
    for k in range(5):
        acc = _fma(a[i, k], b[k, j], acc)
    return acc


@njit(**_OPTIONS)
def _dot_row(a, i, b, j):
    """``(a·bᵀ)[i, j]``, summed as ``_dot_col``."""
    acc = 0.0
    for k in range(5):
        acc = _fma(a[i, k], b[j, k], acc)
    return acc


@njit(**_OPTIONS)
def _process_noise(qm, c, dt, u, detached):
    """``CouplingEKF._process_noise``: only the two 2×2 blocks and the disturbance's variance are non-zero."""
    force_sigma_n = c[C_FORCE_NOISE] + c[C_FORCE_FRACTION] * abs(u)
    q_v1 = math.pow(force_sigma_n * dt / c[C_M1], c[C_TWO]) + c[C_Q_BOTTOM] * dt
    q_v2 = (c[C_Q_TOP_DETACHED] if detached else c[C_Q_TOP]) * dt
    q_dist = 0.0 if detached else c[C_Q_DIST] * dt
    x1v1, x2v2 = q_v1 * dt / 2, q_v2 * dt / 2
    for i in range(5):
        for j in range(5):
            qm[i, j] = 0.0
    qm[0, 0], qm[0, 1], qm[1, 0], qm[1, 1] = q_v1 * dt * dt / 3, x1v1, x1v1, q_v1
    qm[2, 2], qm[2, 3], qm[3, 2], qm[3, 3] = q_v2 * dt * dt / 3, x2v2, x2v2, q_v2
    qm[4, 4] = q_dist


@njit(PROPAGATE_SIGNATURE, **_OPTIONS)
def propagate(x, p, fm, qm, c, dt, u, detached):
    """``CouplingEKF.propagate`` for ``dt > 0``: writes x, P, F and Q; returns the new ``detached``."""
    now_detached = abs(x[0, 0] - x[2, 0]) > c[C_CRITICAL]
    if detached and not now_detached:  # re-attached: learn the disturbance again
        x[4, 0] = 0.0
        for i in range(5):
            p[4, i] = 0.0
            p[i, 4] = 0.0
        p[4, 4] = c[C_DIST_VAR0]
    _process_noise(qm, c, dt, u, now_detached)
    # predict_x: RK4 sub-steps, the transition over the whole interval from its start
    n = max(1, math.ceil(dt / c[C_MAX_SUBSTEP] - 1e-9))
    h = dt / n
    x1, v1, x2, v2, dist = x[0, 0], x[1, 0], x[2, 0], x[3, 0], x[4, 0]
    if now_detached:
        decay = c[C_DECAY]
        _transition(fm, c, x1, x2, v2, dt, decay, 0.0)
    else:
        decay = 0.0
        _transition(fm, c, x1, x2, v2, dt, 0.0, c[C_INV_M2])
    for _ in range(n):
        x1, v1, x2, v2 = _rk4(c, x1, v1, x2, v2, u, dist, decay, h)
    vmax = c[C_VMAX]
    if v2 > vmax or v2 < -vmax:
        v2 = vmax if v2 > 0 else -vmax
    x[0, 0], x[1, 0], x[2, 0], x[3, 0] = x1, v1, x2, v2
    # P = F·P·Fᵀ + Q in place, no allocation: M = F·P column by column (a column of M needs only that column
    # of P), then M·Fᵀ row by row (a row needs only that row of M)
    for j in range(5):
        t0, t1, t2 = _dot_col(fm, 0, p, j), _dot_col(fm, 1, p, j), _dot_col(fm, 2, p, j)
        t3, t4 = _dot_col(fm, 3, p, j), _dot_col(fm, 4, p, j)
        p[0, j], p[1, j], p[2, j], p[3, j], p[4, j] = t0, t1, t2, t3, t4
    for i in range(5):
        t0, t1, t2 = _dot_row(p, i, fm, 0), _dot_row(p, i, fm, 1), _dot_row(p, i, fm, 2)
        t3, t4 = _dot_row(p, i, fm, 3), _dot_row(p, i, fm, 4)
        p[i, 0], p[i, 1], p[i, 2] = t0 + qm[i, 0], t1 + qm[i, 1], t2 + qm[i, 2]
        p[i, 3], p[i, 4] = t3 + qm[i, 3], t4 + qm[i, 4]
    if now_detached:  # frozen: the disturbance neither moves nor correlates with the rest
        for i in range(4):
            p[4, i] = 0.0
            p[i, 4] = 0.0
    cap = c[C_CAP]
    if p[2, 2] > cap:  # as ``P[X2, :] *= …; P[:, X2] *= …`` (the second factor sees the scaled diagonal)
        scale = math.sqrt(cap / p[2, 2])
        for i in range(5):
            p[2, i] *= scale
        scale = math.sqrt(cap / p[2, 2])
        for i in range(5):
            p[i, 2] *= scale
    return now_detached


@njit(UPDATE_SIGNATURE, **_OPTIONS)
def update(x, p, index, z, r, vmax, detached):
    """``CouplingEKF._update``: the scalar update of state ``index`` measured directly; returns (y, S)."""
    c0, c1, c2, c3, c4 = p[0, index], p[1, index], p[2, index], p[3, index], p[4, index]
    s = p[index, index] + r
    k0, k1, k2, k3, k4 = c0 / s, c1 / s, c2 / s, c3 / s, c4 / s
    y = z - x[index, 0]
    x3 = x[3, 0] + k3 * y
    if x3 > vmax or x3 < -vmax:
        x3 = vmax if x3 > 0 else -vmax
    x[0, 0] = x[0, 0] + k0 * y
    x[1, 0] = x[1, 0] + k1 * y
    x[2, 0] = x[2, 0] + k2 * y
    x[3, 0] = x3
    x[4, 0] = x[4, 0] + k4 * y
    e00 = 0.5 * ((p[0, 0] - k0 * c0) + (p[0, 0] - k0 * c0))
    e01 = 0.5 * ((p[0, 1] - k0 * c1) + (p[1, 0] - k1 * c0))
    e02 = 0.5 * ((p[0, 2] - k0 * c2) + (p[2, 0] - k2 * c0))
    e03 = 0.5 * ((p[0, 3] - k0 * c3) + (p[3, 0] - k3 * c0))
    e11 = 0.5 * ((p[1, 1] - k1 * c1) + (p[1, 1] - k1 * c1))
    e12 = 0.5 * ((p[1, 2] - k1 * c2) + (p[2, 1] - k2 * c1))
    e13 = 0.5 * ((p[1, 3] - k1 * c3) + (p[3, 1] - k3 * c1))
    e22 = 0.5 * ((p[2, 2] - k2 * c2) + (p[2, 2] - k2 * c2))
    e23 = 0.5 * ((p[2, 3] - k2 * c3) + (p[3, 2] - k3 * c2))
    e33 = 0.5 * ((p[3, 3] - k3 * c3) + (p[3, 3] - k3 * c3))
    e44 = 0.5 * ((p[4, 4] - k4 * c4) + (p[4, 4] - k4 * c4))
    if detached:  # frozen disturbance: uncorrelated with the rest
        e04 = e14 = e24 = e34 = 0.0
    else:
        e04 = 0.5 * ((p[0, 4] - k0 * c4) + (p[4, 0] - k4 * c0))
        e14 = 0.5 * ((p[1, 4] - k1 * c4) + (p[4, 1] - k4 * c1))
        e24 = 0.5 * ((p[2, 4] - k2 * c4) + (p[4, 2] - k4 * c2))
        e34 = 0.5 * ((p[3, 4] - k3 * c4) + (p[4, 3] - k4 * c3))
    p[0, 0], p[0, 1], p[0, 2], p[0, 3], p[0, 4] = e00, e01, e02, e03, e04
    p[1, 0], p[1, 1], p[1, 2], p[1, 3], p[1, 4] = e01, e11, e12, e13, e14
    p[2, 0], p[2, 1], p[2, 2], p[2, 3], p[2, 4] = e02, e12, e22, e23, e24
    p[3, 0], p[3, 1], p[3, 2], p[3, 3], p[3, 4] = e03, e13, e23, e33, e34
    p[4, 0], p[4, 1], p[4, 2], p[4, 3], p[4, 4] = e04, e14, e24, e34, e44
    return y, s


@njit(PROPAGATE_ENCODER_SIGNATURE, **_OPTIONS)
def propagate_encoder(x, p, fm, qm, c, dt, u, detached, z, r):
    """``CouplingEKF.propagate_and_fuse_encoder`` for ``dt > 0``, a filter's whole per-sample sequence in one call:
    ``propagate``; magnets apart, ``decorrelate_top``; ``update`` with the encoder. Returns (detached, y, S)."""
    now_detached = propagate(x, p, fm, qm, c, dt, u, detached)
    if now_detached:
        for i in range(2):
            for j in range(2, 4):
                p[j, i] = 0.0
                p[i, j] = 0.0
    y, s = update(x, p, 0, z, r, c[C_VMAX], now_detached)
    return now_detached, y, s


def set_tuning(c: np.ndarray, tuning, decay_per_s: float) -> None:
    """Write ``EkfTuning``'s part of the constants vector (plain Python; run once per filter)."""
    c[C_MAX_SUBSTEP], c[C_DECAY] = tuning.max_substep_s, decay_per_s
    c[C_FORCE_NOISE], c[C_FORCE_FRACTION] = tuning.motor_force_noise_n, tuning.motor_force_noise_fraction
    c[C_Q_BOTTOM] = tuning.accel_noise_bottom_mps2_per_rthz**2
    c[C_Q_TOP] = tuning.accel_noise_top_mps2_per_rthz**2
    c[C_Q_TOP_DETACHED] = tuning.accel_noise_top_detached_mps2_per_rthz**2
    c[C_Q_DIST] = tuning.disturbance_walk_n_per_rthz**2
    c[C_VMAX], c[C_CAP] = tuning.max_top_speed_mps, tuning.max_position_sigma_m**2
    c[C_DIST_VAR0] = tuning.initial_disturbance_sigma_n**2
    c[C_SMOOTH] = tuning.friction_smoothing_mps
    # CPython's ``x ** 2`` calls libm's pow, which is not always x·x rounded; with a constant exponent LLVM
    # would turn pow into multiplications, so the exponents are data.
    c[C_TWO], c[C_THREE] = 2.0, 3.0


def set_model(c: np.ndarray, model) -> None:
    """Write the ``PlatformModel``'s part of the constants vector (plain Python; once per model)."""
    cf, fr = model.coupling, model.top_friction
    c[C_GAIN], c[C_A], c[C_D] = cf.gain_n, cf.a_per_m2, cf.separation_m
    c[C_DP], c[C_FP], c[C_TAIL] = cf.peak_offset_m, cf.peak_force_n, cf.tail_length_m
    c[C_FK], c[C_DFS], c[C_VS], c[C_KV] = fr.kinetic_n, fr.static_n - fr.kinetic_n, fr.stribeck_velocity_mps, \
        fr.viscous_ns_per_m
    c[C_VISC1], c[C_M1], c[C_M2] = model.bottom_viscous_ns_per_m, model.m1_kg, model.m2_kg
    c[C_INV_M1], c[C_INV_M2] = 1.0 / model.m1_kg, 1.0 / model.m2_kg
    c[C_CRITICAL] = model.critical_offset_m


@njit(**_OPTIONS)
def _views(buf, o):
    """One filter's (x, P, F, Q, constants) in the dual vector at offset ``o`` (ekf_storage's layout)."""
    return (buf[o + S_X:o + S_P].reshape((5, 1)), buf[o + S_P:o + S_F].reshape((5, 5)),
            buf[o + S_F:o + S_Q].reshape((5, 5)), buf[o + S_Q:o + S_C].reshape((5, 5)), buf[o + S_C:o + FILTER_LEN])


@njit(DUAL_PROPAGATE_ENCODER_SIGNATURE, **_OPTIONS)
def dual_propagate_encoder(buf, out, dt, u, detached_a, detached_b, z, r):
    """``propagate_encoder`` for both filters of the dual vector (ekf_storage.DUAL_LEN) in one call, the same
    inputs for each; per filter (detached as 0/1, y, S) into ``out``."""
    for f in range(2):
        x, p, fm, qm, c = _views(buf, f * FILTER_LEN)
        detached, y, s = propagate_encoder(x, p, fm, qm, c, dt, u, detached_a if f == 0 else detached_b, z, r)
        out[3 * f] = 1.0 if detached else 0.0
        out[3 * f + 1] = y
        out[3 * f + 2] = s


@njit(READ_OUT_SIGNATURE, **_OPTIONS)
def read_out(buf, out):
    """Per filter of the dual vector: x (5), σ (5) and the offset's σ, as ``CouplingEKF.state``, ``sigma`` and
    ``offset_sigma_m`` compute them (the same expressions), into ``out``."""
    for f in range(2):
        o, k = f * FILTER_LEN, 11 * f
        for i in range(5):
            out[k + i] = buf[o + S_X + i]
            v = buf[o + S_P + 6 * i]
            out[k + 5 + i] = 0.0 if v < 0.0 else math.sqrt(v)
        var = buf[o + S_P] + buf[o + S_P + 12] - 2 * buf[o + S_P + 2]
        out[k + 10] = math.sqrt(var if var > 0.0 else 0.0)
