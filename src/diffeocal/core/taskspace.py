"""Task spaces of the calibration: positions ``Y = R^m`` or full poses ``Y = SE(3)`` (docs/method.md section 7).

A task space says what a task point is (how it comes out of the nominal robot), how two of them
differ (the data term), how a tangent vector moves one (the linearized model), and how task-space
landmarks and passive points flow. The momenta ``P_i`` live in its tangent coordinates:

- :class:`Euclidean`: points and tangents ``(N, m)``; differences ``a - b``; the flows of
  :mod:`diffeocal.core.shooting`.
- :class:`Poses`: points ``(N, 12) = (p, vec R)``; tangents ``(v, L omega)`` in metres, with the
  angular velocity ``omega`` in the base frame (right-trivialized) and ``L`` metres per radian;
  differences ``(p_a - p_b, L log(R_a R_b^T))``; the Lie-group flows of :mod:`diffeocal.core.poseflow`,
  whose values stay rigid motions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
from jax import Array

from diffeocal.core import poseflow, shooting, so3


@dataclass(frozen=True)
class Euclidean:
    """``Y = R^m``: the robot's ``fk`` position; tangents are differences of points."""

    name = "position"

    def point(self, k0: Any, q: Array) -> Array:
        return k0.fk(q)

    def tangent(self, z: Array, Jz: Array) -> Array:
        """Jacobian ``(m, n)`` of the point map in tangent coordinates (here: itself)."""
        return Jz

    def gram(self, kernel, a: Array, b: Array) -> Array:
        return kernel(a, b)

    def minus(self, a: Array, b: Array) -> Array:
        return a - b

    def retract(self, z: Array, v: Array) -> Array:
        return z + v

    def hamiltonian(self, kernel, z: Array, r: Array) -> Array:
        return shooting.hamiltonian(kernel, z, r)

    def shoot(self, kernel, z0, r0, scheme, steps) -> shooting.Geodesic:
        return shooting.shoot(kernel, z0, r0, scheme, steps)

    def reverse(self, kernel, geo, scheme) -> shooting.Geodesic:
        return shooting.reverse(kernel, geo, scheme)

    def flow(self, kernel, geo, z, scheme) -> Array:
        return shooting.flow(kernel, geo, z, scheme)


@dataclass(frozen=True)
class Poses:
    """``Y = SE(3)``: points ``(p, vec R)``, tangents ``(v, L omega)``, ``length = L`` in m/rad.

    ``L`` says how many metres of position error weigh as much as one radian of orientation
    error, in the data term and in the task kernel, whose squared distance on the embedding
    ``(p, L / sqrt(2) vec R)`` is ``|p - p'|^2 + L^2 |R - R'|_F^2 / 2 ~ |p - p'|^2 + L^2 angle^2``.
    """

    length: float = 0.1
    name = "pose"

    def point(self, k0: Any, q: Array) -> Array:
        T = k0.transform(q)
        return jnp.concatenate([T[:3, 3], T[:3, :3].reshape(9)])

    def tangent(self, z: Array, Jz: Array) -> Array:
        """``(dp, L vee(dR R^T))`` for each column of the Jacobian ``Jz: (12, n)`` of the point map."""
        R = z[3:].reshape(3, 3)
        dR = jnp.moveaxis(Jz[3:].reshape(3, 3, -1), -1, 0)  # (n, 3, 3)
        omega = so3.vee(dR @ R.T)  # (n, 3)
        return jnp.concatenate([Jz[:3], self.length * omega.T], axis=0)

    def embed(self, z: Array) -> Array:
        return jnp.concatenate([z[..., :3], (self.length / jnp.sqrt(2.0)) * z[..., 3:]], axis=-1)

    def gram(self, kernel, a: Array, b: Array) -> Array:
        return kernel(self.embed(a), self.embed(b))

    def minus(self, a: Array, b: Array) -> Array:
        Ra, Rb = a[..., 3:].reshape(a.shape[:-1] + (3, 3)), b[..., 3:].reshape(b.shape[:-1] + (3, 3))
        return jnp.concatenate([a[..., :3] - b[..., :3], self.length * so3.log(Ra @ jnp.swapaxes(Rb, -1, -2))],
                               axis=-1)

    def retract(self, z: Array, v: Array) -> Array:
        R = z[..., 3:].reshape(z.shape[:-1] + (3, 3))
        R1 = so3.exp(v[..., 3:] / self.length) @ R
        return jnp.concatenate([z[..., :3] + v[..., :3], R1.reshape(z.shape[:-1] + (9,))], axis=-1)

    def hamiltonian(self, kernel, z: Array, r: Array) -> Array:
        return 0.5 * jnp.sum(r * (self.gram(kernel, z, z) @ r))

    def shoot(self, kernel, z0, r0, scheme, steps) -> shooting.Geodesic:
        return poseflow.shoot(self, kernel, z0, r0, scheme, steps)

    def reverse(self, kernel, geo, scheme) -> shooting.Geodesic:
        return poseflow.shoot(self, kernel, geo.z1, -geo.r1, scheme, geo.z.shape[0])

    def flow(self, kernel, geo, z, scheme) -> Array:
        return poseflow.flow(self, kernel, geo, z, scheme)


EUCLIDEAN = Euclidean()


def task_space(name: str, length: float = 0.1) -> Euclidean | Poses:
    """``"position"`` or ``"pose"`` (with ``length`` metres per radian)."""
    if name == "position":
        return EUCLIDEAN
    if name == "pose":
        if not (length > 0 and jnp.isfinite(length)):
            raise ValueError(f"the orientation length scale must be positive and finite (m/rad), got {length!r}")
        return Poses(float(length))
    raise ValueError(f"unknown task space {name!r}: choose 'position' or 'pose'")
