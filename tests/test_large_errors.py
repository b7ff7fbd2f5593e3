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


def test_auto_keeps_the_linearization_where_the_flows_stall(large, monkeypatch):
    """The flows' Newton-Krylov made to fail: auto keeps the linearization, says why, and spends no
    continuation in sigma on flows it does not need (one momentum fit in all)."""
    import diffeocal.calibrators.diffeo as diffeo_mod
    from diffeocal.calibrators.auto import AutoCalibrator

    real, calls = diffeo_mod.fit_momenta, []

    def failing(*args, **kwargs):
        P, rep = real(*args, **kwargs)
        calls.append(kwargs["continuation"])
        rep.converged, rep.message = False, "made to fail by the test"
        return P, rep

    monkeypatch.setattr(diffeo_mod, "fit_momenta", failing)
    est = AutoCalibrator(PlanarChain((1.0, 0.5))).fit(large.x_train, large.y_train)
    c = est.choice_
    assert calls == [0]
    assert not c["nonlinear"]["converged"] and not c["nonlinear"]["kept"]
    assert c["method"] == "parametric+diffeo-linear" and "did not converge (made to fail" in c["reason"]
    lin = est.candidates_["parametric"]
    np.testing.assert_array_equal(est.predict(large.x_test), lin.predict(large.x_test))


def test_diffeo_continues_in_sigma_unless_told_not_to(large, monkeypatch):
    """``diffeo`` alone has no fallback model: a stalled Newton-Krylov is continued in sigma (8 stages by
    default); ``continuation=0`` switches that off, and bad values are refused."""
    import diffeocal.calibrators.diffeo as diffeo_mod
    from diffeocal.calibrators import DiffeoCalibrator

    real, calls = diffeo_mod.fit_momenta, []

    def record(*args, **kwargs):
        calls.append(kwargs["continuation"])
        return real(*args, **kwargs)

    monkeypatch.setattr(diffeo_mod, "fit_momenta", record)
    robot = PlanarChain((1.0, 0.5))
    q, y = large.x_train[:30], large.y_train[:30]
    DiffeoCalibrator(robot, sigma=1e-3).fit(q, y)
    DiffeoCalibrator(robot, sigma=1e-3, continuation=0).fit(q, y)
    assert calls == [8, 0]
    assert DiffeoCalibrator(robot, continuation=3).get_config()["continuation"] == 3
    with pytest.raises(ValueError, match="continuation"):
        DiffeoCalibrator(robot, continuation=-1)


def test_auto_keeps_the_linearization_where_the_flows_only_converge_with_grown_momenta(large, monkeypatch):
    """A growth limit no fit meets: the flows converge, but only with momenta past the limit, so the
    linearization is the model, and the reason says so."""
    from diffeocal.calibrators import DiffeoCalibrator
    from diffeocal.calibrators.auto import AutoCalibrator

    monkeypatch.setattr(DiffeoCalibrator, "max_momentum_growth", 1e-3)
    est = AutoCalibrator(PlanarChain((1.0, 0.5))).fit(large.x_train, large.y_train)
    c = est.choice_
    assert c["nonlinear"]["converged"] and not c["nonlinear"]["kept"]
    assert c["method"] == "parametric+diffeo-linear" and "the model is its linearization" in c["reason"]
    assert est.summary().method == "parametric+diffeo-linear"


def test_generalized_parametric_stage_keeps_the_true_geometry():
    """Least squares lets the base absorb part of the joint compliance under gravity (y off by about 0.2 m on
    the 4x arm); re-identified under the diffeo stage's covariance, the base comes near the arm's own (0.08, -0.06),
    and the linearized model predicts as well as on the least-squares stage."""
    from diffeocal.calibrators import DiffeoLinearCalibrator, ParametricCalibrator
    from diffeocal.calibrators.hybrid import ParametricThenDiffeoLinear

    b = rr_paper(n_grid=8, n_test=400, scale=4.0)
    robot = PlanarChain((1.0, 0.5))
    ols = ParametricCalibrator(robot).fit(b.x_train, b.y_train)
    est = ParametricThenDiffeoLinear(robot, auto=True, loss="squared").fit(b.x_train, b.y_train)
    true_base = np.array([0.08, -0.06])
    check = est.parametric_.report_["generalized_check"]
    assert est.parametric_.report_["generalized"] and check["kept"]
    assert check["loo_generalized"] <= 1.5 * check["loo_least_squares"]
    gls_off = np.linalg.norm(np.asarray(est.robot_.base[:2]) - true_base)
    ols_off = np.linalg.norm(np.asarray(ols.robot_.base[:2]) - true_base)
    # 8x8 grid: 0.205 m off by least squares, 0.060 m by GLS (16x16: 0.003 m, studies/rr_large_errors_sweep.py)
    assert ols_off > 0.1 and gls_off < 0.4 * ols_off, (ols.robot_.base, est.robot_.base)
    assert est.second_.robot is est.robot_
    err = lambda m: np.linalg.norm(m.predict(b.x_test) - b.y_test, axis=1).mean()  # noqa: E731
    h = est.second_.hyperparameters
    lin_ols = DiffeoLinearCalibrator(ols.robot_, **h, loss="squared").fit(b.x_train, b.y_train)
    assert err(est) < 1.5 * err(lin_ols)


def test_a_converged_fit_whose_momenta_grew_says_so(large, monkeypatch):
    """A growth limit no fit meets: ``diffeo`` keeps its converged fit (it has no other model) and its report
    says how far the momenta grew."""
    from diffeocal.calibrators import DiffeoCalibrator, ParametricCalibrator

    monkeypatch.setattr(DiffeoCalibrator, "max_momentum_growth", 1e-3)
    par = ParametricCalibrator(PlanarChain((1.0, 0.5))).fit(large.x_train, large.y_train)
    est = DiffeoCalibrator(par.robot_, auto=True, loss="squared").fit(large.x_train, large.y_train)
    rep = est.report_
    assert rep.converged and rep.momentum_growth > 1e-3 and "their linearization's, over 0.001x" in rep.message


@pytest.mark.slow  # a benchmark-sized accuracy study (256 grid points of the 4x arm, about 60 s)
def test_auto_is_as_good_as_its_linearization_on_the_4x_arm_noise_free():
    """16x16 grid, noise-free: leave-one-out's kernels give a converged flow whose momenta grew about 90x (it
    oscillates between the grid lines, 11x its linearization's held-out error); auto keeps the linearization
    there, or flows no worse than it (benchmarks/rr_large_errors.py)."""
    from diffeocal.calibrators.auto import AutoCalibrator
    from diffeocal.calibrators.hybrid import ParametricThenDiffeoLinear

    b = rr_paper(n_test=300, scale=4.0)
    robot = PlanarChain((1.0, 0.5))
    est = AutoCalibrator(robot).fit(b.x_train, b.y_train)
    lin = ParametricThenDiffeoLinear(robot, auto=True).fit(b.x_train, b.y_train)
    err = lambda m: np.linalg.norm(m.predict(b.x_test) - b.y_test, axis=1).mean()  # noqa: E731
    assert est.choice_["base"] == "parametric"
    assert err(est) <= 1.1 * err(lin), (err(est), err(lin), est.choice_["reason"])
