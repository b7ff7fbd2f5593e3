"""Measurement planning (issue 22 item 1): which postures to measure, in the order to measure them.

The calibrated model the default fits is the parametric stage followed by the kernel stage, whose posterior is
universal kriging (docs/method.md section 15): a Gaussian process with the induced kernel ``G`` and a mean
``k(.; p)`` whose parameters have a flat prior. Its prior covariance is the limit of
``K = G + lam H H^T`` as ``lam`` grows (``H = dk/dp``, the parametric stage's identification Jacobian, its
columns scaled to unit RMS over the candidates), and the planner uses ``K`` with ``lam`` large
(``PARAMETRIC_WEIGHT`` times the kernel's prior variance).

Criterion (``criterion="variance"``, the default): greedy reduction of the integrated posterior variance. Each
step measures the candidate ``c`` that most reduces ``sum_r tr Sigma_rr`` over a random subset ``R`` of the
candidates (a sample of their distribution: the workspace the user will run in), which is
``tr(Sigma_cR Sigma_Rc (Sigma_cc + s2 I)^-1)``, and conditions on it. While the parameters are not yet
identified, ``lam H H^T`` dominates and the steps reduce the parametric prediction's variance (an I-optimal
design of the parametric stage); after that the kernel's share spreads the measurements where the prediction
is least certain on average. ``criterion="entropy"``: greedy maximum entropy (each step the candidate whose
posterior block has the largest determinant), cheaper, but it favours postures of large prior variance (an
outstretched arm, whose joint-space term ``gamma J J^T`` is large): on the simulated 6-axis arm it was worse than
random postures at 50 and 100 measurements, the integrated variance better at 25 and 100 and level at 50
(``benchmarks/planning.py``, docs/results/planning.md).

Any prefix of the order is the greedy plan of its length, so measuring can stop early. Cost: the posterior is
kept as a block Cholesky factor of the chosen columns, so each step costs one kernel column over the
candidates (``O(N_c m t m)`` at step ``t``) and a rank-``m`` update of ``Sigma(C, R)`` (``O(N_c m r m)``, its
memory bounded by :data:`REFERENCE_ENTRIES`). The mean posterior variance over the candidates is reported
after each step.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from scipy.linalg import cholesky, solve_triangular
from scipy.linalg.blas import dgemm

import diffeocal._x64  # noqa: F401  (float64 before any array is made)
from diffeocal.core.cbd import Deformation, nominal_jit
from diffeocal.core.kernels import GaussianKernel, TorusKernel
from diffeocal.core.taskspace import task_space
from diffeocal.robots.limits import sampling_range

# The parametric part's prior variance over the kernel's (per coordinate, averaged over the candidates): large
# enough that the parameters are identified first (a flat prior on them, as generalized least squares fits
# them), small enough to keep the factorization well conditioned.
PARAMETRIC_WEIGHT = 1e4
# The noise of a measurement, relative to the kernel's mean prior variance: the planner's ridge.
RELATIVE_NOISE = 1e-6
# The integrated-variance criterion's reference postures: as many as keep their covariance with the candidates
# under this many entries (200 MB; 138 references for 20,000 candidates of 3 coordinates), 16 to 256.
REFERENCE_ENTRIES = 25_000_000


@dataclass
class Plan:
    """The postures to measure, in order: ``q: (n, n_joints)``, their rows in the candidates (``index``), and
    after each step the mean posterior variance over the candidates relative to the kernel stage's prior
    (``variance``: ``mean_c tr Sigma_c / mean_c tr G_cc``; above 1 while parameters are unidentified)."""

    q: np.ndarray
    index: np.ndarray
    variance: np.ndarray
    seconds: float
    parametric: bool
    kernels: dict = field(default_factory=dict)


def default_kernels(robot) -> dict:
    """Kernels at the robot's scale when no model gives them: a von Mises concentration of 1 per revolute joint
    (correlation 0.14 across half a turn), task width ``reach^2`` m^2, gamma ``1 / reach^2`` (the joint term
    ``gamma J J^T`` then weighs about as much as the task term)."""
    reach = float(robot.reach)
    return {"joint_width": [1.0 if r else (0.5 * reach) ** 2 for r in robot.revolute], "task_width": reach**2,
            "gamma": 1.0 / reach**2}


def joint_limits(robot, limits=None) -> tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)``: the given ``limits`` (one ``(lo, hi)`` per joint), else the robot's own (a URDF's), else
    one turn for revolute joints, a revolute range wider than a turn cut to one turn about its middle
    (``robots.limits.sampling_range``); a prismatic joint without limits is an error naming it."""
    n = robot.n_joints
    if limits is None:
        limits = getattr(robot, "limits", None)
    if limits is None:
        limits = [(-np.pi, np.pi) if r else (np.nan, np.nan) for r in robot.revolute]
    lo, hi = (np.array([float(v[k]) for v in limits]) for k in (0, 1))
    if lo.shape != (n,):
        raise ValueError(f"limits must give (lower, upper) for each of the {n} joints, got {len(lo)}")
    lo, hi = sampling_range(lo, hi, robot.revolute)
    bad = np.flatnonzero(~np.isfinite(lo) | ~np.isfinite(hi) | (hi <= lo))
    if bad.size:
        j = int(bad[0])
        given = "none given" if np.isnan(lo[j]) and np.isnan(hi[j]) else f"{lo[j]:.6g}, {hi[j]:.6g}"
        raise ValueError(f"joint {j + 1} has no usable limits ({given}): give limits=[(lo, hi), ...] for every joint "
                         f"(prismatic joints need them; --limits lo:hi,... on the command line)")
    return lo, hi


