"""Landmark geodesics and passive flows on ``SE(3) = SO(3) x R^3`` (docs/method.md section 7).

Landmarks ``g_i = (p_i, R_i)`` carry momenta ``mu_i = (mu_v, mu_w)`` paired with tangents
``(v, L omega)`` (right-trivialized: ``dR/dtheta = [omega] R``). With the task kernel ``K`` on
poses, ``H = 1/2 sum_ij K(g_i, g_j) mu_i . mu_j`` and the velocity field
``w(g) = sum_j K(g, g_j) mu_j`` moves a pose by ``dp/dtheta = w_v``, ``dR/dtheta = [w_w / L] R``.
Hamilton's equations in this trivialization are

    dmu_v/dtheta = -dH/dp,    dmu_w/dtheta = omega x mu_w - (1/L) d^R H/dR,

with ``d^R H/dR_i = grad_eta H(R_i -> exp([eta]) R_i)`` at ``eta = 0`` (the ``omega x mu`` term
is what keeps a free rigid body's spatial momentum constant). Each Runge-Kutta step is taken in
the Lie algebra (Runge-Kutta-Munthe-Kaas): the rotation is ``exp([phi]) R_n`` with ``phi``
integrated by ``dphi/dtheta = dexp_phi^-1(omega)``, so rotations stay rotations to rounding at any
step size; passive poses go through the same stages as the landmarks, as in
:mod:`diffeocal.core.shooting`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from diffeocal.core import so3
from diffeocal.core.shooting import Geodesic, Tableau, _combine


def split(z: Array) -> tuple[Array, Array]:
    """``(p: (..., 3), R: (..., 3, 3))`` of points ``z: (..., 12)``."""
    return z[..., :3], z[..., 3:].reshape(z.shape[:-1] + (3, 3))


def join(p: Array, R: Array) -> Array:
    return jnp.concatenate([p, R.reshape(R.shape[:-2] + (9,))], axis=-1)


def _rhs(space, kernel, p: Array, R: Array, mu: Array) -> tuple[Array, Array, Array]:
    """``(dp, omega, dmu)`` of the landmarks at ``(p, R, mu)``."""

    def H(p, eta, mu):
        # The derivative at eta = 0 needs exp([eta]) R only to first order.
        z = join(p, R + so3.skew(eta) @ R)
        return 0.5 * jnp.sum(mu * (space.gram(kernel, z, z) @ mu))

    dp_, deta, dmu_ = jax.grad(H, argnums=(0, 1, 2))(p, jnp.zeros_like(p), mu)
    omega = dmu_[:, 3:] / space.length
    dmu = jnp.concatenate([-dp_, jnp.cross(omega, mu[:, 3:]) - deta / space.length], axis=-1)
    return dmu_[:, :3], omega, dmu


def shoot(space, kernel, z0: Array, r0: Array, scheme: Tableau, steps: int) -> Geodesic:
    """Integrate the pose landmark geodesic from ``(z0: (N, 12), r0: (N, 6))`` over ``[0, 1]``."""
    h = 1.0 / steps

    def step(carry, _):
        p0, R0, mu0 = carry
        local = (p0, jnp.zeros_like(p0), mu0)  # (p, phi, mu) with R = exp([phi]) R0
        ks, zs, rs = [], [], []
        for row in scheme.A:
            p, phi, mu = _combine(local, ks, row, h)
            R = so3.exp(phi) @ R0
            zs.append(join(p, R))
            rs.append(mu)
            dp, omega, dmu = _rhs(space, kernel, p, R, mu)
            ks.append((dp, so3.dexp_inv(phi, omega), dmu))
        p, phi, mu = _combine(local, ks, scheme.b, h)
        return (p, so3.exp(phi) @ R0, mu), (jnp.stack(zs), jnp.stack(rs))

    p0, R0 = split(z0)
    (p1, R1, mu1), (zs, rs) = jax.lax.scan(step, (p0, R0, r0), None, length=steps)
    return Geodesic(zs, rs, join(p1, R1), mu1)


def flow(space, kernel, geo: Geodesic, z: Array, scheme: Tableau) -> Array:
    """Carry passive poses ``z: (M, 12)`` through the time-1 flow of ``geo``."""
    h = 1.0 / geo.z.shape[0]

    def step(zc, stage):
        zst, rst = stage
        p0, R0 = split(zc)
        local = (p0, jnp.zeros_like(p0))
        ks = []
        for s, row in enumerate(scheme.A):
            p, phi = _combine(local, ks, row, h)
            w = space.gram(kernel, join(p, so3.exp(phi) @ R0), zst[s]) @ rst[s]
            ks.append((w[:, :3], so3.dexp_inv(phi, w[:, 3:] / space.length)))
        p, phi = _combine(local, ks, scheme.b, h)
        return join(p, so3.exp(phi) @ R0), None

    z1, _ = jax.lax.scan(step, z, (geo.z, geo.r))
    return z1
