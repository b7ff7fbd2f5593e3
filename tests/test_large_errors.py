"""An arm with four times the paper's errors (issue 4): the default method converges; an unconverged
fit says so."""

import numpy as np
import pytest

from diffeocal import PlanarChain
from diffeocal.compare import compare_methods, format_markdown, make_calibrator
from diffeocal.datasets import rr_paper


def _first_fit_fails(monkeypatch):
    """Make the first momentum fit of the test report no convergence (its momenta stay as they are)."""
    import diffeocal.calibrators.diffeo as diffeo_mod

    real, calls = diffeo_mod.fit_momenta, []

    def first_fails(*args, **kwargs):
        P, rep = real(*args, **kwargs)
        calls.append(rep.converged)
        if len(calls) == 1:
            rep.converged, rep.message = False, "made to fail by the test"
        return P, rep

    monkeypatch.setattr(diffeo_mod, "fit_momenta", first_fails)


def _selected_on_the_parametric_stage(data):
    """A squared-loss diffeo estimator on the parametric stage of ``data``, the prepared data and its
    leave-one-out selection within the default limits: ``(est, q, y, sel, limits)``."""
    from diffeocal.calibrators import DiffeoCalibrator, ParametricCalibrator
    from diffeocal.core.hyper import default_limits, select_hyperparameters

    par = ParametricCalibrator(PlanarChain((1.0, 0.5))).fit(data.x_train, data.y_train)
    est = DiffeoCalibrator(par.robot_, loss="squared")
    q, y = est._prepare(data.x_train, data.y_train)
    limits = default_limits((True, True), q, y)
    return est, q, y, select_hyperparameters(par.robot_, q, y, limits=limits), limits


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


def test_kernels_are_narrowed_where_the_geodesic_does_not_converge(large):
    """Wide kernels with cancelling momenta (what leave-one-out picks for the 16x16 grid at noise 1e-4) stall
    Newton-Krylov; the fit then moves the selection into narrower limits and keeps the choice that converges."""
    import jax.numpy as jnp

    from diffeocal.calibrators import DiffeoCalibrator, ParametricCalibrator
    from diffeocal.core.cbd import nominal
    from diffeocal.core.hyper import Selection, default_limits, loo_residuals
    from diffeocal.core.linear import induced_gram

    par = ParametricCalibrator(PlanarChain((1.0, 0.5))).fit(large.x_train, large.y_train)
    est = DiffeoCalibrator(par.robot_, loss="squared", flow="geodesic")  # the stationary flow converges there
    q, y = est._prepare(large.x_train, large.y_train)
    limits = default_limits((True, True), q, y)
    h = {"joint_width": (0.2, 0.2), "task_width": float(limits["task_width"][1]), "gamma": 0.1, "sigma": 1e-4}
    G = induced_gram(par.robot_, est._deformation(h), jnp.asarray(q))
    r = jnp.asarray(y) - nominal(par.robot_, jnp.asarray(q))[0]
    loo = float(np.sqrt(np.mean(np.sum(np.asarray(loo_residuals(G, r, h["sigma"] ** 2)) ** 2, axis=1))))
    wide = Selection(h["joint_width"], h["task_width"], h["gamma"], h["sigma"], loo, 1, True, float("nan"))
    P, rep = est._fit_narrowing(q, y, wide, limits, None)
    steps = est.narrowing_
    assert steps[0]["factor"] == 1.0 and not steps[0]["converged"]
    assert rep.converged and steps[-1]["converged"] and steps[-1]["factor"] == 0.5
    h = est.hyperparameters_
    assert min(h["joint_width"]) >= 4 * 0.2 * (1 - 1e-9)  # half the width: four times the concentration
    assert h["task_width"] <= 0.25 * limits["task_width"][1] * (1 + 1e-9)
    assert est.selection_.hyperparameters == h and est.selection_.loo_rms <= 4 * loo
    est._set_state(q, P)
    est.fitted_ = True
    err = np.linalg.norm(est.predict(large.x_test) - large.y_test, axis=1).mean()
    assert err < 1e-3


