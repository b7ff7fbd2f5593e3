"""Static gravity torques of a serial chain from its nominal mass model, and the elastic chain they deflect.

Bodies: body ``k`` (``k = 0 .. n-1``) is what joint ``k`` moves and joint ``k + 1`` does not: DH link ``k + 1``
(frame ``k + 1`` of the table), the URDF links rigidly attached after moving joint ``k`` (fixed joints and
branches off the chain folded in, see :mod:`diffeocal.robots.urdf`), for a PoE chain the links between joints
``k`` and ``k + 1``. Each has a mass ``m_k`` (kg) and a centre of mass ``s_k`` (m): in its DH frame, in the URDF
frame after joint ``k``, or for a PoE chain in the base frame at ``q = 0`` (PoE has no link frames). A payload
``(mass, cx, cy, cz)`` sits in the flange frame (DH: the last frame before the tool point; URDF: the tip link;
PoE: the home frame ``M``), carried by every joint.

Sign convention: ``tau_i = -dV/dq_i``, the generalized force that gravity exerts on joint ``i``, with
``V(q) = -sum_k m_k g . c_k(q)`` the potential energy (``g`` the gravity vector, m/s^2, in the robot's base frame:
DH frame 0, the URDF ``base_link``, the PoE space frame, *before* the chain's ``base`` transform, so that a
sensor frame identified into ``base`` does not turn gravity). For a revolute joint with unit axis ``a_i``
through ``p_i``: ``tau_i = sum_{k >= i} (a_i x (c_k - p_i)) . (m_k g)``; prismatic: ``tau_i = a_i . sum_{k >= i}
m_k g`` (newtons). A joint spring of compliance ``C_i`` then settles at ``q_i + C_i tau_i(q)``: a positive
compliance lets the arm sag the way gravity pulls (``q_actual = q + C tau(q)``). Link bending: the moment
``M_i = sum_{k >= i} (c_k - p_i) x m_k g`` has, besides ``tau_i = a_i . M_i``, a part across the axis; a lateral
compliance ``B_i`` turns joint ``i`` and all it carries about ``p_i`` by ``B_i (M_i - tau_i a_i)``
(:func:`lateral_tilts`).

Everything here is pure JAX (jit, vmap and jacfwd friendly) except the constructors.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.tree_util import register_dataclass

from diffeocal.core.so3 import axis_angle, exp_revolute_rp, rpy_matrix
from diffeocal.robots.coupled import COUPLING_TOL, CoupledChain, inner
from diffeocal.robots.dh import DHChain, _rot_x, _rot_z, _trans
from diffeocal.robots.equality import value_equality
from diffeocal.robots.poe import PoEChain
from diffeocal.robots.urdf import URDFChain

GRAVITY = (0.0, 0.0, -9.81)  # m/s^2 in the base frame: "down" for a robot mounted upright
ELASTIC_KINDS = (DHChain, URDFChain, PoEChain)


# --- frames -------------------------------------------------------------------------------------------

def _dh_frames(r: DHChain, q):
    R, p = jnp.eye(3), jnp.zeros(3)
    axes, points, body_R, body_p, joint_R = [], [], [], [], []
    for i, rev in enumerate(r.revolute):
        th = r.theta[i] + (q[i] if rev else 0.0)
        d = r.d[i] + (0.0 if rev else q[i])
        if r.modified:
            A = _rot_x(r.alpha[i]) @ _trans(r.a[i], 0.0, 0.0) @ _rot_z(th)
            Ra, pa = R @ A[:3, :3], p + R @ A[:3, 3]
            axes.append(Ra[:, 2])
            points.append(pa)
            joint_R.append(R @ _rot_x(r.alpha[i])[:3, :3])
            R, p = Ra, pa + Ra[:, 2] * d
        else:
            axes.append(R[:, 2])
            points.append(p)
            joint_R.append(R)
            A = _rot_z(th) @ _trans(0.0, 0.0, d) @ _trans(r.a[i], 0.0, 0.0) @ _rot_x(r.alpha[i])
            R, p = R @ A[:3, :3], p + R @ A[:3, 3]
        body_R.append(R)
        body_p.append(p)
    return axes, points, body_R, body_p, R, p, joint_R


def _urdf_frames(r: URDFChain, q):
    R, p = jnp.eye(3), jnp.zeros(3)
    axes, points, body_R, body_p, joint_R = [], [], [], [], []
    for i, kind in enumerate(r.joint_types):
        p = p + R @ r.origin_xyz[i]
        R = R @ rpy_matrix(r.origin_rpy[i])
        u = r.axes[i] / jnp.sqrt(r.axes[i] @ r.axes[i])
        qi = q[i] + r.offsets[i]
        axes.append(R @ u)
        points.append(p)
        joint_R.append(R)
        if kind == "prismatic":
            p = p + R @ (u * qi)
        else:
            R = R @ axis_angle(u, qi)
        body_R.append(R)
        body_p.append(p)
    Rf = R @ rpy_matrix(r.tip_rpy)
    return axes, points, body_R, body_p, Rf, p + R @ r.tip_xyz, joint_R


def _poe_frames(r: PoEChain, q):
    R, p = jnp.eye(3), jnp.zeros(3)
    axes, points, body_R, body_p = [], [], [], []
    for i, rev in enumerate(r.revolute):
        w, v = r.screws[i, :3], r.screws[i, 3:]
        if rev:
            axes.append(R @ w / jnp.sqrt(w @ w))
            points.append(p + R @ (jnp.cross(w, v) / (w @ w)))  # a point on the axis at q = 0, moved
            Ri, pi = exp_revolute_rp(r.screws[i], q[i])
            p, R = p + R @ pi, R @ Ri
        else:
            axes.append(R @ v / jnp.sqrt(v @ v))
            points.append(p)
            p = p + R @ (v * q[i])
        body_R.append(R)
        body_p.append(p)
    return axes, points, body_R, body_p, R @ r.home[:3, :3], p + R @ r.home[:3, 3], None  # PoE: no link frames


def _frames(robot, q):
    fn = {DHChain: _dh_frames, URDFChain: _urdf_frames, PoEChain: _poe_frames}.get(type(robot))
    if fn is None:
        raise TypeError(f"gravity torques need a DH, URDF or PoE chain, not {type(robot).__name__}")
    return fn(robot, q)


def _stacked(raw):
    axes, points, body_R, body_p, Rf, pf, _ = raw
    return (jnp.stack(axes), jnp.stack(points), jnp.stack(body_R + [Rf]), jnp.stack(body_p + [pf]))


def chain_frames(robot, q):
    """``(axes (n, 3), points (n, 3), body_R (n + 1, 3, 3), body_p (n + 1, 3))`` at ``q: (n,)`` in the base frame
    (the chain's ``base`` left out): joint ``i``'s unit axis and a point on it; body ``k``'s frame (the frame its
    centre of mass is given in); entry ``n`` is the flange frame (the payload's)."""
    return _stacked(_frames(robot, q))


# --- mass models --------------------------------------------------------------------------------------

def has_masses(robot) -> bool:
    """Whether ``robot`` carries a mass model (``masses`` with a positive total)."""
    m = getattr(robot, "masses", None)
    return m is not None and float(np.sum(np.asarray(m))) > 0


def _bodies(robot, payload):
    """``(m (n + 1,), s (n + 1, 3))``: the chain's bodies and the payload (entry ``n``, zero without one)."""
    n = robot.n_joints
    m = jnp.zeros(n) if robot.masses is None else jnp.asarray(robot.masses)
    s = jnp.zeros((n, 3)) if robot.coms is None else jnp.asarray(robot.coms)
    pl = jnp.zeros(4) if payload is None else jnp.asarray(payload, dtype=jnp.float64)
    return jnp.concatenate([m, pl[:1]]), jnp.concatenate([s, pl[None, 1:]])


def _wrench(robot, q, gravity, payload, raw=None):
    """``(axes (n, 3), M (n, 3), F (n, 3))``: each joint's unit axis, and the moment about its point ``p_i``
    (``M_i = sum_{k >= i} (c_k - p_i) x f_k``) and the force (``F_i = sum_{k >= i} f_k``) of gravity on the
    bodies it carries, ``f_k = m_k g`` at their centres ``c_k``, in the base frame (``raw``: the chain's frames
    at ``q`` where the caller has them)."""
    axes, points, body_R, body_p = _stacked(_frames(robot, q) if raw is None else raw)
    m, s = _bodies(robot, payload)
    c = body_p + jnp.einsum("kab,kb->ka", body_R, s)
    f = m[:, None] * jnp.asarray(gravity, dtype=jnp.float64)
    n = axes.shape[0]
    F = jnp.cumsum(f[::-1], axis=0)[::-1]  # F[i] = sum_{k >= i} f_k; body n (the payload) is carried by all
    Mo = jnp.cumsum(jnp.cross(c, f)[::-1], axis=0)[::-1]
    return axes, Mo[:n] - jnp.cross(points, F[:n]), F[:n]


def gravity_torques(robot, q: Array, gravity=GRAVITY, payload=None) -> Array:
    """Static joint torques ``tau(q): (n,)`` (N m, or N for prismatic joints) for ``q: (n,)``; see the module's
    sign convention. ``gravity: (3,)`` in the base frame (m/s^2); ``payload``: ``(mass, cx, cy, cz)`` in the
    flange frame or None. Batch with ``jax.vmap``. For coupled joints (:class:`~diffeocal.robots.coupled.
    CoupledChain`) the torques on the coordinates, ``A^T tau(A q + b)``."""
    if isinstance(robot, CoupledChain):
        return robot.reduce(gravity_torques(robot.chain, robot.expand(q), gravity, payload))
    axes, M, F = _wrench(robot, q, gravity, payload)
    return jnp.where(jnp.asarray(robot.revolute), jnp.sum(axes * M, axis=1), jnp.sum(axes * F, axis=1))


def gravity_moments(robot, q: Array, gravity=GRAVITY, payload=None) -> Array:
    """``M_i = sum_{k >= i} (c_k - p_i) x m_k g: (n, 3)``: the moment of gravity on everything beyond joint ``i``
    about a point ``p_i`` on its axis, in the base frame (N m; ``tau_i = a_i . M_i`` for a revolute joint). For
    coupled joints, per moving joint (``(n_moving, 3)`` at ``A q + b``)."""
    if isinstance(robot, CoupledChain):
        return gravity_moments(robot.chain, robot.expand(q), gravity, payload)
    return _wrench(robot, q, gravity, payload)[1]


def across_axes(axis: Array) -> Array:
    """Two unit axes across each unit ``axis: (n, 3)``, ``(n, 2, 3)``: ``e1 = a x x`` (``a x y`` where ``a`` is within
    26 degrees of ``x``) normalized, ``e2 = a x e1``. A fixed choice per joint: the anisotropic bending compliance
    is a symmetric 2x2 in this basis, and any other basis gives the same family of models."""
    other = jnp.where(jnp.abs(axis[:, :1]) < 0.9, jnp.array([[1.0, 0.0, 0.0]]), jnp.array([[0.0, 1.0, 0.0]]))
    e1 = jnp.cross(axis, other)
    e1 = e1 / jnp.linalg.norm(e1, axis=1, keepdims=True)
    return jnp.stack([e1, jnp.cross(axis, e1)], axis=1)


def lateral_tilts(robot, q: Array, bend: Array, gravity=GRAVITY, payload=None) -> Array:
    """Link bending: ``t_i = B_i R_i^T (M_i - (a_i . M_i) a_i): (n_moving, 3)``, the rotation by which each joint
    (and all beyond it) gives about its point ``p_i`` under the part of the gravity moment :func:`gravity_moments`
    across its axis, in the joint's own frame ``R_i`` (where ``transform(q, tilts)`` inserts it). ``bend:
    (n_moving,)``: one lateral compliance per joint (rad/(N m)), ``B_i = b_i``; ``(n_moving, 3)``: ``(b_i, d_i,
    c_i)``, the symmetric ``B_i = [[b + d, c], [c, b - d]]`` in :func:`across_axes` of the joint's local axis (a
    link stiffer one way than the other; ``d = c = 0`` is the isotropic model). ``robot``: a DH or URDF chain, or
    a coupled one (its moving joints, at ``A q + b``)."""
    chain = inner(robot)
    qm = robot.expand(q) if isinstance(robot, CoupledChain) else q
    if not isinstance(chain, (DHChain, URDFChain)):
        raise TypeError(f"link bending needs a DH or URDF chain (its link frames), not {type(chain).__name__}")
    raw = _frames(chain, qm)  # one pass: the joint frames and the moments come from the same chain frames
    a, M, _ = _wrench(chain, qm, gravity, payload, raw)
    R = jnp.stack(raw[6])
    lateral = M - jnp.sum(a * M, axis=1, keepdims=True) * a
    local = jnp.einsum("iba,ib->ia", R, lateral)  # in the joint's frame, across its local axis
    if jnp.ndim(bend) == 1:
        return bend[:, None] * local
    E = across_axes(jnp.einsum("iba,ib->ia", R, a))  # the local axis R^T a is fixed: E does not depend on q
    u = jnp.einsum("ija,ia->ij", E, local)
    b, d, c = bend[:, 0], bend[:, 1], bend[:, 2]
    v = jnp.stack([(b + d) * u[:, 0] + c * u[:, 1], c * u[:, 0] + (b - d) * u[:, 1]], axis=1)
    return jnp.einsum("ij,ija->ia", v, E)


def potential_energy(robot, q: Array, gravity=GRAVITY, payload=None) -> Array:
    """``V(q) = -sum_k m_k g . c_k(q)`` (J): ``gravity_torques = -grad V``."""
    if isinstance(robot, CoupledChain):
        return potential_energy(robot.chain, robot.expand(q), gravity, payload)
    _, _, body_R, body_p = chain_frames(robot, q)
    m, s = _bodies(robot, payload)
    c = body_p + jnp.einsum("kab,kb->ka", body_R, s)
    return -jnp.sum(m * (c @ jnp.asarray(gravity, dtype=jnp.float64)))


# --- lumped coefficients ------------------------------------------------------------------------------

def lumped_pairs(robot) -> tuple[tuple[int, int], ...]:
    """``(j, k)``: coordinate ``j``'s compliance times body ``k``'s mass moments, for every body that the first
    joint ``j`` moves carries (``robot``: a chain, or its number of joints ``n`` for ``0 <= j <= k < n``). With
    coupled joints body ``k`` counts from the first moving joint that coordinate ``j`` drives. The payload is
    rigid with the last body, so it lumps into body ``n - 1``."""
    if isinstance(robot, (int, np.integer)):
        return tuple((i, k) for i in range(robot) for k in range(i, robot))
    if not isinstance(robot, CoupledChain):
        return lumped_pairs(robot.n_joints)
    A = np.abs(robot.A) > COUPLING_TOL
    first = [int(np.flatnonzero(A[:, j])[0]) for j in range(robot.n_joints)]
    return tuple((j, k) for j in range(robot.n_joints) for k in range(first[j], robot.n_moving))


LUMPED_PARTS = ("m", "mx", "my", "mz")


def lumped_labels(robot) -> tuple[str, ...]:
    """``compliance[j]*m[k]``, ``compliance[j]*mx[k]``, ...: the products of coordinate ``j``'s compliance with body
    ``k``'s mass and first mass moments ``m s`` (in its frame), in rad/(N m) times kg and kg m, for the pairs of
    :func:`lumped_pairs` (``robot``: a chain or ``n``)."""
    return tuple(f"compliance[{j}]*{part}[{k}]" for j, k in lumped_pairs(robot) for part in LUMPED_PARTS)


def lumped_deflection(robot, q: Array, coef: Array, gravity=GRAVITY) -> Array:
    """``C tau(q)`` from the lumped coefficients ``coef: (4 P,)`` (``lumped_labels`` order): linear in them, since
    ``tau_i`` is linear in the bodies' ``(m_k, m_k s_k)``. No mass model needed.

    Per moving joint ``i`` and body ``k >= i`` the torque is ``B_ik . (m_k, m_k s_k)`` with, for a revolute joint
    of axis ``a_i`` through ``p_i``, ``B_ik = (a_i . ((o_k - p_i) x g), R_k^T (g x a_i))`` (``o_k``, ``R_k`` body
    ``k``'s frame) and for a prismatic one ``(a_i . g, 0, 0, 0)``; coordinate ``j`` feels ``sum_i A_ij B_ik``
    (``A`` the coupling, the identity without one)."""
    chain, A = (robot.chain, jnp.asarray(robot.A)) if isinstance(robot, CoupledChain) else (robot, None)
    axes, points, body_R, body_p = chain_frames(chain, robot.expand(q) if A is not None else q)
    g = jnp.asarray(gravity, dtype=jnp.float64)
    nm = axes.shape[0]
    lever = jnp.einsum("ij,ikj->ik", axes, jnp.cross(body_p[None, :nm] - points[:, None], g))
    turn = jnp.einsum("kba,ib->ika", body_R[:nm], jnp.cross(g, axes))
    push = jnp.broadcast_to((axes @ g)[:, None, None] * jnp.array([1.0, 0.0, 0.0, 0.0]), (nm, nm, 4))
    B = jnp.where(jnp.asarray(chain.revolute)[:, None, None], jnp.concatenate([lever[..., None], turn], -1), push)
    B = B * jnp.asarray(np.triu(np.ones((nm, nm))))[..., None]  # joint i carries bodies k >= i only
    W = B if A is None else jnp.einsum("ij,ikc->jkc", A, B)
    pairs = lumped_pairs(robot)
    jj, kk = np.array([j for j, _ in pairs]), np.array([k for _, k in pairs])
    terms = jnp.sum(W[jj, kk] * coef.reshape(len(pairs), 4), axis=1)
    return jax.ops.segment_sum(terms, jnp.asarray(jj), num_segments=robot.n_joints)


# --- the elastic chain --------------------------------------------------------------------------------

MODES = ("masses", "lumped")


# Fixed-point steps of the deflection q_a = q + C tau(q_a) in a new elastic chain: each multiplies the error by
# about C |d tau / d q| (the relative sag, 1e-2 at 10 mm of sag on a 1 m arm), so three leave ~1e-6 of it, where
# one (the first-order model of chains saved before, ``steps`` absent from their specs) left 1e-2
# (tests/test_elastic.py: test_deflection_solves_the_fixed_point_and_old_specs_keep_one_step).
DEFLECTION_STEPS = 3


@partial(register_dataclass, data_fields=["chain", "coef", "gravity", "payload", "bend"],
         meta_fields=["mode", "steps"])
@value_equality
@dataclass(frozen=True)
class ElasticChain:
    """``k(q) = chain.fk(q + C tau(q))``: a DH, URDF or PoE chain whose joints give under gravity.

    ``mode="masses"``: ``coef: (n,)`` the joint compliances ``C_i`` (rad/(N m); m/N for a prismatic joint) and
    ``tau`` from the chain's mass model plus ``payload`` (:func:`gravity_torques`); ``mode="lumped"``: ``coef``
    the products of :func:`lumped_labels` (:func:`lumped_deflection`; ``payload`` unused). ``bend:
    (n_moving,)`` (masses mode, DH or URDF chains; empty without): lateral (link-bending) compliances, each joint
    tilting by :func:`lateral_tilts` under the gravity moment across its axis, ``chain.transform(q + C tau,
    tilts)``. The deflection solves ``q_a = q + C tau(q_a)`` by ``steps`` fixed-point steps from ``q``
    (:data:`DEFLECTION_STEPS` in a new chain; 1, the torques at the commanded ``q``, in chains saved before), and
    with more than one step the tilts are taken at ``q_a`` too. Every other attribute (``n_joints``,
    ``revolute``, ``base``, ``tool``, limits, ...) is the chain's.
    """

    chain: object
    coef: Array
    gravity: Array = field(default_factory=lambda: jnp.asarray(GRAVITY))
    payload: Array = field(default_factory=lambda: jnp.zeros(4))
    mode: str = "masses"
    bend: Array = field(default_factory=lambda: jnp.zeros(0))  # after mode: positional calls stay as they were
    steps: int = 1

    @property
    def lateral(self) -> bool:
        """Whether the chain bends (has lateral compliances)."""
        return self.bend is not None and np.ndim(self.bend) >= 1 and np.shape(self.bend)[0] > 0

    @property
    def anisotropic(self) -> bool:
        """Whether its bending compliances are symmetric 2x2 across each axis (``bend: (n_moving, 3)``), not one
        number per joint."""
        return self.lateral and np.ndim(self.bend) == 2

    def __getattr__(self, name):
        # Only missing attributes get here; no analytic IK (the chain's would ignore the deflection).
        if name in ("chain", "ik", "split") or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.chain, name)

    def _spring(self, q: Array) -> Array:
        """``C tau(q): (n,)``: the deflection the torques at ``q`` give."""
        if self.mode == "lumped":
            return lumped_deflection(self.chain, q, self.coef, self.gravity)
        return self.coef * gravity_torques(self.chain, q, self.gravity, self.payload)

    def deflection(self, q: Array) -> Array:
        """``q_a - q: (n,)`` for ``q: (n,)``, with ``q_a = q + C tau(q_a)`` solved by ``steps`` fixed-point steps."""
        d = self._spring(q)
        for _ in range(int(self.steps) - 1):
            d = self._spring(q + d)
        return d

    def tilts(self, q: Array) -> Array:
        """The joints' bending tilts ``(n_moving, 3)`` at the posture ``q: (n,)`` (:func:`lateral_tilts`)."""
        return lateral_tilts(self.chain, q, self.bend, self.gravity, self.payload)

    def transform(self, q: Array) -> Array:
        qa = q + self.deflection(q)
        if self.lateral:
            return self.chain.transform(qa, self.tilts(qa if int(self.steps) > 1 else q))
        return self.chain.transform(qa)

    def fk(self, q: Array) -> Array:
        if self.lateral:
            return self.transform(q)[:3, 3]
        return self.chain.fk(q + self.deflection(q))

    def to_spec(self) -> dict:
        return {"kind": "elastic", "mode": self.mode, "chain": self.chain.to_spec(),
                "coef": np.asarray(self.coef).tolist(), "gravity": np.asarray(self.gravity).tolist(),
                "payload": np.asarray(self.payload).tolist(),
                # written only for a bending chain, so that other specs stay as they were
                **({"bend": np.asarray(self.bend).tolist()} if self.lateral else {}),
                **({"steps": int(self.steps)} if int(self.steps) != 1 else {})}

    @classmethod
    def from_spec(cls, spec: dict, chain) -> "ElasticChain":
        """Inverse of ``to_spec``, with ``chain`` the model of ``spec["chain"]`` (``robots.from_spec`` reads both)."""
        return elastic(chain, spec.get("mode", "masses"), spec.get("gravity", GRAVITY), spec.get("payload"),
                       spec["coef"], bend=spec.get("bend"), steps=spec.get("steps", 1))


