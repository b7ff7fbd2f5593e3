"""Calibration by Diffeomorphisms: ``k1 = psi o k0 o chi`` from momenta ``P`` (method.md 3-6).

Momenta ``P: (N, m)`` at configurations ``x: (N, n)`` induce two landmark systems at ``theta = 0``:
joint space ``z = x``, ``r = J0(x)^T P``; task space ``q = k0(x)``, ``p = P``. Their geodesics define
``chi`` and ``psi``; ``k1(xi) = psi(k0(chi(xi)))`` carries ``xi`` as a passive point through both.
The data term of the fit and every prediction go through :func:`calibrated`, one evaluation path.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array
from jax.tree_util import register_dataclass

from diffeocal.core.kernels import GaussianKernel, TorusKernel
from diffeocal.core.shooting import Geodesic, flow, hamiltonian, reverse, shoot, tableau

Robot = Any  # a pytree with fk(q: (n,)) -> (m,)


@partial(register_dataclass, data_fields=["joint_kernel", "task_kernel"], meta_fields=["integrator", "steps"])
@dataclass(frozen=True)
class Deformation:
    """Kernels and integrator of the two flows: everything but the data and the momenta."""

    joint_kernel: TorusKernel
    task_kernel: GaussianKernel
    integrator: str = "rk2"
    steps: int = 5

    @property
    def scheme(self):
        return tableau(self.integrator)


def nominal(k0: Robot, x: Array) -> tuple[Array, Array]:
    """``k0(x): (N, m)`` and ``J0(x) = Dk0(x): (N, m, n)`` (Jacobian by forward-mode autodiff)."""
    return jax.vmap(k0.fk)(x), jax.vmap(jax.jacfwd(k0.fk))(x)


def initial_covectors(J0: Array, P: Array) -> Array:
    """``r_i(0) = J0(x_i)^T P_i``: (N, n)."""
    return jnp.einsum("iak,ia->ik", J0, P)


def geodesics(k0: Robot, deform: Deformation, x: Array, P: Array) -> tuple[Geodesic, Geodesic]:
    """Shoot the joint-space and task-space geodesics induced by ``P`` (section 3)."""
    y0, J0 = nominal(k0, x)
    s = deform.scheme
    geo_v = shoot(deform.joint_kernel, x, initial_covectors(J0, P), s, deform.steps)
    geo_w = shoot(deform.task_kernel, y0, P, s, deform.steps)
    return geo_v, geo_w


def calibrated(k0: Robot, deform: Deformation, geo_v: Geodesic, geo_w: Geodesic, xi: Array) -> Array:
    """``k1(xi) = psi(k0(chi(xi)))`` for ``xi: (M, n)`` (section 4)."""
    s = deform.scheme
    return flow(deform.task_kernel, geo_w, jax.vmap(k0.fk)(flow(deform.joint_kernel, geo_v, xi, s)), s)


def predict_at(k0: Robot, deform: Deformation, x: Array, P: Array, xi: Array) -> Array:
    """``k1(xi; P)``: shoot from ``P`` and evaluate, the map the fit differentiates."""
    geo_v, geo_w = geodesics(k0, deform, x, P)
    return calibrated(k0, deform, geo_v, geo_w, xi)


def energy_terms(k0: Robot, deform: Deformation, x: Array, P: Array, y: Array) -> tuple[Array, Array, Array]:
    """The three sums of the energy (16): ``(H_V(0), H_W(0), 1/2 sum_i |k1(x_i) - y_i|^2)``."""
    y0, J0 = nominal(k0, x)
    h_v = hamiltonian(deform.joint_kernel, x, initial_covectors(J0, P))
    h_w = hamiltonian(deform.task_kernel, y0, P)
    res = predict_at(k0, deform, x, P, x) - y
    return h_v, h_w, 0.5 * jnp.sum(res * res)


def energy(k0: Robot, deform: Deformation, x: Array, P: Array, y: Array, sigma: float) -> Array:
    """``E(P) = H_V(0) + H_W(0) + 1/(2 sigma^2) sum_i |k1(x_i) - y_i|^2`` (method.md eq. 16)."""
    h_v, h_w, data = energy_terms(k0, deform, x, P, y)
    return h_v + h_w + data / sigma**2


@partial(register_dataclass,
         data_fields=["k0", "deform", "x", "P", "geo_v", "geo_w", "geo_v_inv", "geo_w_inv"], meta_fields=[])
@dataclass(frozen=True)
class CalibratedKinematics:
    """A fitted ``k1 = psi o k0 o chi`` with its geodesics (and their reverses) shot once.

    All maps take batches: configurations ``(M, n)``, task points ``(M, m)``.
    """

    k0: Robot
    deform: Deformation
    x: Array
    P: Array
    geo_v: Geodesic
    geo_w: Geodesic
    geo_v_inv: Geodesic
    geo_w_inv: Geodesic

    @classmethod
    def build(cls, k0: Robot, deform: Deformation, x: Array, P: Array) -> "CalibratedKinematics":
        geo_v, geo_w = geodesics(k0, deform, x, P)
        s = deform.scheme
        return cls(k0, deform, x, P, geo_v, geo_w,
                   reverse(deform.joint_kernel, geo_v, s), reverse(deform.task_kernel, geo_w, s))

    def __call__(self, xi: Array) -> Array:
        return calibrated(self.k0, self.deform, self.geo_v, self.geo_w, xi)

    def chi(self, xi: Array) -> Array:
        return flow(self.deform.joint_kernel, self.geo_v, xi, self.deform.scheme)

    def chi_inv(self, x: Array) -> Array:
        return flow(self.deform.joint_kernel, self.geo_v_inv, x, self.deform.scheme)

    def psi(self, y: Array) -> Array:
        return flow(self.deform.task_kernel, self.geo_w, y, self.deform.scheme)

    def psi_inv(self, y: Array) -> Array:
        return flow(self.deform.task_kernel, self.geo_w_inv, y, self.deform.scheme)

    def jacobian(self, xi: Array) -> Array:
        """``Dk1(xi) = Dpsi . J0 . Dchi``: (M, m, n), by forward-mode autodiff of the same map."""
        return jax.vmap(jax.jacfwd(lambda p: self(p[None])[0]))(xi)

    def jacobian_chi(self, xi: Array) -> Array:
        return jax.vmap(jax.jacfwd(lambda p: self.chi(p[None])[0]))(xi)

    def jacobian_psi(self, y: Array) -> Array:
        return jax.vmap(jax.jacfwd(lambda p: self.psi(p[None])[0]))(y)
