"""The CbD model and its fit: derivatives against finite differences, invariants at the solution."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffeocal
from diffeocal.core.cbd import CalibratedKinematics, Deformation, energy, energy_terms, predict_at
from diffeocal.core.kernels import GaussianKernel, TorusKernel
from diffeocal.core.linear import induced_gram
from diffeocal.core.errors import error_norms


def _deform(integrator="rk2", steps=3):
    return Deformation(TorusKernel(jnp.array([1.0186, 1.0186]), 8.0, (True, True)), GaussianKernel(1.027),
                       integrator, steps)


def _small(rng, rr, n=10):
    x = jnp.asarray(rng.uniform(-np.pi, np.pi, (n, 2)))
    P = jnp.asarray(0.02 * rng.normal(size=(n, 2)))
    y = jax.vmap(rr.fk)(x) + 0.05 * jnp.asarray(rng.normal(size=(n, 2)))
    return x, P, y


def test_energy_gradient_matches_finite_differences(rng, rr):
    x, P, y = _small(rng, rr)
    d = _deform()
    E = jax.jit(lambda P: energy(rr, d, x, P, y, 0.1))
    g = jax.grad(E)(P)
    for _ in range(3):
        v = jnp.asarray(rng.normal(size=P.shape))
        h = 1e-6
        fd = (E(P + h * v) - E(P - h * v)) / (2 * h)
        np.testing.assert_allclose(float(jnp.sum(g * v)), float(fd), rtol=1e-7)


def test_energy_regularizer_is_the_linearized_gram_norm(rng, rr):
    """H_V(0) + H_W(0) = 1/2 P^T G P (docs/method.md section 10)."""
    x, P, y = _small(rng, rr)
    d = _deform()
    h_v, h_w, _ = energy_terms(rr, d, x, P, y)
    G = induced_gram(rr, d, x)
    u = P.reshape(-1)
    np.testing.assert_allclose(float(h_v + h_w), 0.5 * float(u @ G @ u), rtol=1e-12)


def test_linearization_of_k1_at_zero_momentum_is_G(rng, rr):
    x, P, _ = _small(rng, rr)
    d = _deform()
    f = lambda u: predict_at(rr, d, x, u.reshape(P.shape), x).reshape(-1)  # noqa: E731
    jvp = jax.jvp(f, (jnp.zeros(P.size),), (P.reshape(-1),))[1]
    np.testing.assert_allclose(jvp, induced_gram(rr, d, x) @ P.reshape(-1), rtol=1e-11, atol=1e-14)


def test_zero_momenta_give_the_nominal_model(rng, rr):
    x, P, _ = _small(rng, rr)
    m = CalibratedKinematics.build(rr, _deform(), x, jnp.zeros_like(P))
    xi = jnp.asarray(rng.uniform(-3, 3, (20, 2)))
    np.testing.assert_array_equal(m(xi), jax.vmap(rr.fk)(xi))
    np.testing.assert_array_equal(m.chi(xi), xi)


def test_jacobian_of_k1_matches_finite_differences(fitted, rng):
    q = rng.uniform(-np.pi, np.pi, (5, 2))
    J = fitted.jacobian(q)
    h = 1e-6
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        fd = (fitted.predict(q + e) - fitted.predict(q - e)) / (2 * h)
        np.testing.assert_allclose(J[:, :, j], fd, rtol=1e-6, atol=1e-8)


def test_fit_interpolates_and_beats_nominal(fitted, rr, small_bench):
    rep = fitted.report_
    assert rep.converged, rep.message
    assert rep.train_max < 1e-9
    e_nom = error_norms(np.asarray(jax.vmap(rr.fk)(small_bench.x_test)), small_bench.y_test)
    e_cal = error_norms(fitted.predict(small_bench.x_test), small_bench.y_test)
    assert e_cal.mean() < 1e-2 * e_nom.mean()  # 64 grid points; the 256-point benchmark reaches 1e-7


def test_model_at_training_points_is_what_the_fit_optimized(fitted, small_bench):
    """predict() and the data term of the energy evaluate the same map."""
    m = fitted.model_
    via_fit = predict_at(m.k0, m.deform, m.x, m.P, m.x)
    np.testing.assert_allclose(fitted.predict(small_bench.x_train), via_fit, rtol=0, atol=1e-15)
    _, _, data = energy_terms(m.k0, m.deform, m.x, m.P, jnp.asarray(small_bench.y_train))
    np.testing.assert_allclose(float(data), fitted.report_.data_term, rtol=1e-6, atol=1e-30)


def test_jacobian_determinants_positive_at_the_solution(fitted, rr, small_bench):
    q = small_bench.x_test
    assert np.linalg.det(fitted.jacobian_chi(q)).min() > 0
    y_mid = np.asarray(jax.vmap(rr.fk)(fitted.chi(q)))
    assert np.linalg.det(fitted.jacobian_psi(y_mid)).min() > 0


def test_inverse_consistency_of_the_fitted_model(fitted_rk4, small_bench):
    q = small_bench.x_test
    assert fitted_rk4.inverse_consistency(q) < 1e-9
    y = np.asarray(jax.vmap(fitted_rk4.robot.fk)(fitted_rk4.chi(q)))
    assert np.max(np.abs(fitted_rk4.psi(fitted_rk4.psi(y), inverse=True) - y)) < 1e-9


@pytest.mark.parametrize("elbow", [1, -1])
def test_calibrated_ik_round_trip(fitted, small_bench, elbow):
    y = small_bench.y_test[:50]
    q, ok = fitted.ik(y, elbow=elbow)
    assert ok.all()
    assert np.max(np.abs(fitted.predict(q) - y)) < 1e-9
    assert np.all(np.sign(q[:, 1]) == elbow)


def test_discretized_flow_converges_as_steps_grow(fitted, small_bench):
    """For fixed momenta, k1 computed with T steps converges at the integrator's order."""
    m = fitted.model_
    xi = jnp.asarray(small_bench.x_test[:100])
    preds = {}
    for T in (2, 4, 8, 32):
        d = dataclasses.replace(m.deform, steps=T)
        preds[T] = np.asarray(jax.jit(predict_at)(m.k0, d, m.x, m.P, xi))
    errs = [np.abs(preds[T] - preds[32]).max() for T in (2, 4, 8)]
    assert errs[0] > errs[1] > errs[2]
    assert errs[1] / errs[2] > 3.0  # second order: about 4x per halving


