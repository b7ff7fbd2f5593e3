"""Planar serial chains of revolute joints (the paper's RR arm is ``PlanarChain((1.0, 0.5))``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.tree_util import register_dataclass

from diffeocal.robots.equality import value_equality


@partial(register_dataclass, data_fields=["lengths", "offsets", "base"], meta_fields=[])
@value_equality
@dataclass(frozen=True)
class PlanarChain:
    """``k0(q) = base_xy + sum_i l_i (cos th_i, sin th_i)``, ``th_i = base_angle + sum_{j<=i} (q_j + o_j)``.

    ``lengths: (n,)`` link lengths in metres, ``offsets: (n,)`` joint zero offsets in radians,
    ``base: (3,)`` base position ``(x, y)`` and orientation angle.
    """

    lengths: Array
    offsets: Array | None = None
    base: Array | None = field(default=None)

    def __post_init__(self):
        lengths = jnp.asarray(self.lengths, dtype=jnp.float64)
        object.__setattr__(self, "lengths", lengths)
        # (lists and tuples as arrays: a tuple of offsets failed inside the first jitted call)
        object.__setattr__(self, "offsets", jnp.zeros_like(lengths) if self.offsets is None else
                           jnp.asarray(self.offsets, dtype=jnp.float64))
        object.__setattr__(self, "base", jnp.zeros(3) if self.base is None else jnp.asarray(self.base, dtype=jnp.float64))

    @property
    def n_joints(self) -> int:
        return int(np.shape(self.lengths)[0])

    dim = 2

    @property
    def revolute(self) -> tuple[bool, ...]:
        return (True,) * self.n_joints

    @property
    def reach(self) -> float:
        return float(np.sum(np.abs(np.asarray(self.lengths)))) + float(np.hypot(*np.asarray(self.base)[:2]))

    def fk(self, q: Array) -> Array:
        """End-effector position ``(2,)`` for one configuration ``q: (n,)``."""
        th = self.base[2] + jnp.cumsum(q + self.offsets)
        return self.base[:2] + jnp.stack([jnp.sum(self.lengths * jnp.cos(th)), jnp.sum(self.lengths * jnp.sin(th))])

    def ik(self, y: Array, elbow: int = 1) -> tuple[Array, Array]:
        """Analytic inverse kinematics of a 2-link chain for targets ``y: (M, 2)``.

        ``elbow = +1`` or ``-1`` picks the branch ``sign(q2)``. Returns ``(q: (M, 2), reachable: (M,))``;
        unreachable targets get the closest stretched or folded configuration.
        """
        if self.n_joints != 2:
            raise ValueError(f"analytic IK is for 2-link planar chains, this one has {self.n_joints} links")
        l1, l2 = self.lengths[0], self.lengths[1]
        c, s = jnp.cos(self.base[2]), jnp.sin(self.base[2])
        d = y - self.base[:2]
        px, py = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        cos_q2 = (px**2 + py**2 - l1**2 - l2**2) / (2 * l1 * l2)
        reachable = jnp.abs(cos_q2) <= 1.0
        q2 = elbow * jnp.arccos(jnp.clip(cos_q2, -1.0, 1.0))
        q1 = jnp.arctan2(py, px) - jnp.arctan2(l2 * jnp.sin(q2), l1 + l2 * jnp.cos(q2))
        q = jnp.stack([q1, q2], axis=1) - self.offsets
        return jnp.angle(jnp.exp(1j * q)), reachable

    def to_spec(self) -> dict:
        return {
            "kind": "planar",
            "lengths": np.asarray(self.lengths).tolist(),
            "offsets": np.asarray(self.offsets).tolist(),
            "base": np.asarray(self.base).tolist(),
        }

    @classmethod
    def from_spec(cls, spec: dict) -> "PlanarChain":
        """Checked: ``lengths (n,)``, ``offsets (n,)``, ``base (3,)``, all finite (ValueError otherwise)."""
        lengths = np.asarray(spec["lengths"], dtype=float)
        if lengths.ndim != 1 or lengths.size == 0:
            raise ValueError(f"planar 'lengths' must be a list of link lengths, got {spec['lengths']!r}")
        offsets = np.asarray(spec.get("offsets", np.zeros(lengths.size)), dtype=float)
        base = np.asarray(spec.get("base", np.zeros(3)), dtype=float)
        for name, v, shape in (("offsets", offsets, lengths.shape), ("base", base, (3,))):
            if v.shape != shape:
                raise ValueError(f"planar '{name}' must have shape {shape}, got {v.shape}")
        if not all(np.all(np.isfinite(v)) for v in (lengths, offsets, base)):
            raise ValueError("planar lengths, offsets and base must be finite")
        return cls(jnp.asarray(lengths), jnp.asarray(offsets), jnp.asarray(base))
