"""The compiled EKF kernels (estimation/ekf_kernels.py) against the pure-Python path they replace.

Both paths run on the same device samples of a closed-loop simulated session that detaches, loses the laser,
sees laser outliers and adapts a mismatched model. Where numpy's BLAS sums a 5×5 product with sequential
fused multiply-adds (as on this machine), the estimates must be the same bits; elsewhere within 1e-9.
"""

from __future__ import annotations

import math
import subprocess
from fractions import Fraction

import numpy as np
import pytest
from magrehab.contracts.paths import PROTOCOLS_DIR
from magrehab.contracts.units import encoder_x1_m, laser_x2_m
from magrehab.drivers.protocol import Command, Sample
from magrehab.drivers.sim.firmware import SimulatedFirmware
from magrehab.drivers.sim.plant import PlantState
from magrehab.drivers.sim.scenario import LaserBlock, Participant, Perturbation, Scenario
from magrehab.estimation import jit
from magrehab.estimation.ekf import CouplingEKF, EkfTuning
from magrehab.estimation.estimator import SENSORLESS, DualEstimator, EstimatorInput
from magrehab.estimation.model import PlatformModel
from magrehab.scheduler.protocol_file import load_protocol
from magrehab.scheduler.trajectory import TrajectoryScheduler

from tests.support import PYTHON

REL = 1e-9


def _numpy_sums_with_sequential_fma() -> bool:
    """Is ``np.dot`` of 5×5 float64 here ``fma(a[i,k], b[k,j], acc)`` over k in order (what the kernel does)?"""
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.normal(size=(5, 5)), rng.normal(size=(5, 5))
        got = np.dot(a, b)
        for i in range(5):
            for j in range(5):
                acc = Fraction(0)
                for k in range(5):
                    acc = Fraction(float(Fraction(a[i, k]) * Fraction(b[k, j]) + acc))
                if float(acc) != got[i, j]:
                    return False
    return True


EXACT = _numpy_sums_with_sequential_fma()


def _same(a: object, b: object, where: str) -> None:
    """Equal bits where EXACT, else numbers within REL (NaN equals NaN), recursively through tuples."""
    if isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b), where
        for i, (u, v) in enumerate(zip(a, b, strict=True)):
            _same(u, v, f"{where}[{i}]")
    elif isinstance(a, float) and not EXACT:
        assert (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=REL, abs_tol=1e-300), where
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b), where
    else:
        assert a == b, (where, a, b)


def test_the_kernels_are_loaded():
    """numba is a dependency: the compiled path must be the one in use (no silent fallback)."""
    status = jit.status()
    assert status.enabled, status.reason


@pytest.fixture(scope="module")
def session_inputs(params):
    """~12 s at 200 Hz: mismatched plant (the adaptation rebuilds the model), laser outliers, a spasm that
    detaches the magnets, a laser block (sensorless), recapture."""
    proto = load_protocol(PROTOCOLS_DIR / "short-demo.toml", params)
    sc = Scenario(name="jit", seed=23, participant=Participant(hand_load_kg=1.4, voluntary_force_n=2.0),
                  plant_factors=(("drive.travel_per_rev_m", 1.03), ("friction.top_kinetic_coeff", 1.4),
                                 ("magnet.energy_constant_n_per_m2", 1.2)),
                  sensors=(("laser_outlier_probability", 0.06),),
                  perturbations=(Perturbation(5.0, -28.0, 0.4),), laser_blocks=(LaserBlock(8.0, 1.5),))
    fw = SimulatedFirmware(params, sc)
    fw.plant.state = PlantState(proto.start_m, 0.0, proto.start_m, 0.0)
    sched = TrajectoryScheduler(proto, params)
    inputs, n = [], 0
    for _ in range(round(12.0 * params.firmware.physics_rate_hz)):
        for m in fw.tick():
            if isinstance(m, Sample):
                n += 1
                x1 = encoder_x1_m(params, m.encoder_counts)
                inputs.append(EstimatorInput(m.seq, m.device_time_us, x1, laser_x2_m(params, m.laser_range_mm),
                                             m.laser_status, m.laser_seq, m.motor_force_n))
                fw.handle(Command(n, sched.step(m.device_time_us * 1e-6, x1).velocity_mps, True))
    return inputs


