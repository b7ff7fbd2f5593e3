"""Fitting the momenta (docs/method.md section 5).

Solves ``k1(x_i; P) + sigma^2 P_i = y_i`` by Newton-Krylov from the linearized solution
``P = (G + sigma^2 I)^-1 (y - k0(x))``, preconditioned by ``(G + sigma^2 I)^-1``. For the linearized
model ``k1 = k0 + G P`` this system is exactly the stationarity of the energy (16); the Jacobian of
``P -> k1(x; P)`` at ``P = 0`` is ``G``, so the first Newton step from zero is the linear solution.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from typing import Callable

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax import Array

from diffeocal.core.cbd import Deformation, Robot, nominal_jit, predict_at
from diffeocal.core.linear import induced_gram_jit, ridge_factor_jit
from diffeocal.core.newton import compiled_system, newton_krylov


@dataclass
class _SolverReport:
    """What every momentum solver reports: outcome, fit at the measurements, size of P, time (s)."""

    converged: bool
    message: str
    iterations: int
    data_term: float
    train_rms: float
    train_max: float
    max_momentum: float
    seconds_total: float

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class FitReport(_SolverReport):
    """Newton-Krylov: residual history, backtracking, energy terms, and ``momentum_growth``:
    ``max |P| / max |P_lin|`` (``linear_max_momentum``) with ``P_lin = (G + sigma^2 W^-1)^-1 (y - k0(x))``
    the linearized solution, how far the flow's nonlinearity pushed the momenta from their linearization."""

    residual_norms: list[float]
    backtracks: int
    blowups: int
    energy_joint: float
    energy_task: float
    seconds_newton: float
    momentum_growth: float = float("nan")
    linear_max_momentum: float = float("nan")


def _residual(u, data):
    k0, deform, x, y, s2 = data[:5]  # data[5] is the preconditioner's factor
    P = u.reshape(x.shape[0], -1)
    return (deform.task.minus(predict_at(k0, deform, x, P, x), y) + s2 * P).reshape(-1)




def _precondition(v, data_and_factor):
    return jsl.cho_solve((data_and_factor[-1], True), v)


def linearization_defect(k0: Robot, deform: Deformation, x: Array, y: Array, sigma: float) -> float:
    """How far the geodesic model strays from its linearization at the linear solution
    ``P = (G + sigma^2 I)^-1 (y - k0(x))``: ``max_i |F_i(P)| / max_i |(G P)_i|``, where
    ``F(P) = k1(x; P) - y + sigma^2 P`` is the residual the nonlinear fit solves. At the linear solution
    ``y - k0(x) = (G + sigma^2 I) P``, so ``F = k1(x; P) - k0(x) - G P``: the geodesic's departure from its
    linearization, relative to the size of the correction.

    Near zero, the nonlinear fit starts in its linearization's basin and keeps its accuracy; of order
    one, the momenta are so large that the flow is far from linear (wide kernels with cancelling
    momenta, docs/method.md section 10), and the nonlinear model may be worse than the linear one. Computed
    with the fit's own compiled functions: a fit of the same shapes and flow that follows compiles
    nothing new.
    """
    x, y = jnp.asarray(x), jnp.asarray(y)
    s2 = float(sigma) ** 2
    r0 = deform.task.minus(y, nominal_jit(k0, x, deform.task)[0])
    G = induced_gram_jit(k0, deform, x)
    L = ridge_factor_jit(G, jnp.broadcast_to(s2, r0.shape).reshape(-1))
    u = jsl.cho_solve((L, True), r0.reshape(-1))
    F = compiled_system(_residual, _precondition)[0]
    defect = jnp.linalg.norm(F(u, (k0, deform, x, y, s2, L)).reshape(r0.shape), axis=1)
    step = jnp.linalg.norm((G @ u).reshape(r0.shape), axis=1)
    return float(jnp.max(defect) / jnp.maximum(jnp.max(step), 1e-300))


def _jacobian(u: Array, data, chunk: int) -> Array:
    """``dF/du`` ``(K, K)`` of the fit's residual at ``u``, from one linearization and ``chunk`` JVPs at a time
    (all ``K = N m`` at once would hold ``K`` copies of every intermediate of the integrator)."""
    jvp = jax.linearize(lambda v: _residual(v, data), u)[1]
    k = u.shape[0]
    basis = jnp.concatenate([jnp.eye(k), jnp.zeros(((-k) % chunk, k))]).reshape(-1, chunk, k)
    return jax.lax.map(jax.vmap(jvp), basis).reshape(-1, k)[:k].T


