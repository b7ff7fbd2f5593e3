"""Several tips of one URDF tree: markers on two arms (or on a torso and a hand) of one robot.

A humanoid, a dual-arm robot or a mobile manipulator with a head is a tree: its branches share the joints
before they part (a torso). Measured with markers on two of its links, each posture gives one point per marker,
and a joint they share is one joint with one geometry, which both arms see. Fitting the branches apart would
identify that geometry twice (and disagree).

:class:`TreeChain` keeps every moving joint of the branches once (origins, axes, zero offsets), each branch as the
indices of its joints, and the fixed transform from its last moving joint to its tip link:

    ``T_b(q) = base prod_{i in path_b} [Trans(xyz_i) Rot(rpy_i) J_i(q_i + o_i)] Trans(end_xyz_b) Rot(end_rpy_b)``

(:func:`diffeocal.robots.urdf.joint_pose`, as a serial URDF chain composes it). It places no point itself: it
is measured through :class:`~diffeocal.robots.markers.MarkerChain`, marker ``j`` on the tip link
``point_tips[j]`` (``arm.urdf#left_tool,right_tool`` with ``--columns "p1=..;p2=.."``), so the parametric stage
identifies the shared geometry once, with one sensor frame and every marker's position on its link.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.tree_util import register_dataclass

from diffeocal.core.so3 import np_rpy_from_matrix
from diffeocal.robots.equality import value_equality
from diffeocal.robots.limits import JointBounds
from diffeocal.robots.reading import MAX_JOINTS, RobotSpecError
from diffeocal.robots.se3 import is_construction
from diffeocal.robots.urdf import MOVING, URDFChainError, joint_entries, joint_pose

MAX_TIPS = 16  # more tips than any robot measured at once has: a typing error


class TreeError(RobotSpecError):
    """Tips that do not define branches of one URDF tree."""


@partial(register_dataclass, data_fields=["origin_xyz", "origin_rpy", "axes", "offsets", "base", "end_xyz", "end_rpy"],
         meta_fields=["joint_types", "joint_names", "limits", "paths", "tips", "point_tips", "base_link", "source"])
@value_equality
@dataclass(frozen=True)
class TreeChain(JointBounds):
    """The branches ``base_link -> tips[b]`` of one tree (module docstring). ``origin_xyz, origin_rpy, axes: (n, 3)``
    and ``offsets: (n,)`` per moving joint (``n`` the joints of all branches, each once, in the order of
    ``joint_names``); ``paths[b]``: branch ``b``'s joints, indices in order from the base; ``end_xyz, end_rpy:
    (B, 3)`` the fixed transform after a branch's last moving joint; ``point_tips[j]``: the branch that measured
    point ``j`` sits on. ``limits``, ``base_link`` and ``source`` as for :class:`~diffeocal.robots.urdf.URDFChain`."""

    origin_xyz: Array
    origin_rpy: Array
    axes: Array
    offsets: Array
    base: Array
    end_xyz: Array
    end_rpy: Array
    joint_types: tuple[str, ...]
    joint_names: tuple[str, ...]
    limits: tuple[tuple[float, float], ...]
    paths: tuple[tuple[int, ...], ...]
    tips: tuple[str, ...]
    point_tips: tuple[int, ...]
    base_link: str = "base"
    source: str = ""

    def __post_init__(self):
        if not is_construction(self.origin_xyz, 2) or isinstance(self.origin_xyz, jax.core.Tracer):
            return  # one of JAX's rebuilds (tracers, None leaves): nothing to check
        n, b = len(self.joint_types), len(self.tips)
        bad = [t for t in self.joint_types if t not in MOVING]
        if bad:
            raise TreeError(f"URDF tree: joint types must be one of {MOVING}, got {bad[0]!r}")
        if not 1 <= n <= MAX_JOINTS:
            raise TreeError(f"URDF tree: {n} moving joints; 1 to {MAX_JOINTS} are supported")
        if not 2 <= b <= MAX_TIPS or len(set(self.tips)) != b:
            raise TreeError(f"URDF tree: 2 to {MAX_TIPS} different tips, got {list(self.tips)}")
        for name, shape in (("origin_xyz", (n, 3)), ("origin_rpy", (n, 3)), ("axes", (n, 3)), ("offsets", (n,)),
                            ("base", (4, 4)), ("end_xyz", (b, 3)), ("end_rpy", (b, 3))):
            x = np.asarray(getattr(self, name), dtype=np.float64)
            if x.shape != shape or not np.all(np.isfinite(x)):
                raise TreeError(f"URDF tree: {name} must be finite with shape {shape}, got {x.shape}")
            object.__setattr__(self, name, jnp.asarray(x))
        paths = tuple(tuple(int(i) for i in p) for p in self.paths)
        if len(paths) != b or any(not 0 <= i < n for p in paths for i in p) or set(range(n)) - {
                i for p in paths for i in p}:
            raise TreeError(f"URDF tree: one path per tip, of joint indices 0..{n - 1} covering every joint")
        point_tips = tuple(int(k) for k in self.point_tips)
        if not point_tips or any(not 0 <= k < b for k in point_tips):
            raise TreeError(f"URDF tree: each measured point sits on one of the {b} tips, got {list(point_tips)}")
        limits = tuple((float(lo), float(hi)) for lo, hi in self.limits)
        if len(limits) != n or len(tuple(self.joint_names)) != n:
            raise TreeError(f"URDF tree: one name and one (lower, upper) limit per joint ({n})")
        for k, v in (("paths", paths), ("point_tips", point_tips), ("limits", limits),
                     ("joint_names", tuple(str(s) for s in self.joint_names)), ("tips", tuple(map(str, self.tips))),
                     ("joint_types", tuple(map(str, self.joint_types)))):
            object.__setattr__(self, k, v)

    @property
    def n_joints(self) -> int:
        return len(self.joint_types)

    @property
    def revolute(self) -> tuple[bool, ...]:
        return tuple(t != "prismatic" for t in self.joint_types)

    @property
    def tip_link(self) -> str:
        return ",".join(self.tips)

    @property
    def reach(self) -> float:
        """The longest branch's bound, as :attr:`URDFChain.reach <diffeocal.robots.urdf.URDFChain.reach>` gives a
        chain's (the markers' own distances are :class:`~diffeocal.robots.markers.MarkerChain`'s to add)."""
        xyz, tips = np.asarray(self.origin_xyz), np.asarray(self.end_xyz)
        base = float(np.linalg.norm(np.asarray(self.base)[:3, 3]))
        out = 0.0
        for b, path in enumerate(self.paths):
            r = base + float(np.linalg.norm(tips[b]))
            for i in path:
                r += float(np.linalg.norm(xyz[i]))
                lo, hi = self.limits[i]
                if self.joint_types[i] == "prismatic":
                    r += max(abs(lo), abs(hi))
            out = max(out, r)
        return out

    def branch_transform(self, b: int, q: Array) -> Array:
        """Tip link ``b``'s pose ``(4, 4)`` for ``q: (n,)``."""
        return joint_pose(self.base, self.origin_xyz, self.origin_rpy, self.axes, self.joint_types, self.offsets, q,
                          self.end_xyz[b], self.end_rpy[b], path=self.paths[b])

    def point_frames(self, q: Array) -> Array:
        """``(P, 4, 4)``: the pose of the tip link each measured point sits on (each tip's branch composed once
        for all its points; the joints branches share are composed again per branch)."""
        poses = [self.branch_transform(b, q) for b in range(len(self.tips))]
        return jnp.stack([poses[k] for k in self.point_tips])

    def transform(self, q: Array) -> Array:
        raise TypeError(f"a URDF tree with tips {', '.join(self.tips)} has one frame per tip, not one transform: "
                        "measure it through markers (robots.markers.MarkerChain), whose points sit on the tips")

    @property
    def dim(self) -> int:
        # (an AttributeError, so that duck-typed ``getattr(robot, "dim", None)`` still reads "not a point chain")
        raise AttributeError(f"a URDF tree with tips {', '.join(self.tips)} measures no point of its own: wrap it "
                             f"in its markers, robots.markers.with_points(tree, 1) (load_robot('file.urdf#a,b') "
                             f"does)")

    def to_spec(self) -> dict:
        return {
            "kind": "tree",
            "source": self.source,
            "base_link": self.base_link,
            "joints": joint_entries(self),
            "tips": [{"link": link, "joints": [self.joint_names[i] for i in path], "xyz": xyz.tolist(),
                      "rpy": rpy.tolist()}
                     for link, path, xyz, rpy in zip(self.tips, self.paths, np.asarray(self.end_xyz),
                                                     np.asarray(self.end_rpy))],
            "points_on": [self.tips[k] for k in self.point_tips],
            "base": np.asarray(self.base).tolist(),
        }

    @classmethod
    def from_spec(cls, spec: dict) -> "TreeChain":
        joints, tips = spec["joints"], spec["tips"]
        names = [j["name"] for j in joints]
        index = {n: i for i, n in enumerate(names)}
        links = [t["link"] for t in tips]
        unknown = [n for t in tips for n in t["joints"] if n not in index] + [
            p for p in spec["points_on"] if p not in links]
        if unknown:
            raise TreeError(f"URDF tree spec: {unknown[0]!r} is not one of its joints or tips")
        return cls(
            origin_xyz=np.array([j["xyz"] for j in joints], dtype=float).reshape(-1, 3),
            origin_rpy=np.array([j["rpy"] for j in joints], dtype=float).reshape(-1, 3),
            axes=np.array([j["axis"] for j in joints], dtype=float).reshape(-1, 3),
            offsets=np.array([float(j.get("offset", 0.0)) for j in joints]),
            base=np.asarray(spec.get("base", np.eye(4)), dtype=float),
            end_xyz=np.array([t["xyz"] for t in tips], dtype=float).reshape(-1, 3),
            end_rpy=np.array([t["rpy"] for t in tips], dtype=float).reshape(-1, 3),
            joint_types=tuple(j["type"] for j in joints), joint_names=tuple(names),
            limits=tuple((-math.inf if j.get("lower") is None else j["lower"],
                          math.inf if j.get("upper") is None else j["upper"]) for j in joints),
            paths=tuple(tuple(index[n] for n in t["joints"]) for t in tips), tips=tuple(links),
            point_tips=tuple(links.index(p) for p in spec["points_on"]),
            base_link=spec.get("base_link", "base"), source=spec.get("source", ""))