def test_both_paths_give_the_same_estimates_through_a_session(params, session_inputs):
    compiled, python = DualEstimator(params), DualEstimator(params, jit=False)
    assert compiled.jit and not python.jit
    outs = []
    for i, s in enumerate(session_inputs):
        a, b = compiled.step(s), python.step(s)
        _same(tuple(a), tuple(b), f"sample {i}")
        outs.append(a)
    for fa, fb in ((compiled.sensor, python.sensor), (compiled.sensorless, python.sensorless)):
        assert fa is not None and fb is not None
        assert fa.ekf._kernels is not None and fb.ekf._kernels is None
        if EXACT:
            assert np.array_equal(fa.ekf.x, fb.ekf.x) and np.array_equal(fa.ekf.P, fb.ekf.P)
        np.testing.assert_allclose(fa.ekf.P, fb.ekf.P, rtol=REL, atol=0)
    # the session exercised every path the kernels replace
    assert len(outs) > 2000
    assert any(o.sensor.detached for o in outs) and any(o.sensorless.detached for o in outs)
    assert any(o.mode == SENSORLESS for o in outs[400:])
    assert python.health.rejections > 0 and python.resets > 0
    assert python.adapter.model() is not python.model  # the adaptation handed the filters a rebuilt model


@pytest.mark.parametrize("detached", [False, True])
def test_one_filter_step_by_step_including_the_cap_and_the_restart(params, detached):
    """x, F and Q are always the same bits; P too where EXACT. The variance cap, the disturbance restart on
    re-attachment, the speed bound in the update and a sub-stepped interval are all crossed."""
    model = PlatformModel.from_params(params, hand_load_kg=1.0)
    rng = np.random.default_rng(5)
    pair = [CouplingEKF(model, EkfTuning(), 0.3, 0.25 if detached else 0.2995, jit=j) for j in (True, False)]
    a = rng.normal(size=(5, 5))
    for e in pair:
        e.P = a @ a.T * 1e-5 + np.eye(5) * 1e-8
        e.P[2, 2] = 3.0  # above the 1 m² cap
        e.x[3, 0] = 1.9
    for k in range(300):
        dt = 0.012 if k % 7 == 0 else 0.005  # 0.012 s: three RK4 sub-steps
        u = 3.0 * math.sin(k / 9.0)
        for e in pair:
            e.propagate(dt, u)
        assert pair[0].detached == pair[1].detached
        for name in ("x", "F", "Q"):
            assert np.array_equal(getattr(pair[0], name), getattr(pair[1], name)), (k, name)
        if EXACT:
            assert np.array_equal(pair[0].P, pair[1].P), k
        np.testing.assert_allclose(pair[0].P, pair[1].P, rtol=REL, atol=1e-300)
        z1 = 0.3 + 1e-4 * math.sin(k / 5.0)
        _same(pair[0].update_encoder(z1, 1e-10), pair[1].update_encoder(z1, 1e-10), f"encoder {k}")
        if k % 6 == 0:
            z2 = 0.2995 + (0.0 if k < 150 else 0.04)  # the laser says re-attached, then far away
            _same(pair[0].update_laser(z2, 4e-6), pair[1].update_laser(z2, 4e-6), f"laser {k}")
        if k == 150:
            for e in pair:  # a re-attachment: restart of the disturbance on the next prediction
                e.x[2, 0] = e.x[0, 0] - 1e-4
        np.testing.assert_allclose(pair[0].x, pair[1].x, rtol=REL, atol=1e-300)


_FRESH = """
import os, sys
from magrehab.contracts.config import load_platform
from magrehab.estimation.estimator import DualEstimator, EstimatorInput
from magrehab.estimation import jit
before = 'numba' in sys.modules
est = DualEstimator(load_platform())
after = 'numba' in sys.modules
for i in range(50):
    out = est.step(EstimatorInput(i, i * 5000, 0.3, 0.3, 0, i // 6, 0.5))
print(before, after, est.jit, 'scipy' in sys.modules, out.fused.x2_m > 0, jit.status().reason)
"""


def _fresh(**env: str) -> list[str]:
    import os

    out = subprocess.run([str(PYTHON), "-c", _FRESH], capture_output=True, text=True, timeout=300, check=True,
                         env={**os.environ, **env})
    return out.stdout.split(maxsplit=5)


def test_numba_is_imported_when_the_estimator_is_built_not_before_and_without_scipy():
    before, after, used, scipy, ok, _reason = _fresh()
    assert (before, after, used, scipy, ok) == ("False", "True", "True", "False", "True")


def test_magrehab_jit_0_keeps_numba_out():
    before, after, used, _scipy, ok, reason = _fresh(MAGREHAB_JIT="0")
    assert (before, after, used, ok) == ("False", "False", "False", "True")
    assert "MAGREHAB_JIT=0" in reason


def test_no_usable_cache_location_falls_back_to_the_python_path():
    """numba finds nowhere to keep its cache (here: only the zip-import locator allowed): one reason, the
    estimator still runs, on the Python path."""
    _before, _after, used, _scipy, ok, reason = _fresh(NUMBA_CACHE_LOCATOR_CLASSES="ZipCacheLocator")
    assert (used, ok) == ("False", "True")
    assert "numba failed" in reason and "cache" in reason
