"""Serial chains read from URDF files (parsed with yourdfpy), and DH tables written out as URDF.

A ``URDFChain`` keeps only the kinematics of one branch ``base_link -> ... -> tip_link``: fixed joints
are folded into the origin of the next moving joint (or into the tip transform), so each moving joint
is an origin ``(xyz, rpy)`` followed by a rotation about, or a translation along, its axis. The chain
data is self-contained: ``to_spec()`` embeds it and a saved model loads without the URDF file.

Reading a file refuses, with a ``URDFChainError`` naming the file (and the line where there is one): a
directory, a file over ``MAX_URDF_BYTES`` or not UTF-8; XML that is not well-formed (yourdfpy would recover
the part before the error, silently) or declares entities; a root other than ``<robot name=...>`` (SDF,
unexpanded xacro); unnamed or duplicate links and joints; a joint whose parent or child is not a link of the
file (yourdfpy keeps it, and the chain would lose it); non-numeric or non-finite numbers, origin angles of
more than one turn; a link with two parents or a closed loop of joints. In the chain itself: joints other than
revolute, continuous, prismatic and fixed; a mimic joint that follows a joint off the chain, or a cycle of them; a zero axis; a
prismatic joint without limits; more than ``MAX_JOINTS`` moving joints or a joint more than ``MAX_LENGTH_M``
from the previous one. Outside the chain a file may hold any of the joints yourdfpy reads.
"""

from __future__ import annotations

import dataclasses
import io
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

from diffeocal.core.so3 import axis_angle, homogeneous, np_rpy_from_matrix, np_xyz_rpy_matrix, rpy_matrix
from diffeocal.core.so3 import exp as so3_exp
from diffeocal.robots.equality import value_equality
from diffeocal.robots.se3 import is_construction
from diffeocal.robots.dh import check_masses, dh_split, mass_entry, masses_from_rows
from diffeocal.robots.limits import JointBounds
from diffeocal.robots.reading import (MAX_JOINTS, MAX_LENGTH_M, MAX_URDF_BYTES, RobotSpecError, decode_utf8,
                                      read_robot_bytes)

MOVING = ("revolute", "continuous", "prismatic")
URDF_JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed", "floating", "planar")
# Numeric attributes of a <joint>'s elements, as yourdfpy reads them (float(), which would fail with no line).
JOINT_NUMBERS = {"limit": ("lower", "upper", "effort", "velocity"), "dynamics": ("damping", "friction"),
                 "calibration": ("rising", "falling"), "mimic": ("multiplier", "offset"),
                 "safety_controller": ("soft_lower_limit", "soft_upper_limit", "k_position", "k_velocity")}


class URDFChainError(RobotSpecError):
    """A URDF file, link or joint that cannot be turned into a serial chain."""


def _f64(x, default, shape, what):
    """``x`` as a float64 array of ``shape`` (``default`` for None)."""
    x = jnp.asarray(default if x is None else x, dtype=jnp.float64)
    if x.shape != shape:
        raise ValueError(f"URDF chain: {what} must have shape {shape}, got {x.shape}")
    return x


def joint_entries(chain, extra=lambda i: {}) -> list[dict]:
    """The spec entries of a URDF chain's or tree's moving joints (``extra(i)``: more keys for joint ``i``)."""
    def lim(v):
        return v if math.isfinite(v) else None  # JSON has no infinity

    return [{"name": name, "type": t, "xyz": xyz.tolist(), "rpy": rpy.tolist(), "axis": ax.tolist(),
             "lower": lim(lo), "upper": lim(hi), "offset": float(o), **extra(i)}
            for i, (name, t, xyz, rpy, ax, (lo, hi), o) in enumerate(zip(
                chain.joint_names, chain.joint_types, np.asarray(chain.origin_xyz), np.asarray(chain.origin_rpy),
                np.asarray(chain.axes), chain.limits, np.asarray(chain.offsets)))]


