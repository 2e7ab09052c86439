"""One EKF on the paper's model, with a disturbance-force state: filterpy's ExtendedKalmanFilter, nonlinear.

State ``[x1_m, v1_mps, x2_m, v2_mps, disturbance_n]``. The fifth state is a slowly varying force on the
top magnet (the hand, unmodelled friction): DESIGN.md §6 found it worth 2× in accuracy, because it lets the
offset be read from the bottom magnet's force balance while the patient pushes. It is frozen (no process
noise, no coupling into the update) while the filter believes the magnets are detached, where it is not
observable and would otherwise soak up the error.

filterpy's EKF is linear in ``predict()``: we override ``predict_x`` to integrate the nonlinear model with
RK4 sub-steps and set ``F`` (the discrete transition Jacobian, exp(J·dt) to RK4's order) before
``predict()`` uses it (../shared/STACK.md). The model's side of a step (RK4, ``Q``, the scalar update) is
arithmetic on Python floats with one numpy array built per result: at 5×5, numpy's per-call cost is larger
than the arithmetic.

Where numba is available (``magrehab.estimation.jit``), ``propagate`` and the updates are instead one call
each of a compiled kernel (``ekf_kernels``) writing into the same ``x``, ``P``, ``F`` and ``Q``: the same
expressions and, where numpy's BLAS sums with FMA as here, the same bits. filterpy's ``predict``/``update`` and
this file's Python path stay the reference; ``x_prior``/``P_prior`` are then not refreshed (nothing reads
them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from magrehab.estimation import ekf_storage, jit
from magrehab.estimation.ekf_storage import N_STATES
from magrehab.estimation.filterpy_ekf import extended_kalman_filter
from magrehab.estimation.model import PlatformModel

ExtendedKalmanFilter = extended_kalman_filter()  # filterpy's, without its package's scipy imports
jit_kernels = jit.kernels

X1, V1, X2, V2, DIST = range(N_STATES)
H_ENCODER = np.array([[1.0, 0.0, 0.0, 0.0, 0.0]])
H_LASER = np.array([[0.0, 0.0, 1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class EkfTuning:
    """Noise model and numerics of the filters. Units in the names; each default says why."""

    # Integration sub-step: RK4 at 5 ms keeps ω·h ≈ 0.7 for the ~23 Hz coupling mode, well inside RK4's
    # stability region (2.8); the measurement updates at every sample correct the small phase error.
    max_substep_s: float = 5e-3
    # tanh smoothing of sgn(v) in the friction model; wide enough that the filter's Jacobian stays tame.
    friction_smoothing_mps: float = 2e-3
    # Unmodelled accelerations (continuous white-noise densities), bottom and top magnet.
    # Tuned on simulated participants (hand forces ≤ 3 N RMS, ±15 % mismatch): the top magnet's unmodelled
    # acceleration is small once the disturbance state carries the hand; a larger value lets the offset
    # wander with the motor-force noise (0.2 → 0.05 cut the worst coupled x2 RMSE by ~20 %).
    accel_noise_bottom_mps2_per_rthz: float = 0.05
    accel_noise_top_mps2_per_rthz: float = 0.05
    # While detached the hand's force on the top magnet is unknown (a spasm: tens of newtons on ~1.5 kg) and
    # the frozen disturbance cannot follow it: the top magnet's acceleration noise is then much larger, so
    # the laser, not a model that lost the magnet, decides where it is.
    accel_noise_top_detached_mps2_per_rthz: float = 3.0
    # ... and the arm carried on the armrest damps its velocity (a spasm's excursion ends within ~0.5 s):
    # without this prior a laser outlier could set the free magnet's velocity running away between readings.
    detached_velocity_decay_s: float = 0.2
    # Physical bound on the armrest's speed (a human arm, even in a spasm).
    max_top_speed_mps: float = 2.0
    # Random walk of the disturbance force: a voluntary push changes by a few newtons within ~0.3 s
    # (3 → 10 N/√s cut the worst coupled x2 RMSE by ~15 %; 20+ lets noise in).
    disturbance_walk_n_per_rthz: float = 10.0
    # Motor force read-out noise, as the firmware reports it (platform file's motor.* noise).
    motor_force_noise_n: float = 0.05
    motor_force_noise_fraction: float = 0.05
    # Initial uncertainty.
    initial_position_sigma_m: float = 1e-3
    initial_velocity_sigma_mps: float = 1e-2
    initial_disturbance_sigma_n: float = 2.0
    # Cap on the position variance of the top magnet: beyond this the estimate is meaningless anyway.
    max_position_sigma_m: float = 1.0


class _StoredArray:
    """A filterpy array attribute (``x``, ``P``, ``F``, ``Q``) kept in the filter's ``storage``: reading gives
    its view (``_x``, ``_p``…), assigning copies into it, so the kernels' flat storage stays the filter's."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.view = "_" + name.lower()

    def __get__(self, obj: object, owner: type | None = None) -> np.ndarray:
        return getattr(obj, self.view) if obj is not None else self  # type: ignore[return-value]

    def __set__(self, obj: object, value: np.ndarray) -> None:
        getattr(obj, self.view)[...] = value


