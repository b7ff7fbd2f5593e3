"""Coupled (mimic) joints: a chain whose moving joints follow fewer, independent coordinates linearly.

A URDF ``<mimic joint="j" multiplier="k" offset="o">`` drives a joint by ``k q_j + o``; a DH row with
``coupling = {2 = 1.0, 3 = -1.0}`` (and an optional ``coupling_offset``) drives it by a linear combination of
other rows' angles, the way a parallelogram or a belt couples the joints of a torso or a palletizer. The
measurements then hold one column per *coordinate* (the independent joints), not per moving joint.

:class:`CoupledChain` composes: ``k(q) = chain.fk(A q + b)`` with ``A: (n_moving, n)``, ``b: (n_moving,)``.
The inner chain keeps one entry per moving joint (origins, axes, zero offsets, masses), so the parametric stage
identifies every moving joint's geometry, the mimicking ones' zero offsets included; the coupling itself (``A``,
``b``) is data of the robot and is not identified (an error in it is what the kernel stage learns). Gravity acts
on the coordinates through ``A^T``: the torque a coupled drive holds is the virtual work of every joint it moves.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.tree_util import register_dataclass

from diffeocal.robots.equality import value_equality
from diffeocal.robots.limits import JointBounds

COUPLING_TOL = 1e-12  # a coefficient below this drives nothing


class CouplingError(ValueError):
    """A coupling that does not define each moving joint from the independent coordinates."""


def resolve(couplings: list[dict | None], n_moving: int, names: list[str] | None = None
            ) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """``(A (n_moving, n), b (n_moving,), coordinates)`` from one entry per moving joint: None for an independent
    joint (a coordinate), else ``{"joints": {leader: coefficient}, "offset": o}`` with leaders indexing moving
    joints. A leader may itself be coupled (URDF lets a mimic joint mimic another): the chain is followed to the
    coordinates; a cycle, a joint coupled to itself or a leader that is not a moving joint is a ``CouplingError``.
    ``coordinates[k]`` is the moving joint that coordinate ``k`` is (row ``coordinates[k]`` of ``A`` is ``e_k``)."""
    label = (lambda i: repr(names[i])) if names else (lambda i: f"{i + 1}")
    if len(couplings) != n_moving:
        raise CouplingError(f"{len(couplings)} coupling entries for {n_moving} moving joints")
    coordinates = tuple(i for i, c in enumerate(couplings) if c is None)
    if not coordinates:
        raise CouplingError("every moving joint is coupled to another: at least one must be independent")
    n = len(coordinates)
    rows: dict[int, tuple[np.ndarray, float]] = {i: (np.eye(n)[k], 0.0) for k, i in enumerate(coordinates)}

    def row(i: int, path: tuple[int, ...]) -> tuple[np.ndarray, float]:
        if i in rows:
            return rows[i]
        if i in path:
            cycle = " -> ".join(label(j) for j in (*path[path.index(i):], i))
            raise CouplingError(f"coupled joints form a cycle ({cycle}); one of them must be independent")
        a, b = np.zeros(n), float(couplings[i].get("offset", 0.0))
        for leader, coef in couplings[i]["joints"].items():
            if not (isinstance(leader, (int, np.integer)) and 0 <= leader < n_moving):
                raise CouplingError(f"joint {label(i)} is coupled to {leader!r}, which is not a moving joint of the "
                                    "chain")
            if leader == i:
                raise CouplingError(f"joint {label(i)} is coupled to itself")
            ra, rb = row(int(leader), (*path, i))
            a, b = a + float(coef) * ra, b + float(coef) * rb
        rows[i] = (a, b)
        return rows[i]

    A, b = np.zeros((n_moving, n)), np.zeros(n_moving)
    for i in range(n_moving):
        A[i], b[i] = row(i, ())
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
        raise CouplingError("a coupling coefficient or offset is not finite")
    return A, b, coordinates


def _static(x, what: str) -> tuple:
    """``x`` (a matrix or a vector of finite numbers) as nested tuples of floats: hashable, so static under ``jit``."""
    a = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise CouplingError(f"coupled chain: {what} must be finite numbers")
    return tuple(map(tuple, a.tolist())) if a.ndim == 2 else tuple(a.tolist())


@partial(register_dataclass, data_fields=["chain"], meta_fields=["matrix", "offset", "coordinates"])
@value_equality
@dataclass(frozen=True)
class CoupledChain(JointBounds):
    """``k(q) = chain.fk(A q + b)``: ``chain`` a DH or URDF chain of ``n_moving`` joints, ``q: (n,)`` the
    independent coordinates, ``matrix = A: (n_moving, n)``, ``offset = b: (n_moving,)``; coordinate ``k`` is
    moving joint ``coordinates[k]`` (its row of ``A`` is ``e_k``, its ``b`` zero), whose type, name and limits
    it takes. Every attribute not defined here (``base``, ``tool``, ``masses``, ...) is the chain's.

    The coupling is data of the robot, never identified: ``A`` and ``b`` are static (nested tuples), so that code
    traced with the robot as an argument still reads them as numbers (which joints a coordinate drives)."""

    chain: object
    matrix: tuple
    offset: tuple
    coordinates: tuple[int, ...]

    def __post_init__(self):
        # A spatial chain of its own joints: not another wrapper (coupled, elastic: they hold a chain) nor a planar
        # arm (this module sits below the chain modules, which build it, so it asks rather than imports).
        if hasattr(self.chain, "chain") or not callable(getattr(self.chain, "transform", None)):
            raise CouplingError(f"coupled chain: the chain of moving joints must be a DH or URDF chain, not "
                                f"{type(self.chain).__name__}")
        coords = tuple(self.coordinates)
        if not all(isinstance(i, (int, np.integer)) and not isinstance(i, bool) for i in coords):
            raise CouplingError(f"coupled chain: coordinates must be integers (moving-joint indices), got "
                                f"{list(coords)!r}"[:300])
        object.__setattr__(self, "coordinates", tuple(int(i) for i in coords))
        object.__setattr__(self, "matrix", _static(self.matrix, "matrix"))
        object.__setattr__(self, "offset", _static(self.offset, "offset"))
        A, b = self.A, self.b
        m, n = len(self.chain.revolute), len(self.coordinates)
        if A.shape != (m, n) or b.shape != (m,):
            raise CouplingError(f"coupled chain: matrix must be ({m}, {n}) and offset ({m},); got {A.shape} and "
                                f"{b.shape}")
        if sorted(set(self.coordinates)) != list(self.coordinates) or not all(0 <= i < m for i in self.coordinates):
            raise CouplingError(f"coupled chain: coordinates must be increasing moving-joint indices, got "
                                f"{list(self.coordinates)}")
        if not np.array_equal(A[list(self.coordinates)], np.eye(n)) or np.any(b[list(self.coordinates)]):
            raise CouplingError("coupled chain: each coordinate's own row must be e_k with offset 0")
        rev = self.chain.revolute
        for i in range(m):
            for k in np.flatnonzero(np.abs(A[i]) > COUPLING_TOL):
                if rev[i] != rev[self.coordinates[k]]:
                    raise CouplingError(f"coupled chain: moving joint {i + 1} is "
                                        f"{'revolute' if rev[i] else 'prismatic'} and follows a "
                                        f"{'revolute' if rev[self.coordinates[k]] else 'prismatic'} one; a coupling "
                                        "must join joints of one kind (radians to radians, metres to metres)")
        if hasattr(self.chain, "limits"):
            empty = [k for k, (lo, hi) in enumerate(self.limits) if not lo <= hi]
            if empty:
                raise CouplingError(f"coupled chain: no value of coordinate {empty[0] + 1} keeps it and the joints "
                                    "that follow it within their limits")

    @property
    def A(self) -> np.ndarray:
        """The coupling matrix ``(n_moving, n)``."""
        return np.array(self.matrix, dtype=np.float64).reshape(len(self.offset), len(self.coordinates))

    @property
    def b(self) -> np.ndarray:
        """The coupling offsets ``(n_moving,)``."""
        return np.array(self.offset, dtype=np.float64)

    def __getattr__(self, name):
        # Only missing attributes get here. No analytic IK: the chain's would solve for its moving joints.
        if name in ("chain", "ik", "split") or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.chain, name)

    # --- the robot protocol, in the coordinates ---------------------------------------------------------

    @property
    def n_joints(self) -> int:
        return len(self.coordinates)

    @property
    def n_moving(self) -> int:
        return len(self.chain.revolute)

    @property
    def revolute(self) -> tuple[bool, ...]:
        return tuple(self.chain.revolute[i] for i in self.coordinates)

    @property
    def joint_names(self) -> tuple[str, ...]:
        names = getattr(self.chain, "joint_names", None)
        if names is None:
            raise AttributeError("joint_names")  # a DH table names no joint; getattr's default then applies
        return tuple(names[i] for i in self.coordinates)

    @property
    def limits(self) -> tuple[tuple[float, float], ...]:
        """Each coordinate's joint limits, narrowed by those of every joint that follows it alone (``lo <= a q + b
        <= hi``), so that a posture within them keeps the coupled joints within theirs too."""
        A, b = self.A, self.b
        out = []
        for k, i in enumerate(self.coordinates):
            lo, hi = self.chain.limits[i]
            for j in range(self.n_moving):
                live = np.flatnonzero(np.abs(A[j]) > COUPLING_TOL)
                if j == i or list(live) != [k]:
                    continue
                bounds = sorted(((v - b[j]) / A[j, k] for v in self.chain.limits[j]), key=float)
                lo, hi = max(lo, bounds[0]), min(hi, bounds[1])
            out.append((float(lo), float(hi)))
        return tuple(out)

    def expand(self, q: Array) -> Array:
        """The moving joints' positions ``A q + b: (n_moving,)`` for ``q: (n,)``."""
        return jnp.asarray(self.A) @ q + jnp.asarray(self.b)

    def reduce(self, tau: Array) -> Array:
        """Generalized forces on the coordinates, ``A^T tau: (n,)``, from the moving joints' ``tau: (n_moving,)``
        (virtual work: ``tau . d(A q + b) = (A^T tau) . dq``)."""
        return jnp.asarray(self.A).T @ tau

    def transform(self, q: Array, tilts: Array | None = None) -> Array:
        """The chain's transform at ``A q + b`` (``tilts: (n_moving, 3)``: the chain's, per moving joint)."""
        return self.chain.transform(self.expand(q)) if tilts is None else self.chain.transform(self.expand(q), tilts)

    def fk(self, q: Array) -> Array:
        return self.chain.fk(self.expand(q))

    def to_spec(self) -> dict:
        return {"kind": "coupled", "chain": self.chain.to_spec(), "coordinates": list(self.coordinates),
                "matrix": self.A.tolist(), "offset": self.b.tolist()}

    @classmethod
    def from_spec(cls, spec: dict, chain) -> "CoupledChain":
        """Inverse of ``to_spec``, with ``chain`` the model of ``spec["chain"]`` (``robots.from_spec`` reads both)."""
        return cls(chain, np.asarray(spec["matrix"], dtype=np.float64), np.asarray(spec["offset"], dtype=np.float64),
                   tuple(spec["coordinates"]))


