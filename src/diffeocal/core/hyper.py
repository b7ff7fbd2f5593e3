"""Hyperparameters of the linearized model from the data (closed-form leave-one-out).

For kernel ridge regression with the induced Gram ``G`` (docs/method.md section 10),
``A = G + sigma^2 I``, ``c = A^-1 (y - k0)``, the leave-one-out residual of measurement ``i`` is
``e_i = B_i^-1 c_i`` with ``B_i`` the i-th ``m x m`` diagonal block of ``A^-1`` (held-out point
removed exactly, all its ``m`` coordinates together). The mean of ``|e_i|^2`` is smooth in the
log-hyperparameters, so it is minimized with exact gradients (L-BFGS-B).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
import scipy.linalg
from jax import Array

from diffeocal.core.cbd import Deformation, Robot, TaskSpace, nominal
from diffeocal.core.taskspace import EUCLIDEAN
from diffeocal.core.kernels import GaussianKernel, TorusKernel
from diffeocal.core.linear import ridge_cholesky, ridge_factor


@partial(jax.jit, static_argnums=2)
def _gram_parts(k0: Robot, x: Array, task: TaskSpace = EUCLIDEAN):
    """What the Gram needs that does not depend on the hyperparameters."""
    y0, J0 = nominal(k0, x, task)
    return y0, jnp.einsum("iak,jbk->iajb", J0, J0)


@jax.jit
def _gram(deform: Deformation, x, y0, JJ) -> Array:
    n, m = JJ.shape[:2]
    kw = deform.task_gram(y0, y0)
    kv = deform.joint_kernel(x, x)
    G = kw[:, None, :, None] * jnp.eye(m)[None, :, None, :] + kv[:, None, :, None] * JJ
    return G.reshape(n * m, n * m)


def loo_residuals(G: Array, r: Array, s2: Array | float) -> Array:
    """Leave-one-out residuals ``(N, m)`` of ridge regression ``(G + s2 I) c = r`` for ``r: (N, m)``."""
    return loo_from_factor(ridge_factor(G, s2), r)


def weighted_rms(e, w) -> float:
    """``sqrt(sum_i w_i |e_i|^2 / sum_i w_i)`` for residuals ``e: (N, m)``."""
    return float(np.sqrt(np.sum(w * np.sum(np.asarray(e) ** 2, axis=1)) / np.sum(w)))


def loo_from_factor(L: Array, r: Array) -> Array:
    """:func:`loo_residuals` from the lower Cholesky factor ``L`` of ``G + s2 I``."""
    n, m = r.shape
    c = jsl.cho_solve((L, True), r.reshape(-1)).reshape(n, m)
    # Only the diagonal blocks of A^-1 = L^-T L^-1 are needed: B_i = (L^-1)_{:,i}^T (L^-1)_{:,i} from one
    # triangular inverse (a sixth of the flops of forming A^-1).
    Linv = jsl.solve_triangular(L, jnp.eye(n * m), lower=True).reshape(n * m, n, m)
    B = jnp.einsum("kia,kib->iab", Linv, Linv)  # (N, m, m)
    return jnp.linalg.solve(B, c[..., None])[..., 0]


def _loo_parts(A: Array, r: Array):
    """``A^-1``, its diagonal blocks ``B: (N, m, m)``, ``c = A^-1 r: (N, m)`` and ``e_i = B_i^-1 c_i``."""
    n, m = r.shape
    L = jnp.linalg.cholesky(A)
    Linv = jsl.solve_triangular(L, jnp.eye(A.shape[0]), lower=True)
    Ainv = Linv.T @ Linv
    c = (Ainv @ r.reshape(-1)).reshape(n, m)
    i = jnp.arange(n)
    B = Ainv.reshape(n, m, n, m)[i, :, i, :]
    return Ainv, B, c, jnp.linalg.solve(B, c[..., None])[..., 0]


@jax.custom_vjp
def loo_mean_square(A: Array, r: Array, w: Array) -> Array:
    """``J = sum_i w_i |e_i|^2 / sum_i w_i`` for the leave-one-out residuals ``e: (N, m)`` of ``A c = r``
    (:func:`loo_residuals`, ``A = G + diag(s2)`` symmetric positive definite ``(N m, N m)``, ``w: (N,)``).

    Its gradient is written out rather than traced through the Cholesky factor and the triangular inverse
    (which costs about five evaluations): with ``g_i = 2 w_i e_i / W``, ``h_i = B_i^-1 g_i``,
    ``dJ/dA = -A^-1 h c^T + A^-1 D A^-1`` (``D`` block diagonal, ``D_ii = h_i e_i^T``), symmetrized,
    ``dJ/dr = A^-1 h`` and ``dJ/dw_i = (|e_i|^2 - J) / W``: one more matrix product."""
    e = _loo_parts(A, r)[3]
    return jnp.sum(w * jnp.sum(e * e, axis=1)) / jnp.sum(w)


def _loo_ms_fwd(A, r, w):
    Ainv, B, c, e = _loo_parts(A, r)
    W = jnp.sum(w)
    sq = jnp.sum(e * e, axis=1)
    J = jnp.sum(w * sq) / W
    return J, (Ainv, B, c, e, sq, w, W, J)


def _loo_ms_bwd(res, gbar):
    Ainv, B, c, e, sq, w, W, J = res
    n, m = e.shape
    h = jnp.linalg.solve(B, (2.0 * w / W)[:, None, None] * e[..., None])[..., 0]  # (N, m)
    Ah = Ainv @ h.reshape(-1)
    u = jnp.einsum("kia,ia->ki", Ainv.reshape(-1, n, m), h)  # A^-1 D = u (x) e, block by block
    gA = -jnp.outer(Ah, c.reshape(-1)) + (u[:, :, None] * e[None, :, :]).reshape(n * m, n * m) @ Ainv
    gA = 0.5 * (gA + gA.T)
    return gbar * gA, gbar * Ah.reshape(n, m), gbar * (sq - J) / W


loo_mean_square.defvjp(_loo_ms_fwd, _loo_ms_bwd)


@dataclass(frozen=True)
class Selection:
    """Chosen hyperparameters and the leave-one-out error they reach (RMS of |e_i|, metres)."""

    joint_width: tuple[float, ...]
    task_width: float
    gamma: float
    sigma: float
    loo_rms: float
    iterations: int
    per_joint: bool
    noise: float = 0.0
    # (parameter, "lower" | "upper", value, limit, joint indices) for each value that ended on a limit of the
    # search box: a sign that the model family or the limits do not suit the data (:func:`describe_limits`)
    at_limits: tuple = ()

    @property
    def hyperparameters(self) -> dict:
        """The chosen values as an estimator's hyperparameters (and a later selection's ``init``)."""
        return {"joint_width": list(self.joint_width), "task_width": self.task_width, "gamma": self.gamma,
                "sigma": self.sigma}

    @classmethod
    def from_dict(cls, d: dict) -> "Selection | None":
        """The record :meth:`to_dict` wrote (a model file's report); None where it is incomplete (a value written
        as null, non-finite when saved)."""
        try:
            at = tuple((a["parameter"], a["side"], float(a["value"]), float(a["limit"]),
                        tuple(int(j) for j in a["joints"])) for a in d.get("at_limits") or ())
            return cls(tuple(float(v) for v in d["joint_width"]), float(d["task_width"]), float(d["gamma"]),
                       float(d["sigma"]), float(d["loo_rms"]), int(d["iterations"]), bool(d["per_joint"]),
                       float(d.get("noise") or 0.0), at)
        except (KeyError, TypeError, ValueError):
            return None

    def to_dict(self) -> dict:
        return {"joint_width": list(self.joint_width), "task_width": self.task_width, "gamma": self.gamma,
                "sigma": self.sigma, "loo_rms": self.loo_rms, "iterations": self.iterations,
                "per_joint": self.per_joint, "noise": self.noise,
                "at_limits": [{"parameter": p, "side": side, "value": v, "limit": lim, "joints": list(j)}
                              for p, side, v, lim, j in self.at_limits]}


def _unpack(theta, sigma, group: tuple[int, ...], fixed_sigma: bool):
    """``(b, a, gamma, sigma)`` from the log-parameters ``theta``: one ``log b`` per width group, then
    ``log a``, ``log gamma`` and (unless ``fixed_sigma``) ``log sigma``."""
    nb = max(group) + 1
    b = jnp.exp(theta[:nb])[jnp.asarray(group)]
    a, g = jnp.exp(theta[nb]), jnp.exp(theta[nb + 1])
    s = sigma if fixed_sigma else jnp.exp(theta[nb + 2])
    return b, a, g, s


def _loo_objective(theta, sigma, x, y0, JJ, r, w, floor2, group, revolute, task, fixed_sigma):
    """``log max(sum_i w_i |e_i|^2 / sum_i w_i, floor2)`` with ``e`` the leave-one-out residuals."""
    b, a, g, s = _unpack(theta, sigma, group, fixed_sigma)
    d = Deformation(TorusKernel(b, g, revolute), GaussianKernel(a), task=task)
    G = _gram(d, x, y0, JJ)
    # Keep cond(G + s^2 I) below ~1e13: past that the closed-form LOO is rounding noise that
    # the optimizer would happily exploit.
    s2 = s**2 * jnp.repeat(1.0 / w, G.shape[0] // w.shape[0]) + 1e-13 * jnp.trace(G) / G.shape[0]
    return jnp.log(jnp.maximum(loo_mean_square(G + jnp.diag(s2), r, w), floor2))


# Module level, so that it compiles once per data shape and structure: every selection of a process
# (two starts, a relaxed width floor, robust reweighting, cross-validation folds) reuses it.
_loo_value_and_grad = jax.jit(jax.value_and_grad(_loo_objective), static_argnums=(8, 9, 10, 11))


PROGRESS_SECONDS = 2.0  # a dense selection's iterations are said at most this often
MAX_SELECTION_POINTS = 250  # measurements a leave-one-out selection uses at most (an evenly spread subset)
# Line-search evaluations per L-BFGS-B iteration (SciPy's default is 20). Near the optimum the leave-one-out
# objective is rounding noise at the 1e-5 level; each failed line search there spent 20 evaluations before L-BFGS-B
# gave up (4x-error planar arm, 256 postures: 136 evaluations, 60 of them in two failed line searches; with 5, 85
# evaluations, the same kernels to 14 digits and leave-one-out 0.03% higher).
MAX_LINE_SEARCH = 5


def iteration_reporter(progress, label: str, max_iter: int, score: str, every: float = 0.0):
    """A ``callback`` for ``scipy.optimize.minimize`` that tells ``progress(message)`` the iteration of
    ``label`` (e.g. "5-fold selection") and its ``score`` RMS error (the objective is its log mean square), at
    most once per ``every`` seconds (a dense selection's iterations take milliseconds, a k-fold one's seconds)."""
    import time

    state = {"k": 0, "said": time.perf_counter()}

    def said(intermediate_result):  # (scipy passes an OptimizeResult to a parameter of this name)
        state["k"] += 1
        now = time.perf_counter()
        if now - state["said"] >= every:
            state["said"] = now
            progress(f"{label}: iteration {state['k']} of at most {max_iter}, {score} rms "
                     f"{np.sqrt(np.exp(intermediate_result.fun)):.3e} m")

    return said


def select_hyperparameters(k0: Robot, x: Array, y: Array, *, per_joint: bool | None = None,
                           sigma: float | None = None,
                           init: dict | None = None, bounds_scale: float = 1e3, max_iter: int = 200,
                           limits: dict | None = None, max_points: int | None = MAX_SELECTION_POINTS,
                           task: TaskSpace = EUCLIDEAN, weights: np.ndarray | None = None,
                           loo_floor: float = 1e-8, second_start: bool = True,
                           progress: Callable[[str], None] | None = None) -> Selection:
    """Minimize the leave-one-out mean squared error of the linearized model over
    ``log b_j`` (per joint or shared), ``log a``, ``log gamma`` and ``log sigma`` (unless given).

    ``per_joint=None`` chooses: a width per joint with at least 5 measurements per joint, else one width per
    kind of joint (revolute, prismatic). Per-joint widths on fewer points fit the leave-one-out error, not
    the arm (real TIAGo, 30 points, 8 joints: 3.3 mm cross-validated with shared widths, 4.0 mm per joint;
    simulated UR5e, 50 points, 6 joints: per joint is better, 0.14 vs 0.15 mm).

    Starts from ``init`` (defaults: the paper's widths) and keeps each parameter within
    ``bounds_scale`` of its start, or within ``limits[name] = (low, high)`` where given; sigma is kept above 1e-9 m so that ``G + sigma^2 I`` stays
    numerically positive definite.

    Unless sigma is given, L-BFGS-B runs from two starts and keeps the lower leave-one-out error: ``init``
    and the same widths with ``sigma^2 = 1e-4`` of the mean prior variance ``tr(G) / (N m)``. The surface
    has a second basin of wide, strongly regularized kernels (low-order trigonometric corrections; the
    better one for 6-axis arms: 1.2x lower held-out error on the simulated UR5e at N = 200) that a start
    near interpolation does not reach. ``second_start=False`` runs from ``init`` alone (a continuation
    from an earlier selection, which already chose its basin).
    ``max_iter=0`` scores ``init``, moved into ``limits``, without optimizing. ``progress(message)`` hears
    the iterations, at most one every :data:`PROGRESS_SECONDS`.
    With more than ``max_points`` measurements the selection uses an evenly spread subset of that many:
    each step costs ``O((N m)^3)``, and the chosen values change slowly with N.

    ``weights: (N,)`` (a robust data term, :mod:`diffeocal.core.robust`) score the weighted model
    ``G + diag(sigma^2 / w_i)`` by the weighted mean ``sum_i w_i |e_i|^2 / sum_i w_i``, so that
    down-weighted measurements neither pull the fit nor count in its score.

    The objective is floored at ``loo_floor`` times the RMS of ``|y_i - k0(x_i)|`` (so ``loo_rms`` is at
    least that): leave-one-out cannot resolve smaller errors, and chasing them picked kernels far
    worse off the training grid (noise-free benchmark: 4e-7 held-out without the floor, 1.5e-10 with).
    """
    x, y = jnp.asarray(x), jnp.asarray(y)
    w = jnp.ones(x.shape[0]) if weights is None else jnp.asarray(weights, dtype=jnp.float64)
    if max_points is not None and x.shape[0] > max_points:
        keep = np.unique(np.linspace(0, x.shape[0] - 1, max_points).round().astype(int))
        x, y, w = x[keep], y[keep], w[keep]
    n = x.shape[1]
    revolute = tuple(k0.revolute)
    if per_joint is None:
        per_joint = x.shape[0] >= 5 * n
    y0, JJ = _gram_parts(k0, x, task)
    r = task.minus(y, y0)
    init = {"joint_width": 1.0186, "task_width": 1.0270, "gamma": 8.0, "sigma": 1e-4, **(init or {})}
    b0 = np.broadcast_to(np.asarray(init["joint_width"], dtype=float), (n,))
    # Shared widths are shared per kind of joint: a revolute concentration (1/rad^2) and a prismatic
    # squared length (m^2) are different quantities.
    group = np.arange(n) if per_joint else np.unique(np.asarray(revolute), return_inverse=True)[1].reshape(n)
    nb = int(group.max()) + 1
    first = [int(np.flatnonzero(group == g)[0]) for g in range(nb)]
    theta0 = [*np.log(b0[first]), np.log(init["task_width"]), np.log(init["gamma"])]
    fixed_sigma = sigma is not None
    if not fixed_sigma:
        theta0.append(np.log(init["sigma"]))
    theta0 = np.asarray(theta0)
    span = np.log(bounds_scale)
    bounds = [(t - span, t + span) for t in theta0]
    if not fixed_sigma:
        bounds[-1] = (np.log(1e-9), np.log(max(1.0, float(jnp.max(jnp.abs(r))))))
    names = ["joint_width"] * nb + ["task_width", "gamma"] + ([] if fixed_sigma else ["sigma"])
    for i, name in enumerate(names):
        if limits and name in limits:
            lo, hi = limits[name]
            if name == "joint_width":  # per joint, or the loosest box of the joints sharing a width
                lo, hi = np.broadcast_to(lo, (n,)), np.broadcast_to(hi, (n,))
                lo, hi = lo[group == i].min(), hi[group == i].max()
            bounds[i] = (float(np.log(lo)), float(np.log(hi)))
            theta0[i] = np.clip(theta0[i], *bounds[i])

    group_t = tuple(int(v) for v in group)
    sigma_arg = jnp.float64(sigma if fixed_sigma else 0.0)

    def unpack(theta):
        return _unpack(theta, sigma_arg, group_t, fixed_sigma)

    # Floor on the leave-one-out error, relative to k0's own error: below it the objective is flat
    # and L-BFGS stops at the first iterate that reaches it. Smaller differences are not resolved:
    # rounding, and on a regular grid aliasing (modes that vanish at every node are invisible to
    # leave-one-out: noise-free 16x16 benchmark, LOO 5e-12 where the held-out error was 4e-7).
    # Chasing them made the choice differ from run to run and across machines.
    floor2 = (loo_floor**2) * float(jnp.mean(jnp.sum(r * r, axis=1)))

    def fun(theta):
        v, g = _loo_value_and_grad(jnp.asarray(theta), sigma_arg, x, y0, JJ, r, w, jnp.float64(floor2),
                                   group_t, revolute, task, fixed_sigma)
        v, g = float(v), np.asarray(g)
        if not np.isfinite(v) or not np.all(np.isfinite(g)):
            return 1e10, np.zeros_like(theta)
        return v, g

    starts = [theta0]
    if not fixed_sigma and second_start:
        b, a, g, _ = unpack(jnp.asarray(theta0))
        G0 = _gram(Deformation(TorusKernel(b, g, revolute), GaussianKernel(a), task=task), x, y0, JJ)
        second = theta0.copy()
        second[-1] = np.clip(0.5 * np.log(1e-4 * float(jnp.trace(G0)) / G0.shape[0]), *bounds[-1])
        starts.append(second)
    import scipy.optimize  # here: 0.2 s of every command's start-up otherwise

    if max_iter == 0:  # score the start, moved into the limits (L-BFGS-B would still take a step)
        res = scipy.optimize.OptimizeResult(x=theta0, fun=fun(theta0)[0], nit=0)
    else:
        opts = {"maxiter": max_iter, "maxls": MAX_LINE_SEARCH}
        res = min((scipy.optimize.minimize(
            fun, t, jac=True, method="L-BFGS-B", bounds=bounds, options=opts,
            callback=None if progress is None else iteration_reporter(
                progress, f"  start {i + 1} of {len(starts)}", max_iter, "leave-one-out", PROGRESS_SECONDS))
            for i, t in enumerate(starts)), key=lambda o: o.fun)
    b, a, g, s = unpack(jnp.asarray(res.x))
    G = _gram(Deformation(TorusKernel(b, g, revolute), GaussianKernel(a), task=task), x, y0, JJ)
    s2 = float(s) ** 2 + 1e-13 * float(jnp.trace(G)) / G.shape[0]  # the sigma that was scored, floor included
    return Selection(tuple(float(v) for v in np.asarray(b)), float(a), float(g), float(np.sqrt(s2)),
                     float(np.sqrt(np.exp(res.fun))), int(res.nit), per_joint, residual_noise(G, r, s2),
                     _at_limits(np.asarray(res.x), bounds, names, group))


LIMIT_TOL = np.log(1.01)  # a value within 1% of a limit of the search box is on it


def _at_limits(theta: np.ndarray, bounds, names, group: np.ndarray) -> tuple:
    """The entries of :attr:`Selection.at_limits` for the log-parameters ``theta`` in their ``bounds``."""
    out = []
    for i, (name, (lo, hi)) in enumerate(zip(names, bounds)):
        side = "lower" if theta[i] <= lo + LIMIT_TOL else "upper" if theta[i] >= hi - LIMIT_TOL else None
        if side:
            joints = tuple(int(j) for j in np.flatnonzero(group == i)) if name == "joint_width" else ()
            out.append((name, side, float(np.exp(theta[i])), float(np.exp(lo if side == "lower" else hi)), joints))
    return tuple(out)


# What a value on a limit of the search means, by parameter and side.
_LIMIT_MEANING = {
    ("joint_width", "lower"): "the widest joint kernels allowed: a joint width is the torus kernel's "
                              "concentration, larger is narrower",
    ("joint_width", "upper"): "the narrowest joint kernels allowed: a joint width is the torus kernel's "
                              "concentration, larger is narrower",
    ("task_width", "lower"): "the narrowest task kernel allowed",
    ("task_width", "upper"): "the widest task kernel allowed: a correction nearly constant over the workspace "
                             "(a frame offset the nominal model lacks?)",
    ("gamma", "lower"): "the least weight of the joint-space deformation",
    ("gamma", "upper"): "the most weight of the joint-space deformation",
    ("sigma", "lower"): "the fit interpolates (noise-free data?)",
    ("sigma", "upper"): "the data term is as weak as allowed: the correction is smoothed away",
}
# The limits that say something about the data or the nominal model a user can act on; the others (smooth
# errors end on the widest joint kernels, the least gamma and the narrowest task kernel on most clean fits; noise-
# free data on the least sigma) are reported as information.
NOTEWORTHY_LIMITS = frozenset({("task_width", "upper"), ("sigma", "upper"), ("joint_width", "upper"),
                               ("gamma", "upper")})


def describe_limits(selection: Selection, joint_names=None) -> list[tuple[str, bool]]:
    """One ``(phrase, noteworthy)`` per parameter and side of ``selection`` on a limit of its search, e.g.
    ``("gamma 0.1 at its lower limit (the least weight of the joint-space deformation)", False)``; joint widths
    on the same limit are one phrase. ``noteworthy``: in :data:`NOTEWORTHY_LIMITS`."""
    groups: dict[tuple, list] = {}
    for name, side, value, limit, joints in selection.at_limits:
        groups.setdefault((name, side, f"{value:.3g}", f"{limit:.3g}"), []).extend(joints)
    out = []
    for (name, side, value, limit), joints in groups.items():
        label = name.replace("_", " ")
        if joints:
            label += f" of {', '.join(joint_names[j] if joint_names else f'q{j + 1}' for j in joints)}"
        out.append((f"{label} {value} at its {side} limit {limit} ({_LIMIT_MEANING[(name, side)]})",
                    (name, side) in NOTEWORTHY_LIMITS))
    return out


def residual_noise(G: Array, r: Array, s2: float) -> float:
    """Noise per coordinate from the training residual of the ridge fit, corrected for the
    degrees of freedom it used: ``sigma_hat^2 = |y - y_hat|^2 / (N m - tr H)`` with the hat matrix
    ``H = G A^-1``; since ``y - y_hat = s2 c`` and ``N m - tr H = s2 tr A^-1``, this is
    ``s2 |c|^2 / tr A^-1``."""
    n = G.shape[0]
    L = ridge_cholesky(G, s2)
    c = scipy.linalg.cho_solve((L, True), np.asarray(r).reshape(-1))
    tr_inv = float(np.sum(scipy.linalg.solve_triangular(L, np.eye(n), lower=True) ** 2))
    if s2 * tr_inv < 0.1 * n:  # the fit (nearly) interpolates: too few residual degrees of freedom
        return float("nan")
    return float(np.sqrt(s2 * float(c @ c) / tr_inv))


def default_limits(revolute: tuple[bool, ...], q: np.ndarray, y: np.ndarray, points: int = 1) -> dict:
    """Search box for the kernel parameters, at the scale of the data.

    Left alone, leave-one-out drifts to ever wider kernels: nearly constant fields whose small
    corrections need huge, cancelling momenta (5e5 and more, docs/method.md section 11). The linear
    model tolerates that, the geodesic does not (its momentum equation is quadratic in P). Capping
    the width at the size of the data keeps the nonlinear flow near its linearization:
    revolute concentration ``b >= 0.2`` (correlation still falls to 0.67 across the circle),
    prismatic and task widths at most a few times the data's extent, ``gamma`` in [0.1, 100].
    ``y: (N, 3 points)`` the measured positions; with several points per posture (markers on one link) the
    squared task distance is a sum over them, about ``points`` times one point's, and so are the task widths.
    """
    q, y = np.asarray(q), np.asarray(y)
    extent = float(np.max(np.ptp(y, axis=0))) if len(y) > 1 else 1.0
    extent *= float(np.sqrt(points))
    travel = np.ptp(q, axis=0) if len(q) > 1 else np.ones(q.shape[1])
    rev = np.asarray(revolute)
    lo = np.where(rev, 0.2, (0.05 * np.maximum(travel, 1e-3)) ** 2)
    hi = np.where(rev, 20.0, (3.0 * np.maximum(travel, 1e-3)) ** 2)
    return {"joint_width": (lo, hi), "task_width": ((0.05 * extent) ** 2, (3.0 * extent) ** 2), "gamma": (0.1, 100.0)}


def estimate_noise(selection: Selection, dim: int) -> float:
    """Measurement noise per coordinate (metres): the degrees-of-freedom corrected training residual
    of the selected model (:func:`residual_noise`). The selected sigma itself is not a noise level:
    with wide kernels it acts as a regularizer. When the selected model interpolates, the
    leave-one-out error per coordinate stands in: an upper bound (noise plus interpolation error)."""
    return selection.noise if np.isfinite(selection.noise) else selection.loo_rms / np.sqrt(dim)


# Revolute concentrations below default_limits' floor: the 6-axis arm's leave-one-out optimum (down to
# 0.02, correlation 0.96 across the circle), acceptable wherever the geodesic stays near its linearization.
RELAXED_REVOLUTE_FLOOR = 0.02


def relaxed_limits(limits: dict, revolute: tuple[bool, ...]) -> dict:
    """``limits`` with the revolute width floor lowered to ``RELAXED_REVOLUTE_FLOOR``."""
    lo, hi = limits["joint_width"]
    lo = np.where(np.asarray(revolute), RELAXED_REVOLUTE_FLOOR, np.broadcast_to(lo, (len(revolute),)))
    return {**limits, "joint_width": (lo, hi)}


def at_width_floor(selection: Selection, limits: dict, revolute: tuple[bool, ...]) -> bool:
    """Whether a revolute joint's selected concentration sits on the floor of ``limits`` (within 1%)."""
    lo = np.broadcast_to(np.asarray(limits["joint_width"][0], dtype=float), (len(revolute),))
    b = np.asarray(selection.joint_width)
    return bool(np.any(np.asarray(revolute) & (b <= 1.01 * lo)))
