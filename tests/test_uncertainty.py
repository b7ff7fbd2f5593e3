"""Predictive uncertainty (docs/method.md section 15): the posterior covariance against dense formulas, its
behaviour at and away from the data, its calibration on a seeded noisy problem, every estimator's
``predict(q, return_std=True)``, model files old and new, and the command line's ``--std``, coverage and
extrapolation warning."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from typer.testing import CliRunner

from diffeocal.calibrators import build, load_model
from diffeocal.calibrators.base import UncertaintyUnavailable
from diffeocal.calibrators.nominal import NominalModel
from diffeocal.cli import app
from diffeocal.compare import uncertainty_coverage
from diffeocal.core.hyper import loo_residuals
from diffeocal.core.linear import induced_gram
from diffeocal.core.uncertainty import coverage, loo_amplitude, loo_model_std, ml_amplitude, posterior_covariance
from diffeocal.io.data import write_measurements
from diffeocal.io.modelfile import read_model, write_model
from diffeocal.robots import PlanarChain
from diffeocal.robots.simulated import ElastoGeometricRR

runner = CliRunner()
RNG = np.random.default_rng(7)


def _psd(n, rng):
    A = rng.standard_normal((n, n))
    return A @ A.T / n + 0.1 * np.eye(n)


# --- the core formulas -------------------------------------------------------------------------

def test_posterior_covariance_matches_dense_gp():
    rng = np.random.default_rng(0)
    N, M, m = 7, 4, 2
    K = _psd((N + M) * m, rng)  # joint prior of the training and the test coordinates
    Kxx, Kxs, Kss = K[:N * m, :N * m], K[:N * m, N * m:], K[N * m:, N * m:]
    S = 0.05 * np.eye(N * m)
    dense = Kss - Kxs.T @ np.linalg.inv(Kxx + S) @ Kxs
    prior = np.stack([Kss[i * m:(i + 1) * m, i * m:(i + 1) * m] for i in range(M)])
    got = posterior_covariance(prior, Kxs, np.linalg.cholesky(Kxx + S))
    for i in range(M):
        np.testing.assert_allclose(got[i], dense[i * m:(i + 1) * m, i * m:(i + 1) * m], rtol=1e-10, atol=1e-12)


def test_kriging_term_is_the_limit_of_a_flat_prior_on_the_mean():
    """Universal kriging = a GP whose prior adds ``lam H H^T`` (the mean's parameters), as ``lam -> inf``."""
    rng = np.random.default_rng(1)
    N, M, m, p = 9, 3, 2, 2
    K = _psd((N + M) * m, rng)
    Hall = rng.standard_normal(((N + M) * m, p))
    S = 0.02 * np.eye(N * m)
    prior = np.stack([K[N * m + i * m:N * m + (i + 1) * m, N * m + i * m:N * m + (i + 1) * m] for i in range(M)])
    H, h = Hall[:N * m], Hall[N * m:].reshape(M, m, p)
    got = posterior_covariance(prior, K[:N * m, N * m:], np.linalg.cholesky(K[:N * m, :N * m] + S), H, h)
    lam = 1e7
    Ka = K + lam * Hall @ Hall.T
    dense = Ka[N * m:, N * m:] - Ka[N * m:, :N * m] @ np.linalg.solve(Ka[:N * m, :N * m] + S, Ka[:N * m, N * m:])
    for i in range(M):
        np.testing.assert_allclose(got[i], dense[i * m:(i + 1) * m, i * m:(i + 1) * m], rtol=1e-4, atol=1e-6)
    plain = posterior_covariance(prior, K[:N * m, N * m:], np.linalg.cholesky(K[:N * m, :N * m] + S))
    assert np.all(np.diagonal(got - plain, axis1=1, axis2=2) > 0)  # not knowing the mean only adds variance


def test_loo_amplitude_recovers_the_prior_amplitude():
    """Residuals drawn from ``N(0, s^2 (K + S))`` give back ``s^2`` (both estimators), and the leave-one-out
    quantities agree with core.hyper's."""
    rng = np.random.default_rng(2)
    N, m, s2 = 150, 2, 3.7e-6
    x = np.sort(rng.uniform(-3, 3, N))
    Kx = np.exp(-(x[:, None] - x[None, :]) ** 2)
    K = np.kron(Kx, np.eye(m))
    A = K + 1e-2 * np.eye(N * m)
    L = np.linalg.cholesky(A)
    r = (np.sqrt(s2) * L @ rng.standard_normal(N * m)).reshape(N, m)
    assert loo_amplitude(L, r) == pytest.approx(s2, rel=0.2)
    assert ml_amplitude(L, r) == pytest.approx(s2, rel=0.2)
    e = np.asarray(loo_residuals(jnp.asarray(K), jnp.asarray(r), 1e-2))
    Binv = np.linalg.inv(np.linalg.inv(A).reshape(N, m, N, m)[np.arange(N), :, np.arange(N), :])
    expect = np.mean([e[i] @ np.linalg.solve(Binv[i], e[i]) for i in range(N)]) / m
    assert loo_amplitude(L, r) == pytest.approx(expect, rel=1e-8)
    loo = loo_model_std(L, np.full(N * m, 1e-2), m)
    np.testing.assert_allclose(loo**2, np.trace(Binv, axis1=1, axis2=2) - m * 1e-2, rtol=1e-8)


def test_kriging_loo_refits_the_mean_without_the_held_out_measurement():
    """``loo_amplitude(L, r, H)`` against explicit leave-one-out: for each measurement, the mean refitted by
    generalized least squares on the others, the kriging prediction and its variance without it."""
    rng = np.random.default_rng(3)
    N, m, p = 12, 2, 3
    K = _psd(N * m, rng)
    A = K + 0.05 * np.eye(N * m)
    H = rng.standard_normal((N * m, p))
    r = rng.standard_normal(N * m)
    terms = []
    for i in range(N):
        out = np.r_[i * m:(i + 1) * m]
        keep = np.setdiff1d(np.arange(N * m), out)
        Ak, Hk = A[np.ix_(keep, keep)], H[keep]
        Ai = np.linalg.inv(Ak)
        beta = np.linalg.solve(Hk.T @ Ai @ Hk, Hk.T @ Ai @ r[keep])
        kx = A[np.ix_(out, keep)]  # the prior cross-covariance (A off the diagonal is K)
        pred = H[out] @ beta + kx @ Ai @ (r[keep] - Hk @ beta)
        R = H[out] - kx @ Ai @ Hk
        var = A[np.ix_(out, out)] - kx @ Ai @ kx.T + R @ np.linalg.solve(Hk.T @ Ai @ Hk, R.T)
        e = r[out] - pred
        terms.append(e @ np.linalg.solve(var, e))
    L = np.linalg.cholesky(A)
    assert loo_amplitude(L, r.reshape(N, m), H) == pytest.approx(np.mean(terms) / m, rel=1e-8)
    assert loo_amplitude(L, r.reshape(N, m), H) != pytest.approx(loo_amplitude(L, r.reshape(N, m)), rel=1e-3)


def test_coverage_counts_coordinates():
    assert coverage(np.array([[0.5, -1.5], [3.0, 0.0]]), np.ones((2, 2)), 1) == 0.5
    with pytest.raises(ValueError, match="same shape"):
        coverage(np.zeros((2, 2)), np.ones((2, 3)), 1)


# --- estimators on the planar arm ----------------------------------------------------------------

ARM = PlanarChain((1.0, 0.5))
NOISE = 1e-4


def _box_data(n, seed, lo=-1.5, hi=1.5, noise=NOISE):
    rng = np.random.default_rng(seed)
    q = rng.uniform(lo, hi, size=(n, 2))
    y = ElastoGeometricRR()(q)
    return q, y + noise * rng.standard_normal(y.shape), y


@pytest.fixture(scope="module")
def noisy():
    q, y, _ = _box_data(60, 0)
    qt, _, yt = _box_data(400, 1)
    return q, y, qt, yt


@pytest.fixture(scope="module")
def linear_auto(noisy):
    q, y, _, _ = noisy
    return build("diffeo-linear", ARM, diffeo={"auto": True}).fit(q, y)


def test_std_matches_the_dense_formula_with_the_induced_gram(linear_auto, noisy):
    est, (q, _, qt, _) = linear_auto, noisy
    qi = qt[:5]
    X = np.concatenate([q, qi])
    G = np.asarray(induced_gram(ARM, est.deformation, jnp.asarray(X)))
    n = q.shape[0] * 2
    s2 = float(est.hyperparameters["sigma"]) ** 2
    w = est.uncertainty_["weights"]
    A = G[:n, :n] + np.diag(np.repeat(s2 / w, 2))
    post = G[n:, n:] - G[n:, :n] @ np.linalg.solve(A, G[:n, n:])
    std = est.predict_std(qi)
    np.testing.assert_allclose(std**2, est.uncertainty_["amplitude"] * np.diag(post).reshape(5, 2), rtol=1e-7)
    y, std2 = est.predict(qi, return_std=True)
    np.testing.assert_array_equal(std2, std)
    np.testing.assert_allclose(y, est.predict(qi))


def test_std_small_at_the_data_and_growing_away_from_it():
    q, y, _ = _box_data(40, 3)
    est = build("diffeo-linear", ARM, diffeo={"sigma": 1e-5}).fit(q, y)  # near interpolation
    at = est.predict_std(q)
    assert np.all(at >= 0)
    noise = np.sqrt(est._noise_variance())
    assert np.all(at <= 1.01 * noise)  # at a measurement: no more than the noise it was fitted with
    inside = est.position_std(_box_data(200, 4)[0])
    outside = est.position_std(np.array([[2.8, 2.8], [-2.9, 2.5], [3.0, -3.0]]))
    assert outside.min() > 5 * np.median(inside)
    ratio = est.extrapolation_ratio(np.array([[2.8, 2.8], [0.1, 0.2]]))
    assert ratio[0] > 3 > ratio[1]


def test_intervals_are_calibrated_on_a_noisy_problem(linear_auto, noisy):
    """Held-out errors (exact test positions) inside the predicted 1 and 2 sigma at about the Gaussian rates;
    a model that were overconfident or under-confident by 2x would fail both bands."""
    _, _, qt, yt = noisy
    cov = uncertainty_coverage(linear_auto, qt, yt, noise=False)["position"]
    assert 0.85 <= cov["2"] <= 0.99, cov
    assert 0.5 <= cov["1"] <= 0.85, cov
    pred, std = linear_auto.predict(qt, return_std=True)
    assert 0.85 > coverage(pred - yt, std / 2, 2)  # half the std: overconfident, visibly
    assert coverage(pred - yt, 2 * std, 1) > 0.92  # twice the std: visibly too wide


@pytest.mark.parametrize("method", ["diffeo", "parametric+diffeo-linear", "gp"])
def test_other_kernel_methods_are_calibrated(method, noisy):
    q, y, qt, yt = noisy
    est = build(method, ARM, diffeo={"auto": True}).fit(q, y)
    cov = uncertainty_coverage(est, qt, yt, noise=False)["position"]
    assert 0.85 <= cov["2"] <= 0.995, cov


def test_kriging_adds_the_parameters_uncertainty(noisy):
    q, y, qt, _ = noisy
    est = build("parametric+diffeo-linear", ARM, diffeo={"auto": True}).fit(q, y)
    with_p = est.predict_std(qt[:50])
    without = np.sqrt(np.diagonal(est.second_._kernel_covariance(qt[:50]), axis1=1, axis2=2))
    assert np.all(with_p >= without - 1e-15) and np.any(with_p > 1.01 * without)


def test_parametric_std_matches_monte_carlo():
    """A parametric model that is right but for its parameters: the predicted std of the prediction against
    its spread over 40 noise draws."""
    rng = np.random.default_rng(5)
    true = PlanarChain((1.02, 0.48), offsets=np.array([0.01, -0.02]))
    q = rng.uniform(-np.pi, np.pi, size=(30, 2))
    qt = np.array([[0.3, 0.4], [2.0, -1.0], [-2.5, 2.9]])
    noise = 1e-3
    preds, stds = [], []
    for k in range(40):
        y = np.stack([np.asarray(true.fk(jnp.asarray(v))) for v in q]) + noise * rng.standard_normal((30, 2))
        est = build("parametric", ARM).fit(q, y)
        preds.append(est.predict(qt))
        stds.append(est.predict_std(qt))
    spread = np.std(np.stack(preds), axis=0)
    ratio = np.mean(stds, axis=0) / spread
    assert np.all((ratio > 0.65) & (ratio < 1.5)), ratio


def test_nominal_has_no_std():
    with pytest.raises(UncertaintyUnavailable, match="no predictive uncertainty"):
        NominalModel(ARM).fit(None, None).predict(np.zeros((1, 2)), return_std=True)


# --- model files ---------------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["diffeo-linear", "parametric+diffeo-linear", "parametric", "gp"])
def test_std_survives_the_model_file(method, noisy, tmp_path):
    q, y, qt, _ = noisy
    est = build(method, ARM, diffeo={"auto": True}).fit(q, y)
    est.save(tmp_path / "m.dcal")
    back = load_model(tmp_path / "m.dcal")
    np.testing.assert_allclose(back.predict_std(qt[:20]), est.predict_std(qt[:20]), rtol=1e-9, atol=1e-15)
    assert back._reference_std() == pytest.approx(est._reference_std(), rel=1e-9)


def test_old_model_file_loads_without_std(linear_auto, noisy, tmp_path):
    """A file written before the uncertainty arrays: it predicts as before, and asking for a std says why not."""
    path = tmp_path / "new.dcal"
    linear_auto.save(path)
    meta, arrays = read_model(path)
    old = tmp_path / "old.dcal"
    write_model(old, meta["method"], meta["robot"], meta["config"], meta["report"],
                {k: v for k, v in arrays.items() if not k.startswith("uncertainty")})
    back = load_model(old)
    qt = noisy[2][:3]
    np.testing.assert_allclose(back.predict(qt), linear_auto.predict(qt))
    with pytest.raises(UncertaintyUnavailable, match="refit it"):
        back.predict(qt, return_std=True)


# --- full poses ------------------------------------------------------------------------------------

def test_pose_std_has_rotation_rows_in_radians():
    from diffeocal.robots import load_robot
    from diffeocal.robots.simulated import ElastoGeometricArm, sample_configurations

    robot, real = load_robot("ur5e"), ElastoGeometricArm(seed=0)
    q = sample_configurations(25, real.lower, real.upper, seed=0)
    from diffeocal.core.so3 import np_transform_to_pose

    y = np_transform_to_pose(np.stack([np.asarray(robot.transform(jnp.asarray(v))) for v in q]))
    y[:, :3] = real(q)
    opts = {"sigma": 1e-3, "joint_width": 0.5, "task_width": 1.0, "gamma": 1.0}
    a = build("diffeo-linear", robot, diffeo=opts, task={"task": "pose", "orientation_scale": 0.2}).fit(q, y)
    qi = q[:4] + 0.3
    sa = a.predict_std(qi)
    assert sa.shape == (4, 6) and np.all(np.isfinite(sa)) and np.all(sa > 0)
    # the tangent's rotation coordinates are L omega: the std in radians is theirs over L
    tangent = np.sqrt(np.diagonal(a._tangent_covariance(qi), axis1=1, axis2=2))
    np.testing.assert_allclose(sa[:, :3], tangent[:, :3], rtol=1e-12)
    np.testing.assert_allclose(sa[:, 3:], tangent[:, 3:] / 0.2, rtol=1e-12)
    cov = a.predictive_covariance(qi[:2])
    np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2))
    assert np.all(np.linalg.eigvalsh(cov) > -1e-18)