def test_auto_keeps_a_narrowed_flow_that_converged(large, monkeypatch):
    """The first Newton-Krylov attempt is made to fail; auto then narrows the kernels and keeps the converged
    flows at the narrowed selection."""
    from diffeocal.calibrators.auto import AutoCalibrator

    _first_fit_fails(monkeypatch)
    est = AutoCalibrator(PlanarChain((1.0, 0.5))).fit(large.x_train, large.y_train)
    c = est.choice_
    steps = c["nonlinear"]["narrowing"]
    assert not steps[0]["converged"] and steps[-1]["converged"] and steps[-1]["factor"] == 0.5
    assert c["nonlinear"]["converged"] and c["nonlinear"]["kept"] and "2x narrower adopted" in c["reason"]
    assert c["method"] == "parametric+diffeo" and est.selection_.hyperparameters == steps[-1]["hyperparameters"]


def test_auto_keeps_the_linearization_where_the_flows_only_converge_with_grown_momenta(large, monkeypatch):
    """A growth limit no fit meets: the flows converge at every width tried, but only with momenta past the
    limit, so the linearization is the model, and the reason says so."""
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


def test_a_converged_fit_whose_momenta_grew_is_narrowed_or_kept_with_the_reason(large, monkeypatch):
    """A growth limit no fit meets: the converged first fit is set against narrower kernels, none of which is
    acceptable either, so the first fit is returned as it was, with the reason recorded."""
    from diffeocal.calibrators import DiffeoCalibrator

    monkeypatch.setattr(DiffeoCalibrator, "max_momentum_growth", 1e-3)
    est, q, y, sel, limits = _selected_on_the_parametric_stage(large)
    P, rep = est._fit_narrowing(q, y, sel, limits, None)
    steps = est.narrowing_
    assert steps[0]["converged"] and steps[0]["momentum_growth"] > 1e-3
    assert rep.converged and not any(s.get("adopted") for s in steps)
    assert all(s["factor"] < 1 for s in steps[1:])  # no continuation fallback: the first fit converged
    assert rep.momentum_growth == steps[0]["momentum_growth"] and "no narrower kernels were acceptable" in rep.message
    assert est.hyperparameters_ is None
    assert "only with momenta" in est.narrowing_summary()


@pytest.mark.slow  # a benchmark-sized accuracy study (256 grid points of the 4x arm, 48 s)
def test_stationary_flow_matches_its_linearization_on_the_4x_arm_noise_free():
    """16x16 grid, noise-free: leave-one-out's kernels give a converged flow whose momenta grew about 90x
    (it oscillates between the grid lines, 11x its linearization's held-out error); the kernels projected
    onto the narrowed limits give one within 1.2x (benchmarks/rr_large_errors.py)."""
    from diffeocal.calibrators.hybrid import ParametricThenDiffeo, ParametricThenDiffeoLinear

    b = rr_paper(n_test=300, scale=4.0)
    robot = PlanarChain((1.0, 0.5))
    nl = ParametricThenDiffeo(robot, auto=True, flow="stationary").fit(b.x_train, b.y_train)
    lin = ParametricThenDiffeoLinear(robot, auto=True).fit(b.x_train, b.y_train)
    steps = nl.second_.narrowing_
    assert steps[0]["converged"] and steps[0]["momentum_growth"] > nl.second_.max_momentum_growth
    assert steps[-1].get("adopted") and nl.second_.report_.converged
    assert nl.second_.report_.momentum_growth <= nl.second_.max_momentum_growth
    err = lambda m: np.linalg.norm(m.predict(b.x_test) - b.y_test, axis=1).mean()  # noqa: E731
    assert err(nl) <= 1.2 * err(lin), (err(nl), err(lin))


def test_a_narrowed_fit_with_grown_momenta_never_replaces_a_stalled_one(large, monkeypatch):
    """The first fit made to stall and a growth limit no fit meets: the narrowed fits converge but are not
    kept, and the fit at the selection is redone with continuation."""
    from diffeocal.calibrators import DiffeoCalibrator

    _first_fit_fails(monkeypatch)
    monkeypatch.setattr(DiffeoCalibrator, "max_momentum_growth", 1e-3)
    est, q, y, sel, limits = _selected_on_the_parametric_stage(large)
    est._fit_narrowing(q, y, sel, limits, None)
    steps = est.narrowing_
    assert not steps[0]["converged"]
    assert any(s["factor"] < 1 and s["converged"] for s in steps)  # converged, but grown past the limit
    assert steps[-1]["factor"] == 1.0 and not any(s.get("adopted") for s in steps)
    assert est.hyperparameters_ is None and "continuation" in est.narrowing_summary()