_jacobian_jit = jax.jit(_jacobian, static_argnums=2)


def nonlinear_loo_residuals(k0: Robot, deform: Deformation, x: Array, y: Array, P: Array, sigma: float, *,
                            weights: Array | None = None, chunk: int = 64) -> np.ndarray:
    """Leave-one-out residuals ``(N, m)`` of the fitted flow model, to first order about its solution.

    Leaving measurement ``i`` out drops its equation and its momentum: ``F_j(P + d) = 0`` for ``j != i``
    and ``(P + d)_i = 0``, with ``F(P) = k1(x; P) - y + sigma^2 W^-1 P`` the residual the fit solved. To
    first order ``DF d = E_i u``, so ``d_i = B_i u = -P_i`` with ``B_i`` the ``i``-th ``m x m`` diagonal
    block of ``DF^-1``, and the held-out residual ``k1(x_i; P + d) - y_i = F_i(P + d) = u`` is

        ``e_i = -B_i^-1 P_i``.

    For the linearized model ``DF = G + sigma^2 W^-1`` and this is its exact leave-one-out
    (:func:`diffeocal.core.hyper.loo_residuals`), so the two models are scored alike. ``DF`` comes from
    ``N m`` JVPs through the integrator, ``chunk`` at a time.
    """
    x, y, P = jnp.asarray(x), jnp.asarray(y), jnp.asarray(P)
    n, m = P.shape
    s2 = float(sigma) ** 2 * (1.0 if weights is None else 1.0 / jnp.asarray(weights, dtype=jnp.float64)[:, None])
    DF = np.asarray(_jacobian_jit(P.reshape(-1), (k0, deform, x, y, s2), int(chunk)))
    Dinv = np.linalg.inv(DF).reshape(n, m, n, m)
    B = Dinv[np.arange(n), :, np.arange(n), :]  # (N, m, m)
    return -np.linalg.solve(B, np.asarray(P)[..., None])[..., 0]


def _last_norm(rep) -> float:
    # A solve that failed before its first step (a non-finite initial residual) has no norms.
    return rep.residual_norms[-1] if rep.residual_norms else float("inf")


