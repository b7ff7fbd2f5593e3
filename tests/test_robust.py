"""The robust data term (Huber, Cauchy by IRLS on leave-one-out residuals), outlier flags, and
deterministic hyperparameter selection."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import chi2

import diffeocal
from diffeocal.calibrators import DiffeoCalibrator, DiffeoLinearCalibrator
from diffeocal.core.cbd import Deformation
from diffeocal.core.hyper import default_limits, select_hyperparameters
from diffeocal.core.kernels import GaussianKernel, TorusKernel
from diffeocal.core.linear import induced_gram
from diffeocal.core.robust import EXCLUDED, OUTLIER_FLOOR, default_constant, irls, loo_standardized, weights
from diffeocal.datasets import rr_paper

NOISE = 1e-4


def _err(est, bench):
    return float(np.linalg.norm(est.predict(bench.x_test) - bench.y_test, axis=1).mean())


@pytest.fixture(scope="module")
def planted():
    """The paper's arm on a 10x10 grid, noise 1e-4, and 5% of the measurements moved by 100x the noise."""
    bench = rr_paper(n_grid=10, noise=NOISE, n_test=500, seed=2)
    rng = np.random.default_rng(0)
    n = bench.x_train.shape[0]
    idx = np.sort(rng.choice(n, n // 20, replace=False))
    d = rng.normal(size=(idx.size, 2))
    y = bench.y_train.copy()
    y[idx] += 100 * NOISE * d / np.linalg.norm(d, axis=1, keepdims=True)
    return bench, y, [int(i) for i in idx]


@pytest.fixture(scope="module")
def clean(rr, planted):
    bench = planted[0]
    return DiffeoLinearCalibrator(rr, auto=True).fit(bench.x_train, bench.y_train)


# --- the weights --------------------------------------------------------------------------------

@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_weights_are_rho_prime_over_u(loss):
    c = 1.7
    rho = {"huber": lambda u: np.where(u <= c, u**2 / 2, c * u - c**2 / 2),
           "cauchy": lambda u: c**2 / 2 * np.log1p((u / c) ** 2)}[loss]
    u = np.array([0.05, 0.5, 1.0, 1.69, 1.71, 3.0, 10.0, 1e3])
    h = 1e-6 * u
    np.testing.assert_allclose(weights(u, loss, c), (rho(u + h) - rho(u - h)) / (2 * h) / u, rtol=1e-6)


def test_weights_formulas_and_constants():
    u = np.array([0.0, 1.0, 2.0, 4.0, 100.0])
    np.testing.assert_array_equal(weights(u, "squared", 1.0), np.ones(5))
    np.testing.assert_allclose(weights(u, "huber", 2.0), [1.0, 1.0, 1.0, 0.5, 0.02])
    np.testing.assert_allclose(weights(u, "cauchy", 2.0), 1.0 / (1.0 + (u / 2.0) ** 2))
    assert default_constant("huber", 2) == pytest.approx(np.sqrt(chi2.ppf(0.9, 2)))
    assert default_constant("cauchy", 3) == pytest.approx(np.sqrt(chi2.ppf(0.95, 3)))
    with pytest.raises(ValueError, match="loss must be one of"):
        weights(u, "l1", 1.0)


def test_cauchy_nll_is_the_multivariate_cauchy_likelihood():
    """``cauchy_nll`` is minus the log-likelihood of residuals ``e_i`` under isotropic multivariate Cauchy laws
    (``multivariate_t``, one degree of freedom) of scales ``c s sqrt(v_i)``, minimized over ``s``, up to a
    constant that depends on neither the residuals nor the inflations ``v_i``."""
    import scipy.optimize
    from scipy.stats import multivariate_t

    from diffeocal.core.robust import cauchy_nll

    rng, m, c, n = np.random.default_rng(5), 3, 2.0, 40
    offsets = []
    for s in (1e-4, 3e-3):
        v = rng.uniform(1.0, 4.0, n)
        e = s * np.sqrt(v)[:, None] * rng.standard_t(1, size=(n, m))

        def ref(log_s):
            return -sum(multivariate_t(np.zeros(m), (c * np.exp(log_s)) ** 2 * vi * np.eye(m), df=1).logpdf(ei)
                        for ei, vi in zip(e, v))

        best = scipy.optimize.minimize_scalar(ref, bounds=(np.log(s) - 5, np.log(s) + 5), method="bounded",
                                              options={"xatol": 1e-10}).fun
        offsets.append(cauchy_nll(np.linalg.norm(e, axis=1) / np.sqrt(v), v, c, m) - best)
    np.testing.assert_allclose(offsets[0], offsets[1], rtol=0, atol=1e-6)


def test_loo_residuals_with_per_point_sigma_equal_refitting(rng, rr):
    x = jnp.asarray(rng.uniform(-np.pi, np.pi, (8, 2)))
    d = Deformation(TorusKernel(jnp.array([1.0, 1.0]), 8.0, (True, True)), GaussianKernel(1.0))
    G = np.asarray(induced_gram(rr, d, x))
    r = 0.01 * rng.normal(size=(8, 2))
    s2 = 1e-4 * rng.uniform(0.5, 50.0, 8)  # sigma_i^2 = sigma^2 / w_i
    e, v = loo_standardized(G, r, s2)
    for i in range(8):
        keep = np.setdiff1d(np.arange(8), [i])
        rows = np.concatenate([[2 * k, 2 * k + 1] for k in keep])
        Ainv = np.linalg.inv(G[np.ix_(rows, rows)] + np.diag(np.repeat(s2[keep], 2)))
        np.testing.assert_allclose(e[i], r[i] - G[2 * i:2 * i + 2, rows] @ Ainv @ r[keep].reshape(-1), rtol=1e-8)
        # e_i = r_i - H r_-i: unit i.i.d. noise has variance (|I|^2 + |H|^2) / m per coordinate
        H = G[2 * i:2 * i + 2, rows] @ Ainv
        assert v[i] == pytest.approx((2 + np.sum(H * H)) / 2, rel=1e-8)


# --- planted outliers ---------------------------------------------------------------------------

def test_robust_loss_ignores_planted_outliers(rr, planted, clean):
    """Selection and fit both robust (diffeo-linear, auto): the squared loss is 9x worse with 5% outliers
    at 100x the noise, Cauchy within 1.1x of the outlier-free fit, and exactly the planted ones flagged."""
    bench, y, idx = planted
    e_clean = _err(clean, bench)
    assert clean.outliers_ == []
    squared = DiffeoLinearCalibrator(rr, auto=True, loss="squared").fit(bench.x_train, y)
    robust = DiffeoLinearCalibrator(rr, auto=True, loss="cauchy").fit(bench.x_train, y)
    e_sq, e_rob = _err(squared, bench), _err(robust, bench)
    assert e_sq > 4 * e_clean, (e_sq, e_clean)
    assert e_rob < 1.25 * e_clean, (e_rob, e_clean)
    np.testing.assert_array_equal(squared.weights_, 1.0)
    assert set(idx) <= set(squared.outliers_)  # flagged with the squared loss too, among others
    assert robust.outliers_ == idx
    assert np.all(robust.weights_[idx] < 1e-2)
    assert np.median(np.delete(robust.weights_, idx)) > 0.5
    rep = robust.report_dict()["robust"]
    assert rep["n_outliers"] == len(idx) and rep["loss"] == "cauchy"
    assert abs(robust.noise_ / NOISE - 1) < 0.3  # the robust scale: outliers do not inflate it


@pytest.fixture(scope="module")
def robust_nl(rr, planted, clean):
    """The geodesic fit with the Cauchy loss on the planted data, at the outlier-free fit's hyperparameters."""
    bench, y, _ = planted
    return DiffeoCalibrator(rr, **clean.hyperparameters, loss="cauchy").fit(bench.x_train, y)


def test_nonlinear_fit_with_robust_weights(rr, planted, clean, robust_nl, tmp_path):
    """The geodesic fit with per-point sigma_i^2 = sigma^2 / w_i, at the outlier-free fit's hyperparameters."""
    bench, y, idx = planted
    h = clean.hyperparameters
    e_clean = _err(clean, bench)
    e_sq = _err(DiffeoLinearCalibrator(rr, **h).fit(bench.x_train, y), bench)
    est = robust_nl
    assert est.report_.converged, est.report_.message
    assert est.outliers_ == idx
    e_rob = _err(est, bench)
    assert e_rob < 1.25 * e_clean < 0.25 * e_sq, (e_rob, e_clean, e_sq)
    # stationarity of the weighted energy: k1(x_i) + sigma^2 / w_i P_i = y_i
    P = np.asarray(est.model_.P)
    res = est.predict(bench.x_train) + h["sigma"] ** 2 / est.weights_[:, None] * P - y
    assert np.max(np.abs(res)) < 1e-9
    est.save(tmp_path / "r.dcal")
    back = diffeocal.load_model(tmp_path / "r.dcal")
    assert back.loss == "cauchy" and back.saved_report_["robust"]["outliers"] == idx
    np.testing.assert_array_equal(back.predict(bench.x_test[:5]), est.predict(bench.x_test[:5]))


def test_known_noise_sets_the_scale(rr, planted, clean):
    bench, y, idx = planted
    h = clean.hyperparameters
    e_sq = _err(DiffeoLinearCalibrator(rr, **h).fit(bench.x_train, y), bench)
    cau = DiffeoLinearCalibrator(rr, **h, loss="cauchy", noise=NOISE).fit(bench.x_train, y)
    assert cau.robust_.scale == NOISE
    assert cau.outliers_ == idx
    # Huber bounds the outliers' pull without removing it (the weight falls only as 1/u)
    hub = DiffeoLinearCalibrator(rr, **h, loss="huber", noise=NOISE).fit(bench.x_train, y)
    assert set(idx) <= set(hub.outliers_)
    assert _err(cau, bench) < _err(hub, bench) < 0.5 * e_sq
    with pytest.raises(ValueError, match=r"noise must be a number > 0 \(or None\), got -1.0"):
        DiffeoLinearCalibrator(rr, loss="huber", noise=-1.0)
    with pytest.raises(ValueError, match="loss must be one of"):
        DiffeoCalibrator(rr, loss="l2")


def test_auto_loss_is_squared_on_clean_data_and_cauchy_with_outliers(rr, planted, clean):
    bench, y, idx = planted
    h = clean.hyperparameters
    plain = DiffeoLinearCalibrator(rr, **h).fit(bench.x_train, bench.y_train)
    on_clean = DiffeoLinearCalibrator(rr, **h, loss="auto").fit(bench.x_train, bench.y_train)
    assert on_clean.robust_.loss == "squared" and on_clean.outliers_ == []
    np.testing.assert_array_equal(on_clean.predict(bench.x_test), plain.predict(bench.x_test))  # costs nothing
    on_dirty = DiffeoLinearCalibrator(rr, **h, loss="auto").fit(bench.x_train, y)
    assert on_dirty.robust_.loss == "cauchy" and on_dirty.outliers_ == idx
    assert on_dirty.get_config()["loss"] == "auto"


def test_residuals_below_the_floor_flag_nothing(rr, planted, clean):
    """Heavy-tailed but sub-micrometre leave-one-out errors (an interpolant of exact data) are no outliers; the
    same errors scaled to millimetres are (core.robust.OUTLIER_FLOOR)."""
    bench, y, idx = planted
    G = np.asarray(induced_gram(rr, clean.deformation, jnp.asarray(bench.x_train)))
    r_dirty = np.asarray(y - jax.vmap(rr.fk)(jnp.asarray(bench.x_train)))
    s2 = clean.hyperparameters["sigma"] ** 2
    big = irls(G, r_dirty, s2, "squared")
    assert set(idx) <= set(big.outliers) and all(big.flagged(i) for i in big.outliers)
    tiny = irls(G, r_dirty * 1e-5, s2, "squared")  # residuals 1e5 times smaller, linear in r
    np.testing.assert_allclose(tiny.residuals, big.residuals, rtol=1e-6)  # same standardized residuals ...
    assert max(tiny.errors) < OUTLIER_FLOOR and tiny.outliers == [] and not any(map(tiny.flagged, big.outliers))
    np.testing.assert_allclose(big.errors, 1e5 * tiny.errors, rtol=1e-6)


def test_irls_reaches_a_fixed_point(rr, planted, clean):
    bench, y, _ = planted
    x = jnp.asarray(bench.x_train)
    G = np.asarray(induced_gram(rr, clean.deformation, x))
    r = y - np.asarray(jax.vmap(rr.fk)(x))
    s2 = clean.hyperparameters["sigma"] ** 2
    rw = irls(G, r, s2, "cauchy")
    assert rw.converged
    e, v = loo_standardized(G, r, s2 / rw.weights)
    u = np.linalg.norm(e, axis=1) / np.sqrt(v) / rw.scale
    np.testing.assert_allclose(weights(u, "cauchy", rw.constant), rw.weights, atol=1e-5)


def test_too_few_measurements_keep_their_weights_unless_the_noise_is_given(rr, planted, clean):
    """Below MIN_ROWS_TO_FLAG rows the median residual is no scale: a planted gross error among 5 measurements
    keeps weight 1 and is not flagged; with the noise given, the same rows are judged against it."""
    from diffeocal.core.robust import MIN_ROWS_TO_FLAG

    bench, y, idx = planted
    rows = np.r_[idx[:1], [i for i in range(len(y)) if i not in idx][:4]]
    assert rows.size < MIN_ROWS_TO_FLAG
    x = jnp.asarray(bench.x_train[rows])
    G = np.asarray(induced_gram(rr, clean.deformation, x))
    r = y[rows] - np.asarray(jax.vmap(rr.fk)(x))
    s2 = clean.hyperparameters["sigma"] ** 2
    for loss in ("huber", "cauchy", "squared"):
        rw = irls(G, r, s2, loss)
        np.testing.assert_array_equal(rw.weights, 1.0)
        assert rw.outliers == [] and rw.converged
    # Given a noise level that the kernels' prediction of a clean row from four others meets (theirs is 36-40x
    # NOISE off: with NOISE itself, most rows exceed it and nothing is judged, test below), the rows are judged.
    known = irls(G, r, s2, "cauchy", noise=10 * NOISE)
    assert known.weights[0] < 0.1 and known.outliers == [0]


def test_a_robust_loss_that_could_not_judge_says_so(rr, planted, clean):
    """Five measurements, no noise level: the Cauchy loss keeps every weight at 1, and the summary says so (the
    loss asked for did nothing); with the noise given, it judges them and reports what it down-weighted."""
    bench, y, idx = planted
    rows = np.r_[idx[:1], [i for i in range(len(y)) if i not in idx][:4]]
    q, yy = bench.x_train[rows], y[rows]
    est = DiffeoLinearCalibrator(rr, loss="cauchy").fit(q, yy)
    assert est.summary().robust == ("unjudged", ())
    (note,) = [n for n in est.summary().notes() if "no noise level" in n.text]
    assert note.level == "note" and "kept its full weight" in note.text
    known = DiffeoLinearCalibrator(rr, loss="cauchy", noise=10 * NOISE, **clean.hyperparameters).fit(q, yy)
    assert known.summary().robust == ("cauchy", (0,))


def test_a_noise_level_that_most_measurements_exceed_judges_nothing(rr, planted, clean):
    """A robust estimator breaks down beyond half the data: where most leave-one-out residuals exceed the given
    noise's threshold (here a noise 1e3x too small), the weights stay 1, nothing is flagged, and the summary says
    why; the true noise still finds the planted errors (an exploratory run had every one of 7 rows left out, and
    NumPy's "Mean of empty slice" on the training error)."""
    from diffeocal.core.robust import MOST_OFF

    bench, y, idx = planted
    x = jnp.asarray(bench.x_train)
    G = np.asarray(induced_gram(rr, clean.deformation, x))
    r = y - np.asarray(jax.vmap(rr.fk)(x))
    s2 = clean.hyperparameters["sigma"] ** 2
    for loss in ("huber", "cauchy"):
        rw = irls(G, r, s2, loss, noise=NOISE * 1e-3)
        np.testing.assert_array_equal(rw.weights, 1.0)
        assert rw.outliers == [] and rw.unjudged == MOST_OFF and rw.iterations == 0
    # the squared loss reports its flags whatever their number: a few gross errors pull its fit so that most
    # residuals exceed the noise, which the robust loss it leads to sorts out (test below)
    assert len(irls(G, r, s2, "squared", noise=NOISE * 1e-3).outliers) > len(r) / 2
    assert set(idx) <= set(irls(G, r, s2, "cauchy", noise=NOISE).outliers)
    rows = np.r_[idx[:1], [i for i in range(len(y)) if i not in idx][:9]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no NumPy warning over an empty set of measurements
        est = DiffeoLinearCalibrator(rr, loss="cauchy", noise=NOISE * 1e-3, auto=True).fit(bench.x_train[rows],
                                                                                          y[rows])
    assert est.summary().robust == ("unjudged", ()) and np.isfinite(est.train_rms_)
    (note,) = [n for n in est.summary().notes() if "most measurements" in n.text]
    assert note.level == "note" and "kept its full weight" in note.text
    # measurements excluded by an earlier round count, and come back in: every weight is then 1
    rw = irls(G, r, s2, "cauchy", noise=NOISE * 1e-3, excluded=idx[:2])
    np.testing.assert_array_equal(rw.weights, 1.0)
    assert rw.outliers == [] and not rw.flagged(idx[0])
    # the control-point fit judges alike: nothing left out (it once left every row out, a NaN training error)
    for loss in ("auto", "cauchy"):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            cp = DiffeoLinearCalibrator(rr, control_points=40, loss=loss, noise=NOISE * 1e-3,
                                        **clean.hyperparameters).fit(bench.x_train, y)
        assert cp.outliers_ == [] and np.all(cp.weights_ == 1.0) and np.isfinite(cp.train_rms_)
        assert cp.summary().robust == ("unjudged", ())
    # the squared loss flags most rows at such a noise level, and the summary names the noise level as the cause
    sq = DiffeoLinearCalibrator(rr, loss="squared", noise=NOISE * 1e-3, **clean.hyperparameters).fit(bench.x_train, y)
    assert len(sq.robust_.outliers) > len(y) / 2 and sq.summary().robust == ("unjudged", ())
    assert any(n.text.startswith("most measurements are further") for n in sq.summary().notes())


def test_a_control_point_fit_read_from_its_file_says_what_it_left_out(rr, planted, clean, tmp_path):
    """The saved report carries the left-out measurements: the summary of the model read back says what the
    fitted one said (it reported them as kept in the fit, under the squared loss)."""
    from diffeocal.calibrators import load_model

    bench, y, idx = planted
    cp = DiffeoLinearCalibrator(rr, control_points=40, loss="auto", **clean.hyperparameters).fit(bench.x_train, y)
    assert cp.summary().robust[0] == "left out" and set(idx) <= set(cp.summary().robust[1])
    cp.save(tmp_path / "cp.dcal")
    back = load_model(tmp_path / "cp.dcal").summary()
    assert back.robust == cp.summary().robust
    assert [n.text for n in back.notes() if "left out" in n.text] == [n.text for n in cp.summary().notes()
                                                                      if "left out" in n.text]


def test_excluded_measurements_stay_out_and_are_judged_by_the_others(rr, planted, clean):
    """``excluded`` points keep the weight EXCLUDED and stay flagged; the scale comes from the others; an
    excluded point's residual is its prediction's from the others (refitting without it)."""
    bench, y, idx = planted
    x = jnp.asarray(bench.x_train)
    G = np.asarray(induced_gram(rr, clean.deformation, x))
    r = y - np.asarray(jax.vmap(rr.fk)(x))
    clean_one = next(i for i in range(len(r)) if i not in idx)
    out = [idx[0], clean_one]
    for sigma in (1e-9, 1e-7):  # left out whatever sigma: the selection's floor is 1e-9 m
        rw = irls(G, r, sigma**2, "squared", excluded=out)
        keep = np.setdiff1d(np.arange(len(r)), out)
        rows = np.concatenate([[2 * k, 2 * k + 1] for k in keep])
        c = np.linalg.solve(G[np.ix_(rows, rows)] + sigma**2 * np.eye(rows.size), r[keep].reshape(-1))
        e, _ = loo_standardized(G, r, sigma**2 / rw.weights)
        np.testing.assert_allclose(e[idx[0]], r[idx[0]] - G[2 * idx[0]:2 * idx[0] + 2, rows] @ c, rtol=1e-4)
    s2 = clean.hyperparameters["sigma"] ** 2
    rw = irls(G, r, s2, "cauchy", excluded=out)
    np.testing.assert_array_equal(rw.weights[out], EXCLUDED)
    assert set(rw.outliers) == set(idx) | {clean_one}  # an excluded point stays flagged, however small
    keep = np.setdiff1d(np.arange(len(r)), out)
    rows = np.concatenate([[2 * k, 2 * k + 1] for k in keep])
    w = rw.weights[keep]
    c = np.linalg.solve(G[np.ix_(rows, rows)] + np.diag(np.repeat(s2 / w, 2)), r[keep].reshape(-1))
    e, _ = loo_standardized(G, r, s2 / rw.weights)
    for i in out:  # the residual judged: the measurement against the fit of the others
        np.testing.assert_allclose(e[i], r[i] - G[2 * i:2 * i + 2, rows] @ c, rtol=1e-5, atol=1e-12)
    assert rw.residuals[clean_one] < rw.threshold < rw.residuals[idx[0]]


def _sparse_planted(scale: float):
    """8x8 grid of an arm with ``scale`` times the paper's errors, noise 1e-4, 3 measurements (5%) moved by
    100x the noise: ``benchmarks/rr_outliers.py --grid 8``'s recipe, with 1000 test points instead of 3000,
    which changes the draw of the noise (it follows the test set's)."""
    bench = rr_paper(n_grid=8, noise=NOISE, n_test=1000, scale=scale)
    rng = np.random.default_rng(2026)
    idx = np.sort(rng.choice(64, 3, replace=False))
    d = rng.normal(size=(3, 2))
    y = bench.y_train.copy()
    y[idx] += 100 * NOISE * d / np.linalg.norm(d, axis=1, keepdims=True)
    return bench, y, [int(i) for i in idx]


def test_outliers_on_a_sparse_grid_of_a_large_error_arm():
    """8x8 grid, an arm with 4x the paper's errors (model error near the outliers' size/20: soft weights
    alone let them into the fit, 2.4x): parametric stage then the linearized model, Cauchy, within 1.5x of
    the outlier-free fit, every planted outlier flagged and left out of the fit."""
    from diffeocal.calibrators.hybrid import ParametricThenDiffeoLinear

    robot = diffeocal.PlanarChain((1.0, 0.5))
    bench, y, idx = _sparse_planted(4.0)
    clean = ParametricThenDiffeoLinear(robot, auto=True).fit(bench.x_train, bench.y_train)
    robust = ParametricThenDiffeoLinear(robot, auto=True, loss="cauchy").fit(bench.x_train, y)
    squared = ParametricThenDiffeoLinear(robot, auto=True, loss="squared").fit(bench.x_train, y)
    e_clean, e_rob, e_sq = _err(clean, bench), _err(robust, bench), _err(squared, bench)
    assert e_rob < 1.5 * e_clean, (e_rob, e_clean)
    assert e_sq > 3 * e_clean, (e_sq, e_clean)
    stage = robust.second_
    assert set(idx) <= set(stage.outliers_)
    assert len(stage.outliers_) <= 2 * len(idx)
    np.testing.assert_array_equal(stage.weights_[idx], EXCLUDED)


def test_cauchy_on_a_sparse_grid_keeps_the_folded_arm_edge(rr):
    """8x8 grid of the paper's arm, the linearized model on the nominal one, Cauchy. With Cauchy weights in the
    alternation of selection and weights, the selection gave up the whole folded-arm column (q2 = -pi: rows 0,
    8, ..., 56), which was then left out: 160x the outlier-free error on these data. The alternation with
    Huber weights keeps it, and its outcome is kept here: 1.7x (the 1.5x target is met by the default
    pipeline, not by this model without a parametric stage on 64 points), the planted ones flagged and left
    out, and the edge in the fit."""
    bench, y, idx = _sparse_planted(1.0)
    clean = DiffeoLinearCalibrator(rr, auto=True).fit(bench.x_train, bench.y_train)
    robust = DiffeoLinearCalibrator(rr, auto=True, loss="cauchy").fit(bench.x_train, y)
    e_clean, e_rob = _err(clean, bench), _err(robust, bench)
    assert e_rob < 2.5 * e_clean, (e_rob, e_clean)
    assert set(idx) <= set(robust.outliers_) and len(robust.outliers_) <= 2 * len(idx), robust.outliers_
    np.testing.assert_array_equal(robust.weights_[idx], EXCLUDED)
    edge = np.flatnonzero(np.isclose(bench.x_train[:, 1], -np.pi))
    assert edge.size == 8 and not set(edge) & set(robust.outliers_)
    assert np.all(robust.weights_[edge] > 0.5)


def test_the_default_pipeline_judges_the_measurements_once(rr, planted, clean):
    """AutoCalibrator: the planted outliers flagged, the nonlinear fit on its linearization's weights (handed
    to its fit), and the model within 1.25x of the outlier-free one."""
    from diffeocal.calibrators.auto import AutoCalibrator

    bench, y, idx = planted
    auto = AutoCalibrator(rr, auto=True).fit(bench.x_train, y)
    assert "nonlinear" in auto.choice_
    lin = auto.candidates_[auto.choice_["base"]]
    lin = getattr(lin, "second_", lin)
    stage = getattr(auto.chosen_, "second_", auto.chosen_)
    assert lin.outliers_ == idx and stage.outliers_ == idx
    np.testing.assert_array_equal(stage.weights_, lin.weights_)
    assert stage.robust_ is lin.robust_  # handed to fit() as an argument, not refitted
    assert _err(auto, bench) < 1.25 * _err(clean, bench)


# --- deterministic selection --------------------------------------------------------------------

def test_noise_free_selection_is_deterministic_and_floored(rr):
    """Noise-free, the leave-one-out objective falls towards rounding level; floored (here at 1e-6 of k0's
    error, so that it binds on a 10x10 grid; the default 1e-8 binds on 16x16) L-BFGS stops on the floor,
    and two runs give identical hyperparameters."""
    bench = rr_paper(n_grid=10, n_test=10)
    x, y = jnp.asarray(bench.x_train), jnp.asarray(bench.y_train)
    lim = default_limits((True, True), bench.x_train, bench.y_train)
    a = select_hyperparameters(rr, x, y, limits=lim, loo_floor=1e-6)
    b = select_hyperparameters(rr, x, y, limits=lim, loo_floor=1e-6)
    np.testing.assert_equal(a.to_dict(), b.to_dict())  # bitwise, NaN noise estimate included
    r = bench.y_train - np.asarray(jax.vmap(rr.fk)(x))
    floor = 1e-6 * np.sqrt(np.mean(np.sum(r**2, axis=1)))
    assert a.loo_rms == pytest.approx(floor, rel=1e-9)  # stopped on the floor


def test_loss_auto_keeps_the_squared_fit_where_the_robust_one_predicts_the_others_worse(rr, planted, clean,
                                                                                        monkeypatch):
    """``loss="auto"`` goes robust where the squared loss flags measurements, and keeps the robust outcome only
    where it predicts the measurements neither flagged no worse (median leave-one-out error): outliers pull their
    neighbours, error the model lacks does not go away by weighing it down (a nominal-only kernel model of a
    3-joint arm had 10 of 50 clean measurements down-weighted, 1.28x the squared loss's held-out error)."""
    import dataclasses

    from diffeocal.calibrators import outliers

    bench, y, idx = planted
    kw = dict(loss="auto", noise=NOISE, **clean.hyperparameters)
    est = DiffeoLinearCalibrator(rr, **kw).fit(bench.x_train, y)
    assert est.robust_.loss == "cauchy" and set(idx) <= set(est.robust_.outliers)  # the planted errors
    real = outliers._robust
    monkeypatch.setattr(outliers, "_robust", lambda *a: dataclasses.replace(real(*a), errors=real(*a).errors * 10))
    worse = DiffeoLinearCalibrator(rr, **kw).fit(bench.x_train, y)
    assert worse.robust_.loss == "squared" and worse.robust_.outliers == [] and np.all(worse.weights_ == 1.0)
    assert worse.robust_.unjudged.startswith("the robust fit predicted the other measurements worse")
    (note,) = [n for n in worse.summary().notes() if "predicted the other measurements worse" in n.text]
    assert note.level == "note" and "kept its full weight" in note.text
