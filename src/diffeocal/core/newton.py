"""Inexact Newton-Krylov with backtracking, for square systems ``F(u) = 0``.

Each step solves ``DF(u) du = -F(u)`` by right-preconditioned GMRES on exact Jacobian-vector
products (``jax.linearize``) to a relative tolerance ``eta_k`` (the forcing term), then backtracks on
``|F|`` (Armijo). A trial point whose residual is not finite, or whose step is absurdly large, counts
as a blown-up geodesic: the step is halved.

The forcing term is Eisenstat and Walker's choice 2 with Kelley's safeguards (C. T. Kelley, *Solving
Nonlinear Equations with Newton's Method*, SIAM 2003, section 3.2.3):
``eta_k = min(eta_max, max(gamma |F_k|^2 / |F_{k-1}|^2, gamma eta_{k-1}^2 [if > 0.1], 0.5 tol / |F_k|))``,
never below ``krylov_rtol``. Far from the solution it asks GMRES for a rough step; near it the
quadratic term tightens it, and the last term keeps it from solving past the tolerance.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse.linalg
from jax import Array


@dataclass
class NewtonReport:
    converged: bool = False
    iterations: int = 0
    residual_norms: list[float] = field(default_factory=list)
    krylov_iterations: list[int] = field(default_factory=list)
    forcing: list[float] = field(default_factory=list)  # GMRES's relative tolerance at each step
    step_sizes: list[float] = field(default_factory=list)
    backtracks: int = 0
    blowups: int = 0
    seconds: float = 0.0
    message: str = ""
    residual: Array | None = None


@functools.lru_cache(maxsize=32)
def compiled_system(residual, precondition):
    """Jitted residual, JVP and preconditioner, made once per pair of functions: pass module-level
    functions (not fresh lambdas), so that every later fit of the same shapes skips compilation."""
    F = jax.jit(residual)
    jvp = jax.jit(lambda u, v, data: jax.jvp(lambda w: residual(w, data), (u,), (v,))[1])
    return F, jvp, jax.jit(precondition)


def newton_krylov(
    residual: Callable[[Array, Any], Array],
    precondition: Callable[[Array, Any], Array],
    u0: Array,
    data: Any,
    *,
    tol: float,
    max_iter: int = 20,
    krylov_dim: int = 150,
    krylov_rtol: float = 1e-6,
    eta_max: float = 0.9,
    floor_tol: float | None = None,
    max_backtracks: int = 12,
    stall_window: int = 4,
    callback: Callable[[int, float, float], None] | None = None,
) -> tuple[Array, NewtonReport]:
    """Solve ``residual(u, data) = 0`` from ``u0``; ``precondition(v, data)`` approximates ``DF^-1 v``.

    Converged when ``max|F| <= tol``, or when ``max|F| <= floor_tol`` stops falling: a full Newton step
    that fails to halve it, a step the line search shortened, a line search that finds no decrease, or the
    stall test below (rounding, not the solver, then limits the residual: going on cannot help). Stops
    early, not converged, when ``max|F|`` falls less than 2x over ``stall_window`` steps. ``eta_max=0`` turns
    the forcing term off (every GMRES solve to ``krylov_rtol``). ``callback(iteration, max|F|, step)`` reports progress.
    """
    t0 = time.perf_counter()
    report = NewtonReport()
    F, jvp, prec = compiled_system(residual, precondition)


    def direction(u, Fu, data, rtol):
        # Right-preconditioned GMRES in SciPy on compiled JVPs: compiles in a fraction of the time
        # of a jitted Krylov loop, and stops as soon as the relative tolerance is met.
        n = u.shape[0]
        count = [0]

        def mv(w):
            count[0] += 1
            return np.array(jvp(u, prec(jnp.asarray(w), data), data))

        A = scipy.sparse.linalg.LinearOperator((n, n), matvec=mv, dtype=np.float64)
        # A long restart: far from linear (the 4x-error arm) the preconditioned Jacobian needs 100+
        # directions, and restarting every 40 stalled Newton there; converged solves end early anyway.
        w, _ = scipy.sparse.linalg.gmres(A, -np.array(Fu), rtol=rtol, atol=0.0,
                                         restart=min(krylov_dim, n), maxiter=3)
        report.krylov_iterations.append(count[0])
        return prec(jnp.asarray(w), data)

    u = u0
    Fu = F(u, data)
    norm = float(jnp.max(jnp.abs(Fu)))
    if not np.isfinite(norm):
        report.message = "the initial guess gives a non-finite residual"
        report.residual = Fu
        report.seconds = time.perf_counter() - t0
        return u, report
    report.residual_norms.append(norm)
    if callback:
        callback(0, norm, 0.0)
    unorm = float(jnp.max(jnp.abs(u))) + 1.0
    l2 = float(jnp.linalg.norm(Fu))
    eta, l2_prev, at_floor = eta_max, None, False
    for it in range(1, max_iter + 1):
        if norm <= tol or at_floor:
            break
        if l2_prev is not None:
            e = 0.9 * (l2 / l2_prev) ** 2
            if 0.9 * eta**2 > 0.1:  # do not tighten faster than the convergence has shown it can go
                e = max(e, 0.9 * eta**2)
            eta = min(eta_max, max(e, 0.5 * tol / l2))
        rtol = max(krylov_rtol, eta)
        report.forcing.append(rtol)
        du = direction(u, Fu, data, rtol)
        if not bool(jnp.all(jnp.isfinite(du))):
            report.message = f"Newton step {it}: the Krylov solve returned a non-finite direction"
            break
        t, accepted = 1.0, False
        for _ in range(max_backtracks):
            if float(jnp.max(jnp.abs(t * du))) > 1e3 * unorm:  # exploding momenta: shrink first
                report.blowups += 1
                t *= 0.5
                continue
            trial = u + t * du
            Ft = F(trial, data)
            l2t = float(jnp.linalg.norm(Ft))
            if not np.isfinite(l2t):
                report.blowups += 1
            elif l2t <= (1.0 - 1e-4 * t) * l2:
                accepted = True
                break
            report.backtracks += 1
            t *= 0.5
        if not accepted:
            if floor_tol is not None and norm <= floor_tol:  # rounding noise decides the line search
                at_floor = True
            else:
                report.message = f"Newton step {it}: no decrease of the residual after {max_backtracks} halvings"
            break
        u, Fu, l2_prev, l2 = trial, Ft, l2, l2t
        norm_prev, norm = norm, float(jnp.max(jnp.abs(Fu)))
        # Below the floor a step the line search had to shorten is rounding's doing too (the 4x-error planar
        # arm: two more steps of length 1/8 and 1/512 after reaching 3e-11, 5 s, nothing gained).
        at_floor = floor_tol is not None and norm <= floor_tol and (t < 1.0 or norm > 0.5 * norm_prev)
        unorm = max(unorm, float(jnp.max(jnp.abs(u))) + 1.0)
        report.iterations = it
        report.residual_norms.append(norm)
        report.step_sizes.append(t)
        if callback:
            callback(it, norm, t)
        past = report.residual_norms[-1 - stall_window] if len(report.residual_norms) > stall_window else np.inf
        if norm > 0.5 * past and norm > tol:  # Newton has lost its quadratic convergence
            if floor_tol is not None and norm <= floor_tol:
                at_floor = True
            else:
                report.message = f"stalled: max |F| = {norm:.2e} fell less than 2x over {stall_window} Newton steps"
            break
    report.residual = Fu
    report.converged = norm <= tol or at_floor
    if norm <= tol:
        report.message = f"converged: max |F| = {norm:.2e} <= {tol:.1e} in {report.iterations} Newton steps"
    elif at_floor:
        report.message = (f"converged to rounding: max |F| = {norm:.2e} <= {floor_tol:.1e} stopped falling after "
                          f"{report.iterations} Newton steps")
    elif not report.message:
        report.message = f"not converged after {max_iter} Newton steps: max |F| = {norm:.2e} > {tol:.1e}"
    report.seconds = time.perf_counter() - t0
    return u, report
