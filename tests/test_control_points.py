"""The linearized model on control points (core.sparse, issue 21): agreement with the dense model, the k-fold
selection's gradient, the estimator, its model file and the command line."""

import json
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from typer.testing import CliRunner

from diffeocal.calibrators import DiffeoLinearCalibrator, load_model
from diffeocal.calibrators.linear import selection_count
from diffeocal.cli import app
from diffeocal.core import sparse
from diffeocal.core.cbd import Deformation
from diffeocal.core.kernels import GaussianKernel, TorusKernel
from diffeocal.core.linear import linear_momenta, linear_predict
from diffeocal.core.taskspace import EUCLIDEAN
from diffeocal.datasets import rr_paper
from diffeocal.io.data import write_measurements
from diffeocal.methods import control_point_count

runner = CliRunner()


@pytest.fixture(scope="module")
def bench():
    return rr_paper(n_grid=12, n_test=200, seed=3)


def _deform(robot, b=1.0, a=1.0, g=8.0):
    return Deformation(TorusKernel(jnp.full(robot.n_joints, b), jnp.float64(g), tuple(robot.revolute)),
                       GaussianKernel(jnp.float64(a)))


def _fit(robot, d, c, x, y, s2, chunk):
    r = sparse.residuals(robot, EUCLIDEAN, x, y)
    xs, rs, mask, _ = sparse.chunked(x, chunk, r)
    return sparse.control_point_momenta(robot, d, jnp.asarray(c), jnp.asarray(xs), jnp.asarray(rs), jnp.asarray(mask),
                                        s2)


def test_all_measurements_as_control_points_is_the_dense_model(rr, bench):
    # Narrow kernels and a moderate sigma: G well conditioned, so that the normal equations' squared condition
    # number (about 1e6 here) leaves the 1e-8 agreement to check.
    x, y = bench.x_train[::2], bench.y_train[::2]
    d, s2 = _deform(rr, b=6.0, a=0.05, g=8.0), 1e-2**2
    P_dense = linear_momenta(rr, d, jnp.asarray(x), jnp.asarray(y), s2)
    y_dense = np.asarray(linear_predict(rr, d, jnp.asarray(x), P_dense, jnp.asarray(bench.x_test)))
    y_nominal = np.asarray(linear_predict(rr, d, jnp.asarray(x), 0 * P_dense, jnp.asarray(bench.x_test)))
    corr = np.max(np.abs(y_dense - y_nominal))  # the size of the correction: the scale of "relative"
    for chunk in (7, 72):  # the chunk size does not change the fit
        P = _fit(rr, d, x, x, y, s2, chunk)
        assert np.max(np.abs(np.asarray(P) - np.asarray(P_dense))) < 1e-8 * np.max(np.abs(np.asarray(P_dense)))
        y_cp = sparse.predict(rr, d, jnp.asarray(x), P, bench.x_test, chunk=17)
        assert np.max(np.abs(y_cp - y_dense)) < 1e-8 * corr


def test_host_normal_equations_are_the_scans(rr, bench):
    """The final fit's normal equations (chunk by chunk, BLAS syrk on the host) against the jitted scan (the
    k-fold selection's, and the accelerator path): same matrix to rounding, symmetric, padding rows and zero
    weights left out, progress after each chunk."""
    x, y = bench.x_train[:50], bench.y_train[:50]
    d = _deform(rr, b=2.0, a=0.5)
    c = jnp.asarray(x[sparse.choose_control_points(x, 12, rr.revolute)])
    r = sparse.residuals(rr, EUCLIDEAN, x, y)
    xs, rs, mask, _ = sparse.chunked(x, 8, r)  # 7 chunks, the last padded with 6 rows
    mask[0, :3] = 0.0  # three measurements weighted out
    calls = []
    A, b = sparse.normal_equations(rr, d, c, xs, rs, mask, progress=lambda done, total: calls.append((done, total)))
    A_scan, b_scan, _ = sparse.accumulate(rr, d, c, jnp.asarray(xs), jnp.asarray(rs), jnp.asarray(mask),
                                          jnp.zeros(xs.shape[0], dtype=int), 1)
    np.testing.assert_allclose(A, np.asarray(A_scan[0]), rtol=0, atol=1e-13 * np.abs(A).max())
    np.testing.assert_allclose(b, np.asarray(b_scan[0]), rtol=0, atol=1e-13 * np.abs(b).max())
    np.testing.assert_array_equal(A, A.T)
    assert calls == [(j, 7) for j in range(1, 8)]
    keep = mask.reshape(-1) > 0  # the same sums from the kept rows alone, one chunk
    xs1, rs1, mask1, _ = sparse.chunked(xs.reshape(-1, 2)[keep], int(keep.sum()), rs.reshape(-1, 2)[keep])
    A1, b1 = sparse.normal_equations(rr, d, c, xs1, rs1, mask1)
    np.testing.assert_allclose(A1, A, rtol=0, atol=1e-13 * np.abs(A).max())
    np.testing.assert_allclose(b1, b, rtol=0, atol=1e-13 * np.abs(b).max())