def joint_pose(base, origin_xyz, origin_rpy, axes, joint_types, offsets, q, tip_xyz, tip_rpy, tool=None,
               tilts=None, path=None) -> Array:
    """``base prod_{i in path} [Trans(xyz_i) Rot(rpy_i) exp(tilt_i) J_i(q_i + o_i)] Trans(tip_xyz) Rot(tip_rpy)
    Trans(tool)``: ``(4, 4)``, the pose of a branch of joints (``path``: indices into the joint arrays, default
    all, in order; ``q`` indexed the same way), as :class:`URDFChain` and :class:`~diffeocal.robots.tree.TreeChain`
    compose them."""
    # Rotation and translation composed apart ((R, p) o (R', p') = (R R', R p' + p)): a smaller graph
    # than 4x4 products, which is what jit and jacfwd compile.
    R, p = base[:3, :3], base[:3, 3]
    for i in (range(len(joint_types)) if path is None else path):
        p = p + R @ origin_xyz[i]
        R = R @ rpy_matrix(origin_rpy[i])
        if tilts is not None:
            R = R @ so3_exp(tilts[i])
        u = axes[i] / jnp.sqrt(axes[i] @ axes[i])
        qi = q[i] + offsets[i]
        if joint_types[i] == "prismatic":
            p = p + R @ (u * qi)
        else:
            R = R @ axis_angle(u, qi)
    p = p + R @ tip_xyz
    R = R @ rpy_matrix(tip_rpy)
    return homogeneous(R, p if tool is None else p + R @ tool)


@partial(register_dataclass,
         data_fields=["origin_xyz", "origin_rpy", "axes", "tip_xyz", "tip_rpy", "base", "tool", "offsets", "masses",
                      "coms"],
         meta_fields=["joint_types", "joint_names", "limits", "base_link", "tip_link", "source"])
