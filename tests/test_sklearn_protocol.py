"""scikit-learn's estimator protocol: get_params / set_params / clone for every method, and the estimators
inside sklearn's own model selection (cross_val_score, GridSearchCV)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from sklearn.base import clone, is_regressor
from sklearn.model_selection import GridSearchCV, KFold, cross_val_score

from diffeocal import methods
from diffeocal.calibrators import DiffeoCalibrator, DiffeoLinearCalibrator, ParametricCalibrator, build
from diffeocal.robots.catalog import ur5e


@pytest.mark.parametrize("name", methods.ALL)
def test_every_method_clones_to_an_unfitted_estimator_with_the_same_arguments(name, rr):
    robot = ur5e() if name in methods.RIGID else rr
    given = methods.get(name).diffeo and name != "auto"  # (auto selects sigma: a given one warns, tested above)
    est = build(name, robot, diffeo={"sigma": 1e-4} if given else None)
    twin = clone(est)
    assert type(twin) is type(est) and twin is not est
    assert set(twin.get_params()) == set(est.get_params())
    assert "robot" in est.get_params()
    assert is_regressor(est)
    if given:
        assert twin.get_params()["sigma"] == 1e-4
    assert not getattr(twin, "fitted_", False)


def test_get_params_are_the_arguments_as_given_not_as_normalised(rr):
    """Constructors normalise (``loss=None`` becomes ``"squared"``, the hybrids copy their stage options):
    get_params returns what was passed, so that clone rebuilds the same estimator."""
    with pytest.warns(UserWarning, match=r"auto=True selects .* the given sigma is not used"):
        est = DiffeoCalibrator(rr, sigma=2e-5, auto=True)
    p = est.get_params()
    assert p["loss"] is None and est.loss == "auto"
    assert p["sigma"] == 2e-5 and p["auto"] is True and p["flow"] == "stationary"
    hybrid = build("parametric+diffeo-linear", rr, params=["lengths"], diffeo={"sigma": 3e-5})
    hp = hybrid.get_params()
    assert hp["params"] == ["lengths"] and hp["sigma"] == 3e-5 and hp["parametric"] == {}
    assert "sigma=3e-05" in repr(hybrid) and "params=['lengths']" in repr(hybrid)


def test_get_params_of_the_linearized_model_lists_the_options_it_passes_on(rr):
    """Its constructor takes ``**options`` for DiffeoCalibrator's: get_params listed only robot and
    control_points, so nobody could find ``sigma`` to grid-search."""
    import inspect

    p = DiffeoLinearCalibrator(rr, sigma=3e-5).get_params()
    defaults = {k: v.default for k, v in inspect.signature(DiffeoCalibrator.__init__).parameters.items()
                if v.default is not inspect.Parameter.empty}
    assert set(defaults) <= set(p) and p["sigma"] == 3e-5 and p["control_points"] == "auto"
    assert all(p[k] == v for k, v in defaults.items() if k != "sigma")
    assert repr(DiffeoLinearCalibrator(rr, sigma=3e-5)) == "DiffeoLinearCalibrator(robot=<PlanarChain, 2 joints>, sigma=3e-05)"
    assert clone(DiffeoLinearCalibrator(rr, sigma=3e-5)).get_params()["sigma"] == 3e-5


def test_a_loaded_model_of_selected_kernels_clones_to_an_estimator_that_selects_them_again(rr, small_bench, tmp_path):
    """A model file holds the selected widths, and restoring builds the estimator with ``auto`` off (it must
    not re-select on load); its clone, a refit, must select again as the saved fit did."""
    import diffeocal

    fitted = DiffeoLinearCalibrator(rr, auto=True).fit(small_bench.x_train, small_bench.y_train)
    fitted.save(tmp_path / "m.dcal")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # neither loading nor cloning warns about kernels given with auto
        loaded = diffeocal.load_model(tmp_path / "m.dcal")
        twin = clone(loaded)
    assert loaded.auto and twin.get_params()["auto"] is True and loaded.hyperparameters == fitted.hyperparameters
    np.testing.assert_allclose(clone(loaded).fit(small_bench.x_train, small_bench.y_train).predict(small_bench.x_test),
                               fitted.predict(small_bench.x_test), rtol=0, atol=1e-9)


def test_auto_fits_give_no_warning_about_the_kernels_they_select(rr, small_bench):
    """auto's pipelines carry the selected kernels as their second stage's: neither fitting nor cloning warns that
    kernels were given with auto=True (the default calibrate printed two such warnings)."""
    from diffeocal.calibrators.auto import AutoCalibrator

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        est = AutoCalibrator(rr, nonlinear=False).fit(small_bench.x_train, small_bench.y_train)
        clone(est.chosen_)


def test_set_params_makes_a_fresh_unfitted_estimator_and_names_unknown_arguments(rr, small_bench):
    est = ParametricCalibrator(rr).fit(small_bench.x_train, small_bench.y_train)
    assert est.fitted_
    assert est.set_params(params=["lengths"]) is est
    assert est.params == ["lengths"] and not getattr(est, "fitted_", False)
    with pytest.raises(ValueError, match="ParametricCalibrator has no parameter 'sigmaa'"):
        est.set_params(sigmaa=1.0)
    # (its constructor passes options on to DiffeoCalibrator's, whose name the TypeError gave)
    with pytest.raises(ValueError, match="DiffeoLinearCalibrator has no parameter 'sigmaa': its "
                                         "parameters are robot, control_points, joint_width, .*sigma"):
        DiffeoLinearCalibrator(rr).set_params(sigmaa=1.0)
    with pytest.raises(ValueError, match="sigma must be a number > 0, got -1.0"):  # the constructor's own check
        DiffeoLinearCalibrator(rr).set_params(sigma=-1.0)


def test_cross_val_score_and_grid_search_run_the_estimators(rr, small_bench):
    """The calibrators inside sklearn's model selection: folds scored by held-out RMS, a grid over sigma
    refitted on all the data. The parametric fit of the paper's arm beats the nominal model on every fold."""
    q, y = small_bench.x_train, small_bench.y_train
    folds = KFold(3, shuffle=True, random_state=0)
    nominal = -cross_val_score(build("nominal", rr), q, y, cv=folds, scoring="neg_root_mean_squared_error")
    fitted = -cross_val_score(ParametricCalibrator(rr), q, y, cv=folds, scoring="neg_root_mean_squared_error")
    assert np.all(fitted < 0.5 * nominal)
    grid = GridSearchCV(DiffeoLinearCalibrator(rr), {"sigma": [1e-5, 1e-2]}, cv=folds,
                        scoring="neg_root_mean_squared_error").fit(q, y)
    assert grid.best_params_["sigma"] in (1e-5, 1e-2)
    best = grid.best_estimator_
    assert best.fitted_ and best.sigma == grid.best_params_["sigma"]
    assert np.sqrt(np.mean((best.predict(q) - y) ** 2)) < -grid.best_score_


def test_score_is_the_negative_rms_error_and_cross_val_score_needs_no_scoring():
    from sklearn.model_selection import cross_val_score

    import diffeocal
    from diffeocal.robots.simulated import ElastoGeometricRR

    rng = np.random.default_rng(1)
    q = rng.uniform(-np.pi, np.pi, (30, 2))
    y = ElastoGeometricRR()(q)
    est = diffeocal.ParametricCalibrator(diffeocal.PlanarChain((1.0, 0.5))).fit(q[:20], y[:20])
    e = np.linalg.norm(est.predict(q[20:]) - y[20:], axis=1)
    assert est.score(q[20:], y[20:]) == pytest.approx(-np.sqrt(np.mean(e**2)), rel=1e-12)
    scores = cross_val_score(diffeocal.ParametricCalibrator(diffeocal.PlanarChain((1.0, 0.5))), q, y, cv=3)
    assert scores.shape == (3,) and np.all(scores < 0) and np.all(scores > -0.1)
    with pytest.raises(ValueError, match=r"one posture: q.reshape\(1, -1\)"):
        est.predict(q[0])
