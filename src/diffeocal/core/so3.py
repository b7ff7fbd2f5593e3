"""Rotations for the task space of full poses: ``exp``, ``log`` and ``dexp^-1`` of SO(3), safe at zero.

Vectors ``w: (..., 3)`` stand for ``[w] in so(3)`` with ``[w] x = w x x``; ``exp`` and ``log`` are
Rodrigues' formula and its inverse, with Taylor expansions where the closed forms lose digits or
have no derivative (``theta = 0``), so they can be differentiated anywhere a calibration needs.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from diffeocal.robots.se3 import skew


def vee(W: Array) -> Array:
    """The vector of the skew part of ``W: (..., 3, 3)``: ``vee((W - W^T) / 2)``."""
    return 0.5 * jnp.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0],
                            W[..., 1, 0] - W[..., 0, 1]], axis=-1)


def _safe_theta2(w: Array) -> tuple[Array, Array]:
    t2 = jnp.sum(w * w, axis=-1)
    small = t2 < 1e-12
    return jnp.where(small, 1.0, t2), small


def exp(w: Array) -> Array:
    """``exp([w]) = I + sin(t)/t [w] + (1 - cos t)/t^2 [w]^2`` with ``t = |w|``: (..., 3, 3)."""
    t2s, small = _safe_theta2(w)
    t = jnp.sqrt(t2s)
    t2 = jnp.sum(w * w, axis=-1)
    a = jnp.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - jnp.cos(t)) / t2s)
    K = skew(w)
    return jnp.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def log(R: Array) -> Array:
    """``w`` with ``exp([w]) = R`` and ``|w| < pi``: ``w = t / sin(t) vee(R)``, ``t = atan2(|vee R|, (tr R - 1) / 2)``.

    Accurate for the rotations a calibration meets (well inside ``pi``); at ``t -> pi`` the axis is
    ill-determined from the skew part and the result loses digits.
    """
    s = vee(R)
    c = 0.5 * (jnp.trace(R, axis1=-2, axis2=-1) - 1.0)
    s2s, small = _safe_theta2(s)
    sn = jnp.sqrt(s2s)
    t = jnp.arctan2(sn, c)
    s2 = jnp.sum(s * s, axis=-1)
    # t / sin t = 1 + t^2/6 + 7 t^4 / 360 and sin^2 t = |s|^2 near zero
    ratio = jnp.where(small & (c > 0), 1.0 + s2 / 6.0 + 7.0 * s2 * s2 / 360.0, t / sn)
    return ratio[..., None] * s


def dexp_inv(u: Array, w: Array) -> Array:
    """``dexp_u^-1(w) = w - 1/2 u x w + 1/12 u x (u x w)``, truncated after the terms that matter.

    Runge-Kutta-Munthe-Kaas needs ``dexp^-1`` only for ``u = O(h)`` (the increment within one step);
    the next term is ``O(|u|^4 |w|)``, below the local error of a 4th-order scheme.
    """
    uw = jnp.cross(u, w)
    return w - 0.5 * uw + jnp.cross(u, uw) / 12.0
