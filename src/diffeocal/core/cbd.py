"""Calibration by Diffeomorphisms: ``k1 = psi o k0 o chi`` from momenta ``P`` (docs/method.md sections 3-6).

Momenta ``P: (N, m)`` at configurations ``x: (N, n)`` induce two landmark systems at ``theta = 0``:
joint space ``z = x``, ``r = J0(x)^T P``; task space ``q = k0(x)``, ``p = P``. Their geodesics define
``chi`` and ``psi`` (or, with ``Deformation.flow = "stationary"``, the time-independent fields of the
initial systems do); ``k1(xi) = psi(k0(chi(xi)))`` carries ``xi`` as a passive point through both.
The data term of the fit and every prediction go through :func:`calibrated`, one evaluation path.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Protocol

import jax
import jax.numpy as jnp
from jax import Array
from jax.tree_util import register_dataclass

from diffeocal.core.kernels import GaussianKernel, TorusKernel
from diffeocal.core.shooting import Geodesic, flow, hamiltonian, negated, reverse, shoot, stationary, tableau
from diffeocal.core.taskspace import EUCLIDEAN, Euclidean, Poses

FLOWS = ("geodesic", "stationary")


class Robot(Protocol):
    """A nominal model ``k0`` as the core uses it: a pytree (its parameters are leaves, so that one compiled
    program serves every model of one structure) with ``n_joints``, ``dim`` (2 or 3, the task space), which
    joints are ``revolute``, the ``reach`` (metres) and ``fk(q: (n,)) -> (dim,)``."""

    n_joints: int
    dim: int
    revolute: tuple[bool, ...]
    reach: float

    def fk(self, q: Array) -> Array: ...


class SpatialRobot(Robot, Protocol):
    """A spatial model that also gives the last link's frame, ``transform(q: (n,)) -> (4, 4)``: what full poses,
    the rigid frames and the sensor-frame stage need."""

    def transform(self, q: Array) -> Array: ...


def is_spatial(robot) -> bool:
    """Whether ``robot`` is a 3-D model with ``transform`` (:class:`SpatialRobot`): it measures one 3-D point
    (``dim == 3``) or several, stacked (``dim = 3 P``, :mod:`diffeocal.robots.markers`)."""
    dim = getattr(robot, "dim", None)
    return isinstance(dim, int) and dim >= 3 and dim % 3 == 0 and callable(getattr(robot, "transform", None))

TaskSpace = Euclidean | Poses


@partial(register_dataclass, data_fields=["joint_kernel", "task_kernel"],
         meta_fields=["integrator", "steps", "task", "flow"])
@dataclass(frozen=True)
class Deformation:
    """Kernels and integrator of the two flows, the task space, and the kind of flow (``FLOWS``): geodesic
    (momenta and control points evolve along the landmark geodesic) or stationary (both held at their
    initial values); everything but the data and the momenta."""

    joint_kernel: TorusKernel
    task_kernel: GaussianKernel
    integrator: str = "rk2"
    steps: int = 5
    task: TaskSpace = EUCLIDEAN
    flow: str = "geodesic"

    def __post_init__(self):
        if self.flow not in FLOWS:
            raise ValueError(f"unknown flow {self.flow!r}: choose one of {', '.join(FLOWS)}")

    @property
    def scheme(self):
        return tableau(self.integrator)

    def task_gram(self, a: Array, b: Array) -> Array:
        """The task kernel's Gram matrix between task points ``a`` and ``b``."""
        return self.task.gram(self.task_kernel, a, b)


def nominal(k0: Robot, x: Array, task: TaskSpace = EUCLIDEAN) -> tuple[Array, Array]:
    """Task points ``k0(x): (N, e)`` and ``J0(x): (N, m, n)``, the Jacobian in the task space's
    tangent coordinates (forward-mode autodiff; for positions ``e = m`` and ``J0 = Dk0``)."""
    point = partial(task.point, k0)
    z = jax.vmap(point)(x)
    return z, jax.vmap(task.tangent)(z, jax.vmap(jax.jacfwd(point))(x))


# Compiled once per shape for callers outside a jit (op by op, the first call of a shape cost 2 s at N = 500).
nominal_jit = jax.jit(nominal, static_argnums=2)


def initial_covectors(J0: Array, P: Array) -> Array:
    """``r_i(0) = J0(x_i)^T P_i``: (N, n)."""
    return jnp.einsum("iak,ia->ik", J0, P)


def geodesics(k0: Robot, deform: Deformation, x: Array, P: Array) -> tuple[Geodesic, Geodesic]:
    """Shoot the joint-space and task-space geodesics induced by ``P`` (section 3), or for a stationary
    flow hold the initial landmark systems fixed (:func:`~diffeocal.core.shooting.stationary`)."""
    y0, J0 = nominal(k0, x, deform.task)
    s, r = deform.scheme, initial_covectors(J0, P)
    if deform.flow == "stationary":
        return stationary(x, r, s, deform.steps), stationary(y0, P, s, deform.steps)
    geo_v = shoot(deform.joint_kernel, x, r, s, deform.steps)
    geo_w = deform.task.shoot(deform.task_kernel, y0, P, s, deform.steps)
    return geo_v, geo_w