@jax.jit
def _column(deform: Deformation, xa, ya, Ja, xb, yb, Jb):
    """``G(xa, xb)`` ``(Na m, Nb m)`` from precomputed points and Jacobians (``core.linear.cross_gram``)."""
    m = Ja.shape[1]
    kw = deform.task_gram(ya, yb)
    kv = deform.joint_kernel(xa, xb)
    G = kw[:, None, :, None] * jnp.eye(m)[None, :, None, :] + kv[:, None, :, None] * jnp.einsum("iak,jbk->iajb", Ja, Jb)
    return G.reshape(xa.shape[0] * m, xb.shape[0] * m)


def _parameter_jacobian(robot, q, task, params):
    """``(M, m, p)``: the prediction's derivative in the parametric stage's parameters at their nominal values (the
    default selection for ``task``, or ``params``), or None where the robot has no parameterization."""
    from diffeocal.calibrators.parametric import _jacobian_jit, _points, parameterization

    try:
        par = parameterization(robot)
    except NotImplementedError:
        return None
    mask = par.select(params if params is not None else par.default_for(task.name))
    qj = jnp.asarray(q)
    J = np.asarray(_jacobian_jit(par.structure, task, robot, jnp.zeros(len(par.labels)), qj,
                                 _points(task, robot, qj)))
    return J.reshape(q.shape[0], -1, len(par.labels))[:, :, mask]


def _same(C: np.ndarray, x: np.ndarray, revolute) -> np.ndarray:
    """``(Nc,)``: the rows of ``C`` that are the posture ``x`` (revolute joints modulo a turn, to 1e-9)."""
    d = C - x
    rev = np.asarray(revolute, dtype=bool)
    d[:, rev] = np.angle(np.exp(1j * d[:, rev]))
    return np.all(np.abs(d) <= 1e-9, axis=1)


