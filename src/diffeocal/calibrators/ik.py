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
    mid = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), 0.0)
    return np.tile(mid, (count, 1))
