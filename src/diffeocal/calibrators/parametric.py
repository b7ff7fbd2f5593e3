"""Parametric calibration: identify the nominal model's geometric parameters by Levenberg-Marquardt.

This is what pybotics, ROS robot_calibration, Kalibrot, FIGAROH and RoboDK do. The model is
``k(q; p0 + dp)`` with ``dp`` a correction of the selected parameters; the fit minimizes
``1/2 sum_i |k(q_i; p0 + dp) - y_i|^2``. With ``J`` the identification Jacobian (``d residual / d dp``,
by ``jax.jacfwd``) and ``D`` the column scaling ``D_jj = 1 / |J_j|``, the SVD ``J D = U S V^T`` gives

* the rank ``r`` (singular values above ``rcond * s_max``) and the condition number ``s_max / s_min``;
* the unidentifiable directions: ``dp`` along ``D V_k`` (``k > r``) changes no prediction. The fit moves
  only in ``span(D V_r)`` (LM on ``z`` with ``dp = D V_r z``), so such directions stay at their nominal
  values instead of drifting or blowing up, and the report names them;
* the covariance ``s^2 D V_r S_r^-2 V_r^T D`` with ``s^2 = SSR / (N m - r)``, whose diagonal gives the
  standard deviations of the estimable parameters (non-estimable ones get ``inf``).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy.linalg import solve_triangular

from diffeocal.calibrators.base import Calibrator
from diffeocal.calibrators.checks import number, vector
from diffeocal.core.uncertainty import REFERENCE_PERCENTILE
from diffeocal.calibrators.frames import TIP_RPY_LABELS, TOOL_RPY_LABELS, frame_initial_guess, sensor_from_base
from diffeocal.core import so3
from diffeocal.core.cbd import is_spatial, nominal
from diffeocal.core.errors import error_norms
from diffeocal.core.robust import flag, json_norms, leave_one_out, outlier_report
from diffeocal.robots.coupled import CoupledChain, inner
from diffeocal.robots.dh import DHChain
from diffeocal.robots.markers import MarkerChain, n_points, point_labels, point_links, where_points
from diffeocal.robots.gravity import DEFLECTION_STEPS, GRAVITY, ElasticChain, elastic, has_masses, lumped_labels
from diffeocal.robots.planar import PlanarChain
from diffeocal.robots.tree import TreeChain
from diffeocal.robots.urdf import URDFChain


# --- parameterizations of the nominal models ----------------------------------------------------

@dataclass(frozen=True)
class Parameterization:
    """The identifiable geometry of one robot class.

    ``groups``: ``(name, labels)`` in the order of the flat correction vector ``dp``; ``apply(robot0,
    parts)`` builds the corrected model from ``{name: correction}`` (a module-level, JAX-traceable
    function, so compiled code is shared between estimators); ``default``: the selection used when
    ``params=None``; ``nominal``: the flat nominal values that ``dp`` adds to (zeros for a part
    composed rather than added, such as a DH base motion); ``pose_only``: groups that positions do not
    identify (the measured frame's orientation; a URDF tool point turns with ``tip_rpy``, but ``tool``
    itself covers what positions see of it), left out of the default for positions.
    """

    groups: tuple[tuple[str, tuple[str, ...]], ...]
    apply: Callable
    default: tuple[str, ...]
    nominal: np.ndarray
    pose_only: tuple[str, ...] = ()

    def default_for(self, task: str) -> tuple[str, ...]:
        """The default selection for measured positions (``task="position"``) or full poses."""
        return self.default if task == "pose" else tuple(g for g in self.default if g not in self.pose_only)

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(label for _, labels in self.groups for label in labels)

    @property
    def structure(self) -> tuple:
        """Hashable description of ``dp -> model``: the static argument of the compiled functions."""
        return self.apply, self.groups

    def select(self, params: Sequence[str] | None) -> np.ndarray:
        """Boolean mask over ``labels`` from group names (``"lengths"``) and labels (``"base.x"``); ``None``:
        ``default``, the full-pose default (``default_for`` gives the positions' one)."""
        if params is None:
            params = self.default
        if isinstance(params, str):
            params = [params]
        labels = self.labels
        mask = np.zeros(len(labels), dtype=bool)
        spans, i = {}, 0
        for name, group in self.groups:
            spans[name] = slice(i, i + len(group))
            i += len(group)
        for p in params:
            if p in spans:
                mask[spans[p]] = True
            elif p in labels:
                mask[labels.index(p)] = True
            else:
                raise ValueError(f"unknown parameter {p!r}: expected a group ({', '.join(spans)}) "
                                 f"or one of {', '.join(labels)}")
        if not mask.any():
            raise ValueError("no parameter selected for identification")
        return mask


def _model(structure, robot0, dp):
    """The corrected model for the full correction vector ``dp``."""
    apply, groups = structure
    parts, i = {}, 0
    for name, labels in groups:
        parts[name] = dp[i:i + len(labels)]
        i += len(labels)
    return apply(robot0, parts)


def _point_residual(structure, space, robot0, dp, q, y):
    """``k(q; p0 + dp) - y`` for one measurement ``q: (n,)`` in the task space's tangent coordinates ``(m,)``
    (positions: a difference)."""
    return space.minus(space.point(_model(structure, robot0, dp), q)[None], y[None])[0]


_per_measurement = (None, None, None, None, 0, 0)


def _residual(structure, space, robot0, dp, q, y):
    """``k(q_i; p0 + dp) - y_i`` of every measurement, flattened: ``(N m,)``."""
    return jax.vmap(_point_residual, in_axes=_per_measurement)(structure, space, robot0, dp, q, y).reshape(-1)


def _jacobian(structure, space, robot0, dp, q, y):
    """``d residual / d dp``: ``(N m, P)``, rows ordered like :func:`_residual`'s.

    Reverse mode per measurement: ``m`` cotangents a posture, where forward mode over the whole residual
    pushes one tangent per parameter through every posture (40 for a 7-axis DH table with its frames):
    22 ms against 125 ms on that arm at 500 postures, the same Jacobian to rounding."""
    J = jax.vmap(jax.jacrev(_point_residual, argnums=3), in_axes=_per_measurement)(structure, space, robot0, dp, q, y)
    return J.reshape(-1, dp.shape[0])


# Compiled per robot structure and data shape, not per selection: the Jacobian is taken with respect
# to every parameter and the selected columns are picked afterwards (a few more products, far less compiling).
_residual_jit = jax.jit(_residual, static_argnums=(0, 1))
_jacobian_jit = jax.jit(_jacobian, static_argnums=(0, 1))
_model_jit = jax.jit(_model, static_argnums=0)
_points = jax.jit(lambda space, robot, q: nominal(robot, q, space)[0], static_argnums=0)
_dpoints = jax.jit(lambda space, robot, q: nominal(robot, q, space)[1], static_argnums=0)


def _indexed(name: str, n: int) -> tuple[str, ...]:
    return tuple(f"{name}[{i}]" for i in range(n))


def _planar_apply(r, p):
    return dataclasses.replace(r, lengths=r.lengths + p["lengths"], offsets=r.offsets + p["offsets"],
                               base=r.base + p["base"])


def _planar(robot: PlanarChain) -> Parameterization:
    n = robot.n_joints

    # The base angle enters exactly like offsets[0] (th_i = base_angle + sum (q_j + o_j)), so the
    # default leaves it out; selecting both is allowed and reported as unidentifiable.
    nominal = np.concatenate([np.asarray(robot.lengths), np.asarray(robot.offsets), np.asarray(robot.base)])
    return Parameterization((("lengths", _indexed("lengths", n)), ("offsets", _indexed("offsets", n)),
                             ("base", ("base.x", "base.y", "base.angle"))),
                            _planar_apply, ("lengths", "offsets", "base.x", "base.y"), nominal)


def small_motion(v):
    """``exp`` of the twist-like 6-vector ``(t, w)``: ``[[R(w), t], [0, 1]]`` with ``R(w) = exp([w])`` (:func:`diffeocal.core.so3.exp`,
    exact with its derivatives at ``w = 0``, where the fit starts)."""
    return jnp.eye(4).at[:3, :3].set(so3.exp(v[3:])).at[:3, 3].set(v[:3])


def _dh_apply(r, p):
    # The base correction is a small rigid motion in the world frame, composed on the left.
    return dataclasses.replace(r, a=r.a + p["a"], alpha=r.alpha + p["alpha"], d=r.d + p["d"],
                               theta=r.theta + p["theta"], base=small_motion(p["base"]) @ r.base,
                               tool=r.tool + p["tool"], tool_rpy=r.tool_rpy + p["tool_rpy"])


_BASE = ("base", ("base.tx", "base.ty", "base.tz", "base.rx", "base.ry", "base.rz"))  # the sensor frame's motion


def _dh(robot: DHChain) -> Parameterization:
    n = robot.n_joints

    groups = tuple((k, _indexed(k, n)) for k in ("a", "alpha", "d", "theta"))
    groups += (_BASE, ("tool", ("tool.x", "tool.y", "tool.z")), ("tool_rpy", TOOL_RPY_LABELS))
    # Everything by default: the structural redundancies of a DH table measured by position only
    # (base vs first joint, tool vs last link, parallel axes) are found by the SVD and held fixed.
    nominal = np.concatenate([np.asarray(getattr(robot, k)) for k in ("a", "alpha", "d", "theta")]
                             + [np.zeros(6), np.asarray(robot.tool), np.asarray(robot.tool_rpy)])
    return Parameterization(groups, _dh_apply, tuple(name for name, _ in groups), nominal, ("tool_rpy",))


def _origins_apply(r, p):
    """A URDF chain's or tree's moving joints corrected: origins, zero offsets, and the sensor frame (base)."""
    n = r.n_joints
    return dataclasses.replace(r, origin_xyz=r.origin_xyz + p["xyz"].reshape(n, 3),
                               origin_rpy=r.origin_rpy + p["rpy"].reshape(n, 3), offsets=r.offsets + p["offsets"],
                               base=small_motion(p["base"]) @ r.base)


def _origin_groups(robot) -> tuple:
    """``offsets``, ``xyz`` and ``rpy`` of a URDF chain's or tree's moving joints (``xyz[i].x``, ``rpy[i].roll``)."""
    n = robot.n_joints
    return (("offsets", _indexed("offsets", n)), ("xyz", tuple(f"xyz[{i}].{c}" for i in range(n) for c in "xyz")),
            ("rpy", tuple(f"rpy[{i}].{c}" for i in range(n) for c in ("roll", "pitch", "yaw"))))


def _origin_nominal(robot) -> list:
    return [np.asarray(robot.offsets), np.asarray(robot.origin_xyz).ravel(), np.asarray(robot.origin_rpy).ravel()]


def _urdf_apply(r, p):
    return dataclasses.replace(_origins_apply(r, p), tool=r.tool + p["tool"], tip_rpy=r.tip_rpy + p["tip_rpy"])


def _urdf(robot: URDFChain) -> Parameterization:
    """URDF chains: ``base`` and ``tool`` as for DH; ``offsets`` (joint zero offsets, radians or metres);
    ``xyz`` and ``rpy`` (additive corrections of each moving joint's origin: ``xyz[i].x``, ``rpy[i].roll``);
    ``tip_rpy`` (``tip.roll``, ``tip.pitch``, ``tip.yaw``: the tip frame's orientation, for full poses)."""
    groups = (_BASE, ("tool", ("tool.x", "tool.y", "tool.z")), *_origin_groups(robot), ("tip_rpy", TIP_RPY_LABELS))
    nominal = np.concatenate([np.zeros(6), np.asarray(robot.tool), *_origin_nominal(robot), np.asarray(robot.tip_rpy)])
    return Parameterization(groups, _urdf_apply, tuple(name for name, _ in groups), nominal, ("tip_rpy",))


def _tree(robot: TreeChain) -> Parameterization:
    """Several tips of a URDF tree: ``base``, ``offsets``, ``xyz`` and ``rpy`` as for a URDF chain, each shared
    joint once; the measured points are the markers' (``tool`` of :func:`_markers`)."""
    groups = (_BASE, *_origin_groups(robot))
    nominal = np.concatenate([np.zeros(6), *_origin_nominal(robot)])
    return Parameterization(groups, _origins_apply, tuple(name for name, _ in groups), nominal)


PARAMETERIZATIONS: dict[type, Callable] = {PlanarChain: _planar, DHChain: _dh, URDFChain: _urdf, TreeChain: _tree}


def _coupled_apply(r, p):
    return dataclasses.replace(r, chain=_GEOMETRIC_APPLY[type(r.chain)](r.chain, p))


def _coupled(robot: CoupledChain) -> Parameterization:
    """Coupled joints: the geometry of every moving joint of the chain (the coupling itself is not identified)."""
    geo = parameterization(robot.chain)
    return dataclasses.replace(geo, apply=_coupled_apply)


_FRAME_GROUPS = ("tool", "tool_rpy", "tip_rpy")  # what places the one measured point: markers replace them


def _markers_apply(r, p):
    parts = {**p, **{k: jnp.zeros(3) for k in _FRAME_GROUPS}}  # the chain keeps no point of its own
    return dataclasses.replace(r, chain=_GEOMETRIC_APPLY[type(r.chain)](r.chain, parts),
                               points=r.points + p["tool"].reshape(-1, 3))


def _markers(robot: MarkerChain) -> Parameterization:
    """Several measured points: the chain's geometry without its own tool point and measured-frame turn, and the
    group ``tool`` of the markers' coordinates ``p1.x .. pP.z`` (:func:`diffeocal.robots.markers.point_labels`)."""
    geo = parameterization(robot.chain)
    keep, nominal, i = [], [], 0
    for name, labels in geo.groups:
        if name not in _FRAME_GROUPS:
            keep.append((name, labels))
            nominal.append(geo.nominal[i:i + len(labels)])
        i += len(labels)
    groups = (*keep, ("tool", point_labels(robot)))
    default = tuple(g for g in geo.default if g not in _FRAME_GROUPS) + ("tool",)
    return Parameterization(tuple(groups), _markers_apply, default,
                            np.concatenate([*nominal, np.asarray(robot.points).ravel()]))


# per-joint label groups indexed by the moving joints (the geometry's and the link bending's)
_PER_MOVING_JOINT = frozenset(("offsets", "xyz", "rpy", "a", "alpha", "d", "theta", "lengths", "lateral",
                               "lateral_d", "lateral_c"))


def label_joints(robot, labels: Sequence[str]) -> dict[str, str]:
    """The joint that each per-joint label belongs to (``rpy[6].yaw`` -> the robot's seventh moving joint's
    name), for the robots whose joints have names (URDF chains and trees); the others' labels map to nothing.
    The geometry and the lateral compliances index every moving joint (coupled ones too); ``compliance[i]``
    indexes the joints of the command (the independent ones of a coupled chain)."""
    outer = robot.chain if isinstance(robot, MarkerChain) else robot
    commanded = outer.chain if isinstance(outer, ElasticChain) else outer
    moving = getattr(inner(commanded), "joint_names", None)
    independent = getattr(commanded, "joint_names", None)
    out = {}
    for label in labels:
        group, bracket, rest = label.partition("[")
        if not bracket or not rest.split("]")[0].isdigit():
            continue
        names = independent if group == ELASTIC else moving if group in _PER_MOVING_JOINT else None
        i = int(rest.split("]")[0])
        if names is not None and i < len(names):
            out[label] = str(names[i])
    return out


def parameterization(robot) -> Parameterization:
    if isinstance(robot, MarkerChain):
        return _markers(robot)
    if isinstance(robot, ElasticChain):
        return _elastic(robot)
    if isinstance(robot, CoupledChain):
        return _coupled(robot)
    for cls, make in PARAMETERIZATIONS.items():
        if isinstance(robot, cls):
            return make(robot)
    raise NotImplementedError(f"parametric calibration does not know the parameters of {type(robot).__name__} "
                              f"(it knows {', '.join(c.__name__ for c in PARAMETERIZATIONS)})")


# --- the elastic stage (joint compliance under gravity, robots.gravity) ---------------------------

_GEOMETRIC_APPLY = {PlanarChain: _planar_apply, DHChain: _dh_apply, URDFChain: _urdf_apply,
                    TreeChain: _origins_apply, CoupledChain: _coupled_apply}
ELASTIC = "compliance"  # the group's name in params


LATERAL = "lateral"  # the lateral (link-bending) compliances' group
ANISOTROPIC = "anisotropic"  # their anisotropy: two more per joint (robots.gravity.lateral_tilts)


def _elastic_apply(r, p):
    bend = r.bend
    if ANISOTROPIC in p:  # bend (n, 3): (b, d, c) per joint; the groups hold b, and (d, c) interleaved
        bend = bend + jnp.concatenate([p[LATERAL][:, None], p[ANISOTROPIC].reshape(-1, 2)], axis=1)
    elif LATERAL in p:
        bend = bend + p[LATERAL]
    return dataclasses.replace(r, chain=_GEOMETRIC_APPLY[type(r.chain)](r.chain, p), coef=r.coef + p[ELASTIC],
                               bend=bend)


_GEOMETRIC_APPLY[ElasticChain] = _elastic_apply  # (an elastic chain measured at markers: markers(elastic(chain)))


def elastic_part(model) -> ElasticChain | None:
    """The elastic stage of a model: ``model`` itself, the chain of markers on one (``markers(elastic(...))``),
    or None without one."""
    if isinstance(model, MarkerChain):
        model = model.chain
    return model if isinstance(model, ElasticChain) else None


def compliance_labels(robot, mode: str) -> tuple[str, ...]:
    """The elastic group's labels: ``compliance[i]`` (rad/(N m), m/N for a prismatic joint) with a mass model
    (``mode="masses"``), the products ``compliance[i]*m[k]``, ``compliance[i]*mx[k]``, ... without
    (``"lumped"``, :func:`diffeocal.robots.gravity.lumped_labels`)."""
    return _indexed(ELASTIC, robot.n_joints) if mode == "masses" else lumped_labels(robot)


def lateral_labels(robot) -> tuple[str, ...]:
    """The lateral group's labels: ``lateral[i]`` per moving joint (rad/(N m)), its bending compliance."""
    return _indexed(LATERAL, len(inner(robot).revolute))


def anisotropy_labels(robot) -> tuple[str, ...]:
    """The anisotropic group's labels: ``lateral_d[i]`` and ``lateral_c[i]`` per moving joint (rad/(N m)), the
    half difference of the two bending compliances across its axis and their cross term."""
    return tuple(f"lateral_{k}[{i}]" for i in range(len(inner(robot).revolute)) for k in ("d", "c"))


def bend_labels(model) -> tuple[str, ...]:
    """Labels of an elastic chain's ``bend``, flattened: ``lateral[i]`` per joint, or for an anisotropic one
    ``lateral[i], lateral_d[i], lateral_c[i]`` per joint."""
    b = lateral_labels(model.chain)
    if not model.anisotropic:
        return b
    dc = anisotropy_labels(model.chain)  # (d, c) per joint, interleaved
    return tuple(lab for i, lateral in enumerate(b) for lab in (lateral, dc[2 * i], dc[2 * i + 1]))


def _elastic(robot: ElasticChain) -> Parameterization:
    """The chain's geometric parameters, then the group ``compliance`` and, for a bending chain, ``lateral``
    (both left out of the default): the fit adds to the elastic chain's coefficients, starting from its own
    (zero for a new stage)."""
    geo = parameterization(robot.chain)
    groups = geo.groups + ((ELASTIC, compliance_labels(robot.chain, robot.mode)),)
    nominal = [geo.nominal, np.asarray(robot.coef)]
    if robot.anisotropic:
        b = np.asarray(robot.bend)
        groups += ((LATERAL, lateral_labels(robot.chain)), (ANISOTROPIC, anisotropy_labels(robot.chain)))
        nominal += [b[:, 0], b[:, 1:].reshape(-1)]
    elif robot.lateral:
        groups += ((LATERAL, lateral_labels(robot.chain)),)
        nominal.append(np.asarray(robot.bend))
    return Parameterization(groups, _elastic_apply, geo.default, np.concatenate(nominal), geo.pose_only)


DEAD_TORQUE = 1e-9  # relative to the largest joint deflection per unit coefficient (see _live_columns)


@jax.jit
def _deflection_jacobian(model: ElasticChain, q):
    """``d (C tau(q_i)) / d coef``: ``(N, n, k)`` on the nominal model."""
    return jax.jacfwd(lambda c: jax.vmap(dataclasses.replace(model, coef=c).deflection)(q))(model.coef)


@jax.jit
def _tilt_jacobian(model: ElasticChain, q):
    """``d tilts(q_i) / d bend``: ``(N, n_moving * 3, bend.size)`` on the nominal model (columns in
    :func:`bend_labels`' order)."""
    J = jax.jacfwd(lambda b: jax.vmap(dataclasses.replace(model, bend=b).tilts)(q))(model.bend)
    return J.reshape(q.shape[0], -1, model.bend.size)


def _param_names(params) -> list[str]:
    """``params`` (a group's or a label's name, or an iterable of them) as a list of names."""
    names = [params] if isinstance(params, str) else None
    if names is None:
        try:
            names = list(params)
        except TypeError:
            names = None
    if names is None or not all(isinstance(p, str) for p in names):
        raise ValueError(f"params must be a parameter group's name or a list of them, got {params!r:.80}")
    return [str(p) for p in names]


def _asks(params, group: str) -> bool:
    if params is None:
        return False
    return any(p == group or p.startswith(group + "[") for p in ([params] if isinstance(params, str) else params))


def wants_elastic(params) -> bool:
    """Whether a selection (group names and labels) asks for the elastic stage (``compliance``, ``lateral`` or
    ``anisotropic``)."""
    return _asks(params, ELASTIC) or _asks(params, LATERAL) or _wants_anisotropy(params)


def _wants_anisotropy(params) -> bool:
    return _asks(params, ANISOTROPIC) or _asks(params, "lateral_d") or _asks(params, "lateral_c")


def elastic_mode(robot, payload=None) -> str | None:
    """How ``robot``'s elastic stage is parameterized: ``"masses"`` (one compliance per joint, the torques from its
    link masses and ``payload``), ``"lumped"`` (no mass model: the products of compliances and mass moments), or
    None where it has none (a planar arm)."""
    if not isinstance(inner(robot.chain if isinstance(robot, MarkerChain) else robot), (DHChain, URDFChain)):
        return None
    heavy = payload is not None and float(np.asarray(payload, dtype=float)[0]) > 0
    return "masses" if has_masses(robot) or heavy else "lumped"


def elastic_stage(robot, task: str = "position", n_measurements: int | None = None, payload=None) -> dict | None:
    """What an automatic choice needs to try the elastic stage on ``robot``: None where it does not apply (no
    DH or URDF chain, or fewer equations than parameters with ``n_measurements``), else ``{"params": the
    default selection plus "compliance", "mode": elastic_mode, "n_params": how many it adds}``.
    ``ParametricCalibrator(robot, stage["params"])`` (or a hybrid's ``params``) fits it."""
    mode = elastic_mode(robot, payload)
    if mode is None:
        return None
    geo = parameterization(robot)
    n_geo = int(geo.select(geo.default_for(task)).sum())
    n_el = len(compliance_labels(robot, mode))
    m = 3 if task == "position" else 6
    if n_measurements is not None and n_measurements * m < n_geo + n_el:
        return None
    return {"params": [*geo.default_for(task), ELASTIC], "mode": mode, "n_params": n_el}


# --- identifiability ----------------------------------------------------------------------------

def _combination_text(coefs: dict[str, float]) -> str:
    out = ""
    for i, (label, c) in enumerate(coefs.items()):
        sign = "-" if c < 0 else ("+" if i else "")
        mag = abs(c)
        term = label if abs(mag - 1.0) < 1e-6 else f"{mag:.4g}*{label}"
        out += (f" {sign} " if i else sign) + term
    return out


def combination_basis(combos: Sequence[dict], labels: Sequence[str]) -> np.ndarray:
    """``(p, k)``: an orthonormal basis (raw parameter units) of the span of the named combinations ``combos``
    (:func:`null_combinations`' records) over the parameters ``labels``."""
    N = np.array([[c.get("coefficients", {}).get(lab, 0.0) for lab in labels] for c in combos], dtype=float)
    return np.linalg.qr(N.T)[0]


def null_combinations(null: np.ndarray, labels: Sequence[str], tol: float = 1e-6) -> list[dict]:
    """Name a null-space basis ``null: (k, p)`` (raw parameter units) as sparse combinations.

    The basis is brought to reduced row-echelon form on pivot columns chosen by QR with column
    pivoting, so each combination has one pivot parameter with coefficient 1 and no other pivot:
    a deterministic, readable basis of the same space.
    """
    from scipy.linalg import qr

    if null.shape[0] == 0:
        return []
    _, R, piv = qr(null, mode="economic", pivoting=True)
    k = null.shape[0]
    basis = np.linalg.solve(R[:, :k], R)  # rows: [I, R1^-1 R2] in pivoted order
    rows = np.zeros_like(null)
    rows[:, piv] = basis
    out = []
    for row in rows:
        idx = [j for j in np.argsort(-np.abs(row), kind="stable") if abs(row[j]) > tol]
        idx.sort()
        coefs = {labels[j]: round(float(row[j]), 12) for j in idx}
        # sign convention: first coefficient positive
        first = next(iter(coefs.values()))
        if first < 0:
            coefs = {kk: -v for kk, v in coefs.items()}
        out.append({"combination": _combination_text(coefs), "coefficients": coefs})
    return out


def identifiability(J: np.ndarray, labels: Sequence[str], rcond: float, max_rank: int | None = None) -> dict:
    """Rank, condition numbers and null space of the identification Jacobian ``J: (N m, p)``.

    Columns are scaled to unit norm first, so the numbers do not depend on units (metres vs
    radians); a column of zeros (a parameter with no effect at all) is unidentifiable on its own.
    ``max_rank`` caps the rank (the directions beyond it count as null): the fit's subspace.
    """
    norms = np.linalg.norm(J, axis=0)
    scale = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 1.0)
    # Vt must be p x p (the null space): the thin SVD gives it when there are at least as many rows as columns,
    # and the full one then also forms U, (N m) x (N m): 7.2 GB and 460 s at N = 1e4 of a 6-axis arm.
    _, s, Vt = np.linalg.svd(J * scale, full_matrices=J.shape[0] < J.shape[1])
    s_full = np.zeros(J.shape[1])
    s_full[:s.size] = s
    s_max = s_full[0] if s_full.size else 0.0
    rank = int(np.sum(s_full > rcond * s_max)) if s_max > 0 else 0
    if max_rank is not None:
        rank = min(rank, int(max_rank))
    null = (Vt[rank:] * scale)  # directions in raw parameter units
    null = null / np.linalg.norm(null, axis=1, keepdims=True) if null.size else null
    s_min = s_full[-1]
    finite = lambda v: float(v) if np.isfinite(v) else None  # noqa: E731  (JSON has no inf)
    return {
        "n_params": int(J.shape[1]), "rank": rank,
        "condition_number": finite(s_max / s_min) if s_min > 0 else None,
        "condition_number_identified": finite(s_max / s_full[rank - 1]) if rank else None,
        "singular_values": s_full.tolist(), "rcond": float(rcond),
        "unidentifiable": null_combinations(null, list(labels)),
        "_scale": scale, "_V": Vt.T,
    }


