"""Cost of the estimator: one EKF step (predict + encoder update) of our filterpy-based filter against a
minimal numpy implementation of the same step (the baseline, measured in the same run), the model's share
of it (prediction: RK4 + transition Jacobian), and the whole dual estimator (both EKFs predict + update +
fusion) per sample and as a CPU share at 200 Hz and 1 kHz. Each is measured on both paths in the same run:
the compiled kernels (numba, the default) and the pure-Python path (``MAGREHAB_JIT=0``), with their ratio.
Then the first-use cost of the kernels in fresh processes (import numba + load from its cache, or compile
into an empty cache), beside the same process's numpy import as the baseline. Prints ONE JSON line; ratios,
not absolute times, are what to compare across machines. CPU time (process_time), so a loaded host inflates
less. Target: dual step ≤ 40 µs.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from magrehab.contracts.config import load_platform  # noqa: E402
from magrehab.estimation import jit  # noqa: E402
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


_FIRST_USE = """
import time
c0 = time.process_time()
import numpy
c1 = time.process_time()
from magrehab.contracts.config import load_platform
from magrehab.estimation.estimator import DualEstimator
params = load_platform()
c2, w2 = time.process_time(), time.perf_counter()
est = DualEstimator(params)
c3, w3 = time.process_time(), time.perf_counter()
print(c1 - c0, c3 - c2, w3 - w2, est.jit)
"""


def _first_use(cache_dir: str) -> dict[str, float]:
    """Build a DualEstimator in a fresh process (numba's cache in ``cache_dir``): CPU-s and wall-s of it."""
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    env.pop(jit.JIT_ENV, None)
    out = subprocess.run([sys.executable, "-c", _FIRST_USE], capture_output=True, text=True, check=True, env=env,
                         timeout=600).stdout.split()
    numpy_cpu, cpu, wall, used = float(out[0]), float(out[1]), float(out[2]), out[3] == "True"
    if not used:
        raise SystemExit("bench_estimator: the compiled kernels did not load in a fresh process")
    return {"cpu_s": round(cpu, 3), "wall_s": round(wall, 3), "numpy_import_cpu_s": round(numpy_cpu, 3),
            "ratio_to_numpy_import": round(cpu / numpy_cpu, 2)}


def _dual_cpu_s(params, inputs, use_jit: bool) -> float:
    best = math.inf
    for _ in range(3):  # the best of three: the host is shared
        est = DualEstimator(params, jit=use_jit)
        t0 = time.process_time()
        for s in inputs:
            est.step(s)
        best = min(best, time.process_time() - t0)
    return best


def main() -> None:
    params = load_platform()
    model = PlatformModel.from_params(params)
    tuning = EkfTuning()
    status = jit.status()
    if not status.enabled:
        raise SystemExit(f"bench_estimator: the compiled kernels are not available ({status.reason})")
    ekfs = {path: CouplingEKF(model, tuning, 0.3, jit=path == "jit") for path in ("jit", "python")}

    def step_of(ekf):
        def step(_i):
            ekf.propagate(0.005, 1.0)
            ekf.update_encoder(0.3, 1e-10)
        return step

    state = {"x": np.array([0.3, 0.0, 0.3, 0.0, 0.0]), "p": np.eye(5) * 1e-6}
    q = np.eye(5) * 1e-10

    def minimal(_i):
        state["x"], state["p"] = _minimal_step(state["x"], state["p"], q, 1e-10, 0.005, 1.0, model,
                                               tuning.friction_smoothing_mps)

    py = ekfs["python"]

    def model_only(_i):  # what the model costs inside the Python path's step: RK4 prediction + transition Jacobian
        py._dt_s, py._motor_force_n = 0.005, 1.0
        py.predict_x()

    ours_us = min(_per_call_us(step_of(ekfs["jit"])) for _ in range(3))
    python_us = min(_per_call_us(step_of(py)) for _ in range(3))
    minimal_us = min(_per_call_us(minimal) for _ in range(3))
    model_us = min(_per_call_us(model_only) for _ in range(3))

    result = {"bench": "estimator", "jit": status.reason, "ekf_step_us": round(ours_us, 2),
              "ekf_step_us_python": round(python_us, 2), "minimal_numpy_step_us": round(minimal_us, 2),
              "ratio_ours_to_minimal": round(ours_us / minimal_us, 3),
              "ratio_ekf_step_jit_to_python": round(ours_us / python_us, 3),
              "model_predict_x_us_python": round(model_us, 2)}
    for rate in (200, 1000):
        period_us = round(1e6 / rate)
        n = 5 * rate
        inputs = [EstimatorInput(i, i * period_us, 0.3 + 1e-4 * math.sin(i / rate), 0.3, 0, i * 33 // rate, 1.0)
                  for i in range(n)]
        cpu_s, cpu_python_s = _dual_cpu_s(params, inputs, True), _dual_cpu_s(params, inputs, False)
        result[f"dual_step_us_{rate}hz"] = round(cpu_s / n * 1e6, 2)
        result[f"dual_step_us_{rate}hz_python"] = round(cpu_python_s / n * 1e6, 2)
        result[f"ratio_dual_step_jit_to_python_{rate}hz"] = round(cpu_s / cpu_python_s, 3)
        result[f"estimator_cpu_fraction_{rate}hz"] = round(cpu_s / (n / rate), 4)
        result[f"estimator_cpu_fraction_{rate}hz_python"] = round(cpu_python_s / (n / rate), 4)
    result["ratio_dual_step_to_minimal"] = round(result["dual_step_us_200hz"] / minimal_us, 3)
    result["target_dual_step_us"] = 40
    with tempfile.TemporaryDirectory(prefix="bench-numba-cache-") as cache:
        result["first_use_compile"] = _first_use(cache)  # an empty cache: what a fresh clone's first process pays
        result["first_use_cached"] = _first_use(cache)  # every later process
    # The break-even: samples a process must estimate before the cached load has paid for itself.
    saved_us = result["dual_step_us_200hz_python"] - result["dual_step_us_200hz"]
    result["break_even_samples_200hz"] = round(result["first_use_cached"]["cpu_s"] * 1e6 / saved_us) \
        if saved_us > 0 else None
    print(json.dumps(result))


if __name__ == "__main__":
    main()
