"""An arm with four times the paper's errors (issue 4): the default method converges; an unconverged
fit says so."""

import numpy as np
import pytest

from diffeocal import PlanarChain
from diffeocal.compare import compare_methods, format_markdown, make_calibrator
from diffeocal.datasets import rr_paper


@pytest.fixture(scope="module")
def large():
    # 8x8 grid instead of the paper's 16x16: the same arm, a fit 16x cheaper.
    return rr_paper(n_grid=8, n_test=400, noise=1e-4, scale=4.0)


def test_large_error_arm_has_large_errors(large):
    import jax

    nominal = np.linalg.norm(np.asarray(jax.vmap(PlanarChain((1.0, 0.5)).fk)(large.x_test)) - large.y_test, axis=1)
    assert nominal.mean() > 0.4  # four times the paper's ~0.13 m


def test_default_method_converges_on_a_large_error_arm(large):
    robot = PlanarChain((1.0, 0.5))
    est = make_calibrator("auto", robot).fit(large.x_train, large.y_train)
    c = est.choice_
    # The parametric stage removes most of the error; without it Newton-Krylov from k0 stalls.
    assert c["base"] == "parametric" and c["method"] == "parametric+diffeo"
    assert est.report_ is not None and est.report_.converged, c
    assert c["nonlinear"]["converged"] and "converged" in c["nonlinear"]["message"]
    err = np.linalg.norm(est.predict(large.x_test) - large.y_test, axis=1).mean()
    lin = np.linalg.norm(est.candidates_["parametric"].predict(large.x_test) - large.y_test, axis=1).mean()
    assert err < 1e-3  # from 0.5 m; noise 1e-4 m on 64 points
    assert err <= 1.2 * lin  # the nonlinear fit is not worse than its own linearization


def test_an_unconverged_fit_is_flagged(large):
    robot = PlanarChain((1.0, 0.5))
    # A tolerance below rounding error cannot be met: the fit must say so, and the table must show it.
    res = compare_methods(robot, large.x_train, large.y_train, large.x_test[:50], large.y_test[:50],
                          methods=["diffeo"], diffeo_options={"tol": 1e-18, "max_iter": 3})
    entry = res["methods"]["diffeo"]
    assert entry["converged"] is False and entry["note"]
    assert "diffeo (not converged)" in format_markdown(res)
