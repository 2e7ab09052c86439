"""The EKF core: its lean scalar update is filterpy's update, its transition Jacobian is the model's."""

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from magrehab.contracts.config import load_platform
from magrehab.estimation.ekf import H_ENCODER, H_LASER, CouplingEKF, EkfTuning
from magrehab.estimation.model import PlatformModel


@pytest.fixture(scope="module")
def model():
    return PlatformModel.from_params(load_platform(), hand_load_kg=1.0)


def _random_filter(model, rng):
    f = CouplingEKF(model, EkfTuning(), 0.3)
    a = rng.normal(size=(5, 5))
    f.P = a @ a.T * 1e-6 + np.eye(5) * 1e-8
    f.x = np.array([[0.3], [0.01], [0.2996], [0.012], [0.4]])
    return f


@pytest.mark.parametrize("detached", [False, True])
@pytest.mark.parametrize(("h", "z", "r"), [(H_ENCODER, 0.30002, 1e-10), (H_LASER, 0.3011, 4e-6)])
def test_scalar_update_equals_filterpy_update(model, h, z, r, detached):
    rng = np.random.default_rng(3)
    ours = _random_filter(model, rng)
    ours.detached = detached
    ref = ExtendedKalmanFilter(dim_x=5, dim_z=1)
    ref.x, ref.P = ours.x.copy(), ours.P.copy()
    ref.update(np.array([[z]]), lambda _x: h, lambda x: h @ x, R=np.array([[r]]))
    if h is H_ENCODER:
        ours.update_encoder(z, r)
    else:
        ours.update_laser(z, r)
    if detached:  # the frozen disturbance stays uncorrelated with the rest
        ref.P[4, :4] = ref.P[:4, 4] = 0.0
    np.testing.assert_allclose(ours.x, ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ours.P, ref.P, rtol=1e-9, atol=1e-15)
    assert np.array_equal(ours.P, ours.P.T)


def test_transition_matches_finite_difference_of_the_propagation(model):
    """F must be the derivative of predict_x's integration, or the covariance lies about the state."""
    f = CouplingEKF(model, EkfTuning(), 0.3, 0.2997)
    f.x[1, 0], f.x[3, 0], f.x[4, 0] = 0.02, 0.021, 0.3
    dt, u = 0.005, 1.5

    def propagated(x0):
        g = CouplingEKF(model, EkfTuning(), 0.3)
        g.x = x0.copy()
        g._dt_s, g._motor_force_n = dt, u
        g.predict_x()
        return g.x[:, 0].copy()

    f._dt_s, f._motor_force_n = dt, u
    f.predict_x()
    analytic = f.F
    x0 = np.array([[0.3], [0.02], [0.2997], [0.021], [0.3]])
    for j, h in enumerate((1e-7, 1e-6, 1e-7, 1e-6, 1e-4)):
        up, dn = x0.copy(), x0.copy()
        up[j, 0] += h
        dn[j, 0] -= h
        numeric = (propagated(up) - propagated(dn)) / (2 * h)
        np.testing.assert_allclose(analytic[:, j], numeric, rtol=0.05, atol=2e-3 * max(1.0, np.abs(numeric).max()))


def test_disturbance_is_frozen_while_detached(model):
    f = CouplingEKF(model, EkfTuning(), 0.3, 0.25)  # 5 cm apart: detached
    d0 = f.x[4, 0]
    var0 = f.P[4, 4]
    for _ in range(50):
        f.propagate(0.005, 0.0)
        f.update_encoder(0.3, 1e-10)
    assert f.detached
    assert f.x[4, 0] == d0
    assert f.P[4, 4] == pytest.approx(var0)


_FRESH_IMPORT = """
import sys
import numpy as np
from magrehab.contracts.config import load_platform
from magrehab.estimation.ekf import CouplingEKF, EkfTuning
from magrehab.estimation.model import PlatformModel
base = CouplingEKF.__mro__[1]
f = CouplingEKF(PlatformModel.from_params(load_platform()), EkfTuning(), 0.3)
g = CouplingEKF(PlatformModel.from_params(load_platform()), EkfTuning(), 0.3)
for e in (f, g):  # what the estimator does: construct, predict, update, read out
    e.propagate(0.005, 1.0)
    e.update_laser(0.3001, 4e-6)
    assert e.sigma and repr(e)
heavy = sorted(k for k in sys.modules if k.split('.')[0] in ('scipy', 'filterpy'))
h = np.array([[1.0, 0.0, 0.0, 0.0, 0.0]])
f.update(np.array([[0.3002]]), lambda _x: h, lambda x: h @ x, R=np.array([[1e-8]]))  # filterpy's own update
g.update_encoder(0.3002, 1e-8)
print(heavy, base.__name__, base.__init__.__code__.co_filename, np.abs(f.x - g.x).max(), repr(f)[:22])
"""


def test_the_filter_class_is_filterpys_imported_without_scipy():
    """The estimator's start-up skips the scipy filterpy's package imports; filterpy's own methods still work
    (its scipy and helpers are imported on first use)."""
    import subprocess

    from tests.support import PYTHON

    out = subprocess.run([str(PYTHON), "-c", _FRESH_IMPORT], capture_output=True, text=True, timeout=120,
                         check=True).stdout.split()
    heavy, name, source, max_diff = out[0], out[1], out[2], float(out[3])
    assert heavy == "[]"
    assert name == "ExtendedKalmanFilter" and source.endswith("filterpy/kalman/EKF.py")
    assert source == ExtendedKalmanFilter.__init__.__code__.co_filename  # the installed filterpy's file
    assert max_diff < 1e-12


def test_an_adapted_model_handed_to_the_filter_is_the_one_it_predicts_with(model):
    import dataclasses

    heavier = dataclasses.replace(model, m2_kg=model.m2_kg * 2)
    f = CouplingEKF(model, EkfTuning(), 0.3, 0.2995)
    g = CouplingEKF(heavier, EkfTuning(), 0.3, 0.2995)
    f.model = heavier  # what DualEstimator._adapt does when the adaptation rebuilt the model
    for e in (f, g):
        e.propagate(0.005, 2.0)
    np.testing.assert_array_equal(f.x, g.x)