def test_chunk_size_does_not_change_the_fit(rr, bench):
    x, y = bench.x_train, bench.y_train
    d = _deform(rr)
    c = x[sparse.choose_control_points(x, 30, rr.revolute)]
    Ps = [np.asarray(_fit(rr, d, c, x, y, 1e-4**2, chunk)) for chunk in (16, 144)]
    for P in Ps[1:]:
        np.testing.assert_allclose(P, Ps[0], rtol=1e-9, atol=1e-12 * np.max(np.abs(Ps[0])))


def test_control_points_are_seeded_distinct_measurements(rr, bench):
    a = sparse.choose_control_points(bench.x_train, 20, rr.revolute, seed=0)
    b = sparse.choose_control_points(bench.x_train, 20, rr.revolute, seed=0)
    np.testing.assert_array_equal(a, b)
    assert len(np.unique(a)) == len(a) and 15 <= len(a) <= 20
    np.testing.assert_array_equal(sparse.choose_control_points(bench.x_train, 500, rr.revolute),
                                  np.arange(len(bench.x_train)))


def test_predictions_improve_with_more_control_points(rr, bench):
    x, y = bench.x_train, bench.y_train
    d = _deform(rr)
    errs = []
    for m in (5, 20, 60):
        c = x[sparse.choose_control_points(x, m, rr.revolute)]
        P = _fit(rr, d, c, x, y, 1e-4**2, 64)
        errs.append(np.sqrt(np.mean(np.sum((sparse.predict(rr, d, jnp.asarray(c), P, bench.x_test)
                                             - bench.y_test) ** 2, axis=1))))
    assert errs[0] > 1.5 * errs[1] > 1.5 * errs[2], errs