def _last(f: Callable[[np.ndarray], np.ndarray]) -> Callable[[np.ndarray], np.ndarray]:
    """``f`` remembering its last argument and value: the fit asks for the Jacobian at the solution three times."""
    memo: list = [None, None]

    def g(p):
        if memo[0] is None or not np.array_equal(memo[0], p):
            memo[0] = memo[1] = None  # not held while f forms the next (XLA's temporaries are the fit's peak)
            memo[0], memo[1] = np.array(p, copy=True), f(p)
        return memo[1]
    return g


_LM_STOPS = {0: "stopped at its evaluation limit", 1: "converged: the gradient vanished",
             2: "converged: the residual stopped falling", 3: "converged: the parameters stopped moving",
             4: "converged: the residual stopped falling and the parameters stopped moving"}


def _lm_outcome(rep: dict) -> str:
    """The Levenberg-Marquardt outcome in words (SciPy's status), not SciPy's message about ``ftol``."""
    status = rep.get("status")
    said = _LM_STOPS.get(status, rep.get("message", ""))
    return f"Levenberg-Marquardt {said} ({rep.get('nfev', '?')} evaluations)"


def undetermined_move(dp: np.ndarray, info: dict) -> np.ndarray:
    """The part of a correction ``dp: (p,)`` along the directions :func:`identifiability` ``info`` leaves
    undetermined: ``N a`` with ``a = argmin |dp - N a|`` (raw units), ``N`` the null directions. The rest,
    ``dp - N a``, predicts the same measurements to first order with the smallest undetermined part."""
    rank = info["rank"]
    if rank >= dp.size:
        return np.zeros_like(dp)
    N = info["_V"][:, rank:] * info["_scale"][:, None]
    return N @ np.linalg.lstsq(N, dp, rcond=None)[0]