def split_tips(tip: str | None) -> list[str] | None:
    """The tips of ``file.urdf#a,b``: ``["a", "b"]`` (None for no tip or one)."""
    if tip is None or "," not in tip:
        return None
    tips = [t.strip() for t in tip.split(",")]
    if not all(tips):
        raise TreeError(f"tips {tip!r}: an empty link name (file.urdf#left_tool,right_tool)")
    return tips


def depth_first(joints, base_link: str) -> dict[str, int]:
    """Each joint's place in a depth-first walk of a URDF tree from ``base_link`` (a joint, then everything
    below its child link, then its next sibling; siblings in the order of ``joints``, the file's)."""
    children: dict[str, list] = {}
    for j in joints:
        children.setdefault(j.parent, []).append(j)
    order: dict[str, int] = {}
    stack = [iter(children.get(base_link, ()))]
    while stack:
        j = next(stack[-1], None)
        if j is None:
            stack.pop()
        elif j.name not in order:  # (a malformed file's cycle is refused by the parser; never walk one twice)
            order[j.name] = len(order)
            stack.append(iter(children.get(j.child, ())))
    return order


def load_tree(path, tips: list[str], base_link: str | None = None):
    """The branches ``base_link -> tips[j]`` of a URDF file, measured at one point per entry of ``tips`` (a link
    may be named again for a second marker on it): a :class:`~diffeocal.robots.markers.MarkerChain` on a
    :class:`TreeChain` (around a :class:`~diffeocal.robots.coupled.CoupledChain` where the branches hold
    ``<mimic>`` joints), its markers at the tips' origins until a fit finds them."""
    from diffeocal.robots.markers import markers
    from diffeocal.robots.urdf import _branch, _parse_tree, _with_mimics

    path = Path(path)
    tree = _parse_tree(path, base_link)
    unique = list(dict.fromkeys(tree.link(path, t, "tip link") for t in tips))
    if len(unique) == 1:
        raise TreeError(f"{path}: every point is on {unique[0]!r}: one tip is a serial chain "
                        f"({path.name}#{unique[0]} with --columns 'p1=..;p2=..')")
    branches = [_branch(path, tree, t) for t in unique]
    # The joints depth first from the base, siblings in the file's order, whatever the order of the tips: q1..qn
    # of a data file must not change meaning when the tips are named the other way round, and a single tip's
    # joints come in the serial chain's order (base to tip), however the file lists them.
    found = {}
    for br in branches:
        for j, xyz, rpy, ax, lim in zip(br.joints, br.xyz, br.rpy, br.axes, br.limits):
            found.setdefault(j.name, (j, xyz, rpy, ax, lim))
    order = depth_first(tree.robot.joints, tree.base_link)
    joints = sorted(found.values(), key=lambda row: order[row[0].name])
    index = {j.name: k for k, (j, *_) in enumerate(joints)}
    if not joints:
        raise URDFChainError(f"{path}: the branches to {', '.join(unique)} have no moving joint")
    if len(joints) > MAX_JOINTS:
        raise URDFChainError(f"{path}: the branches to {', '.join(unique)} have {len(joints)} moving joints; at most "
                             f"{MAX_JOINTS} are supported")
    chain = TreeChain(
        origin_xyz=np.array([x for _, x, _, _, _ in joints]), origin_rpy=np.array([r for _, _, r, _, _ in joints]),
        axes=np.array([a for _, _, _, a, _ in joints]), offsets=np.zeros(len(joints)), base=np.eye(4),
        end_xyz=np.array([br.pending[:3, 3] for br in branches]),
        end_rpy=np.array([np_rpy_from_matrix(br.pending[:3, :3]) for br in branches]),
        joint_types=tuple(j.type for j, *_ in joints), joint_names=tuple(j.name for j, *_ in joints),
        limits=tuple(lim for *_, lim in joints), paths=tuple(tuple(index[n] for n in br.names) for br in branches),
        tips=tuple(unique), point_tips=tuple(unique.index(t) for t in tips), base_link=tree.base_link,
        source=str(path))
    moving = [j for j, *_ in joints]
    if any(j.mimic is not None for j in moving):
        chain = _with_mimics(path, chain, moving, {j.name: j for j in tree.robot.joints})
    return markers(chain, len(tips))

