"""Several measured points per posture: markers (or reflectors) rigidly fixed to the last link.

Motion-capture systems track a cluster of markers on the flange, and a laser tracker can measure three
reflectors on one tool; each posture then gives ``P`` points, all in one sensor frame. Fitting them together
uses what one point cannot show: the flange's orientation (three points fix it), and three times the
measurements per posture for the same sensor frame and joint geometry.

:class:`MarkerChain` composes: ``k(q) = (T(q) t_1, ..., T(q) t_P)``, stacked to ``(3 P,)``, with ``T(q)`` the
chain's pose of its last link (its own tool point and measured-frame turn set to zero: the markers replace
them) and ``t_j: (3,)`` marker ``j`` in that frame. The task space is then ``R^{3P}``: the kernel stages see one
point of ``R^{3P}`` per posture (their task-space flow moves the markers together), the parametric stage
identifies the ``3 P`` marker coordinates with the sensor frame and the joint geometry.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.tree_util import register_dataclass

from diffeocal.robots.equality import value_equality
from diffeocal.robots.se3 import is_construction

MAX_POINTS = 64  # more columns than any marker cluster has: a mapping error, not a robot


class MarkerError(ValueError):
    """Markers that do not define several measured points on a spatial chain."""


def _frame_fields(chain) -> dict:
    """The fields of ``chain`` (a DH, URDF or PoE chain, or a coupled one around DH or URDF) that place its
    measured point on the last link: ``tool`` and the measured frame's turn (``tool_rpy``, ``tip_rpy``)."""
    return {k: getattr(chain, k) for k in ("tool", "tool_rpy", "tip_rpy") if k in
            {f.name for f in dataclasses.fields(chain)}}


def point_chain(chain):
    """The chain that places the measured point: ``chain`` without its wrappers (an elastic stage's or a
    coupling's ``chain``), a DH, URDF or PoE chain."""
    while hasattr(chain, "chain") and not isinstance(chain, MarkerChain):
        chain = chain.chain
    return chain


def flange(chain):
    """``chain`` with its tool point and measured-frame turn at zero: ``transform`` gives the last link's pose."""
    if hasattr(chain, "chain"):  # a coupled or elastic chain: the point sits on the chain inside
        return dataclasses.replace(chain, chain=flange(chain.chain))
    return dataclasses.replace(chain, **{k: jnp.zeros(3) for k in _frame_fields(chain)})


