"""Landmark geodesic shooting and passive flows (docs/method.md sections 3, 4 and 6).

A landmark system ``(z, r)`` (control points and covectors) follows Hamilton's equations of
``H(z, r) = 1/2 sum_ij r_i^T K(z_i, z_j) r_j`` on ``theta in [0, 1]``:
``dz/dtheta = dH/dr``, ``dr/dtheta = -dH/dz``. Its velocity field
``v_theta(x) = sum_j K(x, z_j(theta)) r_j(theta)`` carries any passive point ``x``; the time-1
map is a diffeomorphism. One explicit Runge-Kutta scheme (a Butcher tableau) serves the
landmarks and the passive points: the landmark stage states are stored, and passive points are
advanced through the very same stages, so a passive point started on a control point follows it
exactly. The inverse map is the flow of the reversed geodesic started at ``(z(1), -r(1))``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
from jax import Array
from jax.tree_util import register_dataclass

Kernel = Callable[[Array, Array], Array]


@dataclass(frozen=True)
class Tableau:
    """Explicit Runge-Kutta scheme: ``A`` strictly lower triangular, weights ``b``."""

    name: str
    A: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]

    @property
    def stages(self) -> int:
        return len(self.b)


RK2 = Tableau("rk2", ((), (0.5,)), (0.0, 1.0))  # explicit midpoint
RK4 = Tableau("rk4", ((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), (1 / 6, 1 / 3, 1 / 3, 1 / 6))
EULER = Tableau("euler", ((),), (1.0,))
TABLEAUS = {t.name: t for t in (EULER, RK2, RK4)}
ORDER = {"euler": 1, "rk2": 2, "rk4": 4}


def tableau(name: str) -> Tableau:
    try:
        return TABLEAUS[name]
    except KeyError:
        raise ValueError(f"unknown integrator {name!r}; choose one of {sorted(TABLEAUS)}") from None


@partial(register_dataclass, data_fields=["z", "r", "z1", "r1"], meta_fields=[])
@dataclass(frozen=True)
class Geodesic:
    """A shot landmark geodesic: stage states ``z, r: (T, S, N, d)`` and the time-1 state."""

    z: Array
    r: Array
    z1: Array
    r1: Array


def hamiltonian(kernel: Kernel, z: Array, r: Array) -> Array:
    """``H(z, r) = 1/2 sum_ij r_i^T K(z_i, z_j) r_j`` (the geodesic energy, conserved)."""
    return 0.5 * jnp.sum(r * (kernel(z, z) @ r))


def _landmark_rhs(kernel: Kernel, z: Array, r: Array) -> tuple[Array, Array]:
    """Hamilton's equations ``(dH/dr, -dH/dz)``."""
    dh_dz, dh_dr = jax.grad(hamiltonian, argnums=(1, 2))(kernel, z, r)
    return dh_dr, -dh_dz


def _combine(y, ks, coeffs, h):
    """``y + h * sum_l coeffs_l ks_l`` over pytrees, skipping zero coefficients."""
    out = y
    for c, k in zip(coeffs, ks):
        if c != 0.0:
            out = jax.tree.map(lambda o, kk: o + (h * c) * kk, out, k)
    return out


def shoot(kernel: Kernel, z0: Array, r0: Array, scheme: Tableau, steps: int) -> Geodesic:
    """Integrate the landmark geodesic from ``(z0, r0)`` over ``[0, 1]`` in ``steps`` steps."""
    h = 1.0 / steps

    def step(y, _):
        ks, states = [], []
        for row in scheme.A:
            ys = _combine(y, ks, row, h)
            states.append(ys)
            ks.append(_landmark_rhs(kernel, *ys))
        y_next = _combine(y, ks, scheme.b, h)
        zs = jnp.stack([s[0] for s in states])
        rs = jnp.stack([s[1] for s in states])
        return y_next, (zs, rs)

    (z1, r1), (zs, rs) = jax.lax.scan(step, (z0, r0), None, length=steps)
    return Geodesic(zs, rs, z1, r1)


def reverse(kernel: Kernel, geo: Geodesic, scheme: Tableau) -> Geodesic:
    """The reversed geodesic from ``(z(1), -r(1))``, whose flow inverts ``geo``'s (section 6)."""
    return shoot(kernel, geo.z1, -geo.r1, scheme, geo.z.shape[0])


def stationary(z0: Array, r0: Array, scheme: Tableau, steps: int) -> Geodesic:
    """A stationary field ``v(x) = sum_j K(x, z_j) r_j`` with fixed control points and covectors, as a
    :class:`Geodesic` whose every stage holds ``(z0, r0)``: :func:`flow` then integrates ``dx/dtheta = v(x)``,
    whose time-1 map is the group exponential ``exp(v)``. Its inverse is ``exp(-v)`` (:func:`negated`)."""
    shape = (steps, scheme.stages)
    return Geodesic(jnp.broadcast_to(z0, shape + z0.shape), jnp.broadcast_to(r0, shape + r0.shape), z0, r0)


def negated(geo: Geodesic) -> Geodesic:
    """The stationary field ``-v`` of :func:`stationary`'s ``v``: the inverse flow."""
    return Geodesic(geo.z, -geo.r, geo.z1, -geo.r1)


def velocity(kernel: Kernel, x: Array, z: Array, r: Array) -> Array:
    """``v(x) = sum_j K(x, z_j) r_j`` for points ``x: (M, d)``."""
    return kernel(x, z) @ r


def flow(kernel: Kernel, geo: Geodesic, x: Array, scheme: Tableau) -> Array:
    """Carry passive points ``x: (M, d)`` through the time-1 flow of ``geo``."""
    h = 1.0 / geo.z.shape[0]

    def step(xc, stage):
        zs, rs = stage
        ks = []
        for s, row in enumerate(scheme.A):
            xs = _combine(xc, ks, row, h)
            ks.append(velocity(kernel, xs, zs[s], rs[s]))
        return _combine(xc, ks, scheme.b, h), None

    x1, _ = jax.lax.scan(step, x, (geo.z, geo.r))
    return x1
