"""Serial chains as a product of exponentials (Brockett; Lynch & Park, "Modern Robotics", ch. 4)."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.tree_util import register_dataclass

from diffeocal.robots.dh import DHChain, check_masses, dh_split, mass_entry, masses_from_rows
from diffeocal.core.so3 import axis_angle, exp_revolute_rp, homogeneous, np_adjoint_screw, np_xyz_rpy_matrix
from diffeocal.robots.equality import value_equality
from diffeocal.robots.se3 import is_construction
from diffeocal.robots.urdf import URDFChain


@partial(register_dataclass, data_fields=["screws", "home", "tool", "masses", "coms"], meta_fields=["revolute"])
@value_equality
@dataclass(frozen=True)
class PoEChain:
    """``T(q) = exp([S_1] q_1) ... exp([S_n] q_n) M Trans(tool)``, ``k0(q) = T(q)[:3, 3]``.

    ``screws: (n, 6)`` space-frame screws ``S_i = (w_i, v_i)``: a revolute joint has ``w_i`` its unit
    axis and ``v_i = -w_i x r_i`` for a point ``r_i`` on it; a prismatic joint has ``w_i = 0`` and ``v_i``
    its unit direction (each screw is scaled to that unit length). ``home: (4, 4)`` the tool frame at ``q = 0``; ``tool: (3,)`` the measured point
    in that frame (metres). ``masses: (n,)`` and ``coms: (n, 3)`` (optional): the mass (kg) of the body that
    joint ``i`` moves and joint ``i + 1`` does not, and its centre of mass in the base frame at ``q = 0`` (m): the
    elastic stage's mass model (:mod:`diffeocal.robots.gravity`).
    """

    screws: Array
    revolute: tuple[bool, ...]
    home: Array | None = field(default=None)
    tool: Array | None = field(default=None)
    masses: Array | None = field(default=None)
    coms: Array | None = field(default=None)

    def __post_init__(self):
        object.__setattr__(self, "revolute", tuple(bool(v) for v in self.revolute))
        if not is_construction(self.screws, 2):
            return
        screws = jnp.asarray(self.screws, dtype=jnp.float64)
        if screws.ndim != 2 or screws.shape[1] != 6 or screws.shape[0] != len(self.revolute):
            raise ValueError(f"PoE chain: screws must be (n, 6) with one joint type each, got {screws.shape} "
                             f"and {len(self.revolute)} types")
        if not isinstance(screws, jax.core.Tracer):  # (a rebuild under a transformation was built and checked)
            # A unit axis (direction), as a URDF's axis is normalized: [0, 2, 0, ...] turned its joint by 2 q.
            s = np.asarray(screws)
            size = np.where(np.asarray(self.revolute), np.linalg.norm(s[:, :3], axis=1),
                            np.linalg.norm(s[:, 3:], axis=1))
            if np.any(size == 0):
                raise ValueError(f"PoE chain: joint {int(np.flatnonzero(size == 0)[0]) + 1} has a zero axis (a "
                                 f"revolute joint's w = screw[0:3], a prismatic joint's v = screw[3:6])")
            # (unit ones to rounding are kept as they are: a file read back predicts bit for bit)
            screws = jnp.asarray(np.where(np.abs(size - 1.0)[:, None] > 1e-12, s / size[:, None], s))
        object.__setattr__(self, "screws", screws)
        home = jnp.eye(4) if self.home is None else jnp.asarray(self.home, dtype=jnp.float64)
        if home.shape != (4, 4):
            raise ValueError(f"PoE chain: home must be 4x4, got {home.shape}")
        object.__setattr__(self, "home", home)
        tool = jnp.zeros(3) if self.tool is None else jnp.asarray(self.tool, dtype=jnp.float64)
        object.__setattr__(self, "tool", tool)
        masses, coms = check_masses(self.masses, self.coms, len(self.revolute), "PoE chain")
        object.__setattr__(self, "masses", masses)
        object.__setattr__(self, "coms", coms)

    @property
    def n_joints(self) -> int:
        return len(self.revolute)

    dim = 3

    @property
    def reach(self) -> float:
        """``|M tool| + sum_revolute 2 |r_i|``: a rotation about an axis through ``r`` moves a point's
        distance from the origin by at most ``2 |r|``. Prismatic travel has no limits here and is not
        counted."""
        S = np.asarray(self.screws)
        M = np.asarray(self.home)
        bound = float(np.linalg.norm(M[:3, :3] @ np.asarray(self.tool) + M[:3, 3]))
        for s, rev in zip(S, self.revolute):
            if rev:
                w, v = s[:3], s[3:]
                bound += 2.0 * float(np.linalg.norm(np.cross(w, v)) / (w @ w))
        return bound

    def transform(self, q: Array) -> Array:
        """Homogeneous pose ``(4, 4)`` of the tool point's frame for ``q: (n,)``."""
        # (R, p) composed apart, as in URDFChain: a smaller graph to compile than 4x4 products.
        R, p = None, jnp.zeros(3)
        for i, rev in enumerate(self.revolute):
            if rev:
                Ri, pi = exp_revolute_rp(self.screws[i], q[i])
            else:
                Ri, pi = None, self.screws[i, 3:] * q[i]
            p = p + (pi if R is None else R @ pi)
            R = Ri if R is None else (R if Ri is None else R @ Ri)
        Rh, ph = self.home[:3, :3], self.home[:3, 3] + self.home[:3, :3] @ self.tool
        if R is None:
            return homogeneous(Rh, p + ph)
        return homogeneous(R @ Rh, p + R @ ph)

    def fk(self, q: Array) -> Array:
        """Tool point position ``(3,)`` for one configuration ``q: (n,)``."""
        return self.transform(q)[:3, 3]

    def to_spec(self) -> dict:
        return {
            "kind": "poe",
            "joints": [{"screw": s.tolist(), "type": "revolute" if rev else "prismatic", **mass_entry(self, i)}
                       for i, (s, rev) in enumerate(zip(np.asarray(self.screws), self.revolute))],
            "home": np.asarray(self.home).tolist(),
            "tool": np.asarray(self.tool).tolist(),
        }

    @classmethod
    def from_spec(cls, spec: dict) -> "PoEChain":
        joints = spec["joints"]
        for i, j in enumerate(joints, start=1):
            if j.get("type", "revolute") not in ("revolute", "prismatic"):
                raise ValueError(f"PoE joint {i}: type must be 'revolute' or 'prismatic', got {j.get('type')!r}")
        return cls(screws=[j["screw"] for j in joints],
                   revolute=tuple(j.get("type", "revolute") == "revolute" for j in joints),
                   home=spec.get("home"), tool=spec.get("tool"), **masses_from_rows(joints))