def test_random_configurations_of_another_arm(rng):
    """Not only the grid: a different RR arm with random measurements calibrates by 1e4x."""
    from diffeocal.robots.simulated import ElastoGeometricRR

    real = ElastoGeometricRR(L1=0.93, L2=0.55, base=(-0.01, 0.02), scale=1.0)
    k0 = diffeocal.PlanarChain((0.9, 0.55))
    q = rng.uniform(-np.pi, np.pi, (200, 2))
    qt = rng.uniform(-np.pi, np.pi, (500, 2))
    cal = diffeocal.DiffeoCalibrator(k0).fit(q, real(q))
    e_nom = error_norms(np.asarray(jax.vmap(k0.fk)(qt)), real(qt)).mean()
    e_cal = error_norms(cal.predict(qt), real(qt)).mean()
    assert e_cal < e_nom / 1e4, (e_nom, e_cal)


def test_blown_up_start_is_reported_not_returned(rr, small_bench):
    """Absurd kernels: the solver must stop with a message, never return non-finite output."""
    cal = diffeocal.DiffeoCalibrator(rr, gamma=1e6, sigma=1e-7, max_iter=3)
    cal.fit(small_bench.x_train, small_bench.y_train)
    assert np.all(np.isfinite(cal.model_.P))
    if not cal.report_.converged:
        assert cal.report_.message


def test_an_earlier_direct_solve_stands_in_for_the_fallbacks_own(rr, small_bench, monkeypatch):
    """fit_momenta(direct=...) skips the direct solve it would repeat and returns what a full call returns;
    where the earlier solve stays the better one, it is returned with this call's time added."""
    from dataclasses import replace

    import diffeocal.core.fit as fit_mod

    x, y = jnp.asarray(small_bench.x_train), jnp.asarray(small_bench.y_train)
    opts = dict(tol=1e-18, max_iter=2)  # unreachable: the direct solve "stalls", the continuation runs
    real, calls = fit_mod.newton_krylov, []
    monkeypatch.setattr(fit_mod, "newton_krylov", lambda *a, **k: calls.append(1) or real(*a, **k))
    full_P, full = fit_mod.fit_momenta(rr, _deform(), x, y, 1e-3, continuation=2, **opts)
    n_full = len(calls)
    first = fit_mod.fit_momenta(rr, _deform(), x, y, 1e-3, continuation=0, **opts)
    calls.clear()
    P, rep = fit_mod.fit_momenta(rr, _deform(), x, y, 1e-3, continuation=2, direct=first, **opts)
    assert len(calls) == n_full - 1  # one Newton-Krylov solve fewer: the direct one
    assert not full.converged and "continuation" in full.message
    np.testing.assert_array_equal(np.asarray(P), np.asarray(full_P))
    assert rep.message == full.message and rep.iterations == full.iterations
    # An earlier solve that no continuation can beat (residual 0, yet "not converged") is the answer.
    best = (first[0], replace(first[1], residual_norms=[0.0]))
    P, rep = fit_mod.fit_momenta(rr, _deform(), x, y, 1e-3, continuation=2, direct=best, **opts)
    np.testing.assert_array_equal(np.asarray(P), np.asarray(first[0]))
    assert rep.residual_norms == [0.0] and rep.seconds_total > first[1].seconds_total