def plan(robot, n: int, *, candidates: np.ndarray | None = None, samples: int = 20000, limits=None,
         existing: np.ndarray | None = None, model=None, kernels: dict | None = None, params=None,
         task: str = "position", orientation_scale: float = 0.1, parametric: bool = True, seed: int = 0,
         criterion: str = "variance", references: int | None = None,
         progress: Callable[[str], None] | None = None) -> Plan:
    """``n`` postures to measure, in order (module docstring), from ``candidates: (Nc, n_joints)`` (the user's
    feasible postures: nothing outside them is proposed) or ``samples`` postures uniform within the joint
    limits (:func:`joint_limits`, seeded by ``seed``).

    ``existing: (Ne, n_joints)``: postures measured already (conditioned on first). Kernels: ``model``'s (a
    fitted estimator, e.g. :func:`diffeocal.calibrators.load_model`; its kernel stage's widths, gamma and
    nominal model), else ``kernels`` (``joint_width``, ``task_width``, ``gamma``), else
    :func:`default_kernels`. ``parametric=False`` plans for the kernel stage alone; ``params`` selects the
    parametric stage's parameters (its default otherwise). ``criterion``: ``"variance"`` (integrated variance
    over ``references`` random candidates, default as many as :data:`REFERENCE_ENTRIES` allows) or
    ``"entropy"`` (module docstring)."""
    t0 = time.perf_counter()
    say = progress or (lambda message: None)
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if criterion not in ("variance", "entropy"):
        raise ValueError(f"criterion must be 'variance' or 'entropy', got {criterion!r}")
    if references is not None and (int(references) != references or references < 1):
        raise ValueError(f"references must be a positive integer, got {references!r}")
    from diffeocal.robots.markers import n_points, where_points

    if task == "pose" and n_points(robot) > 1:
        raise ValueError(f"task='pose' (--poses) plans full poses of one measured point; this robot measures "
                         f"{n_points(robot)} points per posture ({where_points(robot)}): positions only")
    space = task_space(task, orientation_scale)
    k0 = robot
    if model is not None:
        stage = getattr(model, "chosen_", model)
        stage = getattr(stage, "second_", stage)
        if not hasattr(stage, "deformation"):
            raise ValueError(f"model: a {model.method} model has no kernel stage to plan for; plan with the "
                             f"default kernels (model=None; on the command line, leave --model out)")
        mr = stage.robot
        if (mr.n_joints, mr.dim, tuple(mr.revolute)) != (robot.n_joints, robot.dim, tuple(robot.revolute)):
            kind = lambda r: (f"{r.n_joints} joints ({sum(r.revolute)} revolute) and {r.dim}-D "  # noqa: E731
                              f"{'positions' if r.dim in (2, 3) else 'points'}")
            raise ValueError(f"model: the model is of another robot ({type(mr).__name__}, {kind(mr)}) than the one "
                             f"to plan for ({type(robot).__name__}, {kind(robot)})")
        if task != "position" and stage.task_space.name != space.name:
            raise ValueError(f"task={task!r} (--poses): the model was fitted to {stage.task_space.name} "
                             f"measurements; its plan is for those (leave --poses out)")
        h = stage.hyperparameters
        kernels = {k: h[k] for k in ("joint_width", "task_width", "gamma")}
        space, k0 = stage.task_space, stage.robot
    kernels = kernels or default_kernels(robot)
    b = jnp.broadcast_to(jnp.asarray(kernels["joint_width"], dtype=jnp.float64), (robot.n_joints,))
    deform = Deformation(TorusKernel(b, jnp.float64(kernels["gamma"]), tuple(robot.revolute)),
                         GaussianKernel(jnp.float64(kernels["task_width"])), task=space)
    if candidates is None:
        lo, hi = joint_limits(robot, limits)
        candidates = np.random.default_rng(seed).uniform(lo, hi, size=(int(samples), robot.n_joints))
    C = np.asarray(candidates, dtype=np.float64)
    if C.ndim != 2 or C.shape[1] != robot.n_joints or not np.all(np.isfinite(C)):
        raise ValueError(f"candidates must be finite postures of shape (N, {robot.n_joints}), got {C.shape}")
    if n > C.shape[0]:
        raise ValueError(f"cannot plan {n} postures from {C.shape[0]} candidates")
    E = np.zeros((0, robot.n_joints)) if existing is None else np.asarray(existing, dtype=np.float64)
    if E.ndim != 2 or E.shape[1] != robot.n_joints or not np.all(np.isfinite(E)):
        raise ValueError(f"existing postures must be finite, of shape (N, {robot.n_joints}), got {E.shape}"
                         + ("" if np.all(np.isfinite(E)) else " with NaN or infinite values"))
    say(f"planning {n} postures from {C.shape[0]} candidates" + (f" after {E.shape[0]} measured" if len(E) else ""))
    Cj = jnp.asarray(C)
    yC, JC = nominal_jit(k0, Cj, space)
    m = JC.shape[1]
    prior = np.asarray(jax.vmap(lambda x, y, J: _column(deform, x[None], y[None], J[None], x[None], y[None],
                                                        J[None]))(Cj, yC, JC))  # (Nc, m, m)
    prior_var = float(np.mean(np.trace(prior, axis1=1, axis2=2)) / m)
    H_of = None
    HC = _parameter_jacobian(k0, C, space, params) if parametric else None
    if HC is not None:
        scale = np.sqrt(np.mean(HC**2, axis=(0, 1)))
        d = np.where(scale > 0, 1.0 / np.where(scale > 0, scale, 1.0), 0.0) * np.sqrt(PARAMETRIC_WEIGHT * prior_var)
        HC = HC * d

        def H_of(q):
            return _parameter_jacobian(k0, q, space, params) * d

        prior = prior + np.einsum("iap,ibp->iab", HC, HC)
    s2 = RELATIVE_NOISE * prior_var
    Sigma = prior.copy()  # the posterior blocks at the candidates
    kernel0 = m * prior_var  # the kernel's mean prior variance (trace), the unit of Plan.variance
    Ej = jnp.asarray(E)
    yE, JE = nominal_jit(k0, Ej, space) if len(E) else (None, None)
    HE = H_of(E) if (H_of is not None and len(E)) else None
    # One block Cholesky factor over the measured postures (the existing ones, then the chosen ones): ``Lmm`` of
    # K(meas, meas) + s2 I, and ``cols``, its continuation to the candidates (K(C, meas) Lmm^-T).
    Lmm = np.zeros((0, 0))
    factor = np.zeros((C.shape[0] * m, (len(E) + int(n)) * m))  # preallocated: no copy per step
    cols = factor[:, :0]
    chosen: list[int] = []
    added = [0]  # existing postures conditioned on so far
    variance = []

    def kernel_cols(x, c=None):
        """``K(C, x)`` ``(Nc m, m)``, ``K(meas, x)`` ``(Nmeas m, m)`` and ``K(x, x)`` for a posture ``x`` (candidate
        row ``c``, or an existing one). Every shape is fixed (the candidates, the existing postures, one posture),
        so that each compiles once; the measured candidates' rows are read from ``K(C, x)``."""
        xj = jnp.asarray(x[None])
        yx, Jx = nominal_jit(k0, xj, space)
        kc = np.asarray(_column(deform, Cj, yC, JC, xj, yx, Jx))
        kxx = np.asarray(_column(deform, xj, yx, Jx, xj, yx, Jx))
        kE = np.asarray(_column(deform, Ej, yE, JE, xj, yx, Jx)) if len(E) else np.zeros((0, m))
        if H_of is not None:
            hx = H_of(x[None])[0] if c is None else HC[c]  # (m, p)
            kc = kc + HC.reshape(-1, HC.shape[2]) @ hx.T
            kxx = kxx + hx @ hx.T
            if len(E):
                kE = kE + HE.reshape(-1, HE.shape[2]) @ hx.T
        kC = kc.reshape(C.shape[0], m, m)[chosen].reshape(-1, m)
        return kc, np.concatenate([kE[:added[0] * m], kC], axis=0), kxx

    # The integrated variance: the posterior covariance between a random subset R of the candidates (their
    # distribution's sample) and every candidate, updated by the same rank-m steps as Sigma.
    R = cross = None
    if criterion == "variance":
        r = int(references) if references else int(np.clip(REFERENCE_ENTRIES // (C.shape[0] * m * m), 16, 256))
        R = np.random.default_rng([seed, 1]).permutation(C.shape[0])[:min(r, C.shape[0])]
        cross = np.array(_column(deform, Cj, yC, JC, Cj[R], yC[R], JC[R]))  # (Nc m, r m): rows per candidate
        if HC is not None:
            cross += HC.reshape(-1, HC.shape[2]) @ HC[R].reshape(-1, HC.shape[2]).T

    def add(x, c=None):
        nonlocal Lmm, cols, Sigma
        kc, km, kxx = kernel_cols(x, c)
        a = solve_triangular(Lmm, km, lower=True) if Lmm.size else np.zeros((0, m))  # (Nmeas m, m)
        S = kxx - a.T @ a + s2 * np.eye(m)
        Ls = cholesky(0.5 * (S + S.T), lower=True)
        new = solve_triangular(Ls, (kc - cols @ a).T, lower=True).T  # (Nc m, m): the candidates' new columns
        k = cols.shape[1]
        factor[:, k:k + m] = new
        cols = factor[:, :k + m]
        nb = new.reshape(C.shape[0], m, m)
        Sigma = Sigma - np.einsum("iak,ibk->iab", nb, nb)
        if cross is not None:  # Sigma(C, R) -= new_C new_R^T, in place (BLAS on the Fortran-ordered transpose)
            dgemm(-1.0, nb[R].reshape(-1, m), new, beta=1.0, c=cross.T, trans_b=True, overwrite_c=True)
        top = np.concatenate([Lmm, np.zeros((Lmm.shape[0], m))], axis=1)
        Lmm = np.concatenate([top, np.concatenate([a.T, Ls], axis=1)], axis=0)

    for e in E:
        add(e)
        added[0] += 1
    taken = np.zeros(C.shape[0], dtype=bool)
    for e in E:  # a candidate measured already would be a repeated configuration, which calibrate refuses
        taken |= _same(C, e, robot.revolute)
    eye = s2 * np.eye(m)
    for t in range(int(n)):
        if cross is None:
            sign, logdet = np.linalg.slogdet(Sigma + eye)
            score = np.where(taken | (sign <= 0), -np.inf, logdet)
        else:  # the reduction of sum_R tr Sigma_RR: tr(Sigma_cR Sigma_Rc (Sigma_cc + s2 I)^-1)
            S = cross.reshape(C.shape[0], m, -1)
            Q = np.einsum("car,cbr->cab", S, S)
            score = np.trace(np.linalg.solve(Sigma + eye, Q), axis1=1, axis2=2)
            score = np.where(taken | ~np.isfinite(score), -np.inf, score)
        c = int(np.argmax(score))
        if not np.isfinite(score[c]):
            why = (f"the candidates hold only {t} distinct postures (besides the measured ones)" if taken.all() else
                   f"no candidate left lowers the posterior variance after {t} postures")
            raise ValueError(f"{why}; cannot plan {n}")
        taken |= _same(C, C[c], robot.revolute)  # its repeats in the candidates too
        add(C[c], c)
        chosen.append(c)
        variance.append(float(np.mean(np.trace(Sigma, axis1=1, axis2=2))) / kernel0)
        if (t + 1) % 10 == 0 or t + 1 == n:
            # above 1 the parametric stage's (flat-prior) parameters are not all identified yet
            unidentified = " (the parameters not all identified yet)" if variance[-1] > 1 else ""
            say(f"  {t + 1} of {n} postures: mean posterior variance {variance[-1]:.3g} of the kernel stage's "
                f"prior{unidentified}")
    return Plan(C[chosen], np.asarray(chosen), np.asarray(variance), time.perf_counter() - t0, HC is not None,
                {k: (np.asarray(v, dtype=float).tolist()) for k, v in kernels.items()})
