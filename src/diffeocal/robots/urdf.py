"""Serial chains read from URDF files (parsed with yourdfpy), and DH tables written out as URDF.

A ``URDFChain`` keeps only the kinematics of one branch ``base_link -> ... -> tip_link``: fixed joints
are folded into the origin of the next moving joint (or into the tip transform), so each moving joint
is an origin ``(xyz, rpy)`` followed by a rotation about, or a translation along, its axis. The chain
data is self-contained: ``to_spec()`` embeds it and a saved model loads without the URDF file.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections import defaultdict
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.tree_util import register_dataclass

from diffeocal.robots.se3 import (axis_angle, homogeneous, is_construction, np_rpy_from_matrix, np_xyz_rpy_matrix,
                                  rpy_matrix)
from diffeocal.robots.spec import RobotSpecError

MOVING = ("revolute", "continuous", "prismatic")


class URDFChainError(RobotSpecError):
    """A URDF file, link or joint that cannot be turned into a serial chain."""


def _f64(x, default, shape, what):
    """``x`` as a float64 array of ``shape`` (``default`` for None)."""
    x = jnp.asarray(default if x is None else x, dtype=jnp.float64)
    if x.shape != shape:
        raise ValueError(f"URDF chain: {what} must have shape {shape}, got {x.shape}")
    return x


@partial(register_dataclass,
         data_fields=["origin_xyz", "origin_rpy", "axes", "tip_xyz", "tip_rpy", "base", "tool", "offsets"],
         meta_fields=["joint_types", "joint_names", "limits", "base_link", "tip_link", "source"])
@dataclass(frozen=True)
class URDFChain:
    """``T(q) = base prod_i [Trans(xyz_i) Rot(rpy_i) J_i(q_i + o_i)] Trans(tip_xyz) Rot(tip_rpy) Trans(tool)``.

    ``Rot(rpy) = Rz(yaw) Ry(pitch) Rx(roll)`` (URDF's convention); ``J_i`` is the rotation by ``q_i + o_i``
    about the unit axis ``u_i = axes_i / |axes_i|`` (revolute, continuous) or the translation
    ``(q_i + o_i) u_i`` (prismatic). ``offsets: (n,)`` are joint zero offsets ``o_i`` (radians or metres,
    default 0; URDF has none, calibration identifies them). ``k0(q) = T(q)[:3, 3]`` in metres, in the frame
    of ``base_link`` (times ``base: (4, 4)``).
    ``tool: (3,)`` is the measured point in the tip link's frame. ``limits``: ``(lower, upper)`` per joint
    (``+-inf`` for continuous joints); ``source`` names the file it came from (informational only).
    """

    origin_xyz: Array
    origin_rpy: Array
    axes: Array
    joint_types: tuple[str, ...]
    tip_xyz: Array | None = None
    tip_rpy: Array | None = None
    base: Array | None = None
    tool: Array | None = None
    joint_names: tuple[str, ...] | None = None
    limits: tuple[tuple[float, float], ...] | None = None
    base_link: str = "base"
    tip_link: str = "tip"
    source: str = ""
    offsets: Array | None = None

    def __post_init__(self):
        types = tuple(str(t) for t in self.joint_types)
        bad = [t for t in types if t not in MOVING]
        if bad:
            raise ValueError(f"URDF chain: joint types must be one of {MOVING}, got {bad[0]!r}")
        n = len(types)
        object.__setattr__(self, "joint_types", types)
        if is_construction(self.origin_xyz, 2):
            for name, default, shape in (("origin_xyz", None, (n, 3)), ("origin_rpy", None, (n, 3)),
                                         ("axes", None, (n, 3)), ("tip_xyz", np.zeros(3), (3,)),
                                         ("tip_rpy", np.zeros(3), (3,)), ("base", np.eye(4), (4, 4)),
                                         ("tool", np.zeros(3), (3,)), ("offsets", np.zeros(n), (n,))):
                object.__setattr__(self, name, _f64(getattr(self, name), default, shape, name))
        names = tuple(f"joint_{i + 1}" for i in range(n)) if self.joint_names is None else tuple(self.joint_names)
        if len(names) != n:
            raise ValueError(f"URDF chain: {len(names)} joint names for {n} joints")
        object.__setattr__(self, "joint_names", names)
        if self.limits is None:
            limits = ((-math.inf, math.inf),) * n
        else:
            limits = tuple((float(lo), float(hi)) for lo, hi in self.limits)
        if len(limits) != n:
            raise ValueError(f"URDF chain: {len(limits)} joint limits for {n} joints")
        object.__setattr__(self, "limits", limits)

    # --- protocol -------------------------------------------------------------------------------------

    @property
    def n_joints(self) -> int:
        return len(self.joint_types)

    dim = 3

    @property
    def revolute(self) -> tuple[bool, ...]:
        return tuple(t != "prismatic" for t in self.joint_types)

    @property
    def lower(self) -> np.ndarray:
        return np.array([lo for lo, _ in self.limits])

    @property
    def upper(self) -> np.ndarray:
        return np.array([hi for _, hi in self.limits])

    @property
    def reach(self) -> float:
        """``|base_t| + sum_i |xyz_i| + sum_prismatic max(|lower|, |upper|) + |tip_xyz| + |tool|``: rotations
        keep lengths, so the triangle inequality bounds the tool point's distance from the base origin."""
        r = float(np.linalg.norm(np.asarray(self.base)[:3, 3])
                  + np.linalg.norm(np.asarray(self.origin_xyz), axis=1).sum()
                  + np.linalg.norm(np.asarray(self.tip_xyz)) + np.linalg.norm(np.asarray(self.tool)))
        for t, (lo, hi) in zip(self.joint_types, self.limits):
            if t == "prismatic":
                r += max(abs(lo), abs(hi))
        return r

    def transform(self, q: Array) -> Array:
        """Homogeneous pose ``(4, 4)`` of the tool point's frame (the tip link's axes) for ``q: (n,)``."""
        # Rotation and translation composed apart ((R, p) o (R', p') = (R R', R p' + p)): a smaller graph
        # than 4x4 products, which is what jit and jacfwd compile.
        R, p = self.base[:3, :3], self.base[:3, 3]
        for i, kind in enumerate(self.joint_types):
            p = p + R @ self.origin_xyz[i]
            R = R @ rpy_matrix(self.origin_rpy[i])
            u = self.axes[i] / jnp.sqrt(self.axes[i] @ self.axes[i])
            qi = q[i] + self.offsets[i]
            if kind == "prismatic":
                p = p + R @ (u * qi)
            else:
                R = R @ axis_angle(u, qi)
        p = p + R @ self.tip_xyz
        R = R @ rpy_matrix(self.tip_rpy)
        return homogeneous(R, p + R @ self.tool)

    def fk(self, q: Array) -> Array:
        """Tool point position ``(3,)`` for one configuration ``q: (n,)``."""
        return self.transform(q)[:3, 3]

    # --- files ----------------------------------------------------------------------------------------

    @classmethod
    def from_urdf(cls, path, tip: str | None = None, base_link: str | None = None, tool=None) -> "URDFChain":
        """The chain ``base_link -> tip`` of a URDF file. ``base_link`` defaults to the tree's root; ``tip``
        to the deepest link (see ``_default_tip``); ``tool: (3,)`` the measured point in the tip frame."""
        return _chain_from_urdf(Path(path), tip=tip, base_link=base_link, tool=tool)

    def to_spec(self) -> dict:
        def lim(v):
            return v if math.isfinite(v) else None  # JSON has no infinity

        return {
            "kind": "urdf",
            "source": self.source,
            "base_link": self.base_link,
            "tip_link": self.tip_link,
            "joints": [
                {"name": name, "type": t, "xyz": xyz.tolist(), "rpy": rpy.tolist(), "axis": ax.tolist(),
                 "lower": lim(lo), "upper": lim(hi), "offset": float(o)}
                for name, t, xyz, rpy, ax, (lo, hi), o in zip(
                    self.joint_names, self.joint_types, np.asarray(self.origin_xyz), np.asarray(self.origin_rpy),
                    np.asarray(self.axes), self.limits, np.asarray(self.offsets))
            ],
            "tip": {"xyz": np.asarray(self.tip_xyz).tolist(), "rpy": np.asarray(self.tip_rpy).tolist()},
            "base": np.asarray(self.base).tolist(),
            "tool": np.asarray(self.tool).tolist(),
        }

    @classmethod
    def from_spec(cls, spec: dict) -> "URDFChain":
        joints = spec["joints"]
        tip = spec.get("tip", {})
        return cls(
            origin_xyz=np.array([j["xyz"] for j in joints], dtype=float).reshape(-1, 3),
            origin_rpy=np.array([j["rpy"] for j in joints], dtype=float).reshape(-1, 3),
            axes=np.array([j["axis"] for j in joints], dtype=float).reshape(-1, 3),
            joint_types=tuple(j["type"] for j in joints),
            tip_xyz=tip.get("xyz"), tip_rpy=tip.get("rpy"), base=spec.get("base"), tool=spec.get("tool"),
            joint_names=tuple(j.get("name", f"joint_{i + 1}") for i, j in enumerate(joints)),
            limits=tuple((-math.inf if j.get("lower") is None else j["lower"],
                          math.inf if j.get("upper") is None else j["upper"]) for j in joints),
            base_link=spec.get("base_link", "base"), tip_link=spec.get("tip_link", "tip"),
            source=spec.get("source", ""), offsets=[float(j.get("offset", 0.0)) for j in joints],
        )


def load_urdf(path, tip: str | None = None, base_link: str | None = None, tool=None) -> URDFChain:
    """Shorthand for ``URDFChain.from_urdf``."""
    return URDFChain.from_urdf(path, tip=tip, base_link=base_link, tool=tool)


def _load_yourdfpy(path: Path):
    import yourdfpy  # slow to import (trimesh); only URDF users pay for it

    if not path.is_file():
        raise URDFChainError(f"{path}: no such URDF file")
    try:
        # No scene graph and no meshes: kinematics needs neither, and package:// meshes are often absent.
        return yourdfpy.URDF.load(str(path), build_scene_graph=False, build_collision_scene_graph=False,
                                  load_meshes=False, load_collision_meshes=False)
    except Exception as e:  # lxml and yourdfpy say what is wrong, not which file
        raise URDFChainError(f"{path}: cannot parse URDF: {e}") from e


def _names(names, k=12) -> str:
    names = list(names)
    return ", ".join(names[:k]) + (f", ... ({len(names)} in all)" if len(names) > k else "")


def _default_tip(path: Path, base_link: str, children: dict) -> str:
    """The deepest link below ``base_link``: most moving joints on its path, then most joints, then first
    in depth-first order. Branches whose moving joints differ (two arms, an arm and a head of equal length) are
    ambiguous and need an explicit tip."""
    best = []  # (n_moving, depth, order, link, moving joints)
    order = 0
    stack = [(base_link, 0, ())]
    while stack:
        link, depth, moving = stack.pop()
        kids = children.get(link, [])
        if not kids:
            best.append((len(moving), depth, order, link, moving))
        order += 1
        for j in reversed(kids):
            stack.append((j.child, depth + 1, moving + ((j.name,) if j.type in MOVING else ())))
    top = max(b[0] for b in best)
    cands = [b for b in best if b[0] == top]
    if len({b[4] for b in cands}) > 1:
        raise URDFChainError(f"{path}: several branches below {base_link!r} have {top} moving joints "
                             f"(ends {_names(b[3] for b in cands)}); choose one with tip=... (file.urdf#tip_link)")
    return max(cands, key=lambda b: (b[1], -b[2]))[3]


def _chain_from_urdf(path: Path, tip, base_link, tool) -> URDFChain:
    robot = _load_yourdfpy(path).robot
    links = [lk.name for lk in robot.links]
    link_set = set(links)
    parent_joint, children = {}, defaultdict(list)
    for j in robot.joints:
        if j.child in parent_joint:
            raise URDFChainError(f"{path}: link {j.child!r} is the child of two joints "
                                 f"({parent_joint[j.child].name!r}, {j.name!r}); a URDF must be a tree")
        parent_joint[j.child] = j
        children[j.parent].append(j)
    if base_link is None:
        roots = [lk for lk in links if lk not in parent_joint]
        if len(roots) != 1:
            raise URDFChainError(f"{path}: expected one root link, found {len(roots)} ({_names(roots)}); "
                                 "name the base link")
        base_link = roots[0]
    elif base_link not in link_set:
        raise URDFChainError(f"{path}: no link named {base_link!r} (links: {_names(links)})")
    if tip is None:
        tip = _default_tip(path, base_link, children)
    elif tip not in link_set:
        raise URDFChainError(f"{path}: no link named {tip!r} (links: {_names(links)})")

    path_joints, link = [], tip
    while link != base_link:
        j = parent_joint.get(link)
        if j is None:
            raise URDFChainError(f"{path}: link {tip!r} is not below {base_link!r} in the kinematic tree")
        path_joints.append(j)
        link = j.parent
    path_joints.reverse()

    xyz, rpy, axes, types, names, limits = [], [], [], [], [], []
    pending = np.eye(4)  # fixed joints since the last moving one
    for j in path_joints:
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)
        if j.type == "fixed":
            pending = pending @ origin
            continue
        if j.type not in MOVING:
            raise URDFChainError(f"{path}: joint {j.name!r} is of type {j.type!r}; only revolute, continuous, "
                                 "prismatic and fixed joints are supported in a serial chain")
        if j.mimic is not None:
            raise URDFChainError(f"{path}: joint {j.name!r} mimics {j.mimic.joint!r}; mimic joints are not "
                                 "supported in a serial chain")
        ax = np.asarray(j.axis, dtype=float)
        if ax.shape != (3,) or not np.all(np.isfinite(ax)) or np.linalg.norm(ax) == 0:
            raise URDFChainError(f"{path}: joint {j.name!r} has an invalid axis {ax.tolist()}")
        F = pending @ origin
        pending = np.eye(4)
        xyz.append(F[:3, 3])
        rpy.append(np_rpy_from_matrix(F[:3, :3]))
        axes.append(ax / np.linalg.norm(ax))
        types.append(j.type)
        names.append(j.name)
        limits.append(_limits(path, j))
    if not types:
        raise URDFChainError(f"{path}: the chain {base_link!r} -> {tip!r} has no moving joint")
    return URDFChain(origin_xyz=np.array(xyz), origin_rpy=np.array(rpy), axes=np.array(axes),
                     joint_types=tuple(types), tip_xyz=pending[:3, 3], tip_rpy=np_rpy_from_matrix(pending[:3, :3]),
                     tool=tool, joint_names=tuple(names), limits=tuple(limits), base_link=base_link, tip_link=tip,
                     source=str(path))