@value_equality
@dataclass(frozen=True)
class URDFChain(JointBounds):
    """``T(q) = base prod_i [Trans(xyz_i) Rot(rpy_i) J_i(q_i + o_i)] Trans(tip_xyz) Rot(tip_rpy) Trans(tool)``.

    ``Rot(rpy) = Rz(yaw) Ry(pitch) Rx(roll)`` (URDF's convention); ``J_i`` is the rotation by ``q_i + o_i``
    about the unit axis ``u_i = axes_i / |axes_i|`` (revolute, continuous) or the translation
    ``(q_i + o_i) u_i`` (prismatic). ``offsets: (n,)`` are joint zero offsets ``o_i`` (radians or metres,
    default 0; URDF has none, calibration identifies them). ``k0(q) = T(q)[:3, 3]`` in metres, in the frame
    of ``base_link`` (times ``base: (4, 4)``).
    ``tool: (3,)`` is the measured point in the tip link's frame. ``limits``: ``(lower, upper)`` per joint
    (``+-inf`` for continuous joints); ``source`` names the file it came from (informational only).
    ``masses: (n,)`` and ``coms: (n, 3)`` (optional): body ``i``'s mass (kg) and centre of mass (m) in the frame
    after joint ``i``, body ``i`` being every link that joint ``i`` moves and joint ``i + 1`` does not (read from
    the links' ``<inertial>``, see ``from_urdf``); the elastic stage's mass model (:mod:`diffeocal.robots.gravity`).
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
    masses: Array | None = None
    coms: Array | None = None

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
            masses, coms = check_masses(self.masses, self.coms, n, "URDF chain")
            object.__setattr__(self, "masses", masses)
            object.__setattr__(self, "coms", coms)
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

    def transform(self, q: Array, tilts: Array | None = None) -> Array:
        """Homogeneous pose ``(4, 4)`` of the tool point's frame (the tip link's axes) for ``q: (n,)``.
        ``tilts: (n, 3)`` (optional): a small rotation ``exp([t_i])`` inserted at each joint's origin, before its
        motion, in that frame (link bending, :mod:`diffeocal.robots.gravity`)."""
        return joint_pose(self.base, self.origin_xyz, self.origin_rpy, self.axes, self.joint_types, self.offsets, q,
                          self.tip_xyz, self.tip_rpy, self.tool, tilts)

    def fk(self, q: Array) -> Array:
        """Tool point position ``(3,)`` for one configuration ``q: (n,)``."""
        return self.transform(q)[:3, 3]

    # --- files ----------------------------------------------------------------------------------------

    @classmethod
    def from_urdf(cls, path, tip: str | None = None, base_link: str | None = None, tool=None):
        """The chain ``base_link -> tip`` of a URDF file. ``base_link`` defaults to the tree's root; ``tip``
        to the deepest link (see ``_default_tip``); ``tool: (3,)`` the measured point in the tip frame. A chain
        with ``<mimic>`` joints comes as a :class:`~diffeocal.robots.coupled.CoupledChain` around this class,
        its coordinates the independent joints."""
        return _chain_from_urdf(Path(path), tip=tip, base_link=base_link, tool=tool)

    def to_spec(self) -> dict:
        return {
            "kind": "urdf",
            "source": self.source,
            "base_link": self.base_link,
            "tip_link": self.tip_link,
            "joints": joint_entries(self, lambda i: mass_entry(self, i)),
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
            **masses_from_rows(joints),
        )


def load_urdf(path, tip: str | None = None, base_link: str | None = None, tool=None):
    """Shorthand for ``URDFChain.from_urdf``."""
    return URDFChain.from_urdf(path, tip=tip, base_link=base_link, tool=tool)


def _load_yourdfpy(path: Path):
    """yourdfpy's model of a URDF file that passes the checks below: a regular UTF-8 file of at most
    ``MAX_URDF_BYTES``, well-formed XML (``_parse_xml``) and a URDF structure (``_check_urdf_xml``)."""
    import yourdfpy  # slow to import (trimesh); only URDF users pay for it

    data = read_robot_bytes(path, MAX_URDF_BYTES, URDFChainError, missing="no such URDF file")
    decode_utf8(path, data, URDFChainError)
    _check_urdf_xml(path, _parse_xml(path, data))
    try:
        # No scene graph and no meshes: kinematics needs neither, and package:// meshes are often absent. The
        # bytes already read: the file is not read twice, so it cannot change between the checks and the parse.
        return yourdfpy.URDF.load(io.BytesIO(data), build_scene_graph=False, build_collision_scene_graph=False,
                                  load_meshes=False, load_collision_meshes=False)
    except Exception as e:  # lxml and yourdfpy say what is wrong, not which file
        raise URDFChainError(f"{path}: cannot parse URDF: {type(e).__name__}: {e}") from e


def _parse_xml(path: Path, data: bytes):
    """The root element of ``data`` parsed strictly. yourdfpy falls back to a recovering parser on a syntax
    error, which keeps whatever came before it: a truncated file would silently lose its last joints. Entity
    declarations are refused (URDF has no use for them, and yourdfpy would expand them)."""
    from lxml import etree

    if not data.strip():
        raise URDFChainError(f"{path}: the file is empty, not a URDF robot description")
    parser = etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False)
    try:
        root = etree.fromstring(data, parser)
    except etree.XMLSyntaxError as e:
        raise URDFChainError(f"{path}: not well-formed XML: {e.msg}") from None
    docinfo = root.getroottree().docinfo
    if docinfo.internalDTD is not None and any(True for _ in docinfo.internalDTD.iterentities()):
        raise URDFChainError(f"{path}: declares XML entities (<!ENTITY ...>); a URDF file must not")
    if (docinfo.encoding or "UTF-8").upper().replace("_", "-") not in ("UTF-8", "UTF8", "ASCII", "US-ASCII"):
        raise URDFChainError(f"{path}: declares encoding {docinfo.encoding!r}; a robot file must be UTF-8 text")
    return root


def _check_root(path: Path, root) -> None:
    """A ``<robot name=...>`` root, no unexpanded xacro and at least one ``<link>``."""
    from lxml import etree

    tag = etree.QName(root).localname
    if tag == "sdf":
        raise URDFChainError(f"{path}: this is an SDF file (root element <sdf>), not URDF; only URDF is read")
    if root.tag != "robot":
        raise URDFChainError(f"{path}: the root element is <{root.tag}>, not <robot>: not a URDF file")
    for el in root.iter(etree.Element):
        ns = etree.QName(el).namespace or ""
        if "xacro" in ns or (el.prefix or "") == "xacro":
            raise URDFChainError(f"{path}: line {el.sourceline}: <{el.prefix}:{etree.QName(el).localname}> is a xacro "
                                 "macro; expand the file to URDF first (xacro file.urdf.xacro > file.urdf)")
    if not root.get("name"):
        raise URDFChainError(f"{path}: line {root.sourceline}: <robot> has no name attribute")
    if root.find("link") is None:
        raise URDFChainError(f"{path}: no <link> in <robot>: not a robot description")


def _numbers(path: Path, el, attr: str, n: int, default: str | None = None) -> list[float]:
    """Attribute ``attr`` of ``el`` (or ``default``) as ``n`` finite numbers."""
    text = el.get(attr, default)
    try:
        values = [float(v) for v in text.split()]
    except ValueError:
        values = []
    if len(values) != n or not all(math.isfinite(v) for v in values):
        what = "a finite number" if n == 1 else f"{n} finite numbers"
        raise URDFChainError(f"{path}: line {el.sourceline}: <{el.tag} {attr}={text!r}> must be {what}")
    return values


def _unique_names(path: Path, root, tag: str) -> dict[str, int]:
    """Every ``<tag>`` (link or joint) named, no name twice; returns name -> line."""
    lines: dict[str, int] = {}
    for el in root.findall(tag):
        name = el.get("name")
        if not name:
            raise URDFChainError(f"{path}: line {el.sourceline}: <{tag}> has no name attribute")
        if name in lines:
            raise URDFChainError(f"{path}: duplicate {tag} name {name!r} (lines {lines[name]} and {el.sourceline})")
        lines[name] = el.sourceline
    return lines


def _check_joint(path: Path, el, links: set[str]) -> None:
    """One ``<joint>``: a URDF type, ``<parent>`` and ``<child>`` links declared in the file (yourdfpy keeps a
    joint whose parent does not exist, and the chain would silently lose it), an origin of finite numbers with
    angles of at most one turn (radians: rpy="0 0 90" is degrees), a finite axis and finite numbers elsewhere."""
    name, at = el.get("name"), f"line {el.sourceline}"
    kind = el.get("type")
    if kind not in URDF_JOINT_TYPES:
        raise URDFChainError(f"{path}: {at}: joint {name!r} has type {kind!r}; URDF joint types are "
                             f"{', '.join(URDF_JOINT_TYPES)}")
    for tag in ("parent", "child"):
        sub = el.find(tag)
        if sub is None or not sub.get("link"):
            raise URDFChainError(f"{path}: {at}: joint {name!r} has no <{tag} link=...>")
        if sub.get("link") not in links:
            raise URDFChainError(f"{path}: {at}: joint {name!r} has {tag} link {sub.get('link')!r}, which is not a "
                                 "<link> of the file")
    origin = el.find("origin")
    if origin is not None:
        _numbers(path, origin, "xyz", 3, "0 0 0")
        if any(abs(v) > 2 * math.pi + 1e-9 for v in _numbers(path, origin, "rpy", 3, "0 0 0")):
            raise URDFChainError(f"{path}: line {origin.sourceline}: joint {name!r} has origin rpy="
                                 f"{origin.get('rpy')!r}, more than one turn: URDF angles are in radians")
    axis = el.find("axis")
    if axis is not None:
        _numbers(path, axis, "xyz", 3, "1 0 0")
    for tag, attrs in JOINT_NUMBERS.items():
        sub = el.find(tag)
        for attr in attrs if sub is not None else ():
            if sub.get(attr) is not None:
                _numbers(path, sub, attr, 1)


def _check_urdf_xml(path: Path, root) -> None:
    """The URDF structure yourdfpy assumes (it fails with a bare KeyError or AttributeError otherwise) and
    what it does not check: named links and joints, unique names, joints between declared links, mimic
    joints that name an existing joint, numbers where numbers belong."""
    _check_root(path, root)
    links = set(_unique_names(path, root, "link"))
    joints = _unique_names(path, root, "joint")
    for el in root.findall("joint"):
        _check_joint(path, el, links)
    for el in root.findall("joint"):
        mimic = el.find("mimic")
        if mimic is not None and mimic.get("joint") not in joints:
            raise URDFChainError(f"{path}: line {mimic.sourceline}: joint {el.get('name')!r} mimics "
                                 f"{mimic.get('joint')!r}, which is not a joint of the file")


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
            if len(stack[-1][2]) > MAX_JOINTS:  # stops here: the tuples would grow with the depth of the tree
                raise URDFChainError(f"{path}: the branch to link {j.child!r} has more than {MAX_JOINTS} moving "
                                     "joints, more than a serial chain may have; choose a tip (file.urdf#tip_link)")
    top = max(b[0] for b in best)
    cands = [b for b in best if b[0] == top]
    if len({b[4] for b in cands}) > 1:
        raise URDFChainError(f"{path}: several branches below {base_link!r} have {top} moving joints "
                             f"(ends {_names(b[3] for b in cands)}); choose one with tip=... (file.urdf#tip_link)")
    return max(cands, key=lambda b: (b[1], -b[2]))[3]


@dataclass(frozen=True)
class _Tree:
    """A parsed URDF file's kinematic tree: yourdfpy's model, each link's parent joint and each link's child
    joints, and the base link the chains start from."""

    robot: object
    parent_joint: dict
    children: dict
    base_link: str

    def link(self, path: Path, name: str | None, what: str = "link") -> str:
        if name not in {lk.name for lk in self.robot.links}:
            raise URDFChainError(f"{path}: no {what} named {name!r} (links: "
                                 f"{_names(lk.name for lk in self.robot.links)})")
        return name


def _parse_tree(path: Path, base_link: str | None) -> _Tree:
    robot = _load_yourdfpy(path).robot
    links = [lk.name for lk in robot.links]
    parent_joint, children = {}, defaultdict(list)
    for j in robot.joints:
        if j.child in parent_joint:
            raise URDFChainError(f"{path}: link {j.child!r} is the child of two joints "
                                 f"({parent_joint[j.child].name!r}, {j.name!r}); a URDF must be a tree")
        parent_joint[j.child] = j
        children[j.parent].append(j)
    _check_tree(path, links, parent_joint, children)
    tree = _Tree(robot, parent_joint, children, "")
    if base_link is None:
        roots = [lk for lk in links if lk not in parent_joint]
        if len(roots) != 1:
            raise URDFChainError(f"{path}: expected one root link, found {len(roots)} ({_names(roots)}); "
                                 "name the base link")
        base_link = roots[0]
    return _Tree(robot, parent_joint, children, tree.link(path, base_link))


@dataclass(frozen=True)
class _Branch:
    """The moving joints on the way ``base_link -> tip``, each with its origin folded from the fixed joints before
    it (``xyz, rpy``: ``(n, 3)``), and the fixed joints after the last one (``pending``, ``(4, 4)``)."""

    joints: list  # yourdfpy's moving joints
    xyz: list
    rpy: list
    axes: list
    limits: list
    pending: np.ndarray

    @property
    def types(self) -> tuple[str, ...]:
        return tuple(j.type for j in self.joints)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)


def _branch(path: Path, tree: _Tree, tip: str) -> _Branch:
    """The branch of ``tree`` to link ``tip``, with the file's checks (joint types, axes, lengths in metres)."""
    path_joints, link = [], tip
    while link != tree.base_link:
        j = tree.parent_joint.get(link)
        if j is None:
            raise URDFChainError(f"{path}: link {tip!r} is not below {tree.base_link!r} in the kinematic tree")
        path_joints.append(j)
        link = j.parent
    path_joints.reverse()

    out = _Branch([], [], [], [], [], np.eye(4))
    pending = np.eye(4)  # fixed joints since the last moving one
    for j in path_joints:
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)
        if j.type == "fixed":
            pending = pending @ origin
            continue
        if j.type not in MOVING:
            raise URDFChainError(f"{path}: joint {j.name!r} is of type {j.type!r}; only revolute, continuous, "
                                 "prismatic and fixed joints are supported")
        ax = np.asarray(j.axis, dtype=float)
        if ax.shape != (3,) or not np.all(np.isfinite(ax)) or not np.linalg.norm(ax) > 1e-12:
            raise URDFChainError(f"{path}: joint {j.name!r} has a zero (or invalid) axis vector {ax.tolist()}; a "
                                 "moving joint needs a nonzero <axis xyz>")
        F = pending @ origin
        if np.linalg.norm(F[:3, 3]) > MAX_LENGTH_M:
            # A URDF in millimetres would otherwise give an arm a thousand times too long.
            raise URDFChainError(f"{path}: joint {j.name!r} is {np.linalg.norm(F[:3, 3]):g} m from the previous "
                                 f"moving joint (or the base link), more than {MAX_LENGTH_M:g} m: URDF lengths are in "
                                 "metres")
        pending = np.eye(4)
        out.joints.append(j)
        out.xyz.append(F[:3, 3])
        out.rpy.append(np_rpy_from_matrix(F[:3, :3]))
        out.axes.append(ax / np.linalg.norm(ax))
        out.limits.append(_limits(path, j))
    if np.linalg.norm(pending[:3, 3]) > MAX_LENGTH_M:  # the fixed joints after the last moving one, as above
        raise URDFChainError(f"{path}: link {tip!r} is {np.linalg.norm(pending[:3, 3]):g} m from the last moving "
                             f"joint, more than {MAX_LENGTH_M:g} m: URDF lengths are in metres")
    if len(out.joints) > MAX_JOINTS:
        raise URDFChainError(f"{path}: the chain {tree.base_link!r} -> {tip!r} has {len(out.joints)} moving joints; "
                             f"at most {MAX_JOINTS} are supported")
    return dataclasses.replace(out, pending=pending)