def fit_momenta(
    k0: Robot,
    deform: Deformation,
    x: Array,
    y: Array,
    sigma: float,
    *,
    tol: float | None = None,
    floor_tol: float | None = None,
    max_iter: int = 20,
    continuation: int = 8,
    callback: Callable[[int, float, float], None] | None = None,
    weights: Array | None = None,
    direct: tuple[Array, FitReport] | None = None,
    points: int = 1,
    error_dims: int | None = None,
) -> tuple[Array, FitReport]:
    """Momenta ``P: (N, m)`` with ``k1(x; P) + sigma^2 P = y``; ``tol`` on max |residual| (metres).
    The report's training errors are per measured point: with ``points`` points per measurement (``m = 3P``),
    the RMS over them; ``error_dims``: of the residual's first coordinates only (3 for poses: the position's,
    in metres, not mixed with the scaled rotation).

    ``floor_tol`` (default ``100 tol``): at or below it, a full Newton step that fails to halve the
    residual ends the solve as converged; the residual is then at the rounding floor of the flow
    (float64 sums of kernel-weighted momenta), which ``tol`` may lie under.

    If the direct solve stalls, it is redone by continuation over ``continuation`` stages of
    decreasing sigma (0 disables it); the better of the two is returned, with a message.
    ``direct``: the result of an earlier call with the same arguments and ``continuation=0``, which
    stands in for the direct solve (it is deterministic), so that only the continuation runs.
    ``weights: (N,)`` (a robust data term, :mod:`diffeocal.core.robust`) solve
    ``k1(x_i; P) + sigma^2 / w_i P_i = y_i`` instead, the stationarity of the weighted energy.
    """
    t0 = time.perf_counter()
    x, y = jnp.asarray(x), jnp.asarray(y)
    s2 = float(sigma) ** 2
    inv_w = 1.0 if weights is None else 1.0 / jnp.asarray(weights, dtype=jnp.float64)[:, None]
    y0 = nominal_jit(k0, x, deform.task)[0]
    r0 = deform.task.minus(y, y0)  # (N, m): what the momenta must explain, in tangent coordinates
    if tol is None:
        tol = 1e-11 * max(1.0, float(jnp.max(jnp.abs(y))))
    floor_tol = max(tol, 100.0 * tol if floor_tol is None else float(floor_tol))
    G = induced_gram_jit(k0, deform, x)
    linear = {}  # the linearized solution at the target sigma: the yardstick of momentum_growth

    def solve(s2k, u0, tol_k, iters, cb):
        s2k = s2k * inv_w  # sigma_i^2 = sigma^2 / w_i, (N, 1) when weighted
        L = ridge_factor_jit(G, jnp.broadcast_to(s2k, r0.shape).reshape(-1))  # G + diag(sigma_i^2)
        if not bool(jnp.all(jnp.isfinite(L))):
            raise FloatingPointError("the induced Gram G + sigma^2 I is not positive definite: increase sigma")
        if u0 is None:  # the linearized solution, which is also the first Newton step from P = 0
            u0 = jsl.cho_solve((L, True), r0.reshape(-1))
            linear.setdefault("u", u0)
        return newton_krylov(_residual, _precondition, u0, (k0, deform, x, y, s2k, L),
                             tol=tol_k, floor_tol=max(tol_k, floor_tol), max_iter=iters, callback=cb)

    if direct is not None:
        if direct[1].converged or not continuation:
            return direct
        linear["u"] = None  # the direct solve's yardstick is in its report
        u, rep = None, direct[1]  # only its outcome is needed, unless it stays the better one
    else:
        u, rep = solve(s2, None, tol, max_iter, callback)
    if not rep.converged and continuation:
        # Continuation in sigma: a larger sigma makes the system better conditioned and closer to
        # linear; each stage starts from the previous solution, so Newton stays in its basin.
        r_scale = float(jnp.sqrt(jnp.mean(r0**2)))
        s_start = max(float(sigma), 1e-2 * r_scale)
        ladder = s_start * (float(sigma) / s_start) ** (np.arange(1, continuation + 1) / continuation)
        u_k, steps, history = None, 0, []
        for k, s_k in enumerate([s_start, *ladder]):
            last = k == continuation
            u_k, rep_k = solve(s_k**2, u_k, tol if last else max(tol, 1e-9 * r_scale), max_iter, None)
            steps += rep_k.iterations
            history += rep_k.residual_norms
            if callback and rep_k.residual_norms:
                callback(steps, rep_k.residual_norms[-1], s_k)
        rep_k.message = (f"{rep_k.message} (after continuation in sigma from {s_start:.1e} in "
                         f"{continuation} stages, {steps} Newton steps in all; the direct solve stalled at "
                         f"{_last_norm(rep):.1e})")
        if rep_k.converged or _last_norm(rep_k) < _last_norm(rep):
            u, rep = u_k, rep_k
            rep.iterations, rep.residual_norms = steps, history
        elif direct is not None:  # the earlier solve stays the answer; its report counts this call's time too
            return direct[0], replace(direct[1], seconds_total=direct[1].seconds_total + time.perf_counter() - t0)
    P = u.reshape(r0.shape)
    # The residual returned by the solver is k1 - y + sigma^2 P, so the data term costs nothing more;
    # H_V(0) + H_W(0) = 1/2 P^T G P and H_W(0) = 1/2 P^T K_W P need no shooting.
    res = np.asarray(rep.residual).reshape(r0.shape) - s2 * np.asarray(inv_w) * np.asarray(P)
    err = np.linalg.norm(res[:, :error_dims], axis=1) / np.sqrt(points)
    if weights is not None:  # the training error of the measurements in the fit (a left-out one has weight ~0)
        err = err[np.asarray(weights) > 1e-20] if np.any(np.asarray(weights) > 1e-20) else err
    Pn = np.asarray(P)
    h_w = 0.5 * float(np.sum(Pn * (np.asarray(deform.task_gram(y0, y0)) @ Pn)))
    h_v = 0.5 * float(u @ (G @ u)) - h_w
    data_term = 0.5 * float(np.sum(res**2))
    lin_max = (float(jnp.max(jnp.abs(linear["u"]))) if linear.get("u") is not None
               else direct[1].linear_max_momentum)
    growth = float(jnp.max(jnp.abs(u))) / lin_max if lin_max > 0 else float("nan")
    report = FitReport(
        converged=rep.converged, message=rep.message, iterations=rep.iterations,
        residual_norms=rep.residual_norms, backtracks=rep.backtracks, blowups=rep.blowups,
        energy_joint=h_v, energy_task=h_w, data_term=data_term,
        train_rms=float(np.sqrt(np.mean(err**2))), train_max=float(err.max()),
        max_momentum=float(jnp.max(jnp.abs(P))),
        seconds_total=time.perf_counter() - t0 + (0.0 if direct is None else direct[1].seconds_total),
        seconds_newton=rep.seconds, momentum_growth=growth, linear_max_momentum=lin_max)
    return P, report