def coupled(chain, couplings: list[dict | None], names: list[str] | None = None):
    """``chain`` with the couplings of :func:`resolve` (one entry per moving joint), or ``chain`` itself where
    every entry is None."""
    if all(c is None for c in couplings):
        return chain
    A, b, coordinates = resolve(couplings, len(chain.revolute), names)
    return CoupledChain(chain, A, b, coordinates)


def couplings(robot) -> list[dict | None]:
    """One entry per moving joint, as :func:`resolve` takes them, each coupled joint following the coordinates'
    own joints directly (a mimic of a mimic becomes a mimic of the coordinate): what a file needs to write the
    coupling back. None where ``robot`` has no coupling."""
    if hasattr(robot, "n_points"):  # markers (robots.markers) around a chain: the chain's couplings
        robot = robot.chain
    if not isinstance(robot, CoupledChain):
        return [None] * len(robot.revolute)
    A, b = robot.A, robot.b
    coords = set(robot.coordinates)
    return [None if i in coords else
            {"joints": {robot.coordinates[k]: float(A[i, k]) for k in np.flatnonzero(np.abs(A[i]) > COUPLING_TOL)},
             "offset": float(b[i])} for i in range(robot.n_moving)]


def inner(robot):
    """The chain of moving joints behind ``robot`` (a :class:`CoupledChain`'s ``chain``; ``robot`` otherwise)."""
    return robot.chain if isinstance(robot, CoupledChain) else robot


def innermost(robot):
    """The kinematic chain behind every wrapper of ``robot`` (markers, an elastic stage, coupled joints: each
    holds the next as ``chain``): a planar, DH, PoE or URDF chain, or a URDF tree, whose type says what a robot
    file can hold."""
    while getattr(robot, "chain", None) is not None:
        robot = robot.chain
    return robot