def _chain_from_urdf(path: Path, tip, base_link, tool):
    tree = _parse_tree(path, base_link)
    base_link = tree.base_link
    tip = _default_tip(path, base_link, tree.children) if tip is None else tree.link(path, tip)
    br = _branch(path, tree, tip)
    if not br.joints:
        raise URDFChainError(f"{path}: the chain {base_link!r} -> {tip!r} has no moving joint")
    masses, coms = _chain_inertials(tree.robot, br.joints, tree.children)
    chain = URDFChain(origin_xyz=np.array(br.xyz), origin_rpy=np.array(br.rpy), axes=np.array(br.axes),
                      joint_types=br.types, tip_xyz=br.pending[:3, 3], tip_rpy=np_rpy_from_matrix(br.pending[:3, :3]),
                      tool=tool, joint_names=br.names, limits=tuple(br.limits), base_link=base_link, tip_link=tip,
                      source=str(path), masses=masses, coms=coms)
    if all(j.mimic is None for j in br.joints):
        return chain
    return _with_mimics(path, chain, br.joints, {j.name: j for j in tree.robot.joints})


def _with_mimics(path: Path, chain: URDFChain, moving: list, joints: dict):
    """The chain's ``<mimic>`` joints as a :class:`~diffeocal.robots.coupled.CoupledChain`: joint ``i`` at
    ``multiplier q_leader + offset`` (URDF's defaults 1 and 0). The leader must be a moving joint of the same
    chain (a joint off the chain is no column of the measurements), and mimic chains are followed to it."""
    from diffeocal.robots.coupled import CouplingError, coupled

    index = {j.name: i for i, j in enumerate(moving)}
    couplings = []
    for j in moving:
        if j.mimic is None:
            couplings.append(None)
            continue
        leader = j.mimic.joint
        if leader not in index:
            where = "a fixed joint" if joints[leader].type == "fixed" else "not on the chain"
            raise URDFChainError(f"{path}: joint {j.name!r} mimics {leader!r}, which is {where} "
                                 f"{chain.base_link!r} -> {chain.tip_link!r}; a mimic joint must follow a moving joint "
                                 "of the chain")
        mult = 1.0 if j.mimic.multiplier is None else float(j.mimic.multiplier)
        off = 0.0 if j.mimic.offset is None else float(j.mimic.offset)
        couplings.append({"joints": {index[leader]: mult}, "offset": off})
    try:
        return coupled(chain, couplings, list(chain.joint_names))
    except CouplingError as e:
        raise URDFChainError(f"{path}: {e}") from None