# --- the command line ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cli_dir(tmp_path_factory, noisy):
    q, y, qt, yt = noisy
    d = tmp_path_factory.mktemp("unc")
    write_measurements(d / "train.csv", q, y)
    write_measurements(d / "test.csv", qt, yt)
    write_measurements(d / "far.csv", np.array([[0.1, 0.2], [2.9, 2.9], [-3.0, 2.8]]))
    r = runner.invoke(app, ["calibrate", "--robot", "planar-rr", "--data", str(d / "train.csv"), "--out",
                            str(d / "m.dcal"), "--method", "diffeo-linear", "--uncertainty-map", str(d / "map.png")])
    assert r.exit_code == 0, r.output
    return d


def test_cli_calibrate_writes_the_uncertainty_map(cli_dir):
    assert (cli_dir / "map.png").stat().st_size > 10_000


def test_cli_predict_std_and_extrapolation_warning(cli_dir):
    r = runner.invoke(app, ["predict", "--model", str(cli_dir / "m.dcal"), "--joints", str(cli_dir / "far.csv"),
                            "--out", str(cli_dir / "y.csv"), "--std", "--units", "mm"])
    assert r.exit_code == 0, r.output
    header = (cli_dir / "y.csv").read_text().splitlines()[0].split(",")
    assert header == ["x", "y", "std_x", "std_y", "std_pos"]
    v = np.loadtxt(cli_dir / "y.csv", delimiter=",", skiprows=1)
    model = load_model(cli_dir / "m.dcal")
    q = np.array([[0.1, 0.2], [2.9, 2.9], [-3.0, 2.8]])
    np.testing.assert_allclose(v[:, 2:4], 1e3 * model.predict_std(q), rtol=1e-6)
    np.testing.assert_allclose(v[:, 4], np.hypot(v[:, 2], v[:, 3]), rtol=1e-12)
    assert "2 of 3 posture(s) are far outside the measured region" in r.output
    assert "line(s) 3, 4" in r.output