def test_kfold_objective_gradient_matches_finite_differences(rr, bench):
    x, y = bench.x_train[:80], bench.y_train[:80]
    c = jnp.asarray(x[sparse.choose_control_points(x, 15, rr.revolute)])
    r = sparse.residuals(rr, EUCLIDEAN, x, y)
    xs, rs, mask, fold = sparse.chunked(x, 8, r, fold=sparse.fold_ids(len(x)))
    args = (jnp.asarray(xs), jnp.asarray(rs), jnp.asarray(mask), jnp.asarray(fold))

    @jax.jit
    def f(theta):
        d = _deform(rr, *jnp.exp(theta[:3]))
        return jnp.log(sparse.kfold_objective(rr, d, c, *args, sparse.FOLDS, jnp.exp(2 * theta[3])))

    theta = jnp.log(jnp.array([0.8, 0.9, 5.0, 3e-3]))
    g = np.asarray(jax.grad(f)(theta))
    h = 1e-5
    fd = np.array([(f(theta.at[i].add(h)) - f(theta.at[i].add(-h))) / (2 * h) for i in range(4)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)


def test_kfold_uses_every_fold_once():
    ids = sparse.fold_ids(23, 5, seed=1)
    assert sorted(np.bincount(ids)) == [4, 4, 5, 5, 5]
    np.testing.assert_array_equal(ids, sparse.fold_ids(23, 5, seed=1))


@pytest.fixture(scope="module")
def fitted(rr, bench):
    return DiffeoLinearCalibrator(rr, auto=True, control_points=40).fit(bench.x_train, bench.y_train)


def test_estimator_fits_selects_and_round_trips(fitted, bench, tmp_path):
    err = np.linalg.norm(fitted.predict(bench.x_test) - bench.y_test, axis=1).mean()
    nominal = np.linalg.norm(bench.y_test - DiffeoLinearCalibrator(fitted.robot, control_points=40, sigma=1e3)
                             .fit(bench.x_train, bench.y_train).predict(bench.x_test), axis=1).mean()
    # noise-free grid: 40 control points of 144 reach 0.2 mm (the dense model interpolates, 1e-8 m); k0: 0.13 m
    assert err < 0.01 * nominal, (err, nominal)
    assert fitted.sparse_ and fitted.x_.shape[0] <= 40 and fitted.report_dict()["control_points"]["count"] <= 40
    assert np.isfinite(fitted.selection_.loo_rms)
    fitted.save(tmp_path / "m.dcal")
    back = load_model(tmp_path / "m.dcal", verify=True)
    assert back.sparse_ and back.fit_size_ == len(bench.x_train)
    np.testing.assert_allclose(back.predict(bench.x_test), fitted.predict(bench.x_test), rtol=0, atol=1e-14)
    np.testing.assert_allclose(back.jacobian(bench.x_test[:5]), fitted.jacobian(bench.x_test[:5]), atol=1e-12)
    _, std = fitted.predict(bench.x_test, return_std=True)
    assert std.shape == (len(bench.x_test), 2) and np.all(np.isfinite(std)) and np.all(std > 0)
    np.testing.assert_allclose(back.predict_std(bench.x_test), std, rtol=1e-10)
    assert back.extrapolation_ratio(bench.x_test[:3]).shape == (3,)


# --- predictive uncertainty (core.sparse's DTC posterior) ---------------------------------------------
_FIXED = dict(joint_width=6.0, task_width=0.05, gamma=8.0, sigma=1e-2, auto=False)


@pytest.fixture(scope="module")
def noisy_bench(bench):
    rng = np.random.default_rng(7)
    return bench.x_train, bench.y_train + 1e-4 * rng.standard_normal(bench.y_train.shape)


def test_posterior_with_every_measurement_as_control_point_is_the_dense_one(rr, bench, noisy_bench):
    """With c = x the DTC posterior, its leave-one-out amplitude and its reference std are the dense model's
    (narrow kernels: the normal equations' squared conditioning leaves the 1e-6 agreement to check)."""
    q, y = noisy_bench
    dense = DiffeoLinearCalibrator(rr, control_points="dense", **_FIXED).fit(q, y)
    cp = DiffeoLinearCalibrator(rr, control_points=len(q), **_FIXED).fit(q, y)
    assert cp.sparse_ and not dense.sparse_
    for key in ("amplitude", "amplitude_ml", "reference_std"):
        assert cp.uncertainty_[key] == pytest.approx(dense.uncertainty_[key], rel=1e-5), key
    np.testing.assert_allclose(cp.predict_std(bench.x_test), dense.predict_std(bench.x_test), rtol=1e-5)
    np.testing.assert_allclose(cp.predictive_covariance(bench.x_test[:5], noise=True),
                               dense.predictive_covariance(bench.x_test[:5], noise=True), rtol=1e-5, atol=1e-14)


def test_leave_one_out_blocks_are_refits_without_the_measurement(rr, bench, noisy_bench):
    """core.sparse.loo_blocks' Woodbury residuals against the control-point model refitted without measurement j
    (same control points), and its momenta's share D_j (I - w D_j)^-1 against the refit's posterior."""
    from scipy.linalg import cho_factor, cho_solve

    q, y = noisy_bench
    d, s2 = _deform(rr, b=2.0, a=0.3, g=8.0), 3e-3**2
    c = jnp.asarray(q[sparse.choose_control_points(q, 30, rr.revolute)])
    r = sparse.residuals(rr, EUCLIDEAN, q, y)
    xs, rs, mask, _ = sparse.chunked(q, 50, r)
    fit = sparse.control_point_fit(rr, d, c, jnp.asarray(xs), jnp.asarray(rs), jnp.asarray(mask), s2)
    P, Lh = fit.P, fit.factor
    Lc = np.asarray(sparse.nystrom_factor(rr, d, c))
    js = np.array([0, 17, 80])
    nys, D, corr = sparse.posterior_blocks(rr, d, c, P, Lh, Lc, q[js])
    e, C = sparse.loo_blocks(nys, D, r[js] - corr, np.ones(len(js)), s2)
    G = np.asarray(sparse.cross_gram(rr, d, jnp.asarray(q), c))  # (N m, M m)
    Gcc = np.asarray(sparse.cross_gram(rr, d, c, c))
    m = r.shape[1]
    for k, j in enumerate(js):
        rows = np.ones(len(q) * m, dtype=bool)
        rows[j * m:(j + 1) * m] = False
        H = G[rows].T @ G[rows] + s2 * Gcc
        f = cho_factor(H)
        Pj = cho_solve(f, G[rows].T @ r.reshape(-1)[rows])
        Gj = G[j * m:(j + 1) * m]
        np.testing.assert_allclose(e[k], r[j] - Gj @ Pj, rtol=1e-6, atol=1e-12)
        share = Gj @ cho_solve(f, Gj.T)
        np.testing.assert_allclose(C[k] - nys[k] - s2 * np.eye(m), s2 * share, rtol=1e-6, atol=1e-16)
    # the joint posterior's diagonal blocks are the blocks
    J = sparse.joint_posterior(rr, d, c, Lh, Lc, s2, q[js])
    idx = np.arange(len(js))
    np.testing.assert_allclose(J.reshape(len(js), m, len(js), m)[idx, :, idx, :], nys + s2 * D, rtol=1e-8, atol=1e-15)


def test_control_point_intervals_hold_on_held_out_measurements(rr, bench, noisy_bench):
    """Selected kernels, 40 control points: the predicted std with the noise estimate holds most held-out
    measurements within 2 sigma (not 10x over- or under-confident), and the std grows away from the data."""
    from diffeocal.compare import uncertainty_coverage

    q, y = noisy_bench
    cal = DiffeoLinearCalibrator(rr, auto=True, control_points=40).fit(q, y)
    y_test = bench.y_test + 1e-4 * np.random.default_rng(8).standard_normal(bench.y_test.shape)
    cov = uncertainty_coverage(cal, bench.x_test, y_test, noise=True)["position"]
    assert 0.8 <= cov["2"] <= 1.0 and cov["1"] >= 0.4, cov


def test_control_point_std_flags_postures_far_from_the_measurements(rr, noisy_bench):
    """Measured in a box of the torus only (25 postures, 12 control points, selected kernels): a posture inside
    has the reference std's order, those across the torus over core.uncertainty.EXTRAPOLATION_FACTOR times it
    (there the Nystrom residual gives back the prior; measured 0.37, 9.5 and 16.5, dense 0.11, 16 and 31)."""
    from diffeocal.core.uncertainty import EXTRAPOLATION_FACTOR

    q, y = noisy_bench
    box = np.all(np.abs(q) < 1.2, axis=1)
    cal = DiffeoLinearCalibrator(rr, control_points=12, auto=True).fit(q[box], y[box])
    ratio = cal.extrapolation_ratio(np.array([[0.1, -0.2], [2.8, -2.8], [2.8, 0.0]]))
    assert ratio[0] < EXTRAPOLATION_FACTOR < ratio[1:].min(), ratio


def test_corrupt_uncertainty_factor_is_refused(fitted, tmp_path):
    import zipfile

    fitted.save(tmp_path / "m.dcal")
    with np.load(tmp_path / "m.dcal") as f:
        arrays = {k: f[k] for k in f.files}
    key = next(k for k in arrays if k.endswith("uncertainty_factor"))
    assert arrays[key].ndim == 1
    bad = dict(arrays)
    bad[key] = arrays[key][:-1]
    np.savez_compressed(tmp_path / "bad.npz", **bad)
    (tmp_path / "bad.npz").rename(tmp_path / "bad.dcal")
    assert zipfile.is_zipfile(tmp_path / "bad.dcal")
    with pytest.raises(ValueError, match="uncertainty_factor"):
        load_model(tmp_path / "bad.dcal")


def test_jacobian_matches_finite_differences(fitted, bench):
    q = bench.x_test[:4]
    J = fitted.jacobian(q)
    h = 1e-6
    for j in range(q.shape[1]):
        e = np.zeros(q.shape[1])
        e[j] = h
        np.testing.assert_allclose(J[:, :, j], (fitted.predict(q + e) - fitted.predict(q - e)) / (2 * h), atol=1e-7)


def test_default_switch_and_bad_counts():
    assert control_point_count("auto", 500, 6, 3) is None
    assert control_point_count("auto", 3000, 6, 3) == 613  # ceil(20 d + 9 sqrt(N))
    assert control_point_count("auto", 10**5, 6, 3) == 1000  # capped: M m <= 3000
    # The k-fold selection scores at most 1000 measurements: the default count for those, or fewer.
    assert selection_count(1000, 10**5, 6, 3) == 405 and selection_count(50, 10**5, 6, 3) == 50
    assert selection_count(300, 600, 6, 3) == 300
    assert control_point_count("dense", 10**5, 6, 3) is None
    for bad in (0, -3, 2.5, "many", True):
        with pytest.raises(ValueError, match="--control-points"):
            control_point_count(bad, 100, 2, 2)
    with pytest.raises(ValueError, match="--control-points must be at most"):
        control_point_count(101, 100, 2, 2)


def _gross_errors(y):
    """Five of the 144 measurements moved by 2 cm: their indices and the corrupted positions."""
    bad = np.array([3, 40, 77, 101, 130])
    y_bad = y.copy()
    y_bad[bad] += 0.02 * np.random.default_rng(2).choice([-1.0, 1.0], size=(5, 2))
    return bad, y_bad


def _held_out(bench):
    return lambda cal: float(np.sqrt(np.mean(np.sum((cal.predict(bench.x_test) - bench.y_test) ** 2, axis=1))))


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_losses_with_control_points(rr, bench, noisy_bench, loss):
    """Huber and Cauchy weights on every measurement's exact leave-one-out residual, with control points: five
    measurements 2 cm off among 144 get the least weights (Cauchy: under 0.01, redescending), the others keep
    most of theirs, and the held-out error comes back near the clean fit's (the squared loss: 20x). The weights
    are the loss's at the fit's own residuals (a fixed point)."""
    from diffeocal.core import robust

    q, y = noisy_bench
    bad, y_bad = _gross_errors(y)
    held_out = _held_out(bench)

    squared = DiffeoLinearCalibrator(rr, auto=True, control_points=40, loss="squared").fit(q, y_bad)
    cal = DiffeoLinearCalibrator(rr, auto=True, control_points=40, loss=loss).fit(q, y_bad)
    w = np.asarray(cal.weights_)
    good = np.setdiff1d(np.arange(len(q)), bad)
    assert cal.robust_.loss == loss and set(bad) <= set(cal.robust_.outliers)
    assert w[bad].max() < (0.01 if loss == "cauchy" else 0.2) and np.median(w[good]) > 0.7, (w[bad], np.median(w[good]))
    clean = DiffeoLinearCalibrator(rr, auto=True, control_points=40).fit(q, y)
    # measured: clean 0.102 mm, Cauchy 0.104, Huber 0.133, squared 2.12
    assert held_out(cal) < (1.1 if loss == "cauchy" else 1.5) * held_out(clean) < 0.2 * held_out(squared), (
        held_out(cal), held_out(clean), held_out(squared))
    k = robust.default_constant(loss, 2)
    np.testing.assert_allclose(robust.weights(cal.robust_.residuals, loss, k), w, atol=0.05)  # within IRLS_TOL-ish
    assert f"the {loss} loss down-weighted" in " ".join(n.text for n in cal.summary().notes(lambda i: str(list(i))))


def test_every_leave_one_out_residual_is_the_blocks_one(rr, noisy_bench):
    """core.sparse.loo_residuals over all measurements (chunked) against loo_blocks at a few, and a measurement
    with weight 0 gets its prediction's residual from the others."""
    q, y = noisy_bench
    d, s2 = _deform(rr, b=2.0, a=0.3, g=8.0), 3e-3**2
    c = jnp.asarray(q[sparse.choose_control_points(q, 30, rr.revolute)])
    r = sparse.residuals(rr, EUCLIDEAN, q, y)
    w = np.ones(len(q))
    w[5] = 0.0
    xs, rs, ws, mask, _ = sparse.chunked(q, 50, r, w)
    fit = sparse.control_point_fit(rr, d, c, jnp.asarray(xs), jnp.asarray(rs), jnp.asarray(ws * mask), s2)
    P, Lh = fit.P, fit.factor
    e, v = sparse.loo_residuals(rr, d, c, P, Lh, q, r, w, chunk=17)
    Lc = np.asarray(sparse.nystrom_factor(rr, d, c))
    js = np.array([0, 5, 99])
    nys, D, corr = sparse.posterior_blocks(rr, d, c, P, Lh, Lc, q[js])
    e_b, _ = sparse.loo_blocks(nys, D, r[js] - corr, np.maximum(w[js], 1e-300), s2)
    np.testing.assert_allclose(e[js], e_b, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(e[5], r[5] - corr[1], rtol=1e-12)  # left out: the others' prediction
    assert v[5] == 1.0 and np.all(v >= 1.0)
    # reweighted: measurement 5 let back in and 7 left out by a rank update, as a fit with those weights
    w2 = w.copy()
    w2[5], w2[7] = 1.0, 0.0
    up = sparse.reweighted(rr, d, c, fit, q[[5, 7]], r[[5, 7]], w2[[5, 7]] - w[[5, 7]])
    xs, rs, ws, mask, _ = sparse.chunked(q, 50, r, w2)
    full = sparse.control_point_fit(rr, d, c, jnp.asarray(xs), jnp.asarray(rs), jnp.asarray(ws * mask), s2)
    np.testing.assert_allclose(np.asarray(up.P), np.asarray(full.P), rtol=1e-7, atol=1e-9 * np.abs(full.P).max())
    assert up.quad == pytest.approx(full.quad, rel=1e-7)


def test_control_points_flag_and_leave_out_gross_errors(rr, bench, noisy_bench):
    """Five measurements 2 cm off among 144 (0.1 mm noise): the leave-one-out check flags exactly them; loss
    'auto' leaves them out and the held-out error comes back to within 1.5x of the clean fit's, where the
    squared loss (which only flags them) is several times worse."""
    q, y = noisy_bench
    bad, y_bad = _gross_errors(y)
    held_out = _held_out(bench)

    clean = DiffeoLinearCalibrator(rr, auto=True, control_points=40).fit(q, y)
    flagged = DiffeoLinearCalibrator(rr, auto=True, control_points=40, loss="squared").fit(q, y_bad)
    auto = DiffeoLinearCalibrator(rr, auto=True, control_points=40).fit(q, y_bad)
    # the squared loss flags some neighbours that the gross errors pull; left out, only the five stay flagged
    assert clean.outliers_ == [] and set(bad) <= set(flagged.outliers_) and auto.outliers_ == list(bad)
    assert np.all(auto.weights_[bad] < 1e-20) and np.all(flagged.weights_ == 1.0)
    assert held_out(auto) < 1.5 * held_out(clean) and held_out(flagged) > 3 * held_out(clean), (
        held_out(clean), held_out(auto), held_out(flagged))
    assert auto.robust_.flagged(int(bad[0])) and auto.summary() is not None


def test_cli_calibrate_evaluate_predict(tmp_path):
    bench = rr_paper(n_grid=7, n_test=50, seed=4)
    write_measurements(tmp_path / "train.csv", bench.x_train, bench.y_train)
    write_measurements(tmp_path / "test.csv", bench.x_test, bench.y_test)
    model = str(tmp_path / "m.dcal")
    r = runner.invoke(app, ["calibrate", "--robot", "planar-rr", "--data", str(tmp_path / "train.csv"), "--out", model,
                            "--method", "diffeo-linear", "--control-points", "20", "--frame", "base"])
    assert r.exit_code == 0, r.output
    out = " ".join(r.output.split())
    # the estimate of memory and time, once, before the fit's first phase
    assert out.count("20 control points for 49 measurements: about") == 1, r.output
    assert out.index("control points for") < out.index("leave-one-out selection")
    # the k-fold selection's iterations, each as it ends (at N = 5000 each takes seconds)
    assert "5-fold selection: iteration 1 of at most 15, cross-validated rms" in out, r.output
    r = runner.invoke(app, ["evaluate", "--model", model, "--data", str(tmp_path / "test.csv")])
    assert r.exit_code == 0, r.output
    assert "within 1 sigma" in r.output, r.output  # the control points' posterior, judged on new measurements
    r = runner.invoke(app, ["predict", "--model", model, "--joints", str(tmp_path / "test.csv"), "--out",
                            str(tmp_path / "y.csv"), "--jacobian", "--std"])
    assert r.exit_code == 0, r.output
    y = np.loadtxt(tmp_path / "y.csv", delimiter=",", skiprows=1)
    cal = load_model(model)
    np.testing.assert_allclose(y[:, :2], cal.predict(bench.x_test), atol=1e-12)
    header = (tmp_path / "y.csv").read_text().splitlines()[0].split(",")
    std = y[:, [header.index("std_x"), header.index("std_y")]]
    np.testing.assert_allclose(std, cal.predict_std(bench.x_test), rtol=1e-6)


def test_cli_uses_control_points_above_the_dense_limit(tmp_path, monkeypatch):
    """diffeo-linear without --control-points: dense up to methods.DENSE_LIMIT measurements, the default count of
    control points above it, said in one line (the limit lowered here so that a small file crosses it)."""
    import diffeocal.methods as methods

    bench = rr_paper(n_grid=7, n_test=5, seed=4)
    write_measurements(tmp_path / "train.csv", bench.x_train, bench.y_train)
    model = tmp_path / "m.dcal"
    args = ["calibrate", "--robot", "planar-rr", "--data", str(tmp_path / "train.csv"), "--out", str(model),
            "--method", "diffeo-linear", "--frame", "base"]
    monkeypatch.setattr(methods, "DENSE_LIMIT", 40)
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    count = methods.default_control_points(49, 2, 2)
    assert f"49 measurements, more than 40: the linearized model on {count} control points" in " ".join(r.output.split())
    cal = load_model(model)
    assert cal.sparse_ and cal.fit_size_ == 49 and cal.x_.shape[0] == count
    monkeypatch.setattr(methods, "DENSE_LIMIT", 49)
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "control points" not in r.output and not load_model(model).sparse_


def test_cli_default_above_the_dense_limit_is_the_hybrid_on_control_points(tmp_path, monkeypatch):
    """calibrate's default (auto) above methods.DENSE_LIMIT fits parametric+diffeo-linear with its linearized stage
    on control points (least-squares geometry, no GLS); the model saves, loads, predicts and evaluates. The hybrids
    take --control-points at any size."""
    import diffeocal.methods as methods

    bench = rr_paper(n_grid=7, n_test=20, seed=4)
    write_measurements(tmp_path / "train.csv", bench.x_train, bench.y_train)
    write_measurements(tmp_path / "test.csv", bench.x_test, bench.y_test)
    model = tmp_path / "m.dcal"
    monkeypatch.setattr(methods, "DENSE_LIMIT", 40)
    r = runner.invoke(app, ["calibrate", "--robot", "planar-rr", "--data", str(tmp_path / "train.csv"), "--out",
                            str(model), "--frame", "base"])
    assert r.exit_code == 0, r.output
    out = " ".join(r.output.split())
    assert "more than 40: auto fits parametric+diffeo-linear" in out and "control points" in out
    assert "parametric stage: least squares, about" in out  # its own estimate before it starts
    cal = load_model(model)
    assert cal.method == "parametric+diffeo-linear" and cal.second_.sparse_ and cal.second_.fit_size_ == 49
    assert cal.parametric_.report_["generalized_check"]["kept"] is False
    r = runner.invoke(app, ["evaluate", "--model", str(model), "--data", str(tmp_path / "test.csv"), "--json",
                            str(tmp_path / "e.json")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "e.json").read_text())
    assert res["methods"]["calibrated (parametric+diffeo-linear)"]["mean"] < 0.1 * res["methods"]["nominal"]["mean"]
    monkeypatch.setattr(methods, "DENSE_LIMIT", 2000)
    r = runner.invoke(app, ["calibrate", "--robot", "planar-rr", "--data", str(tmp_path / "train.csv"), "--out",
                            str(tmp_path / "r.dcal"), "--method", "parametric+diffeo-linear", "--control-points", "20"])
    assert r.exit_code == 0, r.output
    back = load_model(tmp_path / "r.dcal")
    assert back.second_.sparse_ and back.second_.x_.shape[0] == 20
    r = runner.invoke(app, ["calibrate", "--robot", "planar-rr", "--data", str(tmp_path / "train.csv"), "--out",
                            str(tmp_path / "a.dcal"), "--control-points", "20"])
    assert r.exit_code == 2 and "--control-points is not used by method auto" in r.output, r.output


@pytest.mark.parametrize("value, message", [("0", "positive"), ("-4", "positive"), ("1000", "at most the number")])
def test_cli_bad_control_points(tmp_path, bench, value, message):
    write_measurements(tmp_path / "train.csv", bench.x_train, bench.y_train)
    r = runner.invoke(app, ["calibrate", "--robot", "planar-rr", "--data", str(tmp_path / "train.csv"), "--out",
                            str(tmp_path / "m.dcal"), "--method", "diffeo-linear", "--control-points", value])
    assert r.exit_code != 0
    assert "--control-points" in r.output and message in r.output, r.output
    assert not (tmp_path / "m.dcal").exists()


def test_cli_control_points_only_for_diffeo_linear(tmp_path, bench):
    write_measurements(tmp_path / "train.csv", bench.x_train, bench.y_train)
    r = runner.invoke(app, ["calibrate", "--robot", "planar-rr", "--data", str(tmp_path / "train.csv"), "--out",
                            str(tmp_path / "m.dcal"), "--method", "diffeo", "--control-points", "10"])
    assert r.exit_code != 0 and "--control-points is not used by method diffeo" in r.output, r.output


def test_control_point_estimate_refuses_what_cannot_fit():
    from diffeocal.resources import ResourceError, check_control_point_memory, control_point_estimate

    need, seconds = control_point_estimate(10**5, 3, 753)
    assert need < 4e9 and seconds > 0
    with pytest.raises(ResourceError, match="control points would fit"):
        check_control_point_memory(10**5, 3, 753, available=2**30)
    # a thousand times the measurements at fixed M: memory grows by the data only
    assert control_point_estimate(10**6, 3, 300)[0] < 1.5 * control_point_estimate(10**3, 3, 300)[0]


def test_the_estimate_counts_the_uncertainty_subset_of_the_fit():
    from diffeocal import resources

    assert resources.UNCERTAINTY_POINTS == sparse.MAX_UNCERTAINTY_POINTS


def test_parametric_estimate_grows_linearly_in_the_jacobian():
    from diffeocal.resources import BASE_BYTES, parametric_estimate

    b1, s1 = parametric_estimate(10**4, 3, 33)
    b2, s2 = parametric_estimate(10**5, 3, 33)
    assert b1 > BASE_BYTES and 9.9 < (b2 - BASE_BYTES) / (b1 - BASE_BYTES) < 10.1 and s1 < s2 < 10 * s1
    assert b2 < 4e9 and s2 < 600  # the default's target at N = 1e5 (issue 21), its first stage a part of it


def test_joint_covariance_blocks_are_the_predictive_ones(rr, bench, fitted, noisy_bench):
    """calibrators.drift.joint_covariance with control points (alone and after a parametric stage, whose
    covariance then adds): its diagonal blocks are predictive_covariance, and it is symmetric."""
    from diffeocal.calibrators import build
    from diffeocal.calibrators.drift import _blocks, joint_covariance

    q, y = noisy_bench
    hybrid = build("parametric+diffeo-linear", rr, diffeo={"auto": True, "control_points": 20}).fit(q, y)
    assert hybrid.second_.sparse_
    qi = bench.x_test[:6]
    for cal in (fitted, hybrid):
        J = joint_covariance(cal, qi)
        np.testing.assert_allclose(J, J.T, rtol=0, atol=1e-12 * np.abs(J).max())
        np.testing.assert_allclose(_blocks(J, len(qi), 2), cal.predictive_covariance(qi), rtol=1e-7,
                                   atol=1e-9 * np.abs(J).max())


def test_cli_control_points_say_which_measurements_they_left_out(tmp_path, noisy_bench):
    q, y = noisy_bench
    y = y.copy()
    y[[10, 90]] += 0.03
    write_measurements(tmp_path / "train.csv", q, y)
    args = ["calibrate", "--robot", "planar-rr", "--data", str(tmp_path / "train.csv"), "--method", "diffeo-linear",
            "--control-points", "40", "--frame", "base"]
    r = runner.invoke(app, [*args, "--out", str(tmp_path / "m.dcal")])
    assert r.exit_code == 0, r.output
    out = " ".join(r.output.split())
    # data lines 12 and 92 (the header is line 1)
    assert "left out 2 measurement(s) whose leave-one-out residuals flag them as outliers" in out, r.output
    assert "12, 92" in out, r.output
    r = runner.invoke(app, [*args, "--loss", "squared", "--out", str(tmp_path / "s.dcal")])
    assert r.exit_code == 0, r.output
    assert "kept in the fit (squared loss; --loss auto down-weights or leaves them out)" in " ".join(r.output.split()), r.output


def test_hybrid_identifies_the_geometry_again_without_what_the_kernel_stage_left_out(rr, noisy_bench):
    """parametric+diffeo-linear on control points: the measurements its kernel stage leaves out are left out of a
    second identification of the geometry (the same as a fit without those rows), and the kernel stage is refitted
    on it at its kernels with them still left out."""
    from diffeocal.calibrators import ParametricCalibrator, build

    q, y = noisy_bench
    bad = np.array([8, 60, 111])
    y = y.copy()
    y[bad] += 0.03
    cal = build("parametric+diffeo-linear", rr, diffeo={"auto": True, "control_points": 40}).fit(q, y)
    par, lin = cal.parametric_, cal.second_
    assert par.report_["generalized_check"]["left_out"] == list(bad) and lin.outliers_ == list(bad)
    assert lin.robot is par.robot_ and np.all(lin.weights_[bad] < 1e-20)
    keep = np.setdiff1d(np.arange(len(q)), bad)
    alone = ParametricCalibrator(rr, **{k: v for k, v in par.get_config().items()}).fit(q[keep], y[keep])
    np.testing.assert_allclose(par.delta_, alone.delta_, rtol=1e-5, atol=1e-9)