def _chain_inertials(robot, moving: list, children: dict):
    """``(masses (n,), coms (n, 3))`` of the chain's bodies from the links' ``<inertial>`` (mass and origin = the
    centre of mass), or ``(None, None)`` where no link on or off the chain has a mass. Body ``i`` holds the child
    link of moving joint ``i`` and every link reached from it without passing the chain's next moving joint: the
    fixed links up to it, the links after the last moving joint and the branches off the chain (another arm, a
    head), those at their joints' zero position (their own joints are not in ``q``)."""
    links = {lk.name: lk for lk in robot.links}
    chain_joints = {j.name for j in moving}
    masses, coms = [], []
    for j in moving:
        m, ms = 0.0, np.zeros(3)
        stack = [(j.child, np.eye(4))]
        while stack:
            name, T = stack.pop()
            inertial = links[name].inertial
            if inertial is not None and inertial.mass:
                origin = np.eye(4) if inertial.origin is None else np.asarray(inertial.origin, dtype=float)
                mk = float(inertial.mass)
                m += mk
                ms += mk * (T[:3, :3] @ origin[:3, 3] + T[:3, 3])
            for child in children.get(name, ()):
                if child.name not in chain_joints:
                    origin = np.eye(4) if child.origin is None else np.asarray(child.origin, dtype=float)
                    stack.append((child.child, T @ origin))
        masses.append(m)
        coms.append(ms / m if m > 0 else np.zeros(3))
    if not sum(masses) > 0:
        return None, None
    return np.array(masses), np.array(coms)