def test_cli_evaluate_reports_coverage(cli_dir):
    r = runner.invoke(app, ["evaluate", "--model", str(cli_dir / "m.dcal"), "--data", str(cli_dir / "test.csv"),
                            "--json", str(cli_dir / "e.json")])
    assert r.exit_code == 0, r.output
    assert "within 1 sigma" in r.output and "far outside" not in r.output
    res = json.loads((cli_dir / "e.json").read_text())["uncertainty"]
    assert res["noise_included"] and 0.85 <= res["position"]["2"] <= 1.0


def test_base_frame_std_warns_where_the_frame_is_undetermined(tmp_path):
    """From positions in a tracker's frame the sensor frame's height trades off against the first joint's d
    (and its turn against theta): the fit holds the combination at the nominal, so in the robot's base frame
    the predictions are off by the nominal's error there, which no std counts. Measured here: base-frame errors
    about 1 mm against stds of 15 um. The std says so (a warning naming the motion), the sensor frame's does not
    (the combination is determined there), and a rigid-frames model (no trade-off) never warns."""
    import dataclasses
    import warnings

    import jax

    from diffeocal.calibrators.base import UndeterminedFrameWarning
    from diffeocal.calibrators.parametric import ParametricCalibrator
    from diffeocal.robots import load_robot

    rng = np.random.default_rng(5)
    r = load_robot("ur5e")
    real = dataclasses.replace(r, a=np.asarray(r.a) + rng.normal(0, 1e-3, 6), d=np.asarray(r.d) + rng.normal(0, 1e-3, 6),
                               theta=np.asarray(r.theta) + rng.normal(0, 2e-3, 6), tool=np.array([0.01, 0.0, 0.03]))
    q, qt = rng.uniform(-np.pi, np.pi, (40, 6)), rng.uniform(-np.pi, np.pi, (10, 6))
    y = np.asarray(jax.vmap(real.fk)(jnp.asarray(q))) + rng.normal(0, 2e-5, (40, 3))
    est = ParametricCalibrator(r).fit(q, y)
    moved = est.undetermined_motion(qt, "base")
    assert np.all(moved > 0.1) and est.undetermined_motion(q, "sensor").max() < 1e-5
    # 1 mm of error in the nominal's d[0] moves the base frame's predictions 1 mm (a helper measured it by refits)
    np.testing.assert_allclose(moved, 1.0, atol=1e-6)
    with pytest.warns(UndeterminedFrameWarning, match=r"predictions at 10 of 10 postures depend on how the sensor "
                                                      r"frame splits .* up to 1 mm, which the std does not count"):
        std = est.predict_std_in(qt, "base")
    err = np.linalg.norm(est.predict_in(qt, "base") - np.asarray(jax.vmap(real.fk)(jnp.asarray(qt))), axis=1)
    assert np.median(err / np.linalg.norm(std, axis=1)) > 10  # what the warning is for
    with warnings.catch_warnings():
        warnings.simplefilter("error", UndeterminedFrameWarning)
        est.predict_std_in(qt, "sensor")
        rigid = build("rigid", r).fit(q, y)
        assert rigid.undetermined_motion(qt, "base").max() < 1e-6
        rigid.predict_std_in(qt, "base")
    # the command line: one warning line, with and without --std, none in the sensor frame
    write_measurements(tmp_path / "train.csv", q, y)
    write_measurements(tmp_path / "q.csv", qt, np.zeros((10, 3)))
    runner = CliRunner()
    r1 = runner.invoke(app, ["calibrate", "--robot", "ur5e", "--data", str(tmp_path / "train.csv"), "--out",
                             str(tmp_path / "m.dcal"), "--method", "parametric"])
    assert r1.exit_code == 0, r1.output
    for extra, frame, warned in ((["--std"], "base", True), ([], "base", True), (["--std"], "sensor", False)):
        r2 = runner.invoke(app, ["predict", "--model", str(tmp_path / "m.dcal"), "--joints", str(tmp_path / "q.csv"),
                                 "--out", str(tmp_path / "y.csv"), "--frame", frame, *extra])
        assert r2.exit_code == 0, r2.output
        text = " ".join(r2.output.split())
        assert text.count("depend on how the sensor frame splits") == int(warned), r2.output
        assert ("which the std does not count" in text) == (warned and bool(extra)), r2.output
    # export: MoveIt or a DH controller computes from the base link, where the same split decides
    for fmt, suffix in (("dh", "toml"), ("urdf", "urdf")):
        r5 = runner.invoke(app, ["export", "--model", str(tmp_path / "m.dcal"), "--format", fmt, "--out",
                                 str(tmp_path / f"x.{suffix}")])
        said = " ".join(r5.output.split())
        assert r5.exit_code == 0 and "positions of the exported chain from its base link at 256 of 256" in said, said
        assert "software that computes from the base link alone" in said and "--frame sensor" not in said, said
    # a command without --exclude says to remove a bad row, not to --exclude it
    bad = (tmp_path / "q.csv").read_text().splitlines()
    bad[3] = "nan" + bad[3][bad[3].index(","):]
    (tmp_path / "qn.csv").write_text("\n".join(bad) + "\n")
    r4 = runner.invoke(app, ["predict", "--model", str(tmp_path / "m.dcal"), "--joints", str(tmp_path / "qn.csv"),
                             "--out", str(tmp_path / "yn.csv")])
    said = " ".join(r4.output.split())
    assert r4.exit_code == 2 and "line 4, column q1" in said and "remove that row from the file" in said, r4.output
    # joint targets for base-frame targets: the same split decides where the arm goes
    from diffeocal.io.data import write_csv

    yb = est.predict_in(qt, "base")
    write_csv(tmp_path / "t.csv", {c: yb[:, i] for i, c in enumerate("xyz")})
    r3 = runner.invoke(app, ["ik", "--model", str(tmp_path / "m.dcal"), "--targets", str(tmp_path / "t.csv"), "--out",
                             str(tmp_path / "qi.csv"), "--frame", "base"])
    assert r3.exit_code == 0 and "the positions these joint targets reach at 10 of 10 postures depend" in " ".join(
        r3.output.split()), r3.output


def test_no_undetermined_warning_without_a_sensor_frame():
    """A fit without base parameters has no sensor frame to split: the rounded coefficients of its
    undetermined combinations (1e-6 of motion) never raise the base-frame warning (a review found that they did
    at 5 mm noise with the first threshold, 1e-6)."""
    import dataclasses

    import jax

    from diffeocal.calibrators.parametric import ParametricCalibrator
    from diffeocal.robots import load_robot

    rng = np.random.default_rng(3)
    r = load_robot("ur5e")
    real = dataclasses.replace(r, d=np.asarray(r.d) + rng.normal(0, 1e-3, 6))
    q = rng.uniform(-np.pi, np.pi, (80, 6))
    y = np.asarray(jax.vmap(real.fk)(jnp.asarray(q))) + rng.normal(0, 5e-3, (80, 3))
    est = ParametricCalibrator(r, ["a", "alpha", "d", "theta", "tool"]).fit(q, y)
    assert not est.has_sensor_frame and est.report_["identifiability"]["unidentifiable"]
    assert np.all(est.undetermined_motion(q, "base") == 0) and est.undetermined_warning(q) is None
    from diffeocal.calibrators.export import undetermined_base

    assert undetermined_base(est) is None  # nor does its export
