"""Serial chains from a Denavit-Hartenberg table (standard or modified), revolute and prismatic joints."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.tree_util import register_dataclass

from diffeocal.core.so3 import rpy_matrix


def _rot_z(t):
    c, s = jnp.cos(t), jnp.sin(t)
    return jnp.array([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def _rot_x(t):
    c, s = jnp.cos(t), jnp.sin(t)
    return jnp.array([[1.0, 0.0, 0.0, 0.0], [0.0, c, -s, 0.0], [0.0, s, c, 0.0], [0.0, 0.0, 0.0, 1.0]])


def _trans(x, y, z):
    return jnp.array([[1.0, 0.0, 0.0, x], [0.0, 1.0, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])


@partial(register_dataclass, data_fields=["a", "alpha", "d", "theta", "base", "tool", "tool_rpy"],
         meta_fields=["revolute", "modified"])
@dataclass(frozen=True)
class DHChain:
    """Forward kinematics from DH rows ``(a_i, alpha_i, d_i, theta_i)``.

    Standard: ``T_i = Rz(theta_i + q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``; modified (Craig):
    ``T_i = Rx(alpha_i) Tx(a_i) Rz(theta_i + q_i) Tz(d_i)``. A prismatic joint adds ``q_i`` to
    ``d_i`` instead. ``k0(q) = (base T_1 ... T_n Trans(tool) Rot(tool_rpy))[:3, 3]`` in metres; ``base: (4, 4)``,
    ``tool: (3,)`` the measured point in the last frame, ``tool_rpy: (3,)`` the measured frame's orientation
    there (URDF's roll-pitch-yaw, ``Rz(yaw) Ry(pitch) Rx(roll)``; it moves no point, only full poses see it).
    """

    a: Array
    alpha: Array
    d: Array
    theta: Array
    revolute: tuple[bool, ...]
    modified: bool = False
    base: Array | None = field(default=None)
    tool: Array | None = field(default=None)
    tool_rpy: Array | None = field(default=None)

    def __post_init__(self):
        for name in ("a", "alpha", "d", "theta"):
            object.__setattr__(self, name, jnp.asarray(getattr(self, name), dtype=jnp.float64))
        n = self.a.shape[0]
        if not all(getattr(self, k).shape == (n,) for k in ("alpha", "d", "theta")) or len(self.revolute) != n:
            raise ValueError("DH table: a, alpha, d, theta and joint types must all have one entry per joint")
        object.__setattr__(self, "revolute", tuple(bool(v) for v in self.revolute))
        object.__setattr__(self, "base", jnp.eye(4) if self.base is None else jnp.asarray(self.base, dtype=jnp.float64))
        object.__setattr__(self, "tool", jnp.zeros(3) if self.tool is None else jnp.asarray(self.tool, dtype=jnp.float64))
        object.__setattr__(self, "tool_rpy", jnp.zeros(3) if self.tool_rpy is None
                           else jnp.asarray(self.tool_rpy, dtype=jnp.float64))

    @property
    def n_joints(self) -> int:
        return len(self.revolute)

    dim = 3

    @property
    def reach(self) -> float:
        return float(np.sum(np.abs(np.asarray(self.a))) + np.sum(np.abs(np.asarray(self.d)))
                     + np.linalg.norm(np.asarray(self.tool)) + np.linalg.norm(np.asarray(self.base)[:3, 3]))

    def transform(self, q: Array) -> Array:
        """Homogeneous transform ``(4, 4)`` of the tool point's frame for ``q: (n,)``."""
        T = self.base
        for i, rev in enumerate(self.revolute):
            th = self.theta[i] + (q[i] if rev else 0.0)
            d = self.d[i] + (0.0 if rev else q[i])
            if self.modified:
                T = T @ _rot_x(self.alpha[i]) @ _trans(self.a[i], 0.0, 0.0) @ _rot_z(th) @ _trans(0.0, 0.0, d)
            else:
                T = T @ _rot_z(th) @ _trans(0.0, 0.0, d) @ _trans(self.a[i], 0.0, 0.0) @ _rot_x(self.alpha[i])
        T = T @ _trans(*self.tool)
        return T.at[:3, :3].set(T[:3, :3] @ rpy_matrix(self.tool_rpy))

    def fk(self, q: Array) -> Array:
        """Tool point position ``(3,)`` for one configuration ``q: (n,)``."""
        return self.transform(q)[:3, 3]

    def to_spec(self) -> dict:
        return {
            "kind": "dh",
            "convention": "modified" if self.modified else "standard",
            "joints": [
                {"a": float(a), "alpha": float(al), "d": float(d), "theta": float(t),
                 "type": "revolute" if rev else "prismatic"}
                for a, al, d, t, rev in zip(np.asarray(self.a), np.asarray(self.alpha), np.asarray(self.d),
                                            np.asarray(self.theta), self.revolute)
            ],
            "base": np.asarray(self.base).tolist(),
            "tool": np.asarray(self.tool).tolist(),
            # Written only when set, so that specs of chains without it stay as they were.
            **({"tool_rpy": np.asarray(self.tool_rpy).tolist()} if np.any(np.asarray(self.tool_rpy)) else {}),
        }

    @classmethod
    def from_spec(cls, spec: dict) -> "DHChain":
        joints = spec["joints"]
        return cls(
            a=[j["a"] for j in joints], alpha=[j["alpha"] for j in joints], d=[j["d"] for j in joints],
            theta=[j["theta"] for j in joints], revolute=tuple(j["type"] == "revolute" for j in joints),
            modified=spec.get("convention", "standard") == "modified", base=spec.get("base"), tool=spec.get("tool"),
            tool_rpy=spec.get("tool_rpy"),
        )


def _np(f):
    """The DH chain's own elementary transforms, as NumPy arrays (the conversion runs once, eagerly)."""
    return lambda *a: np.asarray(f(*a))


_np_rot_z, _np_rot_x, _np_trans = _np(_rot_z), _np(_rot_x), _np(_trans)


def dh_split(a, alpha, d, theta, modified: bool) -> tuple[np.ndarray, np.ndarray]:
    """A DH row as ``A_i(q) = P_i X(q) Q_i``, ``X`` a rotation about (or translation along) local ``z``.

    Standard: ``Rz(theta + q) Tz(d) Tx(a) Rx(alpha) = X(q) [Rz(theta) Tz(d) Tx(a) Rx(alpha)]``; modified:
    ``Rx(alpha) Tx(a) Rz(theta + q) Tz(d) = [Rx(alpha) Tx(a) Rz(theta) Tz(d)] X(q)``; both because ``Rz``
    and ``Tz`` commute. Returns ``(P_i, Q_i)`` at ``q = 0``.
    """
    if modified:
        return _np_rot_x(alpha) @ _np_trans(a, 0, 0) @ _np_rot_z(theta) @ _np_trans(0, 0, d), np.eye(4)
    return np.eye(4), _np_rot_z(theta) @ _np_trans(0, 0, d) @ _np_trans(a, 0, 0) @ _np_rot_x(alpha)