def _check_tree(path: Path, links: list[str], parent_joint: dict, children: dict) -> None:
    """Every link reachable from a root (a link that is no joint's child). With one parent per link (checked
    before), the links that are not lie on or below a closed loop of joints: URDF cannot express one, and the
    walk from a tip up to the base would go round it forever."""
    roots = [lk for lk in links if lk not in parent_joint]
    reached, stack = set(roots), list(roots)
    while stack:
        for j in children.get(stack.pop(), ()):
            if j.child not in reached:
                reached.add(j.child)
                stack.append(j.child)
    loop = [lk for lk in links if lk not in reached]
    if loop:
        raise URDFChainError(f"{path}: the joints form a closed loop through links {_names(loop)}; a URDF must be "
                             "a tree")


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


def add_mimics(root, names: list[str], coupling: list[dict | None]) -> None:
    """A ``<mimic>`` in each coupled joint of ``root`` (joint ``i`` named ``names[i]``; ``coupling`` as
    :func:`diffeocal.robots.coupled.couplings` gives it). URDF's mimic follows one joint: a joint driven by a
    combination of several is a ``ValueError``."""
    joints = {j.get("name"): j for j in root.iter("joint")}
    for name, c in zip(names, coupling):
        if c is None:
            continue
        if len(c["joints"]) != 1:
            raise ValueError(f"joint {name!r} follows a combination of {len(c['joints'])} joints; a URDF <mimic> "
                             "follows one joint")
        (leader, mult), = c["joints"].items()
        ET.SubElement(joints[name], "mimic", joint=names[leader], multiplier=repr(mult + 0.0),
                      offset=repr(c["offset"] + 0.0))


