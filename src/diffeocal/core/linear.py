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


induced_gram_jit = jax.jit(induced_gram)
cross_gram_jit = jax.jit(cross_gram)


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
    L = jnp.linalg.cholesky(G + jnp.diag(jnp.repeat(jnp.broadcast_to(s2, (n,)), G.shape[0] // n)))
    r = deform.task.minus(y, nominal(k0, x, deform.task)[0])
    return jax.scipy.linalg.cho_solve((L, True), r.reshape(-1)).reshape(r.shape)


def select_control_points(G: Array, m: int, rtol: float = 1e-9, max_points: int | None = None) -> np.ndarray:
    """Indices of measurements to serve as control points: greedy pivoted Cholesky of ``G``.

    Each step adds the point whose ``m x m`` residual block has the largest trace (the direction
    the chosen points explain worst) and stops when every residual diagonal is below
    ``rtol * max diag(G)``. Wide kernels thus get few control points, which keeps the Gram of the
    control points well conditioned and the momenta small (docs/method.md section 10); a point set
    with distinct information keeps all its points.
    """
    G = np.asarray(G)
    n = G.shape[0] // m
    max_points = n if max_points is None else min(n, max_points)
    diag = np.diag(G).copy()
    scale = diag.max()
    L = np.zeros((G.shape[0], 0))
    chosen: list[int] = []
    for _ in range(max_points):
        block = diag.reshape(n, m).sum(axis=1)
        block[chosen] = -np.inf
        p = int(np.argmax(block))
        if block[p] <= rtol * scale * m:
            break
        chosen.append(p)
        for k in range(p * m, p * m + m):
            piv = G[:, k] - L @ L[k]
            if piv[k] <= rtol * scale:  # this coordinate is already explained
                continue
            col = piv / np.sqrt(piv[k])
            L = np.column_stack([L, col])
            diag = np.maximum(diag - col**2, 0.0)
    return np.asarray(sorted(chosen), dtype=int)
