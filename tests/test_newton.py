"""The Newton-Krylov solver (core.newton): the forcing term and the rounding-floor stop, on small systems whose
solution and rounding floor are known."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffeocal.core.newton import newton_krylov

N = 40
_rng = np.random.default_rng(3)
A = jnp.asarray(np.eye(N) + 0.3 * _rng.standard_normal((N, N)) / np.sqrt(N))
U_TRUE = jnp.asarray(_rng.uniform(-1.0, 1.0, N))
B = A @ U_TRUE + 0.5 * U_TRUE**3


def cubic(u, data):
    """``A u + u^3 / 2 - b``: a mildly nonlinear system with the solution ``U_TRUE``."""
    return A @ u + 0.5 * u**3 - B


def noisy(u, data):
    """:func:`cubic` plus a deterministic +-1e-9 that flips sign from step to step and that the Jacobian does not
    see, so that no step can remove it: a floor like rounding's."""
    return cubic(u, data) + 1e-9 * jax.lax.stop_gradient(jnp.sign(jnp.sin(1e13 * u)))


def identity(v, data):
    return v


@pytest.mark.parametrize("eta_max", [0.0, 0.9])
def test_converges_to_the_solution_with_and_without_the_forcing_term(eta_max):
    u, rep = newton_krylov(cubic, identity, jnp.zeros(N), None, tol=1e-12, eta_max=eta_max)
    assert rep.converged, rep.message
    assert float(jnp.max(jnp.abs(u - U_TRUE))) < 1e-10
    assert all(f >= 1e-6 for f in rep.forcing)  # never tighter than krylov_rtol
    if eta_max == 0.0:
        assert set(rep.forcing) == {1e-6}
    else:
        assert rep.forcing[0] == pytest.approx(0.9)  # the first step only roughly solved
        assert rep.forcing[-1] < 0.1  # tightened as Newton converged


def test_forcing_term_saves_krylov_iterations_where_newton_is_far_from_the_solution():
    start = jnp.full(N, 3.0)  # far: the cubic term dominates
    _, fixed = newton_krylov(cubic, identity, start, None, tol=1e-12, eta_max=0.0)
    _, forced = newton_krylov(cubic, identity, start, None, tol=1e-12)
    assert fixed.converged and forced.converged
    assert sum(forced.krylov_iterations) < sum(fixed.krylov_iterations)


def test_a_residual_at_its_rounding_floor_counts_as_converged_below_floor_tol():
    u, rep = newton_krylov(noisy, identity, jnp.zeros(N), None, tol=1e-14, floor_tol=1e-7)
    assert rep.converged and "rounding" in rep.message, rep.message
    assert 1e-14 < rep.residual_norms[-1] <= 1e-7
    assert float(jnp.max(jnp.abs(u - U_TRUE))) < 1e-7


def test_without_floor_tol_the_same_floor_is_not_called_converged():
    _, rep = newton_krylov(noisy, identity, jnp.zeros(N), None, tol=1e-14, max_iter=30)
    assert not rep.converged
    assert "rounding" not in rep.message


def test_a_floor_tol_under_the_floor_does_not_hide_the_failure():
    # floor_tol below the floor: the stop must not trigger, the solve is reported as not converged.
    _, rep = newton_krylov(noisy, identity, jnp.zeros(N), None, tol=1e-14, floor_tol=1e-13, max_iter=30)
    assert not rep.converged
    assert rep.residual_norms[-1] > 1e-13
