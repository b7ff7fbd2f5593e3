"""Scalar reproducing kernels of joint space and task space (docs/method.md section 2).

Both kernels are written as ``K(x, x') = gamma * exp(phi(x) . phi(x') + h(x) + h(x'))`` so that a
Gram matrix costs one matrix product and one ``exp`` per pair (docs/method.md section 2: 3-4x faster
than forming differences). Matrix-valued kernels are these scalars times the identity.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import jax.numpy as jnp
from jax import Array
from jax.tree_util import register_dataclass


def _exp_inner_gram(phi1: Array, h1: Array, phi2: Array, h2: Array, scale: Array) -> Array:
    """``scale * exp(phi1 phi2^T + h1 + h2^T)``: (N1, N2)."""
    return scale * jnp.exp(phi1 @ phi2.T + h1[:, None] + h2[None, :])


@partial(register_dataclass, data_fields=["a"], meta_fields=[])
@dataclass(frozen=True)
class GaussianKernel:
    """Task-space kernel ``K_W(y, y') = exp(-|y - y'|^2 / a)``.

    ``|y - y'|^2 = |y|^2 + |y'|^2 - 2 y.y'`` gives ``phi = sqrt(2/a) y``, ``h = -|y|^2 / a``.
    """

    a: Array | float

    def features(self, y: Array) -> tuple[Array, Array]:
        return y * jnp.sqrt(2.0 / self.a), -jnp.sum(y * y, axis=-1) / self.a

    def __call__(self, y1: Array, y2: Array) -> Array:
        """Gram matrix ``K(y1_i, y2_j)`` for ``y1: (N1, m)``, ``y2: (N2, m)``."""
        return _exp_inner_gram(*self.features(y1), *self.features(y2), 1.0)


@partial(register_dataclass, data_fields=["b", "gamma"], meta_fields=["revolute"])
@dataclass(frozen=True)
class TorusKernel:
    """Joint-space kernel on ``T^r x R^(n-r)``.

    ``K_V(x, x') = gamma * exp(sum_{j revolute} b_j (cos(x_j - x'_j) - 1)
                              - sum_{j prismatic} (x_j - x'_j)^2 / b_j)``.

    Revolute factors are von Mises terms, periodic in ``2 pi``, so the flow is a diffeomorphism
    of the torus; prismatic factors are Gaussians of squared width ``b_j``. With
    ``cos(u - v) = cos u cos v + sin u sin v`` the revolute part becomes an inner product of
    ``sqrt(b) (cos x, sin x)``.
    """

    b: Array
    gamma: Array | float
    revolute: tuple[bool, ...] = field(default=())

    def features(self, x: Array) -> tuple[Array, Array]:
        rev = jnp.asarray(self.revolute if self.revolute else (True,) * x.shape[-1])
        b = jnp.broadcast_to(jnp.asarray(self.b, dtype=x.dtype), x.shape[-1:])
        sb = jnp.sqrt(jnp.where(rev, b, 2.0 / b))
        # revolute j: (sqrt(b) cos, sqrt(b) sin), h = -b/2; prismatic j: (sqrt(2/b) x, 0), h = -x^2/b.
        phi_c = jnp.where(rev, sb * jnp.cos(x), sb * x)
        phi_s = jnp.where(rev, sb * jnp.sin(x), 0.0)
        h = jnp.sum(jnp.where(rev, -0.5 * b, -(x * x) / b), axis=-1)
        return jnp.concatenate([phi_c, phi_s], axis=-1), h

    def __call__(self, x1: Array, x2: Array) -> Array:
        """Gram matrix ``K(x1_i, x2_j)`` for ``x1: (N1, n)``, ``x2: (N2, n)``."""
        return _exp_inner_gram(*self.features(x1), *self.features(x2), self.gamma)
