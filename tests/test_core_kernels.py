"""Kernels: the fast forms equal the textbook formulas; symmetric, positive definite, periodic."""

import jax.numpy as jnp
import numpy as np
import pytest

from diffeocal.core.kernels import GaussianKernel, TorusKernel


def naive_torus(x1, x2, b, gamma, revolute):
    out = np.zeros((len(x1), len(x2)))
    for i, a in enumerate(x1):
        for j, c in enumerate(x2):
            s = 0.0
            for k, rev in enumerate(revolute):
                s += b[k] * (np.cos(a[k] - c[k]) - 1) if rev else -((a[k] - c[k]) ** 2) / b[k]
            out[i, j] = gamma * np.exp(s)
    return out


@pytest.mark.parametrize("revolute", [(True, True), (True, False, True), (False,)])
def test_torus_kernel_matches_formula(rng, revolute):
    n = len(revolute)
    b = rng.uniform(0.3, 3.0, n)
    x1, x2 = rng.uniform(-4, 4, (7, n)), rng.uniform(-4, 4, (5, n))
    K = TorusKernel(jnp.asarray(b), 2.5, revolute)(jnp.asarray(x1), jnp.asarray(x2))
    np.testing.assert_allclose(K, naive_torus(x1, x2, b, 2.5, revolute), rtol=1e-13, atol=1e-15)


def test_gaussian_kernel_matches_formula(rng):
    y1, y2 = rng.normal(size=(6, 3)), rng.normal(size=(4, 3))
    K = GaussianKernel(0.7)(jnp.asarray(y1), jnp.asarray(y2))
    d2 = ((y1[:, None, :] - y2[None, :, :]) ** 2).sum(-1)
    np.testing.assert_allclose(K, np.exp(-d2 / 0.7), rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("kernel,dim", [(TorusKernel(jnp.array([1.0, 2.0]), 8.0, (True, True)), 2),
                                        (TorusKernel(jnp.array([1.0, 0.5]), 1.0, (True, False)), 2),
                                        (GaussianKernel(1.027), 3)])
def test_symmetric_positive_definite(rng, kernel, dim):
    x = jnp.asarray(rng.uniform(-3, 3, (40, dim)))
    K = np.asarray(kernel(x, x))
    np.testing.assert_allclose(K, K.T, rtol=0, atol=1e-14)
    assert np.linalg.eigvalsh(0.5 * (K + K.T)).min() > 0


def test_torus_kernel_is_periodic_in_revolute_joints_only(rng):
    k = TorusKernel(jnp.array([1.0186, 0.7]), 8.0, (True, False))
    x1, x2 = jnp.asarray(rng.uniform(-3, 3, (6, 2))), jnp.asarray(rng.uniform(-3, 3, (5, 2)))
    shift = jnp.array([2 * np.pi, 0.0])
    np.testing.assert_allclose(k(x1 + shift, x2), k(x1, x2), rtol=1e-12)
    np.testing.assert_allclose(k(x1 - 3 * shift, x2 + shift), k(x1, x2), rtol=1e-12)
    moved = k(x1 + jnp.array([0.0, 2 * np.pi]), x2)
    assert not np.allclose(moved, k(x1, x2))


def test_kernel_diagonal_is_gamma():
    k = TorusKernel(jnp.array([1.0, 1.0]), 8.0, (True, True))
    x = jnp.array([[0.3, -2.0], [3.1, 1.0]])
    np.testing.assert_allclose(jnp.diag(k(x, x)), 8.0, rtol=1e-15)