def _limits(path: Path, j) -> tuple[float, float]:
    if j.type == "continuous":
        return -math.inf, math.inf
    if j.limit is None:
        if j.type == "prismatic":  # its travel bounds the reach; URDF requires it anyway
            raise URDFChainError(f"{path}: prismatic joint {j.name!r} has no <limit lower upper>")
        return -math.inf, math.inf
    # URDF: a missing lower or upper attribute means 0.
    lo = 0.0 if j.limit.lower is None else float(j.limit.lower)
    hi = 0.0 if j.limit.upper is None else float(j.limit.upper)
    if not lo <= hi:
        raise URDFChainError(f"{path}: joint {j.name!r} has lower limit {lo} above upper limit {hi}")
    return lo, hi


# --- writing ----------------------------------------------------------------------------------------

def _fmt(v) -> str:
    # repr: the shortest string that reads back to the same double; + 0.0 turns -0.0 into 0.0
    return " ".join(repr(float(x) + 0.0) for x in v)


def _origin(parent, T):
    T = np.asarray(T, dtype=float)
    ET.SubElement(parent, "origin", xyz=_fmt(T[:3, 3]), rpy=_fmt(np_rpy_from_matrix(T[:3, :3])))


def write_urdf(chain, path, *, lower=None, upper=None, name: str = "robot") -> Path:
    """Write a ``DHChain`` as a URDF file with the same forward kinematics.

    Each DH row ``A_i(q) = P_i X(q) Q_i`` (``X`` about/along local ``z``, see ``poe.dh_split``) becomes a
    joint ``joint_i`` with origin ``Q_{i-1} P_i`` (``base P_1`` for the first) and axis ``0 0 1``, between
    links ``base_link, link_1, ..., link_n``; a fixed joint ``Q_n`` leads to ``flange`` and, for a nonzero
    tool point or measured-frame turn, a fixed ``Trans(tool) Rot(tool_rpy)`` to ``tool_point``. ``lower``/``upper`` (n,) are the joint limits
    (default ``+-2 pi`` for revolute joints; prismatic joints need them). Links carry no geometry.
    """
    from diffeocal.robots.poe import dh_split

    n = chain.n_joints
    lower = np.full(n, -2 * np.pi) if lower is None else np.asarray(lower, dtype=float)
    upper = np.full(n, 2 * np.pi) if upper is None else np.asarray(upper, dtype=float)
    if lower.shape != (n,) or upper.shape != (n,) or np.any(lower > upper):
        raise ValueError(f"write_urdf: lower and upper must be ({n},) with lower <= upper")
    root = ET.Element("robot", name=name)
    ET.SubElement(root, "link", name="base_link")
    prev_link, Q = "base_link", np.asarray(chain.base, dtype=float)
    for i, (a, al, d, th, rev) in enumerate(zip(np.asarray(chain.a), np.asarray(chain.alpha), np.asarray(chain.d),
                                                np.asarray(chain.theta), chain.revolute), start=1):
        if not rev and not (np.isfinite(lower[i - 1]) and np.isfinite(upper[i - 1])):
            raise ValueError(f"write_urdf: prismatic joint {i} needs finite limits")
        P, Q_i = dh_split(a, al, d, th, chain.modified)
        link = f"link_{i}"
        ET.SubElement(root, "link", name=link)
        j = ET.SubElement(root, "joint", name=f"joint_{i}", type="revolute" if rev else "prismatic")
        ET.SubElement(j, "parent", link=prev_link)
        ET.SubElement(j, "child", link=link)
        _origin(j, Q @ P)
        ET.SubElement(j, "axis", xyz="0 0 1")
        ET.SubElement(j, "limit", lower=repr(float(lower[i - 1])), upper=repr(float(upper[i - 1])),
                      effort="0", velocity="0")
        prev_link, Q = link, Q_i
    fixed = [("flange", Q)]
    if np.any(np.asarray(chain.tool)) or np.any(np.asarray(chain.tool_rpy)):
        fixed.append(("tool_point", np_xyz_rpy_matrix(np.asarray(chain.tool), np.asarray(chain.tool_rpy))))
    for child, T in fixed:
        ET.SubElement(root, "link", name=child)
        j = ET.SubElement(root, "joint", name=f"{child}_joint", type="fixed")
        ET.SubElement(j, "parent", link=prev_link)
        ET.SubElement(j, "child", link=child)
        _origin(j, T)
        prev_link = child
    ET.indent(root)
    path = Path(path)
    path.write_text('<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n")
    return path