# --- the estimator ------------------------------------------------------------------------------

# ParametricCalibrator._settle: the groups that place the measured frames (settled back to their alignment, not
# to the nominal), the smallest move worth a refit (m or rad), the residual RMS a settled fit may add, and the
# rounds (each refit moves a little along the directions it turns).
FRAME_GROUPS = ("base", "tool", "tool_rpy", "tip_rpy")
SETTLE_MIN = 1e-6
SETTLE_NFEV = 20  # the refit starts next to a solution: a few steps (the main LM took 13 to 49)
SETTLE_FLOOR = 1e-12  # metres per residual entry: below it, a change of the sum of squares is rounding
SETTLE_RMS = 0.01
SETTLE_ROUNDS = 3
UNDETERMINED_REPORTED = SETTLE_MIN

class ParametricCalibrator(Calibrator):
    """Geometric parameter identification by Levenberg-Marquardt (``scipy.optimize.least_squares``).

    Parameters
    ----------
    robot : nominal model (``PlanarChain``, ``DHChain`` or ``URDFChain``).
    params : which parameters to identify: group names and/or labels. ``PlanarChain``: groups
        ``lengths``, ``offsets`` (labels ``lengths[i]``, 0-based joint index), ``base`` (``base.x``,
        ``base.y``, ``base.angle``); default lengths, offsets, base.x, base.y (the base angle duplicates
        offsets[0]). ``DHChain``: ``a``, ``alpha``, ``d``, ``theta``, ``base`` (``base.tx..tz``,
        ``base.rx..rz``: a world-frame motion composed with the nominal base), ``tool``
        (``tool.x..z``); default all. ``URDFChain``: ``base``, ``tool`` as for DH, ``offsets``, ``xyz``,
        ``rpy`` (joint origins); default all. With ``base`` or ``tool`` selected, the fit starts from their
        closed-form alignment (``calibrators.frames``), so measurements may come in any sensor frame;
        ``sensor_from_base_`` is the identified motion and ``predict_in(q, "base")`` predicts in the robot's.
    rcond : singular values of the column-scaled Jacobian below ``rcond * s_max`` count as zero.
    tol : ``ftol = xtol = gtol`` of the LM solver; ``max_nfev``: its evaluation limit.
    gravity, payload, elastic_mode, deflection_steps : the elastic stage's (``compliance``, ``lateral``,
        ``anisotropic`` in ``params``): gravity in the base frame, the payload ``(mass, cx, cy, cz)``, ``masses`` or
        ``lumped``, and the fixed-point steps of the deflection (``robots.gravity.DEFLECTION_STEPS``; model files
        saved before the option hold 1).

    Attributes after ``fit``: ``robot_`` (the identified model, same class), ``params_``
    (label -> identified value; for a DH base, the correction), ``std_`` (label -> standard
    deviation, ``inf`` if not estimable), ``identifiability_``, ``delta_`` (the full correction);
    ``report_["outliers"]``: measurements with improbable leave-one-out residuals (``calibrators.outliers``).
    """

    method = "parametric"

    supports_pose = True

    def __init__(self, robot, params: Sequence[str] | None = None, *, rcond: float = 1e-9, tol: float = 1e-15,
                 max_nfev: int = 200, task: str = "position", orientation_scale: float = 0.1, gravity=None,
                 payload=None, elastic_mode: str | None = None, deflection_steps: int | None = None):
        self.robot = robot
        self.task, self.orientation_scale = task, orientation_scale
        self._check_task()
        self.params = None if params is None else _param_names(params)
        self.rcond = number("rcond", rcond)
        self.tol = number("tol", tol)
        self.max_nfev = number("max_nfev", max_nfev, low=1, inclusive=True, integer=True)
        self.gravity = None if gravity is None else vector("gravity", gravity)
        self.payload = None if payload is None else vector("payload", payload)
        self.elastic_mode = elastic_mode
        self.deflection_steps = number("deflection_steps", DEFLECTION_STEPS if deflection_steps is None else
                                       deflection_steps, low=1, inclusive=True, high=20, integer=True)
        if _wants_anisotropy(self.params) and not _asks(self.params, LATERAL):
            raise ValueError(f"params {ANISOTROPIC!r} (the bending's anisotropy) needs {LATERAL!r} too (its isotropic "
                             f"part): e.g. default,compliance,lateral,anisotropic")
        self.model0 = self._elastic_model() if wants_elastic(self.params) else robot
        if self.model0 is robot and (gravity is not None or payload is not None or elastic_mode is not None
                                     or deflection_steps is not None):
            raise ValueError("gravity, payload, elastic_mode and deflection_steps set the elastic stage: add "
                             "'compliance' to params")
        self.parameterization = parameterization(self.model0)
        sel = self.params if self.params is not None else self.parameterization.default_for(self.task)
        if "default" in sel and "default" not in self.parameterization.labels:  # the default, and more
            sel = [*self.parameterization.default_for(self.task), *(p for p in sel if p != "default")]
        self.mask = self.parameterization.select(sel)
        if not self.rcond < 1:
            raise ValueError(f"rcond must be in (0, 1), got {rcond!r}")
        if self.tol < np.finfo(float).eps:
            raise ValueError(f"tol must be at least machine epsilon ({np.finfo(float).eps:.2e}), got {tol!r}")

    def _elastic_model(self):
        """The nominal model with the elastic stage (``params`` holds ``compliance``), its compliances zero: an
        :class:`ElasticChain`, or markers on one (``robots.gravity.elastic``)."""
        mode = self.elastic_mode or elastic_mode(self.robot, self.payload)
        if mode is None:
            what = (f"a tree measured at {where_points(self.robot)} has none yet: the gravity torques of a tree's "
                    "shared joints are not modelled; calibrate without compliance (the kernel stage learns what "
                    "elasticity leaves)" if point_links(self.robot) else f"{type(self.robot).__name__} has no "
                    "elastic stage")
            asked = [p for p in (ELASTIC, LATERAL) if _asks(self.params, p)] or [ELASTIC]
            raise ValueError(f"params {', '.join(map(repr, asked))} (the elastic stage: joint compliance, link "
                             f"bending under gravity) needs a DH or URDF chain; {what}")
        return elastic(self.robot, mode, GRAVITY if self.gravity is None else self.gravity, self.payload,
                       lateral=_asks(self.params, LATERAL), anisotropic=_wants_anisotropy(self.params),
                       steps=self.deflection_steps)

    @property
    def elastic_(self) -> bool:
        """Whether the model has the elastic stage (``compliance`` in ``params``)."""
        return elastic_part(self.model0) is not None

    def get_config(self) -> dict:
        cfg = {"params": self.params, "rcond": self.rcond, "tol": self.tol, "max_nfev": self.max_nfev,
               "task": self.task, "orientation_scale": self.orientation_scale}
        if self.elastic_:  # written only with the elastic stage: other configs stay as they were
            cfg.update(gravity=self.gravity, payload=self.payload, elastic_mode=self.model0.mode,
                       deflection_steps=self.deflection_steps)
        return cfg

    @property
    def selected(self) -> tuple[str, ...]:
        return tuple(lab for lab, m in zip(self.parameterization.labels, self.mask) if m)

    # --- fitting ----------------------------------------------------------------------------
    def fit(self, q, y, sample_weight=None, init=None, whiten=None, settle: bool = True) -> "ParametricCalibrator":
        """Least squares ``min sum_i w_i |k(q_i; p) - y_i|^2`` over the selected parameters.

        ``sample_weight: (N,)`` (default 1): non-negative; a zero weight leaves a measurement out while
        keeping the array shapes, so repeated fits on subsets (cross-validation folds) reuse one compiled
        residual and Jacobian. ``init``: a start for the correction (a previous fit's ``delta_``, one
        value per label) instead of the closed-form frame alignment; refits on folds start from the fit
        on all the data.

        ``whiten: (N m, N m)``: the lower Cholesky factor ``L`` of a covariance ``C = L L^T`` of the
        residual, rows ordered like it (measurement, then coordinate); the fit is then generalized least
        squares, ``min r^T C^-1 r`` (:func:`diffeocal.calibrators.hybrid.generalized` says why), and
        ``sample_weight`` must be left out (weights belong in ``C``). ``residual_sigma`` is then the
        RMS of the whitened residual ``L^-1 r`` (unitless, about 1 where ``C`` is right) and ``std_`` the GLS
        standard errors scaled by it; the training errors and the outlier flags stay per measurement, in metres.

        ``settle=False`` leaves out the settling of the undetermined combinations (:meth:`_settle`): for refits
        whose predictions alone count (cross-validation folds), which it does not change."""
        t0 = time.perf_counter()
        q = self._check_q(q)
        y_user = self._check_y(y, rows=q.shape[0])
        self._check_units(q, y_user)
        y = self._to_points(y_user)
        space = self.task_space
        m = self.tangent_dim
        n_sel = int(self.mask.sum())
        w = self._check_weights(sample_weight, q.shape[0])
        used = w > 0
        n_used = int(used.sum())
        if n_used * m < n_sel:
            raise ValueError(f"{n_used} measurements give {n_used * m} equations for {n_sel} parameters: "
                             f"measure more configurations or identify fewer parameters")
        param, robot0, sel = self.parameterization, self.model0, np.flatnonzero(self.mask)
        n_all = len(param.labels)
        st, qj, yj = param.structure, jnp.asarray(q), jnp.asarray(y)

        def full(p):
            dp = np.zeros(n_all)
            dp[sel] = p
            return jnp.asarray(dp)

        if whiten is None and np.all(w == 1.0):
            whitened = lambda r: r  # noqa: E731  (a copy of a 3e5 x 45 Jacobian per LM step otherwise)
        elif whiten is None:
            sw = np.repeat(np.sqrt(w), m)  # residual rows are ordered (i, coordinate)
            whitened = lambda r: sw.reshape((-1,) + (1,) * (r.ndim - 1)) * r  # noqa: E731
        else:
            if sample_weight is not None:
                raise ValueError("give sample_weight or whiten, not both: weights belong in the covariance")
            L = np.asarray(whiten, dtype=np.float64)
            if (L.shape != (q.shape[0] * m,) * 2 or not np.all(np.isfinite(L)) or np.any(np.diag(L) <= 0)
                    or np.any(np.triu(L, 1))):
                raise ValueError(f"whiten must be a lower Cholesky factor of shape {(q.shape[0] * m,) * 2} "
                                 f"(lower triangular, positive finite diagonal), got shape {L.shape}")
            whitened = lambda r: solve_triangular(L, r, lower=True)  # noqa: E731
        raw_res = _last(lambda p: np.asarray(_residual_jit(st, space, robot0, full(p), qj, yj)))
        live = self._live_columns(qj[used])
        # The Jacobian comes for every parameter; the LM steps take the selected live columns by a product with
        # the basis (Bf below), not a copy of the selected columns of a (N m, p) matrix at each step.
        full_jac = _last(lambda p: np.asarray(_jacobian_jit(st, space, robot0, full(p), qj, yj)))
        raw_jac = lambda p: full_jac(p)[:, sel] * live  # noqa: E731
        res_fn = lambda p: whitened(raw_res(p))  # noqa: E731
        jac_fn = lambda p: whitened(raw_jac(p))  # noqa: E731
        # Sensor frame and marker offset start from their closed-form alignment (calibrators.frames):
        # LM from zero would not find a sensor turned far from the robot's axes.
        start = frame_initial_guess(self.robot, self.selected, param.nominal[sel], q, y_user[:, :robot0.dim], w,
                                    orientations=y[:, 3:].reshape(-1, 3, 3) if self.task == "pose" else None)
        if init is None:
            p = start
            info = identifiability(jac_fn(p), self.selected, self.rcond)
        else:
            init = np.asarray(init, dtype=np.float64)
            if init.shape != (n_all,) or not np.all(np.isfinite(init)):
                raise ValueError(f"init must be {n_all} finite corrections (a fit's delta_), got shape {init.shape}")
            p = init[sel].copy()
            # A refit from a fitted geometry (GLS, a re-identification, a fold) judges against the nominal's
            # subspace too: at the fitted start the parallel axes' offsets look determined already (see below).
            info = self._gained(identifiability(jac_fn(p), self.selected, self.rcond),
                                identifiability(jac_fn(start), self.selected, self.rcond)["rank"], jac_fn(p))
        nfev, message, status = 0, "", 0
        # LM in the identifiable subspace at the start, redone at the solution if the rank changed on the way. A
        # direction null at the start is added only if the solution determines it well (``_gained``): the fit's
        # own small deviations make some barely determined (the UR5e's parallel axes: d2..d4 at 1e-7 of the
        # largest singular value once alpha moved by a milliradian), and fitted along, they ran to
        # d = 48.9, -215.7, 167.0 m with the same held-out error (80 noisy postures). Others are real: an elastic
        # stage's compliances, null while nothing deflects.
        from scipy.optimize import least_squares  # here: 0.2 s of every command's start-up otherwise

        def solve(p0, info, max_nfev=None):
            """LM on ``z`` with ``dp = p0 + B z``, ``B`` the identified directions of ``info``."""
            B = info["_V"][:, :info["rank"]] * info["_scale"][:, None]
            Bf = np.zeros((n_all, B.shape[1]))  # jac_fn(p) @ B = full_jac(p) @ Bf, weighted
            Bf[sel] = live[:, None] * B
            sol = least_squares(lambda z: res_fn(p0 + B @ z), np.zeros(B.shape[1]),
                                jac=lambda z: whitened(full_jac(p0 + B @ z) @ Bf), method="lm", ftol=self.tol,
                                xtol=self.tol, gtol=self.tol, max_nfev=max_nfev or self.max_nfev)
            return p0 + B @ sol.x, sol

        for rounds in range(1, 4):
            if info["rank"] == 0:
                raise ValueError("none of the selected parameters changes the predicted positions")
            p, sol = solve(p.copy(), info)
            nfev += int(sol.nfev)
            message, status = sol.message, int(sol.status)
            rank_before = info["rank"]
            info = self._gained(identifiability(jac_fn(p), self.selected, self.rcond), rank_before, jac_fn(p))
            if info["rank"] == rank_before:
                break
        frame = np.isin(np.asarray(self.selected), [lab for name, labs in param.groups if name in FRAME_GROUPS
                                                     for lab in labs])
        ref = np.where(frame, start, 0.0)
        settles, refused = 0, None
        if settle:
            r_lm = res_fn(p)
            ssr, k = float(r_lm @ r_lm), n_sel - info["rank"]
            dof_lm = n_used * m - info["rank"]
            # What settling may cost the fit, against the LM's solution (not round by round): 1% of the residual
            # RMS, and no more than chance would give the k directions moved (4 k s^2; at N = 1e4 the relative
            # bound alone would let a weakly determined direction move by 24 standard errors), above rounding.
            allowed = max(min((1.0 + SETTLE_RMS) ** 2 - 1.0, 4.0 * max(k, 1) / max(dof_lm, 1)) * ssr,
                          r_lm.size * SETTLE_FLOOR**2)
            for settles in range(SETTLE_ROUNDS + 1):
                if settles == SETTLE_ROUNDS:
                    break
                settled, spent, refused = self._settle(p, info, solve, res_fn, jac_fn, ref, ssr + allowed)
                nfev += spent
                if settled is None:
                    break
                p, info = settled
        r = res_fn(p)
        dof = n_used * m - info["rank"]
        s2 = float(r @ r) / dof if dof > 0 else float("nan")
        loose = undetermined_move(p - ref, info)
        # What the data left undetermined and the fit could not settle (export warns about it), m or rad.
        info["undetermined"] = {self.selected[i]: float(loose[i]) for i in np.argsort(-np.abs(loose))
                                if abs(loose[i]) > UNDETERMINED_REPORTED}
        rank, scale, V = info.pop("rank"), info.pop("_scale"), info.pop("_V")
        info["rank"] = rank
        sv = np.asarray(info["singular_values"])
        # Estimable parameters: unit vectors orthogonal to the null space (in scaled coordinates).
        nullness = np.linalg.norm(V[:, rank:], axis=1) if rank < n_sel else np.zeros(n_sel)
        cov_half = V[:, :rank] * scale[:, None] / sv[:rank]
        var = s2 * np.sum(cov_half**2, axis=1)
        std = np.where(nullness > 1e-6, np.inf, np.sqrt(var))
        info["non_estimable"] = [lab for lab, nl in zip(self.selected, nullness) if nl > 1e-6]
        delta, std_all = np.zeros(n_all), np.zeros(n_all)
        delta[sel], std_all[sel] = p, std
        self._set_state(delta, std_all)
        # The parameters' covariance s^2 D V_r S_r^-2 V_r^T D (zero along the unidentifiable directions, which
        # change no prediction), propagated to predictions by J_p Cov J_p^T (docs/method.md section 15).
        cov = s2 * cov_half @ cov_half.T if dof > 0 else None
        rows = np.repeat(used, m)
        J = jac_fn(p)
        if whiten is not None:  # training errors and leave-one-out flags in metres, per measurement
            r, J = raw_res(p), raw_jac(p)
        # (poses: the position's error in metres, not mixed with the scaled rotation)
        err = error_norms(r[rows].reshape(n_used, m)[:, :self._error_dims], 0.0,
                          n_points(robot0) if self.task != "pose" else 1)
        if cov is None:
            self.uncertainty_ = None
        else:
            # A new measurement's noise: s^2 per coordinate (with a covariance given, the whitened s^2 is
            # unitless and the training residual's RMS per coordinate stands in).
            noise = s2 if whiten is None else float(np.mean(r[rows] ** 2))
            Jm = raw_jac(p).reshape(q.shape[0], m, n_sel)[used]
            Jp = Jm[:, :robot0.dim]
            ref = float(np.percentile(np.sqrt(np.maximum(np.sum((Jp @ cov) * Jp, axis=(1, 2)), 0.0)),
                                      REFERENCE_PERCENTILE))
            self.uncertainty_ = {"covariance": cov, "noise_variance": noise, "reference_std": ref}
        e = leave_one_out(J[rows], r[rows], m, rank)
        k = n_points(robot0) if self.task != "pose" else 1
        if k > 1:
            # Several markers on one link move together: their residuals are nearly one 3-D error, not 3 P
            # independent coordinates, so each posture is judged by its RMS over the points, as a 3-D error.
            e_rms = error_norms(e, 0.0, k)
            outliers = {**flag(e_rms, 3), "loo_error": json_norms(e_rms)}
        else:
            outliers = outlier_report(e, m)
        if self.task == "pose":  # the two parts of each held-out residual, in metres and radians
            outliers["loo_position"] = json_norms(np.linalg.norm(e[:, :3], axis=1))
            outliers["loo_orientation"] = json_norms(np.linalg.norm(e[:, 3:], axis=1) / self.orientation_scale)
        if n_used < q.shape[0]:  # indices of the measurements as given
            outliers["outliers"] = [int(i) for i in np.flatnonzero(used)[outliers["outliers"]]]
        self.report_ = {
            "selected": list(self.selected), "identifiability": info, "nfev": nfev, "rounds": rounds,
            "settled": settles, **({"settle_refused": refused} if refused else {}),
            "status": status, "message": message, "residual_sigma": float(np.sqrt(s2)) if dof > 0 else None,
            "train_rms": float(np.sqrt(np.mean(err**2))), "train_max": float(err.max()),
            "outliers": outliers, "generalized": whiten is not None,
        }
        if self.elastic_:
            self.report_["elastic"] = self._elastic_report(info, J)
        self.fit_seconds_ = time.perf_counter() - t0
        self.report_["fit_seconds"] = self.fit_seconds_
        self.fitted_ = True
        return self

    def _settle(self, p, info, solve, res_fn, jac_fn, ref, ssr_max: float):
        """``((p, info) or None, evaluations, why refused or None)``: the correction ``p`` with its part along the
        combinations ``info`` leaves undetermined taken back to ``ref`` and refitted; None where there is none,
        or where the refit's sum of squares exceeds ``ssr_max``.

        The LM moves only in the identified directions at its start, yet those turn as the geometry moves: a
        UR5e's tool point aligned 1 mm off the flange axis makes its last twist weakly visible, and the fit
        turned it by 4.6 deg for 1e-5 of its residual (200 noisy postures), a value the data did not determine
        and an exported model then carries. The undetermined part is :func:`undetermined_move` (the
        minimum-norm one, m and rad alike, from ``ref``: the nominal geometry, the frames where their alignment
        put them); the refit is a short LM (``SETTLE_NFEV``) in the identified directions, whose rank it keeps."""
        rank = info["rank"]
        move = undetermined_move(p - ref, info)
        if np.max(np.abs(move), initial=0.0) < SETTLE_MIN:
            return None, 0, None
        p_set = p - move
        start = identifiability(jac_fn(p_set), self.selected, self.rcond, max_rank=rank)
        p_set, sol = solve(p_set, start, SETTLE_NFEV)
        r1 = res_fn(p_set)
        if float(r1 @ r1) > ssr_max:
            return None, int(sol.nfev), "the refit at the settled geometry lost fit"
        J = jac_fn(p_set)
        return (p_set, identifiability(J, self.selected, self.rcond, max_rank=rank)), int(sol.nfev), None

    def _gained(self, info: dict, rank_before: int, J: np.ndarray) -> dict:
        """``info`` (:func:`identifiability` at a new point) with the directions gained beyond ``rank_before`` kept
        only where determined to ``sqrt(rcond)`` of the largest singular value (a direction lost is lost). With the
        elastic groups selected every gained direction stays: their noise-free recovery needs the weak ones (the
        lateral compliances of a 4-joint arm sit below that bound)."""
        if info["rank"] <= rank_before or any(lab.startswith(("compliance", "lateral")) for lab in self.selected):
            return info
        sv = np.asarray(info["singular_values"])
        well = int(np.sum(sv > np.sqrt(self.rcond) * sv[0])) if sv.size and sv[0] > 0 else 0
        cap = max(rank_before, min(info["rank"], well))
        return info if cap == info["rank"] else identifiability(J, self.selected, self.rcond, max_rank=cap)

    def _live_columns(self, q) -> np.ndarray:
        """1 per selected parameter, 0 for an elastic coefficient that moves no joint on the nominal model at any of
        the postures ``q`` (a joint whose axis is along gravity, or that carries all its mass on its axis: its
        torque is zero, and after a geometric correction a round-off of it would look identifiable once the
        Jacobian's columns are scaled to unit norm). Its column is zeroed: the SVD reports it unidentifiable."""
        live = np.ones(int(self.mask.sum()))
        if not self.elastic_:
            return live
        blocks = [(_deflection_jacobian, compliance_labels(self.robot, self.model0.mode))]  # linear in them
        if self.model0.lateral:
            blocks.append((_tilt_jacobian, bend_labels(elastic_part(self.model0))))
        for jacobian, labels in blocks:
            J = np.asarray(jacobian(elastic_part(self.model0), q))
            norms = np.sqrt(np.sum(J**2, axis=(0, 1)))
            dead = norms <= DEAD_TORQUE * norms.max()
            for lab, d in zip(labels, dead):
                if d and lab in self.selected:
                    live[self.selected.index(lab)] = 0.0
        return live

    def _elastic_report(self, info: dict, J: np.ndarray) -> dict:
        """The elastic stage: its mode, gravity and payload, which of its selected coefficients the data identify
        one by one (``estimable``) and which not (each on a null combination of the identification Jacobian), and
        ``rank``: how many independent combinations of them the data identify (the rank of their columns,
        scaled, at the fit's ``rcond``; lumped products are mostly identifiable only in combinations)."""
        labels = set(compliance_labels(self.robot, self.model0.mode))
        if self.model0.lateral:
            labels |= set(bend_labels(elastic_part(self.model0)))
        chosen = [lab for lab in self.selected if lab in labels]
        bad = set(info.get("non_estimable") or ())
        cols = np.asarray(J)[:, [self.selected.index(lab) for lab in chosen]]
        norms = np.linalg.norm(cols, axis=0)
        s = np.linalg.svd(cols[:, norms > 0] / norms[norms > 0], compute_uv=False) if np.any(norms > 0) else np.zeros(1)
        return {"mode": self.model0.mode, "gravity": np.asarray(self.model0.gravity).tolist(),
                "payload": np.asarray(self.model0.payload).tolist(),
                "estimable": [lab for lab in chosen if lab not in bad],
                "non_estimable": [lab for lab in chosen if lab in bad],
                "rank": int(np.sum(s > self.rcond * s.max())) if s.max() > 0 else 0}

    def _set_state(self, delta: np.ndarray, std: np.ndarray):
        """Fitted state from the full correction ``delta`` and deviations ``std`` (one per label)."""
        self.delta_ = np.asarray(delta, dtype=np.float64)
        self.std_all_ = np.asarray(std, dtype=np.float64)
        self.robot_ = _model_jit(self.parameterization.structure, self.model0, jnp.asarray(self.delta_))
        values = self.parameterization.nominal + self.delta_
        chosen = [(i, lab) for i, lab in enumerate(self.parameterization.labels) if self.mask[i]]
        self.params_ = {lab: float(values[i]) for i, lab in chosen}
        self.std_ = {lab: float(self.std_all_[i]) for i, lab in chosen}

    @property
    def sensor_from_base_(self) -> np.ndarray:
        """The identified sensor-from-base motion ``(4, 4)`` (identity when the base was not identified)."""
        self._check_fitted()
        return sensor_from_base(self.robot, self.robot_)

    @property
    def has_sensor_frame(self) -> bool:
        return is_spatial(self.robot) and any(lab.startswith("base.") for lab in self.selected)

    def summary(self):
        """The frames, the other identified parameters, the leave-one-out flags and the solver's message."""
        from diffeocal.calibrators.summary import Frames, Outliers, Parameters

        base = super().summary()
        rep, sel = self.report_ or {}, self.selected
        frames = None
        if self.has_sensor_frame:
            field = next((f for f, lab in (("tool_rpy", "tool.roll"), ("tip_rpy", "tip.roll")) if lab in sel), None)
            points = set(point_labels(self.robot))  # several markers: their coordinates are the frames' tool
            tool = any(lab.startswith("tool.") or lab in points for lab in sel)
            where = self.robot_.points if points else self.robot_.tool
            frames = Frames(self.sensor_from_base_, np.asarray(where, dtype=float) if tool else None,
                            getattr(self.robot, "tip_link", None) or "the last link",
                            np.asarray(getattr(self.robot_, field), dtype=float) if field else None, field,
                            point_links(self.robot))
        labels = [k for k in self.params_ if not k.startswith(("base.", "tool.", "tip."))
                  and k not in point_labels(self.robot)]
        parameters = None
        if labels:
            info, gls = rep.get("identifiability", {}), rep.get("generalized_check") or {}
            ratio = (gls["loo_generalized"] / max(gls["loo_least_squares"], 1e-300) if "loo_generalized" in gls
                     else None)
            parameters = Parameters({k: self.params_[k] for k in labels}, {k: self.std_[k] for k in labels},
                                    tuple(info.get("non_estimable") or ()), len(info.get("unidentifiable") or ()),
                                    gls.get("kept") if ratio is not None else None, ratio,
                                    label_joints(self.robot, labels))
        flags, outliers = rep.get("outliers") or {}, None
        bad = tuple(int(i) for i in flags.get("outliers") or ())  # core.robust.flag: over its floor only
        if bad:
            outliers = Outliers(bad, float(flags["threshold"]))
        return dataclasses.replace(base, frames=frames, parameters=parameters, outliers=outliers,
                                   solver=(None, _lm_outcome(rep)) if rep.get("message") else None)

    @property
    def identifiability_(self) -> dict:
        self._check_fitted()
        return self.report_["identifiability"]

    def report_dict(self) -> dict:
        rep = dict(getattr(self, "report_", {}))
        # JSON has no inf: a non-estimable parameter's deviation is written as null.
        rep["params"] = dict(self.params_)
        rep["std"] = {k: (v if np.isfinite(v) else None) for k, v in self.std_.items()}
        return rep

    def _state(self) -> dict:
        out = {"delta": self.delta_, "std": np.where(np.isfinite(self.std_all_), self.std_all_, -1.0)}
        u = getattr(self, "uncertainty_", None)
        if u is not None:
            out.update(covariance=u["covariance"], uncertainty=np.array([u["noise_variance"], u["reference_std"]]))
        return out

    # --- predictive uncertainty (docs/method.md section 15) ---------------------------------
    def parameter_jacobian(self, q, frame: str = "sensor") -> np.ndarray:
        """``(M, m, p)``: the derivative of the prediction (tangent coordinates) in the selected parameters at
        the identified values. ``frame="base"``: of ``S^-1 y`` in the sensor frame's axes, zero in the sensor
        frame's own parameters (``base.*``: ``S^-1 y`` is the robot's chain alone, ``S`` their motion)."""
        q = self._check_q(q)
        space, st = self.task_space, self.parameterization.structure
        qj = jnp.asarray(q)
        z = _points(space, self.robot_, qj)  # the residual's Jacobian at its own prediction: d minus = I
        J = np.asarray(_jacobian_jit(st, space, self.model0, jnp.asarray(self.delta_), qj, z))
        J = J.reshape(q.shape[0], self.tangent_dim, -1)[:, :, self.mask]
        if frame == "base":
            J[:, :, [lab.startswith("base.") for lab in self.selected]] = 0.0
        elif frame != "sensor":
            raise ValueError(f"frame must be 'sensor' or 'base', got {frame!r}")
        return J

    def undetermined_motion(self, q, frame: str = "base") -> np.ndarray:
        """``(M,)``: how far the predicted position moves (m; the RMS over the measured points) per unit error
        (1 m or 1 rad) of the nominal model along a combination of parameters that the measurements did not
        determine and that involves the sensor frame, the largest over such combinations (the report's
        ``identifiability.unidentifiable``, each with one parameter of coefficient 1: an error of 1 mm in the
        first joint's ``d`` moves the base frame's predictions 1 mm). They predict the measurements alike, so
        they do not move predictions in the sensor frame; in the robot's ``base`` frame (``S^-1 y``) the split
        of the sensor frame against the first joints moves them, which :meth:`predict_std_in` cannot count.
        Zeros without a sensor frame."""
        q = self._check_q(q)
        combos = [c for c in (self.report_.get("identifiability") or {}).get("unidentifiable") or []
                  if any(lab.startswith("base.") for lab in c.get("coefficients", {}))]
        if not (combos and self.has_sensor_frame):
            return np.zeros(q.shape[0])
        labels = list(self.selected)
        N = np.array([[c["coefficients"].get(lab, 0.0) for lab in labels] for c in combos], dtype=float)
        h = self.parameter_jacobian(q, frame)[:, :self.robot.dim]  # the position rows (every marker's)
        return np.linalg.norm(h @ N.T, axis=1).max(axis=1) / np.sqrt(n_points(self.robot))

    def _uncertainty(self) -> dict:
        return self._stored_uncertainty("parameter covariance", "it had no residual degrees of freedom")

    def _tangent_covariance(self, q, frame: str = "sensor") -> np.ndarray:
        cov = self._uncertainty()["covariance"]
        h = self.parameter_jacobian(q, frame)
        return np.einsum("iap,pr,ibr->iab", h, cov, h)

    def _noise_variance(self):
        return self._uncertainty()["noise_variance"]

    def _reference_std(self) -> float:
        return self._uncertainty()["reference_std"]

    @classmethod
    def _restore(cls, robot, config, report, arrays):
        if "elastic_mode" in config:  # an elastic stage saved before deflection_steps: the one-step model
            config = {"deflection_steps": 1, **config}
        est = cls(robot, **config)
        delta, std = arrays["delta"], arrays["std"]
        n = len(est.parameterization.labels)
        # Files written before the measured frame's orientation was a parameter (DH tool_rpy, URDF tip_rpy, the
        # last group) lack its 3 entries: it was not identified, so its correction is zero.
        if delta.shape == (n - 3,) and std.shape == (n - 3,) and est.parameterization.groups[-1][0] in (
                est.parameterization.pose_only):
            delta, std = np.concatenate([delta, np.zeros(3)]), np.concatenate([std, -np.ones(3)])
        if delta.shape != (n,) or std.shape != (n,):
            raise ValueError(f"arrays delta {delta.shape} and std {std.shape} do not match the "
                             f"{n} parameters of this robot")
        est._set_state(delta, np.where(std < 0, np.inf, std))
        cov, u = arrays.get("covariance"), arrays.get("uncertainty")
        k = int(est.mask.sum())
        est.uncertainty_ = None  # files written before the covariance was stored: no uncertainty
        if cov is not None and u is not None:
            if cov.shape != (k, k) or u.shape != (2,):
                raise ValueError(f"arrays covariance {cov.shape} and uncertainty {u.shape} do not match the {k} "
                                 f"selected parameters")
            est.uncertainty_ = {"covariance": cov, "noise_variance": float(u[0]), "reference_std": float(u[1])}
        est.report_ = {k: v for k, v in report.items() if k not in ("params", "std")}
        est.fitted_ = True
        return est

    # --- the identified model ---------------------------------------------------------------
    def predict(self, q, return_std: bool = False) -> np.ndarray:
        """``k(q; p0 + dp)``: (M, m); with ``return_std``, also ``predict_std(q)`` (``J_p Cov J_p^T``)."""
        self._check_fitted()
        y = self._from_points(_points(self.task_space, self.robot_, jnp.asarray(self._check_q(q))))
        return self._mean_std(y, q, return_std)

    def jacobian(self, q) -> np.ndarray:
        """``Dk(q; p0 + dp)``: (M, m, n)."""
        self._check_fitted()
        return self._tangent_jacobian(_dpoints(self.task_space, self.robot_, jnp.asarray(self._check_q(q))))
