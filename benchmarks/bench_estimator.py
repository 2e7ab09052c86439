"""Cost of the estimator: one EKF step (predict + encoder update) of our filterpy-based filter against a
minimal numpy implementation of the same step (the baseline, measured in the same run), the model's share
of it (prediction: RK4 + transition Jacobian), and the whole dual estimator (both EKFs predict + update +
fusion) per sample and as a CPU share at 200 Hz and 1 kHz. Prints ONE JSON line; ratios, not absolute
times, are what to compare across machines. CPU time (process_time), so a loaded host inflates less.
Target: dual step ≤ 40 µs.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from magrehab.contracts.config import load_platform  # noqa: E402
from magrehab.estimation.ekf import CouplingEKF, EkfTuning  # noqa: E402
from magrehab.estimation.estimator import DualEstimator, EstimatorInput  # noqa: E402
from magrehab.estimation.model import PlatformModel  # noqa: E402

N = 20_000


def _minimal_step(x, p, q, r, dt, u, model, smooth):
    """The same EKF step in plain numpy: Euler-free RK4 of the model, F from the Jacobian, scalar update."""
    def f(s):
        d = model.derivatives((s[0], s[1], s[2], s[3]), u, s[4], smooth)
        return np.array([d[0], d[1], d[2], d[3], 0.0])
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    j = np.zeros((5, 5))
    j[:4, :4] = model.jacobian((x[0], x[1], x[2], x[3]), smooth)
    j[3, 4] = 1.0 / model.m2_kg
    a = j * dt
    phi = np.eye(5) + a + a @ a / 2 + a @ a @ a / 6 + a @ a @ a @ a / 24
    x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    p = phi @ p @ phi.T + q
    s = p[0, 0] + r
    k = p[:, 0] / s
    x = x + k * (0.3 - x[0])
    p = p - np.outer(k, p[:, 0])
    return x, p


def _per_call_us(fn, n=N) -> float:
    t0 = time.process_time()
    for i in range(n):
        fn(i)
    return (time.process_time() - t0) / n * 1e6


def main() -> None:
    params = load_platform()
    model = PlatformModel.from_params(params)
    tuning = EkfTuning()
    ekf = CouplingEKF(model, tuning, 0.3)

    def ours(_i):
        ekf.propagate(0.005, 1.0)
        ekf.update_encoder(0.3, 1e-10)

    state = {"x": np.array([0.3, 0.0, 0.3, 0.0, 0.0]), "p": np.eye(5) * 1e-6}
    q = np.eye(5) * 1e-10

    def minimal(_i):
        state["x"], state["p"] = _minimal_step(state["x"], state["p"], q, 1e-10, 0.005, 1.0, model,
                                               tuning.friction_smoothing_mps)

    def model_only(_i):  # what the model costs inside the step: RK4 prediction + transition Jacobian
        ekf._dt_s, ekf._motor_force_n = 0.005, 1.0
        ekf.predict_x()

    ours_us = min(_per_call_us(ours) for _ in range(3))
    minimal_us = min(_per_call_us(minimal) for _ in range(3))
    model_us = min(_per_call_us(model_only) for _ in range(3))

    result = {"bench": "estimator", "ekf_step_us": round(ours_us, 2), "minimal_numpy_step_us": round(minimal_us, 2),
              "ratio_ours_to_minimal": round(ours_us / minimal_us, 3), "model_predict_x_us": round(model_us, 2)}
    for rate in (200, 1000):
        period_us = round(1e6 / rate)
        n = 5 * rate
        inputs = [EstimatorInput(i, i * period_us, 0.3 + 1e-4 * math.sin(i / rate), 0.3, 0, i * 33 // rate, 1.0)
                  for i in range(n)]
        cpu_s = math.inf
        for _ in range(3):  # the best of three: the host is shared
            est = DualEstimator(params)
            t0 = time.process_time()
            for s in inputs:
                est.step(s)
            cpu_s = min(cpu_s, time.process_time() - t0)
        result[f"dual_step_us_{rate}hz"] = round(cpu_s / n * 1e6, 2)
        result[f"estimator_cpu_fraction_{rate}hz"] = round(cpu_s / (n / rate), 4)
    result["ratio_dual_step_to_minimal"] = round(result["dual_step_us_200hz"] / minimal_us, 3)
    result["target_dual_step_us"] = 40
    print(json.dumps(result))


if __name__ == "__main__":
    main()
