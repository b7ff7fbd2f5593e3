"""Geodesic shooting: identity at zero momentum, conservation, inverse consistency and its order."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffeocal.core.kernels import GaussianKernel, TorusKernel
from diffeocal.core.shooting import RK2, RK4, flow, hamiltonian, reverse, shoot

K_V = TorusKernel(jnp.array([1.0186, 1.0186]), 8.0, (True, True))
K_W = GaussianKernel(1.027)


def _landmarks(rng, n=12, d=2, scale=0.02):
    # scale 0.02 moves points by about 0.6 rad: a large deformation, still in the asymptotic regime
    return jnp.asarray(rng.uniform(-3, 3, (n, d))), jnp.asarray(scale * rng.normal(size=(n, d)))


@pytest.mark.parametrize("kernel", [K_V, K_W])
def test_zero_momentum_is_identity(rng, kernel):
    z, _ = _landmarks(rng)
    geo = shoot(kernel, z, jnp.zeros_like(z), RK4, 10)
    x = jnp.asarray(rng.uniform(-3, 3, (30, 2)))
    np.testing.assert_array_equal(flow(kernel, geo, x, RK4), x)


def test_passive_point_on_a_control_point_follows_it(rng):
    z, r = _landmarks(rng)
    geo = shoot(K_V, z, r, RK2, 7)
    np.testing.assert_allclose(flow(K_V, geo, z, RK2), geo.z1, rtol=0, atol=1e-14)


def test_hamiltonian_is_conserved(rng):
    z, r = _landmarks(rng)
    h0 = hamiltonian(K_V, z, r)
    geo = shoot(K_V, z, r, RK4, 40)
    assert abs(float(hamiltonian(K_V, geo.z1, geo.r1) - h0)) < 1e-9 * float(h0)


@pytest.mark.parametrize("kernel", [K_V, K_W])
def test_inverse_consistency_rk4_T10(rng, kernel):
    z, r = _landmarks(rng, scale=0.01)
    geo = shoot(kernel, z, r, RK4, 10)
    inv = reverse(kernel, geo, RK4)
    x = jnp.asarray(rng.uniform(-3, 3, (50, 2)))
    back = flow(kernel, inv, flow(kernel, geo, x, RK4), RK4)
    assert float(jnp.max(jnp.abs(back - x))) < 1e-9


@pytest.mark.parametrize("scheme,order", [(RK2, 2), (RK4, 4)])
def test_inverse_error_shrinks_at_the_integrators_order(rng, scheme, order):
    z, r = _landmarks(rng)
    x = jnp.asarray(rng.uniform(-3, 3, (50, 2)))
    errs = []
    for T in (4, 8, 16):
        geo = shoot(K_V, z, r, scheme, T)
        back = flow(K_V, reverse(K_V, geo, scheme), flow(K_V, geo, x, scheme), scheme)
        errs.append(float(jnp.max(jnp.abs(back - x))))
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(rates > order - 0.5), (errs, rates)


def test_flow_jacobian_determinant_positive(rng):
    z, r = _landmarks(rng, scale=0.05)
    geo = shoot(K_V, z, r, RK4, 10)
    x = jnp.asarray(rng.uniform(-3, 3, (40, 2)))
    J = jax.vmap(jax.jacfwd(lambda p: flow(K_V, geo, p[None], RK4)[0]))(x)
    assert float(jnp.min(jnp.linalg.det(J))) > 0
