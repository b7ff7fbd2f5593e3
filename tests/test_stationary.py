"""Stationary flows: the group exponential of the initial field, the same linearization as the geodesic."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffeocal import PlanarChain
from diffeocal.calibrators.base import load_model
from diffeocal.calibrators.diffeo import DiffeoCalibrator
from diffeocal.core.cbd import CalibratedKinematics, Deformation, predict_at
from diffeocal.core.kernels import GaussianKernel, TorusKernel
from diffeocal.core.linear import induced_gram
from diffeocal.core.shooting import RK2, RK4, flow, negated, stationary

K_V = TorusKernel(jnp.array([1.0186, 1.0186]), 8.0, (True, True))


def _field(rng, n=12, scale=0.02):
    return jnp.asarray(rng.uniform(-3, 3, (n, 2))), jnp.asarray(scale * rng.normal(size=(n, 2)))


def _deform(flow_kind, steps=4):
    return Deformation(TorusKernel(jnp.array([1.0186, 1.0186]), 8.0, (True, True)), GaussianKernel(1.027),
                       "rk4", steps, flow=flow_kind)


def test_zero_field_is_identity(rng):
    z, r = _field(rng)
    x = jnp.asarray(rng.uniform(-3, 3, (30, 2)))
    np.testing.assert_array_equal(flow(K_V, stationary(z, 0 * r, RK4, 6), x, RK4), x)


def test_exponential_is_a_one_parameter_group(rng):
    """``exp(v) = exp(v/2) o exp(v/2)``, what makes the flow stationary (a geodesic's halves differ), to the
    integrator's accuracy: 40 RK4 steps per half (6e-10) against 400 for the whole."""
    z, r = _field(rng, scale=0.05)
    x = jnp.asarray(rng.uniform(-3, 3, (40, 2)))
    whole = flow(K_V, stationary(z, r, RK4, 400), x, RK4)
    half = stationary(z, r / 2, RK4, 40)
    twice = flow(K_V, half, flow(K_V, half, x, RK4), RK4)
    assert float(jnp.max(jnp.abs(whole - x))) > 1.0  # a large deformation
    np.testing.assert_allclose(twice, whole, rtol=0, atol=5e-9)
    coarse = flow(K_V, stationary(z, r / 2, RK4, 2), flow(K_V, stationary(z, r / 2, RK4, 2), x, RK4), RK4)
    assert float(jnp.max(jnp.abs(coarse - whole))) > 1e-6  # the tolerance above is not vacuous


@pytest.mark.parametrize("scheme,order", [(RK2, 2), (RK4, 4)])
def test_inverse_is_the_negated_field_to_the_integrators_order(rng, scheme, order):
    z, r = _field(rng)
    x = jnp.asarray(rng.uniform(-3, 3, (50, 2)))
    errs = []
    for T in (4, 8, 16):
        geo = stationary(z, r, scheme, T)
        errs.append(float(jnp.max(jnp.abs(flow(K_V, negated(geo), flow(K_V, geo, x, scheme), scheme) - x))))
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(rates > order - 0.5), (errs, rates)


def test_jacobian_determinant_positive(rng):
    z, r = _field(rng, scale=0.05)
    geo = stationary(z, r, RK4, 10)
    x = jnp.asarray(rng.uniform(-3, 3, (40, 2)))
    J = jax.vmap(jax.jacfwd(lambda p: flow(K_V, geo, p[None], RK4)[0]))(x)
    assert float(jnp.min(jnp.linalg.det(J))) > 0


def test_same_linearization_as_the_geodesic(rng, rr):
    """``d/dt k1(x; t P)`` at ``t = 0`` is ``G P`` for both flows; the second order differs."""
    x = jnp.asarray(rng.uniform(-np.pi, np.pi, (10, 2)))
    P = jnp.asarray(0.05 * rng.normal(size=(10, 2)))
    G = induced_gram(rr, _deform("stationary"), x)
    outs = {}
    for kind in ("geodesic", "stationary"):
        f = lambda u, d=_deform(kind): predict_at(rr, d, x, u.reshape(P.shape), x).reshape(-1)  # noqa: E731
        np.testing.assert_allclose(jax.jvp(f, (jnp.zeros(P.size),), (P.reshape(-1),))[1], G @ P.reshape(-1),
                                   rtol=1e-11, atol=1e-14)
        outs[kind] = f(P.reshape(-1))
    assert float(jnp.max(jnp.abs(outs["geodesic"] - outs["stationary"]))) > 1e-6


def test_built_model_inverts_and_matches_the_fit_path(rng, rr):
    x = jnp.asarray(rng.uniform(-np.pi, np.pi, (10, 2)))
    P = jnp.asarray(0.05 * rng.normal(size=(10, 2)))
    d = _deform("stationary", steps=10)
    m = CalibratedKinematics.build(rr, d, x, P)
    xi = jnp.asarray(rng.uniform(-3, 3, (20, 2)))
    np.testing.assert_allclose(m(xi), predict_at(rr, d, x, P, xi), rtol=0, atol=1e-15)
    assert float(jnp.max(jnp.abs(m.chi_inv(m.chi(xi)) - xi))) < 1e-8
    y = m(xi)
    assert float(jnp.max(jnp.abs(m.psi(m.psi_inv(y)) - y))) < 1e-8


def test_fit_converges_saves_and_loads(tmp_path, small_bench):
    b = small_bench
    robot = PlanarChain((1.0, 0.5))
    est = DiffeoCalibrator(robot, flow="stationary").fit(b.x_train, b.y_train)
    assert est.report_.converged and est.get_config()["flow"] == "stationary"
    assert np.isfinite(est.report_.momentum_growth)
    est.save(tmp_path / "m.npz")
    back = load_model(tmp_path / "m.npz")
    assert back.flow == "stationary"
    np.testing.assert_allclose(back.predict(b.x_test), est.predict(b.x_test), rtol=0, atol=1e-13)
    geo = DiffeoCalibrator(robot, flow="geodesic").fit(b.x_train, b.y_train)
    assert float(np.max(np.abs(geo.predict(b.x_test) - est.predict(b.x_test)))) > 1e-9  # not the same flow


def test_unknown_flow_is_an_error():
    with pytest.raises(ValueError, match="flow must be one of 'geodesic', 'stationary', got 'lddmm'"):
        DiffeoCalibrator(PlanarChain((1.0, 0.5)), flow="lddmm")


def test_stationary_pose_flow_stays_rigid_and_inverts():
    from diffeocal.core import poseflow, so3
    from diffeocal.core.taskspace import Poses

    space, kernel = Poses(0.2), GaussianKernel(0.5)
    rng = np.random.default_rng(0)
    z0 = poseflow.join(jnp.asarray(0.3 * rng.normal(size=(5, 3))), so3.exp(jnp.asarray(rng.normal(size=(5, 3)))))
    mu = jnp.asarray(0.1 * rng.normal(size=(5, 6)))
    pts = poseflow.join(jnp.asarray(0.3 * rng.normal(size=(7, 3))), so3.exp(jnp.asarray(rng.normal(size=(7, 3)))))
    errs = []
    for T in (5, 10, 20):
        geo = stationary(z0, mu, RK4, T)
        moved = space.flow(kernel, geo, pts, RK4)
        R = moved[:, 3:].reshape(-1, 3, 3)
        assert float(jnp.max(jnp.abs(R @ jnp.swapaxes(R, -1, -2) - jnp.eye(3)))) < 1e-12
        errs.append(float(jnp.max(jnp.abs(space.flow(kernel, negated(geo), moved, RK4) - pts))))
    assert float(jnp.max(jnp.abs(moved - pts))) > 1e-2 and errs[-1] < 1e-8 and errs[0] / errs[1] > 12
