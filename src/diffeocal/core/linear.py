"""The linearized model: first-order Calibration by Diffeomorphisms (docs/method.md section 10).

To first order in ``P``, ``k1(x_i) = k0(x_i) + sum_j G_ij P_j`` with the induced Gram
``G_ij = K_W(k0 x_i, k0 x_j) I + K_V(x_i, x_j) J0(x_i) J0(x_j)^T`` (an (N m) x (N m) matrix,
rows ordered ``(i, a)`` like ``P.reshape(-1)``; ``m`` is the tangent dimension of the task space). It is the Jacobian of ``P -> k1(x; P)`` at ``P = 0``
and the metric of the energy (16): ``H_V(0) + H_W(0) = 1/2 P^T G P``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from diffeocal.core.cbd import Deformation, Robot, nominal


def cross_gram(k0: Robot, deform: Deformation, xa: Array, xb: Array) -> Array:
    """``G(xa_i, xb_j)`` as an ``(Na m, Nb m)`` matrix."""
    ya, Ja = nominal(k0, xa, deform.task)
    yb, Jb = nominal(k0, xb, deform.task)
    m = Ja.shape[1]
    kw = deform.task_gram(ya, yb)
    kv = deform.joint_kernel(xa, xb)
    G = kw[:, None, :, None] * jnp.eye(m)[None, :, None, :] + kv[:, None, :, None] * jnp.einsum("iak,jbk->iajb", Ja, Jb)
    return G.reshape(xa.shape[0] * m, xb.shape[0] * m)


def induced_gram(k0: Robot, deform: Deformation, x: Array) -> Array:
    """``G(x, x)``, symmetric positive semi-definite."""
    return cross_gram(k0, deform, x, x)


cross_gram_jit = jax.jit(cross_gram)


def induced_gram_jit(k0: Robot, deform: Deformation, x: Array) -> Array:
    """:func:`induced_gram` compiled as the cross Gram of ``x`` with itself: one compiled function per shape
    serves both (each costs seconds to compile for a 7-axis arm; a fit needs the Gram of its measurements in the
    solve, the noise estimate, the uncertainty and the cross-validation)."""
    return cross_gram_jit(k0, deform, x, x)


def ridge_factor(G: Array, s2) -> Array:
    """The lower Cholesky factor of ``A = G + diag(s2)``: ``s2`` is sigma^2, or one variance per row of ``G``
    (``sigma_i^2 = sigma^2 / w_i`` repeated over the ``m`` coordinates of measurement ``i``). NaN where
    ``A`` is not positive definite."""
    return jnp.linalg.cholesky(G + jnp.diag(jnp.broadcast_to(s2, G.shape[:1])))


ridge_factor_jit = jax.jit(ridge_factor)


def ridge_cholesky(G, s2) -> np.ndarray:
    """:func:`ridge_factor` as a NumPy array, raising ``LinAlgError`` where ``A`` is not positive definite (as
    NumPy's Cholesky does, which the callers' fallbacks catch)."""
    L = np.asarray(ridge_factor_jit(jnp.asarray(G, dtype=jnp.float64), jnp.asarray(s2, dtype=jnp.float64)))
    if not np.all(np.isfinite(L)):
        raise np.linalg.LinAlgError("G + sigma^2 I is not positive definite")
    return L


def linear_predict(k0: Robot, deform: Deformation, x: Array, P: Array, xi: Array) -> Array:
    """``k0(xi) + G(xi, x) P``: the linearized calibrated kinematics (for poses, ``G(xi, x) P`` is a
    tangent vector that moves ``k0(xi)`` by the task space's retraction)."""
    y0, J0 = nominal(k0, xi, deform.task)
    return deform.task.retract(y0, (cross_gram(k0, deform, xi, x) @ P.reshape(-1)).reshape(J0.shape[:2]))


@jax.jit
def linear_momenta(k0: Robot, deform: Deformation, x: Array, y: Array, s2) -> Array:
    """``P = (G + sigma^2 W^-1)^-1 (y - k0(x))``: (N, m), the linearized model's momenta; ``s2`` is sigma^2, or
    ``sigma_i^2 = sigma^2 / w_i`` per measurement (a robust data term)."""
    G = induced_gram(k0, deform, x)
    n = x.shape[0]
    L = ridge_factor(G, jnp.repeat(jnp.broadcast_to(s2, (n,)), G.shape[0] // n))
    r = deform.task.minus(y, nominal(k0, x, deform.task)[0])
    return jax.scipy.linalg.cho_solve((L, True), r.reshape(-1)).reshape(r.shape)