class CouplingEKF(ExtendedKalmanFilter):
    """The 5-state EKF. ``propagate(dt_s, motor_force_n)`` then ``update_encoder`` / ``update_laser``.

    ``jit=False`` keeps the pure-Python path even where the compiled kernels are available. ``x``, ``P``, ``F``
    and ``Q`` are views into one flat vector (``ekf_storage``; ``storage``, or the filter's own): assigning one
    (filterpy's ``self.P = …``) writes into it, so the kernels, which take the vector, always see the filter."""

    def __init__(self, model: PlatformModel, tuning: EkfTuning, x1_m: float, x2_m: float | None = None,
                 jit: bool = True, storage: np.ndarray | None = None) -> None:
        self.storage = np.zeros(ekf_storage.FILTER_LEN) if storage is None else storage
        self._x, self._p, self._f, self._q, self._constants = ekf_storage.views(self.storage)
        super().__init__(dim_x=N_STATES, dim_z=1)
        self.tuning = tuning
        self._kernels = jit_kernels() if jit else None
        self.model = model
        self.x = np.array([[x1_m], [0.0], [x1_m if x2_m is None else x2_m], [0.0], [0.0]])
        self.P = np.diag([tuning.initial_position_sigma_m**2, tuning.initial_velocity_sigma_mps**2,
                          tuning.initial_position_sigma_m**2, tuning.initial_velocity_sigma_mps**2,
                          tuning.initial_disturbance_sigma_n**2])
        self._dt_s = 0.0
        self._motor_force_n = 0.0
        self.detached = False
        self._max_substep_s = tuning.max_substep_s
        self._decay_per_s = 1.0 / tuning.detached_velocity_decay_s
        self._force_noise_n, self._force_noise_fraction = tuning.motor_force_noise_n, tuning.motor_force_noise_fraction
        self._q_bottom = tuning.accel_noise_bottom_mps2_per_rthz**2
        self._q_top = tuning.accel_noise_top_mps2_per_rthz**2
        self._q_top_detached = tuning.accel_noise_top_detached_mps2_per_rthz**2
        self._q_dist = tuning.disturbance_walk_n_per_rthz**2
        self._vmax = tuning.max_top_speed_mps
        self._cap_m2 = tuning.max_position_sigma_m**2
        # F and Q are rewritten in place every prediction (through flat views: a third cheaper than a new
        # array); filterpy's ``predict`` only reads them.
        self.F, self.Q = np.eye(N_STATES), np.zeros((N_STATES, N_STATES))
        self._f_flat, self._q_flat = self._f.reshape(-1), self._q.reshape(-1)
        if self._kernels is not None:
            self._kernels.set_tuning(self._constants, tuning, self._decay_per_s)

    # filterpy's arrays, kept in ``storage`` (an assignment copies into it; the shape must match)
    x = _StoredArray()
    P = _StoredArray()  # filterpy's names
    F = _StoredArray()
    Q = _StoredArray()

    @property
    def model(self) -> PlatformModel:
        return self._model

    @model.setter
    def model(self, model: PlatformModel) -> None:
        """Bind the model's equations (magrehab.estimation.dynamics): RK4 step and Jacobian, once per model — also
        when the online adaptation hands the filter a rebuilt one."""
        self._model = model
        dyn = model.smoothed(self.tuning.friction_smoothing_mps)
        self._step, self._transition_fn = dyn.step, dyn.transition
        self._critical_m = model.critical_offset_m
        self._dist_gain = 1.0 / model.m2_kg
        if self._kernels is not None:
            self._kernels.set_model(self._constants, model)

    # -- prediction ---------------------------------------------------------------------------------------
    def _transition(self, x1: float, x2: float, v2: float, dt: float) -> None:
        """Discrete transition Jacobian over ``dt``: exp(J·dt) to fourth order (RK4's), J at the start, in
        closed form on Python floats (``dynamics.transition_series``; equal to the matrix series to ~1e-15
        relative, not bit for bit). The coupling mode has ω·dt ≈ 0.7 at 200 Hz, so a second-order series
        would be 8 % off."""
        if self.detached:
            self._f_flat[:] = self._transition_fn(x1, x2, v2, dt, self._decay_per_s, 0.0)
        else:
            self._f_flat[:] = self._transition_fn(x1, x2, v2, dt, 0.0, self._dist_gain)

    def predict_x(self, u: float = 0.0) -> None:
        """Integrate the model over the pending interval with RK4 sub-steps; also writes ``self.F``."""
        dt = self._dt_s
        n = max(1, math.ceil(dt / self._max_substep_s - 1e-9))
        h = dt / n
        x1, v1, x2, v2, dist = self.x.ravel().tolist()
        self._transition(x1, x2, v2, dt)
        force_n = self._motor_force_n
        decay = self._decay_per_s if self.detached else 0.0
        step = self._step
        for _ in range(n):
            x1, v1, x2, v2 = step(x1, v1, x2, v2, force_n, dist, decay, h)
        vmax = self._vmax
        if v2 > vmax or v2 < -vmax:  # the physical bound on the armrest's speed
            v2 = vmax if v2 > 0 else -vmax
        self.x[:, 0] = (x1, v1, x2, v2, dist)

    def _process_noise(self, dt: float) -> None:
        """Writes Q over ``dt`` (only its two 2×2 blocks and the disturbance's variance are ever non-zero)."""
        u = abs(self._motor_force_n)
        force_sigma_n = self._force_noise_n + self._force_noise_fraction * u
        q_v1 = (force_sigma_n * dt / self.model.m1_kg) ** 2 + self._q_bottom * dt
        q_v2 = (self._q_top_detached if self.detached else self._q_top) * dt
        q_dist = 0.0 if self.detached else self._q_dist * dt
        # Position noise from velocity noise over the interval (white-acceleration model, first order).
        x1v1, x2v2 = q_v1 * dt / 2, q_v2 * dt / 2
        self._q_flat[:] = (q_v1 * dt * dt / 3, x1v1, 0.0, 0.0, 0.0,
                               x1v1, q_v1, 0.0, 0.0, 0.0,
                               0.0, 0.0, q_v2 * dt * dt / 3, x2v2, 0.0,
                               0.0, 0.0, x2v2, q_v2, 0.0,
                               0.0, 0.0, 0.0, 0.0, q_dist)

    def propagate(self, dt_s: float, motor_force_n: float) -> None:
        """Predict over ``dt_s`` of device time with the measured motor force as the (held) input."""
        if dt_s <= 0:
            return
        kernels = self._kernels
        if kernels is not None:
            self.detached = kernels.propagate(self.x, self.P, self.F, self.Q, self._constants, dt_s, motor_force_n,
                                              self.detached)
            return
        was_detached = self.detached
        x = self.x
        self.detached = abs(x.item(X1, 0) - x.item(X2, 0)) > self._critical_m
        if was_detached and not self.detached:
            self._restart_disturbance()
        self._dt_s = dt_s
        self._motor_force_n = motor_force_n
        self._process_noise(dt_s)
        self.predict()  # predict_x bounds the top magnet's speed
        if self.detached:  # frozen: the disturbance neither moves nor correlates with the rest
            self.P[DIST, :DIST] = 0.0
            self.P[:DIST, DIST] = 0.0
        cap = self._cap_m2
        if self.P.item(X2, X2) > cap:
            self.P[X2, :] *= math.sqrt(cap / self.P[X2, X2])
            self.P[:, X2] *= math.sqrt(cap / self.P[X2, X2])

    def propagate_and_fuse_encoder(self, dt_s: float, motor_force_n: float, x1_m: float, variance_m2: float
                                   ) -> tuple[float, float]:
        """A filter's per-sample sequence: ``propagate``; magnets apart, ``decorrelate_top``; ``update_encoder``
        (its innovation and variance). One kernel call where numba is available, the same arithmetic."""
        kernels = self._kernels
        if kernels is not None and dt_s > 0:
            self.detached, y, s = kernels.propagate_encoder(self.x, self.P, self.F, self.Q, self._constants, dt_s,
                                                            motor_force_n, self.detached, x1_m, variance_m2)
            return y, s
        self.propagate(dt_s, motor_force_n)
        if self.detached:
            self.decorrelate_top()
        return self.update_encoder(x1_m, variance_m2)

    def decorrelate_top(self) -> None:
        """Magnets apart: what the encoder says of the bottom magnet says nothing of the top one. Without this the
        covariance left from the coupled phase lets every encoder update push the lost top magnet's velocity."""
        p = self.P
        p[X2:DIST, X1:X2] = 0.0
        p[X1:X2, X2:DIST] = 0.0

    # -- updates --------------------------------------------------------------------------------------------
    def innovation(self, index: int, z: float, r: float) -> tuple[float, float]:
        """Innovation and its variance for a direct measurement of state ``index``, at the prior (gating)."""
        return z - self.x.item(index, 0), self.P.item(index, index) + r

    def _update(self, index: int, z: float, r: float) -> tuple[float, float]:
        """Scalar update of a position measured directly (H selects one state).

        Same algebra as filterpy's ``update`` (tests/unit/test_ekf.py checks it to 1e-12), without its per-call
        overhead (deepcopy, a general matrix inverse), and written out on Python floats: ``x + k·y`` and the
        symmetrised ``P − k·Pᴴᵀ``, ``0.5·(A + Aᵀ)``, element by element, the same operations numpy's array
        form did (so the same bits) for three numpy calls instead of fifteen. filterpy's per-update records
        (``y``, ``S``, ``K``) are not kept: it returns the innovation and its variance (``innovation``'s, at the
        prior).
        """
        kernels = self._kernels
        if kernels is not None:
            return kernels.update(self.x, self.P, index, z, r, self._vmax, self.detached)
        rows = self.P.tolist()
        (p00, p01, p02, p03, p04), (p10, p11, p12, p13, p14), (p20, p21, p22, p23, p24), \
            (p30, p31, p32, p33, p34), (p40, p41, p42, p43, p44) = rows
        c0, c1, c2, c3, c4 = col = [row[index] for row in rows]  # P·Hᵀ
        s = col[index] + r
        k0, k1, k2, k3, k4 = c0 / s, c1 / s, c2 / s, c3 / s, c4 / s
        xs = self.x.ravel().tolist()
        y = z - xs[index]
        x0, x1, x2, x3, x4 = xs
        x3 = x3 + k3 * y
        vmax = self._vmax
        if x3 > vmax or x3 < -vmax:  # the physical bound on the armrest's speed
            x3 = vmax if x3 > 0 else -vmax
        self.x[:, 0] = (x0 + k0 * y, x1 + k1 * y, x2 + k2 * y, x3, x4 + k4 * y)
        e00 = 0.5 * ((p00 - k0 * c0) + (p00 - k0 * c0))
        e01 = 0.5 * ((p01 - k0 * c1) + (p10 - k1 * c0))
        e02 = 0.5 * ((p02 - k0 * c2) + (p20 - k2 * c0))
        e03 = 0.5 * ((p03 - k0 * c3) + (p30 - k3 * c0))
        e11 = 0.5 * ((p11 - k1 * c1) + (p11 - k1 * c1))
        e12 = 0.5 * ((p12 - k1 * c2) + (p21 - k2 * c1))
        e13 = 0.5 * ((p13 - k1 * c3) + (p31 - k3 * c1))
        e22 = 0.5 * ((p22 - k2 * c2) + (p22 - k2 * c2))
        e23 = 0.5 * ((p23 - k2 * c3) + (p32 - k3 * c2))
        e33 = 0.5 * ((p33 - k3 * c3) + (p33 - k3 * c3))
        e44 = 0.5 * ((p44 - k4 * c4) + (p44 - k4 * c4))
        if self.detached:  # frozen disturbance: uncorrelated with the rest
            e04 = e14 = e24 = e34 = 0.0
        else:
            e04 = 0.5 * ((p04 - k0 * c4) + (p40 - k4 * c0))
            e14 = 0.5 * ((p14 - k1 * c4) + (p41 - k4 * c1))
            e24 = 0.5 * ((p24 - k2 * c4) + (p42 - k4 * c2))
            e34 = 0.5 * ((p34 - k3 * c4) + (p43 - k4 * c3))
        self.P = np.array((e00, e01, e02, e03, e04, e01, e11, e12, e13, e14, e02, e12, e22, e23, e24,
                           e03, e13, e23, e33, e34, e04, e14, e24, e34, e44)).reshape(N_STATES, N_STATES)
        return y, s

    def update_encoder(self, x1_m: float, variance_m2: float) -> tuple[float, float]:
        """Fuse an encoder reading; returns its innovation and the innovation's variance."""
        return self._update(X1, x1_m, variance_m2)

    def update_laser(self, x2_m: float, variance_m2: float) -> tuple[float, float]:
        """Fuse a laser reading; returns its innovation and the innovation's variance."""
        return self._update(X2, x2_m, variance_m2)

    def _restart_disturbance(self) -> None:
        """Re-attached: the value frozen at the detachment (often a spasm's) is stale; learn it again."""
        self.x[DIST, 0] = 0.0
        self.P[DIST, :] = 0.0
        self.P[:, DIST] = 0.0
        self.P[DIST, DIST] = self.tuning.initial_disturbance_sigma_n**2

    def reset_top_to(self, x2_m: float, sigma_m: float) -> None:
        """Re-initialise the top magnet at a trusted measurement (after persistent laser rejection)."""
        self.x[X2, 0] = x2_m
        self.x[V2, 0] = 0.0
        self.P[X2, :] = 0.0
        self.P[:, X2] = 0.0
        self.P[V2, :] = 0.0
        self.P[:, V2] = 0.0
        self.P[X2, X2] = sigma_m**2
        self.P[V2, V2] = self.tuning.initial_velocity_sigma_mps**2

    # -- read-out -----------------------------------------------------------------------------------------------
    @property
    def state(self) -> tuple[float, ...]:
        return tuple(self.x.ravel().tolist())

    @property
    def sigma(self) -> tuple[float, ...]:
        """σ of each state; a negative variance (rounding) reads as 0, NaN stays NaN (as ``sqrt(max(v, 0))``)."""
        sqrt = math.sqrt
        p = self.P.ravel().tolist()  # one list of 25 costs less than a diagonal view and its list
        return tuple([0.0 if v < 0.0 else sqrt(v) for v in (p[0], p[6], p[12], p[18], p[24])])

    @property
    def offset_sigma_m(self) -> float:
        item = self.P.item
        var = item(X1, X1) + item(X2, X2) - 2 * item(X1, X2)
        return math.sqrt(var if var > 0.0 else 0.0)
