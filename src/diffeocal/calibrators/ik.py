"""Position inverse kinematics by damped least squares, on any model that predicts and differentiates.

For a target ``y`` and the model's ``f(q)``, ``J = Df(q)``, each step is the Levenberg-Marquardt /
damped least-squares step of the residual ``r = y - f(q)``:

    ``dq = J^T (J J^T + mu s I)^-1 r``,   ``s = tr(J J^T) / m``,

the minimum-norm step for a redundant arm (``n > m``: a 6-axis arm reaching a 3-D point), damped near
singularities. ``mu`` adapts per target: divided by 10 after a step that lowers ``|r|``, multiplied by
10 (and the step retried) otherwise. Near the solution ``mu`` vanishes and the steps are Gauss-Newton,
so the iteration converges quadratically to ``|r| <= tol``. The same function serves the nominal model
(a numerical IK0) and every calibrated model (``Calibrator.ik``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from diffeocal.core.cbd import nominal


@dataclass(frozen=True)
class IKResult:
    """``q: (M, n)``, ``converged: (M,)`` (``|r| <= tol``), ``error: (M,)`` final ``|y - f(q)|``, iterations."""

    q: np.ndarray
    converged: np.ndarray
    error: np.ndarray
    iterations: int


def dls_ik(f: Callable[[np.ndarray], np.ndarray], df: Callable[[np.ndarray], np.ndarray], y, q0, *,
           tol: float = 1e-10, max_iter: int = 100, damping: float = 1e-3, lower=None, upper=None,
           minus: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None) -> IKResult:
    """Solve ``f(q_k) = y_k`` for each target ``y: (M, e)`` from ``q0: (M, n)``; ``f`` and ``df`` take
    batches (``(M, n) -> (M, e)`` and ``(M, m, n)``). ``damping`` is the initial ``mu``; ``lower`` /
    ``upper`` (``(n,)``, may be infinite) clip every step to the joint limits. ``minus(y, f)``: the
    residual ``(M, m)`` in the coordinates of ``df`` (default ``y - f``; full poses: the task space's
    difference, whose tangent coordinates ``df`` must use)."""
    y = np.atleast_2d(np.asarray(y, dtype=float))
    q = np.array(np.atleast_2d(q0), dtype=float)
    if q.shape[0] != y.shape[0]:
        raise ValueError(f"{y.shape[0]} targets but {q.shape[0]} starting configurations")
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(q))):
        raise ValueError("IK targets and starting configurations must be finite")
    n = q.shape[1]
    lo = np.full(n, -np.inf) if lower is None else np.asarray(lower, dtype=float)
    hi = np.full(n, np.inf) if upper is None else np.asarray(upper, dtype=float)
    q = np.clip(q, lo, hi)
    if minus is None:
        minus = np.subtract
    r = np.array(minus(y, f(q)))
    err = np.linalg.norm(r, axis=1)
    mu = np.full(y.shape[0], float(damping))
    it = 0
    for it in range(1, max_iter + 1):
        active = (err > tol) & (mu < 1e8)  # mu that large: no step lowers |r| (a limit or a local minimum)
        if not active.any():
            break
        # The whole batch every time, finished targets included: compiled models recompile for every new
        # batch size, which costs far more than the extra rows.
        J = df(q)
        JJ = J @ J.transpose(0, 2, 1)
        m = JJ.shape[1]
        scale = np.trace(JJ, axis1=1, axis2=2)[:, None, None] / m
        A = JJ + (mu[:, None, None] * np.maximum(scale, 1e-300)) * np.eye(m)
        dq = np.einsum("kmn,km->kn", J, np.linalg.solve(A, r[..., None])[..., 0])
        trial = np.where(active[:, None], np.clip(q + dq, lo, hi), q)
        r_t = np.asarray(minus(y, f(trial)))
        e_t = np.linalg.norm(r_t, axis=1)
        acc = active & (e_t < err)
        q[acc], r[acc], err[acc] = trial[acc], r_t[acc], e_t[acc]
        mu[acc] = np.maximum(mu[acc] / 10.0, 1e-15)
        mu[active & ~acc] *= 10.0
    return IKResult(q, err <= tol, err, it)


_fk = jax.jit(lambda robot, q: jax.vmap(robot.fk)(q))
_dfk = jax.jit(lambda robot, q: jax.vmap(jax.jacfwd(robot.fk))(q))


def nominal_ik(robot, y, q0=None, *, frame=None, **options) -> IKResult:
    """IK0, the nominal model's numerical inverse: :func:`dls_ik` on ``robot.fk`` from ``q0`` (default:
    :func:`start_configurations`). ``frame``: the sensor-from-base motion ``(4, 4)`` the targets are given
    in (default: the robot's base frame)."""
    y = np.atleast_2d(np.asarray(y, dtype=float))
    if frame is not None:
        S = np.asarray(frame, dtype=float)
        y = (y - S[:3, 3]) @ S[:3, :3]
    q0 = start_configurations(robot, y.shape[0]) if q0 is None else q0
    lower, upper = (np.asarray(getattr(robot, k), dtype=float) if hasattr(robot, k) else None
                    for k in ("lower", "upper"))
    options = {"lower": lower, "upper": upper, **options}
    return dls_ik(lambda q: np.asarray(_fk(robot, jnp.asarray(q))), lambda q: np.asarray(_dfk(robot, jnp.asarray(q))),
                  y, q0, **options)


_points = jax.jit(lambda space, robot, q: nominal(robot, q, space), static_argnums=0)
_minus = jax.jit(lambda space, a, b: space.minus(a, b), static_argnums=0)


def nominal_pose_ik(robot, z, space, q0=None, **options) -> IKResult:
    """IK0 for full poses: :func:`dls_ik` on the nominal task points ``z: (M, 12)`` (``core.taskspace.Poses``),
    from ``q0`` (default: the nominal position IK of the target positions)."""
    z = np.atleast_2d(np.asarray(z, dtype=float))
    q0 = nominal_ik(robot, z[:, :3]).q if q0 is None else q0
    lower, upper = (np.asarray(getattr(robot, k), dtype=float) if hasattr(robot, k) else None
                    for k in ("lower", "upper"))
    options = {"lower": lower, "upper": upper, **options}
    return dls_ik(lambda q: np.asarray(_points(space, robot, jnp.asarray(q))[0]),
                  lambda q: np.asarray(_points(space, robot, jnp.asarray(q))[1]), z, q0,
                  minus=lambda a, b: np.asarray(_minus(space, a, b)), **options)


def start_configurations(robot, count: int) -> np.ndarray:
    """``count`` copies of the middle of the joint range (zero where a limit is infinite): IK's default start."""
    lo, hi = (np.asarray(getattr(robot, k), dtype=float) if hasattr(robot, k) else np.full(robot.n_joints, np.nan)
              for k in ("lower", "upper"))
    bounded = np.isfinite(lo) & np.isfinite(hi)
    mid = np.where(bounded, 0.5 * (np.where(bounded, lo, 0.0) + np.where(bounded, hi, 0.0)), 0.0)
    return np.tile(mid, (count, 1))


# --- joint targets on a calibrated model, within its joint limits ----------------------------------------------
IK_RESTARTS = 24  # seeded restarts for targets not reached from the first start (8 left 4 of 60 measured poses of a
# 7-joint arm with tight limits unreached, 24 none)
DEG_PER_METRE = 1.0 / (0.1 * np.pi / 180)  # a degree of orientation error weighs like 1.7 mm (0.1 m/rad)


@dataclass(frozen=True)
class TargetSolution:
    """Joint targets ``q: (M, n)`` for targets ``(M, m)``: position residual ``error`` (metres), orientation
    residual ``angle`` (degrees; zeros for positions), ``inside`` the joint limits, and ``reached`` (within the
    tolerances and the limits)."""

    q: np.ndarray
    error: np.ndarray
    angle: np.ndarray
    inside: np.ndarray
    reached: np.ndarray
    on_branch: np.ndarray | None = None  # 2-link planar arms: the solution is on the asked elbow branch


def joint_limits(robot) -> tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)`` per joint, infinite where the model has none."""
    n = robot.n_joints
    lo, hi = getattr(robot, "lower", None), getattr(robot, "upper", None)
    return (np.full(n, -np.inf) if lo is None else np.asarray(lo, dtype=float),
            np.full(n, np.inf) if hi is None else np.asarray(hi, dtype=float))


def solve_targets(cal, y, *, elbow: int | None = None, tol: float = 1e-6, angle_tol: float = 1e-4,
                  seed: int = 0, progress: Callable[[str], None] | None = None) -> TargetSolution:
    """Joint targets that put the calibrated model ``cal`` at ``y`` (positions ``(M, m)`` or poses ``(M, 7)``,
    in the measurements' frame): ``cal.ik`` from its default start (a planar arm's ``elbow`` branch, else the
    nominal model's solution); solutions beyond a joint limit solved again within the limits; targets not
    reached restarted from seeded postures within the limits (:data:`IK_RESTARTS`); revolute angles written
    within half a turn of the middle of their range where the model agrees. ``progress(message)`` hears each
    pass (a pass over 80 pose targets takes seconds)."""
    y = np.asarray(y, dtype=float)
    say = progress or (lambda message: None)
    opts = _start(cal, y, elbow)
    errors = target_errors(cal, y)

    say(f"inverse kinematics of {len(y)} target(s) from the nominal model's solutions")
    q = np.array(cal.ik(y, **opts)[0], dtype=float)
    lo, hi = joint_limits(cal.robot)
    # (unwrapped first: a solution a turn past a limit is within it, and needs no second solve)
    q, err, ang = _wrap_turns(cal, q, *errors(q), lo, hi, errors, tol, angle_tol)
    outside = np.any((q < lo) | (q > hi), axis=1)
    if outside.any() and "elbow" not in opts:
        # The whole batch, as compiled models recompile for every new batch size (far dearer than extra rows).
        say(f"{int(outside.sum())} solution(s) beyond a joint limit: solved again within the limits")
        q[outside] = _within_limits(cal, y, q, lo, hi)[outside]
        err, ang = errors(q)
    if "elbow" not in opts:  # (a planar arm's analytic branch is its own answer)
        q, err, ang = _restarts(cal, y, q, err, ang, lo, hi, errors, tol, angle_tol, seed, say)
    branch = _branch(cal.robot, elbow)
    if branch is not None:
        q, err, ang = _onto_branch(cal, y, q, err, ang, branch, errors, tol)
    q, err, ang = _wrap_turns(cal, q, err, ang, lo, hi, errors, tol, angle_tol)
    inside = np.all((q >= lo - 1e-9) & (q <= hi + 1e-9), axis=1)
    on = np.ones(len(q), dtype=bool) if branch is None else _elbow_sign(cal, q) * branch >= 0
    return TargetSolution(q, err, ang, inside, (err <= tol) & (ang <= angle_tol) & inside & on, on)


def target_errors(cal, y: np.ndarray):
    """``errors(q) -> (position error (M,), orientation error in degrees (M,), zero for positions)`` of ``cal``'s
    predictions at ``q`` against the targets ``y`` (positions ``(M, m)`` or poses ``(M, 7)``)."""
    m, pose = cal.robot.dim, y.shape[1] == 7

    def errors(q):
        from diffeocal.core.so3 import np_rotation_errors_deg

        pred = cal.predict(q)
        e = np.linalg.norm(pred[:, :m] - y[:, :m], axis=1)
        return e, (np_rotation_errors_deg(pred[:, 3:], y[:, 3:]) if pose else np.zeros(len(q)))

    return errors


def _wrap_turns(cal, q, err, ang, lo, hi, errors, tol: float, angle_tol: float, centre=None):
    """Revolute joints brought within half a turn of ``centre: (M, n)`` (default: the middle of their range,
    [-pi, pi] without limits) where the model agrees: solutions may wander past a full turn (every model here is
    periodic in revolute joints; the check keeps any that is not), and a joints file must read back (angles
    beyond a turn are taken for degrees)."""
    wrap = np.asarray(cal.robot.revolute, dtype=bool)
    if not wrap.any():
        return q, err, ang
    q, err, ang = q.copy(), err.copy(), ang.copy()
    qw = q.copy()
    bounded = np.isfinite(lo) & np.isfinite(hi)
    mid = np.where(bounded, 0.5 * (np.where(bounded, lo, 0.0) + np.where(bounded, hi, 0.0)), 0.0)[wrap]
    if centre is not None:
        mid = np.broadcast_to(np.asarray(centre, dtype=float), q.shape)[:, wrap]
    qw[:, wrap] = q[:, wrap] - 2 * np.pi * np.round((q[:, wrap] - mid) / (2 * np.pi))
    ew, aw = errors(qw)
    # "Agrees" up to rounding: an unreached target's error (metres off) changes in its last digits when a
    # joint moves by 2 pi, and an exact comparison kept its unwrapped 20 rad, which the reader refuses.
    slack = 1.0 + 1e-9
    same = (ew <= slack * np.maximum(err, tol)) & (aw <= slack * np.maximum(ang, angle_tol))
    q[same], err[same], ang[same] = qw[same], ew[same], aw[same]
    return q, err, ang


def _branch(robot, elbow: int | None) -> int | None:
    """The elbow branch a 2-link planar arm's targets are solved on (+1 unless asked), else None."""
    if not analytic_ik(robot):
        return None
    return 1 if elbow is None else elbow


def _elbow_sign(cal, q: np.ndarray) -> np.ndarray:
    """The elbow branch of a calibrated 2-link planar arm at ``q: (M, 2)``: ``sign det(dk1/dq)``. It is
    ``sign sin(q2 + o2)`` for the nominal arm (``l1 l2 sin`` is the determinant), and for ``k1 = psi o k0 o chi``
    that of the nominal elbow at ``chi(q)``, as the diffeomorphisms' determinants are positive (and a parametric
    fit's, at its own offset): the branch boundary is where the calibrated arm is stretched or folded."""
    return np.sign(np.linalg.det(np.asarray(cal.jacobian(q), dtype=float)[:, :2, :2]))


ELBOW_STARTS = (0.3, 1.0, 2.0)  # |q2| of the starts that put a wrong-branch solution on its elbow branch


def _onto_branch(cal, y, q, err, ang, branch: int, errors, tol: float):
    """Solutions on the other elbow branch solved again from starts on the asked one. Beyond the nominal arm's
    reach (a calibrated arm that is longer) the analytic IK starts the arm stretched, ``q2 = 0``, the singular
    boundary between the branches, and the iteration leaves it on either side: both branches reach such a
    target, and the user's ``--elbow`` must hold. A start bends the elbow by ``ELBOW_STARTS`` on the asked side
    and aims the first link so that the nominal arm points at the target; the closest solution on the branch
    is kept (a row that a start put on the branch but not within ``tol`` tries the next start), and a target
    reached only on the other branch is reported by ``on_branch``."""
    rb = cal.robot
    l1, l2 = (float(v) for v in np.asarray(rb.lengths))
    o1, o2 = (float(v) for v in np.asarray(rb.offsets))
    base = np.asarray(rb.base, dtype=float)
    q, err, ang = q.copy(), err.copy(), ang.copy()
    d = y[:, :2] - base[:2]
    aim = np.arctan2(d[:, 1], d[:, 0]) - base[2]
    wrong = _elbow_sign(cal, q) * branch < 0
    retry = wrong.copy()  # the rows solved again: wrong ones, and those a start put on the branch unconverged
    for a in ELBOW_STARTS:
        if not retry.any():
            break
        g2 = branch * a
        q0 = q.copy()
        q0[retry, 1] = g2 - o2
        q0[retry, 0] = aim[retry] - np.arctan2(l2 * np.sin(g2), l1 + l2 * np.cos(g2)) - o1
        qn = np.array(cal.ik(y, q0=q0)[0], dtype=float)
        en, an = errors(qn)
        on = _elbow_sign(cal, qn) * branch >= 0
        take = retry & on & (wrong | (en < err))
        q[take], err[take], ang[take] = qn[take], en[take], an[take]
        wrong &= ~take
        retry = wrong | (retry & ~wrong & (err > tol))
    return q, err, ang


def _start(cal, y: np.ndarray, elbow: int | None) -> dict:
    """Options for ``cal.ik``: an elbow branch where the model's IK takes one, else a start on the branch
    from the nominal model's analytic IK (2-link planar arms); spatial arms start from the nominal DLS."""
    import inspect

    if elbow not in (None, 1, -1):
        raise ValueError(f"elbow must be +1 or -1, got {elbow}")
    if elbow is None and not analytic_ik(cal.robot):
        return {}
    stage = getattr(cal, "second_", cal)
    if analytic_ik(cal.robot) and "elbow" in inspect.signature(stage.ik).parameters:
        return {"elbow": 1 if elbow is None else elbow}
    if analytic_ik(cal.robot):
        q0, _ = cal.robot.ik(y, elbow=1 if elbow is None else elbow)
        return {"q0": np.asarray(q0, dtype=float)}
    raise ValueError(f"--elbow picks a branch of a 2-link planar arm's analytic IK; this {type(cal.robot).__name__} "
                     f"has none (other arms start from the nominal model's damped least-squares solution)")


def analytic_ik(robot) -> bool:
    """Whether ``robot`` has an analytic IK with elbow branches: a 2-link planar chain (``PlanarChain.ik``)."""
    return hasattr(robot, "ik") and getattr(robot, "n_joints", 0) == 2 and robot.dim == 2


def _within_limits(cal, y: np.ndarray, q_free: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Damped least squares on the calibrated model with every step clipped to the joint limits, and the
    joints held at a limit that the residual pushes against taken out of the step (an active set), so the
    others do the work instead of the iteration stalling. Two starts per target (the free solution pushed
    inside the limits, the nominal model's own position solution); the smaller residual wins. Full poses
    iterate on the pose residual in tangent coordinates ``(dp, L dtheta)``, as ``Calibrator.ik`` does."""
    pose = y.shape[1] == 7
    if pose:
        target = cal._to_points(y)
        f, jac, minus = cal._pose_residual()
    else:
        target, minus = y, np.subtract
        f = lambda q: np.asarray(cal.predict(q), dtype=float)  # noqa: E731
        jac = lambda q: np.array(cal.jacobian(q), dtype=float)  # noqa: E731

    def df(q):
        J = jac(q)
        g = np.einsum("kmn,km->kn", J, minus(target, f(q)))  # the Gauss-Newton descent direction's sign per joint
        held = ((q <= lo) & (g < 0)) | ((q >= hi) & (g > 0))
        return J * ~held[:, None, :]

    S = np.asarray(cal.sensor_from_base_, dtype=float) if y.shape[1] in (3, 7) else None
    best, best_err = None, None
    for q0 in (np.clip(q_free, lo, hi), nominal_ik(cal.robot, y[:, :cal.robot.dim], frame=S).q):
        res = dls_ik(f, df, target, np.clip(q0, lo, hi), lower=lo, upper=hi, minus=minus)
        if best is None:
            best, best_err = res.q.copy(), res.error.copy()
        else:
            better = res.error < best_err
            best[better], best_err[better] = res.q[better], res.error[better]
    return best


def _restarts(cal, y, q, err, ang, lo, hi, errors, tol: float, angle_tol: float, seed: int,
              say: Callable[[str], None] = lambda message: None):
    """The targets not reached from the first start solved again from seeded random postures within the joint
    limits ([-pi, pi] where a limit is infinite), each target's best kept: damped least squares from one start
    can end in a local minimum (another wrist or elbow branch) where the target is reachable. Each try solves
    the whole batch, unreached rows from new starts, as compiled models recompile for a new batch size."""
    from diffeocal.robots.limits import sampling_range

    lo_s, hi_s = sampling_range(lo, hi, cal.robot.revolute)  # (one turn of a revolute joint draws every pose)
    lo_s, hi_s = np.where(np.isfinite(lo_s), lo_s, -1.0), np.where(np.isfinite(hi_s), hi_s, 1.0)
    q, err, ang = q.copy(), err.copy(), ang.copy()
    within = lambda q: np.all((q >= lo - 1e-9) & (q <= hi + 1e-9), axis=1)  # noqa: E731
    inside = within(q)
    for k in range(IK_RESTARTS):
        # (a solution beyond a joint limit is no solution: full poses come here without a pass within the limits)
        miss = (err > tol) | (ang > angle_tol) | ~inside
        if not miss.any():
            break
        say(f"restart {k + 1} of at most {IK_RESTARTS}: {int(miss.sum())} target(s) not reached yet")
        q0 = q.copy()
        # Each target's starts seeded by the target itself and the try, not drawn in turn from one stream: its
        # solution then does not depend on which other targets share its batch (one was reached alone and
        # missed among 59 others).
        q0[miss] = [np.random.default_rng((seed, k, *np.frombuffer(y[i].tobytes(), dtype=np.uint32).tolist()))
                    .uniform(lo_s, hi_s) for i in np.flatnonzero(miss)]
        # Odd tries iterate without the limits and unwrap the result: clipped steps from a far start can stall on
        # a limit, a free iteration reaches a branch that may lie within the limits a turn away.
        if k % 2:
            qn = np.array(cal.ik(y, q0=q0)[0], dtype=float)
            qn, en, an = _wrap_turns(cal, qn, *errors(qn), lo, hi, errors, tol, angle_tol)
        else:
            qn = np.array(cal.ik(y, q0=q0, lower=lo, upper=hi)[0], dtype=float)
            en, an = errors(qn)
        inn = within(qn)
        closer = en + an / DEG_PER_METRE < err + ang / DEG_PER_METRE
        better = miss & ((inn & ~inside) | ((inn == inside) & closer))
        q[better], err[better], ang[better], inside[better] = qn[better], en[better], an[better], inn[better]
    return q, err, ang