def calibrated(k0: Robot, deform: Deformation, geo_v: Geodesic, geo_w: Geodesic, xi: Array) -> Array:
    """``k1(xi) = psi(k0(chi(xi)))`` for ``xi: (M, n)`` (section 4)."""
    s, task = deform.scheme, deform.task
    y0 = jax.vmap(partial(task.point, k0))(flow(deform.joint_kernel, geo_v, xi, s))
    return task.flow(deform.task_kernel, geo_w, y0, s)


def predict_at(k0: Robot, deform: Deformation, x: Array, P: Array, xi: Array) -> Array:
    """``k1(xi; P)``: shoot from ``P`` and evaluate, the map the fit differentiates."""
    geo_v, geo_w = geodesics(k0, deform, x, P)
    return calibrated(k0, deform, geo_v, geo_w, xi)


def energy_terms(k0: Robot, deform: Deformation, x: Array, P: Array, y: Array) -> tuple[Array, Array, Array]:
    """The three sums of the energy (16): ``(H_V(0), H_W(0), 1/2 sum_i |k1(x_i) - y_i|^2)``
    (for poses, ``k1(x_i) - y_i`` is the task space's difference)."""
    y0, J0 = nominal(k0, x, deform.task)
    h_v = hamiltonian(deform.joint_kernel, x, initial_covectors(J0, P))
    h_w = deform.task.hamiltonian(deform.task_kernel, y0, P)
    res = deform.task.minus(predict_at(k0, deform, x, P, x), y)
    return h_v, h_w, 0.5 * jnp.sum(res * res)


def energy(k0: Robot, deform: Deformation, x: Array, P: Array, y: Array, sigma: float) -> Array:
    """``E(P) = H_V(0) + H_W(0) + 1/(2 sigma^2) sum_i |k1(x_i) - y_i|^2`` (docs/method.md eq. 16)."""
    h_v, h_w, data = energy_terms(k0, deform, x, P, y)
    return h_v + h_w + data / sigma**2


@partial(register_dataclass,
         data_fields=["k0", "deform", "x", "P", "geo_v", "geo_w", "geo_v_inv", "geo_w_inv"], meta_fields=[])
@dataclass(frozen=True)
class CalibratedKinematics:
    """A fitted ``k1 = psi o k0 o chi`` with its geodesics (and their reverses) shot once; for a
    stationary flow, its fields and their negations.

    All maps take batches: configurations ``(M, n)``, task points ``(M, e)`` (positions, or poses
    as ``(p, vec R)``); ``jacobian`` differentiates those points.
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
        if deform.flow == "stationary":
            return cls(k0, deform, x, P, geo_v, geo_w, negated(geo_v), negated(geo_w))
        return cls(k0, deform, x, P, geo_v, geo_w,
                   reverse(deform.joint_kernel, geo_v, s), deform.task.reverse(deform.task_kernel, geo_w, s))

    def __call__(self, xi: Array) -> Array:
        return calibrated(self.k0, self.deform, self.geo_v, self.geo_w, xi)

    def chi(self, xi: Array) -> Array:
        return flow(self.deform.joint_kernel, self.geo_v, xi, self.deform.scheme)

    def chi_inv(self, x: Array) -> Array:
        return flow(self.deform.joint_kernel, self.geo_v_inv, x, self.deform.scheme)

    def psi(self, y: Array) -> Array:
        return self.deform.task.flow(self.deform.task_kernel, self.geo_w, y, self.deform.scheme)

    def psi_inv(self, y: Array) -> Array:
        return self.deform.task.flow(self.deform.task_kernel, self.geo_w_inv, y, self.deform.scheme)

    def jacobian(self, xi: Array) -> Array:
        """``Dk1(xi) = Dpsi . J0 . Dchi``: (M, m, n) in the task space's tangent coordinates, by
        forward-mode autodiff of the same map."""
        def point(p):
            z = self(p[None])[0]
            return z, z

        Jz, z = jax.vmap(jax.jacfwd(point, has_aux=True))(xi)  # one pass gives the points and their Jacobian
        return jax.vmap(self.deform.task.tangent)(z, Jz)

    def jacobian_chi(self, xi: Array) -> Array:
        return jax.vmap(jax.jacfwd(lambda p: self.chi(p[None])[0]))(xi)

    def jacobian_psi(self, y: Array) -> Array:
        """``Dpsi(y)``: (M, m, m) in tangent coordinates, ``d/de [psi(y + e) - psi(y)]`` at ``e = 0``."""
        task = self.deform.task

        def moved(y1, e):
            return task.minus(self.psi(task.retract(y1, e)[None])[0], self.psi(y1[None])[0])

        m = jax.eval_shape(lambda: task.minus(y[:1], y[:1])).shape[-1]
        return jax.vmap(lambda y1: jax.jacfwd(partial(moved, y1))(jnp.zeros(m)))(y)