def write_urdf(chain, path, *, lower=None, upper=None, name: str = "robot") -> Path:
    """Write a ``DHChain`` (or one with coupled rows, as ``<mimic>`` joints) as a URDF file with the same forward
    kinematics.

    Each DH row ``A_i(q) = P_i X(q) Q_i`` (``X`` about/along local ``z``, see ``dh.dh_split``) becomes a
    joint ``joint_i`` with origin ``Q_{i-1} P_i`` (``base P_1`` for the first) and axis ``0 0 1``, between
    links ``base_link, link_1, ..., link_n``; a fixed joint ``Q_n`` leads to ``flange`` and, for a nonzero
    tool point or measured-frame turn, a fixed ``Trans(tool) Rot(tool_rpy)`` to ``tool_point``. ``lower``/``upper``
    (n,) are the joint limits, one per moving joint (default ``+-2 pi`` for revolute joints; prismatic joints need
    them). Links carry no geometry.
    """
    from diffeocal.robots.coupled import couplings, inner

    coupling = couplings(chain)
    chain = inner(chain)
    root, prev_link = dh_urdf_tree(chain, lower=lower, upper=upper, name=name)
    add_mimics(root, [f"joint_{i}" for i in range(1, chain.n_joints + 1)], coupling)
    if np.any(np.asarray(chain.tool)) or np.any(np.asarray(chain.tool_rpy)):
        fixed_joint(root, prev_link, "tool_point", np_xyz_rpy_matrix(np.asarray(chain.tool),
                                                                     np.asarray(chain.tool_rpy)))
    ET.indent(root)
    path = Path(path)
    path.write_text('<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n")
    return path


def fixed_joint(root, parent: str, child: str, T, joint: str | None = None) -> None:
    """Append a link ``child`` and a fixed joint (``joint``, default ``<child>_joint``) from ``parent`` to it,
    at origin ``T`` (4x4)."""
    ET.SubElement(root, "link", name=child)
    j = ET.SubElement(root, "joint", name=joint or f"{child}_joint", type="fixed")
    ET.SubElement(j, "parent", link=parent)
    ET.SubElement(j, "child", link=child)
    _origin(j, T)


def dh_urdf_tree(chain, *, lower=None, upper=None, name: str = "robot"):
    """``(root, last_link)``: the URDF tree (``xml.etree`` element) of :func:`write_urdf` up to ``flange``
    (the last DH frame), without the tool point."""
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
    fixed_joint(root, prev_link, "flange", Q)
    return root, "flange"
