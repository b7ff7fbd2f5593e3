"""The linearized model: first-order Calibration by Diffeomorphisms (method.md section 10).

To first order in ``P``, ``k1(x_i) = k0(x_i) + sum_j G_ij P_j`` with the induced Gram
``G_ij = K_W(k0 x_i, k0 x_j) I + K_V(x_i, x_j) J0(x_i) J0(x_j)^T`` (an (N m) x (N m) matrix,
rows ordered ``(i, a)`` like ``P.reshape(-1)``). It is the Jacobian of ``P -> k1(x; P)`` at ``P = 0``
and the metric of the energy (16): ``H_V(0) + H_W(0) = 1/2 P^T G P``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from diffeocal.core.cbd import Deformation, Robot, nominal


def cross_gram(k0: Robot, deform: Deformation, xa: Array, xb: Array) -> Array:
    """``G(xa_i, xb_j)`` as an ``(Na m, Nb m)`` matrix."""
    ya, Ja = nominal(k0, xa)
    yb, Jb = nominal(k0, xb)
    m = ya.shape[1]
    kw = deform.task_kernel(ya, yb)
    kv = deform.joint_kernel(xa, xb)
    G = kw[:, None, :, None] * jnp.eye(m)[None, :, None, :] + kv[:, None, :, None] * jnp.einsum("iak,jbk->iajb", Ja, Jb)
    return G.reshape(xa.shape[0] * m, xb.shape[0] * m)


def induced_gram(k0: Robot, deform: Deformation, x: Array) -> Array:
    """``G(x, x)``, symmetric positive semi-definite."""
    return cross_gram(k0, deform, x, x)


def linear_predict(k0: Robot, deform: Deformation, x: Array, P: Array, xi: Array) -> Array:
    """``k0(xi) + G(xi, x) P``: the linearized calibrated kinematics."""
    y0 = nominal(k0, xi)[0]
    return y0 + (cross_gram(k0, deform, xi, x) @ P.reshape(-1)).reshape(y0.shape)
