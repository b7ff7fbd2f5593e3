"""Fitting the momenta (method.md section 5).

Solves ``k1(x_i; P) + sigma^2 P_i = y_i`` by Newton-Krylov from the linearized solution
``P = (G + sigma^2 I)^-1 (y - k0(x))``, preconditioned by ``(G + sigma^2 I)^-1``. For the linearized
model ``k1 = k0 + G P`` this system is exactly the stationarity of the energy (16); the Jacobian of
``P -> k1(x; P)`` at ``P = 0`` is ``G``, so the first Newton step from zero is the linear solution.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax import Array

from diffeocal.core.cbd import Deformation, Robot, nominal, predict_at
from diffeocal.core.linear import induced_gram
from diffeocal.core.newton import newton_krylov


@dataclass
class FitReport:
    """What the solver did: iterations, residuals, energy terms and time (seconds)."""

    converged: bool
    message: str
    iterations: int
    residual_norms: list[float]
    backtracks: int
    blowups: int
    energy_joint: float
    energy_task: float
    data_term: float
    train_rms: float
    train_max: float
    max_momentum: float
    seconds_total: float
    seconds_newton: float

    def to_dict(self) -> dict:
        return asdict(self)


def _residual(u, data):
    k0, deform, x, y, s2 = data
    P = u.reshape(y.shape)
    return (predict_at(k0, deform, x, P, x) - y + s2 * P).reshape(-1)


def _precondition(v, data_and_factor):
    return jsl.cho_solve((data_and_factor[-1], True), v)


def fit_momenta(
    k0: Robot,
    deform: Deformation,
    x: Array,
    y: Array,
    sigma: float,
    *,
    tol: float | None = None,
    max_iter: int = 20,
    callback: Callable[[int, float, float], None] | None = None,
) -> tuple[Array, FitReport]:
    """Momenta ``P: (N, m)`` with ``k1(x; P) + sigma^2 P = y``; ``tol`` on max |residual| (metres)."""
    t0 = time.perf_counter()
    x, y = jnp.asarray(x), jnp.asarray(y)
    s2 = float(sigma) ** 2
    y0, _ = nominal(k0, x)
    if tol is None:
        tol = 1e-11 * max(1.0, float(jnp.max(jnp.abs(y))))
    G = jax.jit(induced_gram)(k0, deform, x)
    L = jax.jit(jnp.linalg.cholesky)(G + s2 * jnp.eye(G.shape[0]))
    if not bool(jnp.all(jnp.isfinite(L))):
        raise FloatingPointError("the induced Gram G + sigma^2 I is not positive definite: increase sigma")
    u0 = jsl.cho_solve((L, True), (y - y0).reshape(-1))
    data = (k0, deform, x, y, s2, L)
    u, rep = newton_krylov(lambda u, d: _residual(u, d[:5]), _precondition, u0, data, tol=tol,
                           max_iter=max_iter, callback=callback)
    P = u.reshape(y.shape)
    # The residual returned by the solver is k1 - y + sigma^2 P, so the data term costs nothing more;
    # H_V(0) + H_W(0) = 1/2 P^T G P and H_W(0) = 1/2 P^T K_W P need no shooting.
    res = np.asarray(rep.residual).reshape(y.shape) - s2 * np.asarray(P)
    err = np.linalg.norm(res, axis=1)
    Pn = np.asarray(P)
    h_w = 0.5 * float(np.sum(Pn * (np.asarray(deform.task_kernel(y0, y0)) @ Pn)))
    h_v = 0.5 * float(u @ (G @ u)) - h_w
    data_term = 0.5 * float(np.sum(res**2))
    report = FitReport(
        converged=rep.converged, message=rep.message, iterations=rep.iterations,
        residual_norms=rep.residual_norms, backtracks=rep.backtracks, blowups=rep.blowups,
        energy_joint=h_v, energy_task=h_w, data_term=data_term,
        train_rms=float(np.sqrt(np.mean(err**2))), train_max=float(err.max()),
        max_momentum=float(jnp.max(jnp.abs(P))), seconds_total=time.perf_counter() - t0,
        seconds_newton=rep.seconds)
    return P, report
