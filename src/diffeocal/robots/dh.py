"""Serial chains from a Denavit-Hartenberg table (standard or modified), revolute and prismatic joints."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.tree_util import register_dataclass

from diffeocal.core.so3 import exp as so3_exp
from diffeocal.core.so3 import rpy_matrix
from diffeocal.robots.equality import value_equality


def _rot_z(t):
    c, s = jnp.cos(t), jnp.sin(t)
    return jnp.array([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def _rot_x(t):
    c, s = jnp.cos(t), jnp.sin(t)
    return jnp.array([[1.0, 0.0, 0.0, 0.0], [0.0, c, -s, 0.0], [0.0, s, c, 0.0], [0.0, 0.0, 0.0, 1.0]])


def _trans(x, y, z):
    return jnp.array([[1.0, 0.0, 0.0, x], [0.0, 1.0, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])


def _link(frame: tuple, th, d, a, alpha, modified: bool) -> tuple:
    """A frame ``(x, y, z, p)`` (its axes and origin, in the base frame) times one joint's transform, standard
    ``Rz(th) Tz(d) Tx(a) Rx(alpha)`` or modified ``Rx(alpha) Tx(a) Rz(th) Tz(d)``, as rotations of its axes: a few
    vector operations per joint where 4x4 matrices and their products were four times the program (every command
    traces and compiles the chain, so its size is each command's fixed cost)."""
    x, y, z, p = frame
    ct, st, ca, sa = jnp.cos(th), jnp.sin(th), jnp.cos(alpha), jnp.sin(alpha)
    if modified:
        y, z = ca * y + sa * z, ca * z - sa * y
        p = p + a * x
        x, y = ct * x + st * y, ct * y - st * x
        return x, y, z, p + d * z
    x, y = ct * x + st * y, ct * y - st * x
    p = p + d * z + a * x
    return x, ca * y + sa * z, ca * z - sa * y, p


@partial(register_dataclass, data_fields=["a", "alpha", "d", "theta", "base", "tool", "tool_rpy", "masses", "coms"],
         meta_fields=["revolute", "modified"])
@value_equality
@dataclass(frozen=True)
class DHChain:
    """Forward kinematics from DH rows ``(a_i, alpha_i, d_i, theta_i)``.

    Standard: ``T_i = Rz(theta_i + q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``; modified (Craig):
    ``T_i = Rx(alpha_i) Tx(a_i) Rz(theta_i + q_i) Tz(d_i)``. A prismatic joint adds ``q_i`` to
    ``d_i`` instead. ``k0(q) = (base T_1 ... T_n Trans(tool) Rot(tool_rpy))[:3, 3]`` in metres; ``base: (4, 4)``,
    ``tool: (3,)`` the measured point in the last frame, ``tool_rpy: (3,)`` the measured frame's orientation
    there (URDF's roll-pitch-yaw, ``Rz(yaw) Ry(pitch) Rx(roll)``; it moves no point, only full poses see it).
    ``masses: (n,)`` (kg) and ``coms: (n, 3)`` (m, link ``i``'s centre of mass in its frame ``i``), optional: the
    mass model of the elastic stage (:mod:`diffeocal.robots.gravity`); they move no point. ``revolute``: one flag
    per joint, False for prismatic (default: every joint revolute).
    """

    a: Array
    alpha: Array
    d: Array
    theta: Array
    revolute: tuple[bool, ...] | None = None
    modified: bool = False
    base: Array | None = field(default=None)
    tool: Array | None = field(default=None)
    tool_rpy: Array | None = field(default=None)
    masses: Array | None = field(default=None)
    coms: Array | None = field(default=None)

    def __post_init__(self):
        for name in ("a", "alpha", "d", "theta"):
            object.__setattr__(self, name, jnp.asarray(getattr(self, name), dtype=jnp.float64))
        n = self.a.shape[0]
        if self.revolute is None:
            object.__setattr__(self, "revolute", (True,) * n)
        if not all(getattr(self, k).shape == (n,) for k in ("alpha", "d", "theta")) or len(self.revolute) != n:
            raise ValueError("DH table: a, alpha, d, theta and joint types must all have one entry per joint")
        object.__setattr__(self, "revolute", tuple(bool(v) for v in self.revolute))
        object.__setattr__(self, "base", jnp.eye(4) if self.base is None else jnp.asarray(self.base, dtype=jnp.float64))
        object.__setattr__(self, "tool", jnp.zeros(3) if self.tool is None else jnp.asarray(self.tool, dtype=jnp.float64))
        object.__setattr__(self, "tool_rpy", jnp.zeros(3) if self.tool_rpy is None
                           else jnp.asarray(self.tool_rpy, dtype=jnp.float64))
        masses, coms = check_masses(self.masses, self.coms, n, "DH table")
        object.__setattr__(self, "masses", masses)
        object.__setattr__(self, "coms", coms)

    @property
    def n_joints(self) -> int:
        return len(self.revolute)

    dim = 3

    @property
    def reach(self) -> float:
        return float(np.sum(np.abs(np.asarray(self.a))) + np.sum(np.abs(np.asarray(self.d)))
                     + np.linalg.norm(np.asarray(self.tool)) + np.linalg.norm(np.asarray(self.base)[:3, 3]))

    def transform(self, q: Array, tilts: Array | None = None) -> Array:
        """Homogeneous transform ``(4, 4)`` of the tool point's frame for ``q: (n,)``. ``tilts: (n, 3)``
        (optional): a small rotation ``exp([t_i])`` inserted in each joint's frame just before its motion (frame
        ``i - 1``; modified: after ``Rx(alpha_i) Tx(a_i)``), in that frame (link bending,
        :mod:`diffeocal.robots.gravity`)."""
        T = self.base
        if tilts is None:
            frame = (T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3])
            for i, rev in enumerate(self.revolute):
                frame = _link(frame, self.theta[i] + (q[i] if rev else 0.0), self.d[i] + (0.0 if rev else q[i]),
                              self.a[i], self.alpha[i], self.modified)
            T = jnp.concatenate([jnp.stack(frame, axis=1), T[3:]])
        else:
            T = self._tilted(q, tilts)
        T = T @ _trans(*self.tool)
        return T.at[:3, :3].set(T[:3, :3] @ rpy_matrix(self.tool_rpy))

    def _tilted(self, q: Array, tilts: Array) -> Array:
        """``base T_1 ... T_n`` with the tilts of :meth:`transform` (the elastic stage's path), as 4x4 products."""
        T = self.base
        for i, rev in enumerate(self.revolute):
            th = self.theta[i] + (q[i] if rev else 0.0)
            d = self.d[i] + (0.0 if rev else q[i])
            if self.modified:
                T = T @ _rot_x(self.alpha[i]) @ _trans(self.a[i], 0.0, 0.0)
            T = T.at[:3, :3].set(T[:3, :3] @ so3_exp(tilts[i]))
            if self.modified:
                T = T @ _rot_z(th) @ _trans(0.0, 0.0, d)
            else:
                T = T @ _rot_z(th) @ _trans(0.0, 0.0, d) @ _trans(self.a[i], 0.0, 0.0) @ _rot_x(self.alpha[i])
        return T

    def fk(self, q: Array) -> Array:
        """Tool point position ``(3,)`` for one configuration ``q: (n,)``."""
        return self.transform(q)[:3, 3]

    def to_spec(self) -> dict:
        return {
            "kind": "dh",
            "convention": "modified" if self.modified else "standard",
            "joints": [
                {"a": float(a), "alpha": float(al), "d": float(d), "theta": float(t),
                 "type": "revolute" if rev else "prismatic", **mass_entry(self, i)}
                for i, (a, al, d, t, rev) in enumerate(zip(np.asarray(self.a), np.asarray(self.alpha),
                                                           np.asarray(self.d), np.asarray(self.theta), self.revolute))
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
            tool_rpy=spec.get("tool_rpy"), **masses_from_rows(joints),
        )


def check_masses(masses, coms, n: int, what: str):
    """``(masses (n,), coms (n, 3))`` as float64 arrays, both None, or a ValueError: finite, masses >= 0. JAX's
    rebuilds (other leaves, :func:`diffeocal.robots.se3.is_construction`) pass through."""
    if masses is None and coms is None:
        return None, None
    if not isinstance(masses, (list, tuple, np.ndarray)) and not isinstance(coms, (list, tuple, np.ndarray)):
        return masses, coms  # a rebuild inside a transformation
    if masses is None or coms is None:
        raise ValueError(f"{what}: masses and coms go together (one mass and one centre of mass per link)")
    m, c = np.asarray(masses, dtype=np.float64), np.asarray(coms, dtype=np.float64)
    if m.shape != (n,) or c.shape != (n, 3) or not (np.all(np.isfinite(m)) and np.all(np.isfinite(c))) or np.any(m < 0):
        raise ValueError(f"{what}: masses must be {n} finite masses >= 0 (kg) and coms {n} finite points (m), "
                         f"got shapes {m.shape} and {c.shape}")
    return jnp.asarray(m), jnp.asarray(c)


def mass_entry(chain, i: int) -> dict:
    """``{"mass": m_i, "com": s_i}`` for a spec's joint row where the chain has a mass model, else ``{}``."""
    if chain.masses is None:
        return {}
    return {"mass": float(np.asarray(chain.masses)[i]), "com": np.asarray(chain.coms)[i].tolist()}


def masses_from_rows(rows) -> dict:
    """``masses``/``coms`` keyword arguments from spec rows (``mass``, ``com``; a row without them: 0 kg)."""
    if not any("mass" in r or "com" in r for r in rows):
        return {}
    return {"masses": [float(r.get("mass", 0.0)) for r in rows],
            "coms": [list(r.get("com", [0.0, 0.0, 0.0])) for r in rows]}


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