def elastic(chain, mode: str = "masses", gravity=GRAVITY, payload=None, coef=None, *, lateral: bool = False,
            bend=None, anisotropic: bool = False, steps: int = DEFLECTION_STEPS) -> ElasticChain:
    """An :class:`ElasticChain` around ``chain`` (compliances zero unless ``coef``), its inputs checked;
    ``lateral`` (or a given ``bend``): with lateral compliances (zero unless ``bend``, one per moving joint, or
    with ``anisotropic`` three: :func:`lateral_tilts`).
    For a chain measured at several markers (``robots.markers.MarkerChain``) the stage goes inside: the markers
    ride on the deflected flange."""
    from diffeocal.robots.markers import MarkerChain

    if isinstance(chain, MarkerChain):
        return MarkerChain(elastic(chain.chain, mode, gravity, payload, coef, lateral=lateral, bend=bend,
                                   anisotropic=anisotropic, steps=steps), chain.points)
    if not isinstance(inner(chain), ELASTIC_KINDS):
        raise TypeError(f"an elastic stage needs a DH, URDF or PoE chain, not {type(inner(chain)).__name__}")
    if mode not in MODES:
        raise ValueError(f"elastic mode must be one of {', '.join(MODES)}, got {mode!r}")
    g = np.asarray(gravity, dtype=np.float64)
    if g.shape != (3,) or not np.all(np.isfinite(g)) or not np.linalg.norm(g) > 0:
        raise ValueError(f"gravity must be 3 finite numbers (m/s^2, in the robot's base frame), not all zero; "
                         f"got {gravity!r}")
    pl = np.zeros(4) if payload is None else np.asarray(payload, dtype=np.float64)
    if pl.shape != (4,) or not np.all(np.isfinite(pl)) or pl[0] < 0:
        raise ValueError(f"payload must be (mass, cx, cy, cz): a mass >= 0 (kg) and its centre in the flange frame "
                         f"(m); got {payload!r}")
    if mode == "masses" and not has_masses(chain) and not pl[0] > 0:
        raise ValueError("joint compliances need a mass model: the robot has no link masses (URDF <inertial>, "
                         "'mass' and 'com' per joint in a DH or PoE file) and no payload; use the lumped mode")
    size = chain.n_joints if mode == "masses" else len(lumped_labels(chain))
    c = np.zeros(size) if coef is None else np.asarray(coef, dtype=np.float64)
    if c.shape != (size,):
        raise ValueError(f"elastic chain ({mode}): {size} coefficients expected, got shape {c.shape}")
    b = np.zeros(0)
    if lateral or anisotropic or bend is not None:
        if mode != "masses" or not isinstance(inner(chain), (DHChain, URDFChain)):
            raise ValueError("lateral (link-bending) compliance needs a DH or URDF chain with a mass model (link "
                             "masses or a payload): the bending moments come from it")
        n_moving = len(inner(chain).revolute)
        shape = (n_moving, 3) if anisotropic else (n_moving,)
        b = np.zeros(shape) if bend is None else np.asarray(bend, dtype=np.float64)
        if anisotropic and b.shape == (n_moving,):  # an isotropic bend made anisotropic: d = c = 0
            b = np.stack([b, np.zeros(n_moving), np.zeros(n_moving)], axis=1)
        if b.shape not in ((n_moving,), (n_moving, 3)) or not np.all(np.isfinite(b)):
            raise ValueError(f"elastic chain: {n_moving} finite lateral compliances (or {n_moving} x 3, anisotropic) "
                             f"expected, got shape {b.shape}")
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or not 1 <= steps <= 20:
        raise ValueError(f"elastic chain: steps must be a whole number of fixed-point steps from 1 to 20, got {steps!r}")
    return ElasticChain(chain, jnp.asarray(c), jnp.asarray(g), jnp.asarray(pl), mode, jnp.asarray(b), int(steps))