def _joint_screw(F, axis, revolute: bool) -> np.ndarray:
    """Space-frame screw of a joint acting about/along unit ``axis`` of the frame ``F`` (at ``q = 0``)."""
    return np_adjoint_screw(F, axis, np.zeros(3)) if revolute else np_adjoint_screw(F, np.zeros(3), axis)


def poe_from_dh(chain) -> PoEChain:
    """The ``PoEChain`` with the same forward kinematics as a ``DHChain``: joint ``i`` acts about local
    ``z`` of ``F_i = base A_1(0) ... A_{i-1}(0) P_i`` (see ``dh_split``), so ``S_i = Ad_{F_i} (e_z, 0)``
    (revolute) or ``Ad_{F_i} (0, e_z)`` (prismatic), and ``M = base A_1(0) ... A_n(0)``."""
    T = np.asarray(chain.base, dtype=float)
    screws = []
    ez = np.array([0.0, 0.0, 1.0])
    for a, al, d, th, rev in zip(np.asarray(chain.a), np.asarray(chain.alpha), np.asarray(chain.d),
                                 np.asarray(chain.theta), chain.revolute):
        P, Q = dh_split(a, al, d, th, chain.modified)
        F = T @ P
        screws.append(_joint_screw(F, ez, rev))
        T = F @ Q
    tool = np.asarray(chain.tool, dtype=float)
    rpy = np.asarray(chain.tool_rpy, dtype=float)
    if np.any(rpy):  # the measured frame turned on the tool point: the home frame is that frame, at the point
        T = T @ np_xyz_rpy_matrix(tool, rpy)
        tool = np.zeros(3)
    return PoEChain(screws=np.array(screws).reshape(-1, 6), revolute=chain.revolute, home=T, tool=tool)


def poe_from_urdf(chain) -> PoEChain:
    """The ``PoEChain`` of a ``URDFChain``: ``F_i = base O_1 ... O_i`` (joint origins), ``S_i = Ad_{F_i} (a_i, 0)``
    or ``Ad_{F_i} (0, a_i)`` for the unit joint axis ``a_i``, ``M = F_n O_tip``."""
    T = np.asarray(chain.base, dtype=float)
    screws = []
    for xyz, rpy, ax, rev, off in zip(np.asarray(chain.origin_xyz), np.asarray(chain.origin_rpy),
                                      np.asarray(chain.axes), chain.revolute, np.asarray(chain.offsets)):
        T = T @ np_xyz_rpy_matrix(xyz, rpy)
        u = ax / np.linalg.norm(ax)
        screws.append(_joint_screw(T, u, rev))
        # A joint offset is the joint's own motion at q = 0: it moves the frames that follow, not this axis.
        T = T @ _np_joint_motion(u, off, rev)
    T = T @ np_xyz_rpy_matrix(chain.tip_xyz, chain.tip_rpy)
    return PoEChain(screws=np.array(screws).reshape(-1, 6), revolute=chain.revolute, home=T,
                    tool=np.asarray(chain.tool))


def _np_joint_motion(u, q, revolute: bool) -> np.ndarray:
    """``J(q)``: rotation by ``q`` about the unit axis ``u`` (Rodrigues), or translation ``q u``."""
    T = np.eye(4)
    if revolute:
        T[:3, :3] = np.asarray(axis_angle(np.asarray(u), q))
    else:
        T[:3, 3] = q * np.asarray(u)
    return T


def to_poe(chain) -> PoEChain:
    """A ``DHChain``, ``URDFChain`` or ``PoEChain`` as a ``PoEChain`` with the same forward kinematics."""
    if isinstance(chain, PoEChain):
        return chain
    if isinstance(chain, DHChain):
        return poe_from_dh(chain)
    if isinstance(chain, URDFChain):
        return poe_from_urdf(chain)
    raise TypeError(f"cannot convert {type(chain).__name__} to a PoE chain (expected DHChain or URDFChain)")