@partial(register_dataclass, data_fields=["chain", "points"], meta_fields=[])
@value_equality
@dataclass(frozen=True)
class MarkerChain:
    """``k(q) = (R(q) t_j + p(q))_{j=1..P}: (3 P,)`` with ``(R, p) = chain.transform(q)`` the last link's pose
    (``chain`` has no tool point of its own: :func:`markers` builds it) and ``points = (t_j): (P, 3)`` the markers
    in that frame (metres). ``transform`` is the chain's, so it is the flange, not a marker. Every attribute not
    defined here (``n_joints``, ``revolute``, ``base``, limits, joint names, ...) is the chain's."""

    chain: object
    points: Array

    def __post_init__(self):
        if not is_construction(self.points, 2) or isinstance(self.points, jax.core.Tracer):
            return  # one of JAX's rebuilds (tracers, None leaves): nothing to check
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not 2 <= pts.shape[0] <= MAX_POINTS:
            raise MarkerError(f"markers: points must be (P, 3) with 2 <= P <= {MAX_POINTS} measured points, got "
                              f"shape {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise MarkerError("markers: the points must be finite (metres in the last link's frame)")
        tips = tree_points(self.chain)
        if tips is not None and tips != pts.shape[0]:
            raise MarkerError(f"markers: {pts.shape[0]} points on a tree whose tips hold {tips}")
        if tips is None and (isinstance(self.chain, MarkerChain) or getattr(self.chain, "dim", None) != 3
                             or not callable(getattr(self.chain, "transform", None))):
            raise MarkerError(f"several measured points need a spatial chain with a transform (DH, URDF, PoE, "
                              f"coupled, or one of them with an elastic stage), not {type(self.chain).__name__}")
        if any(np.any(np.asarray(v)) for v in _frame_fields(point_chain(self.chain)).values()):
            raise MarkerError("markers: the chain must have no tool point or measured-frame turn of its own (the "
                              "markers replace them): build it with markers(robot, P)")
        object.__setattr__(self, "points", jnp.asarray(pts))

    def __getattr__(self, name):
        # Only missing attributes get here. No analytic IK, no single tool point: the markers replace it.
        if name in ("chain", "ik", "split", "tool", "tool_rpy", "tip_rpy") or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.chain, name)

    @property
    def n_points(self) -> int:
        return int(np.shape(self.points)[0])

    @property
    def dim(self) -> int:
        return 3 * self.n_points

    @property
    def reach(self) -> float:
        return float(self.chain.reach + np.max(np.linalg.norm(np.asarray(self.points), axis=1)))

    def transform(self, q: Array) -> Array:
        """The last link's pose ``(4, 4)`` (the flange; no marker). A tree has none (:meth:`point_frames`)."""
        return self.chain.transform(q)

    def point_frames(self, q: Array) -> Array:
        """``(P, 4, 4)``: the pose of the link each marker sits on (the last link's, repeated, on a serial chain)."""
        if tree_points(self.chain) is None:
            return jnp.broadcast_to(self.chain.transform(q), (self.n_points, 4, 4))
        inner = self.chain
        if hasattr(inner, "expand"):  # coupled joints around the tree
            return inner.chain.point_frames(inner.expand(q))
        return inner.point_frames(q)

    def fk(self, q: Array) -> Array:
        """The markers' positions, stacked: ``(3 P,)``."""
        if tree_points(self.chain) is not None:
            F = self.point_frames(q)
            return (jnp.einsum("pab,pb->pa", F[:, :3, :3], self.points) + F[:, :3, 3]).reshape(-1)
        T = self.chain.transform(q)
        return (self.points @ T[:3, :3].T + T[:3, 3]).reshape(-1)

    def to_spec(self) -> dict:
        return {"kind": "markers", "chain": self.chain.to_spec(), "points": np.asarray(self.points).tolist()}

    @classmethod
    def from_spec(cls, spec: dict, chain) -> "MarkerChain":
        """Inverse of ``to_spec``, with ``chain`` the model of ``spec["chain"]`` (``robots.from_spec`` reads both)."""
        if any(np.any(np.asarray(v)) for v in _frame_fields(point_chain(chain)).values()):
            raise MarkerError("a markers spec's chain must have no tool point or measured-frame turn of its own")
        return cls(chain, np.asarray(spec["points"], dtype=np.float64))


def tree_points(chain) -> int | None:
    """How many measured points a tree's tips hold (:class:`~diffeocal.robots.tree.TreeChain`, or coupled joints
    around one); None for a serial chain."""
    tips = getattr(getattr(chain, "chain", chain), "point_tips", None)  # (duck-typed: robots.tree imports this)
    return None if tips is None else len(tips)


def point_links(robot) -> tuple[str, ...] | None:
    """The link each measured point of ``robot`` sits on where they differ (markers on several tips of a tree),
    else None (one point, or every marker on the last link)."""
    chain = getattr(robot, "chain", None) if isinstance(robot, MarkerChain) else None
    if tree_points(chain) is None:
        return None
    tree = getattr(chain, "chain", chain)
    return tuple(tree.tips[k] for k in tree.point_tips)


def where_points(robot) -> str:
    """Where ``robot``'s measured points sit, for messages: ``"markers on the last link"`` or ``"markers on links
    a, b"``."""
    links = point_links(robot)
    return "markers on the last link" if links is None else f"markers on links {', '.join(dict.fromkeys(links))}"


def markers(robot, n_points: int, points=None) -> MarkerChain:
    """``robot`` measured at ``n_points`` markers on its last link: ``points: (P, 3)`` (metres, in the last link's
    frame), by default each at the robot's own tool point (the fit's rigid stage finds them)."""
    if isinstance(robot, MarkerChain):
        raise MarkerError("this robot already has several measured points")
    if tree_points(robot) is not None:
        if n_points != tree_points(robot):
            raise MarkerError(f"the tree's tips hold {tree_points(robot)} measured points, not {n_points}")
        return MarkerChain(robot, np.zeros((n_points, 3)) if points is None else np.asarray(points, dtype=np.float64))
    if getattr(robot, "dim", None) != 3 or not callable(getattr(robot, "transform", None)):
        raise MarkerError(f"several measured points need a spatial robot (DH, URDF or PoE chain); "
                          f"{type(robot).__name__} measures {getattr(robot, 'dim', '?')}-D points")
    if points is None:
        inner = point_chain(robot)
        tool = np.asarray(getattr(inner, "tool", np.zeros(3)), dtype=np.float64)
        rpy = next((np.asarray(getattr(inner, k)) for k in ("tool_rpy", "tip_rpy") if hasattr(inner, k)), None)
        # The tool point in the last link's frame: a URDF's tool point sits in the turned tip frame.
        if rpy is not None and hasattr(inner, "tip_rpy"):
            from diffeocal.core.so3 import np_rpy_matrix

            tool = np_rpy_matrix(rpy) @ tool
        points = np.tile(tool, (n_points, 1))
    return MarkerChain(flange(robot), np.asarray(points, dtype=np.float64))


def n_points(robot) -> int:
    """How many points a posture of ``robot`` measures (1 for an ordinary chain)."""
    return robot.n_points if isinstance(robot, MarkerChain) else 1


def point_labels(robot) -> tuple[str, ...]:
    """The parametric stage's labels of the markers ``p1.x, p1.y, p1.z, ..., pP.z``; ``()`` for a robot measured
    at one point."""
    if not isinstance(robot, MarkerChain):
        return ()
    return tuple(f"p{j}.{c}" for j in range(1, robot.n_points + 1) for c in "xyz")


def with_points(robot, k: int):
    """``robot`` measured at ``k`` points per posture: itself for ``k = 1``, else :func:`markers`; a model that
    has its points already (several tips of a tree) is kept for ``k = 1`` or its own number of points."""
    if not isinstance(robot, MarkerChain) and tree_points(robot) is not None:  # a bare tree (a spec read in Python): its tips say how many points
        robot = markers(robot, tree_points(robot))
    if isinstance(robot, MarkerChain):
        if k not in (1, robot.n_points):  # (1: the columns name no points; the data's are checked when read)
            cols = ';'.join(f'p{j}=X,Y,Z' for j in range(1, robot.n_points + 1))
            where = (f"on tips {', '.join(point_links(robot))}: give one --columns point per tip, in the tips' order"
                     if point_links(robot) else "markers on the last link: give one --columns point per marker")
            raise MarkerError(f"the robot measures {robot.n_points} points per posture ({where}) but the columns "
                              f"name {k} ({cols})")
        return robot
    return robot if k == 1 else markers(robot, k)
