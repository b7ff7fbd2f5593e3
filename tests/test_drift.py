"""Drift checks (issue 20, item 3): ``calibrators.drift`` (the statistics, the covariance across postures, the
field distance) and the ``diffeocal drift`` / ``diffeocal validate`` commands with their exit statuses.

Most models are parametric fits of a planar arm with known link errors (a second or less each): their
uncertainty is exact least squares, so an unchanged robot and a changed one are told apart for known reasons.
The kernel stages are fitted at fixed kernels (no leave-one-out selection) on small sets."""

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2
from typer.testing import CliRunner

from diffeocal.calibrators import (DiffeoLinearCalibrator, NominalModel, ParametricCalibrator,
                                   ParametricThenDiffeoLinear)
from diffeocal.calibrators.drift import (check_same_robot, compare_models, field_distance, joint_covariance,
                                         joint_regions, mean_chi2_bound, significance, validate, weighted_chi2_sf)
from diffeocal.cli import app
from diffeocal.io.data import write_csv
from diffeocal.robots import PlanarChain, load_robot

runner = CliRunner()
NOMINAL = PlanarChain((1.0, 0.5))
NOISE = 20e-6


def _flat(result) -> str:
    """The command's output with its line wrapping undone (rich wraps at 80 columns where paths are long)."""
    return " ".join(result.output.split())


def real_arm(extra: float = 0.0) -> PlanarChain:
    """The "real" planar arm: links 1 mm and -0.6 mm off the nominal ones, the first ``extra`` metres longer."""
    return PlanarChain((1.001 + extra, 0.4994))


def measure(robot, n: int, seed: int, noise: float = NOISE):
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, size=(n, robot.n_joints))
    y = np.asarray(jax.vmap(robot.fk)(jnp.asarray(q)))
    return q, y + noise * rng.standard_normal(y.shape)


def parametric(robot, seed: int, n: int = 60) -> ParametricCalibrator:
    return ParametricCalibrator(NOMINAL).fit(*measure(robot, n, seed))


@pytest.fixture(scope="module")
def models():
    """Two calibrations of the unchanged arm from independent sets, and one of the arm with link 1 0.1 mm
    longer."""
    return {"a": parametric(real_arm(), 1), "b": parametric(real_arm(), 2), "changed": parametric(real_arm(1e-4), 3)}


# --- the null distributions -----------------------------------------------------------------------------------
def test_imhof_matches_the_chi_square_and_a_monte_carlo():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no quadrature warning: few and many weights, near and far in the tail
        for k, x in ((1, 3.0), (2, 0.5), (2, 9.0), (3, 7.8), (3, 60.0), (20, 31.4), (60, 3750.0), (900, 950.0),
                     (900, 1100.0)):
            assert weighted_chi2_sf(x, np.ones(k)) == pytest.approx(chi2.sf(x, k), rel=1e-6, abs=1e-9)
    lam = np.array([5.0, 2.0, 1.0, 0.5, 0.1, 1e-14])
    z = np.random.default_rng(0).standard_normal((400_000, lam.size))
    mc = np.mean((z**2) @ lam > 15.0)
    assert weighted_chi2_sf(15.0, lam) == pytest.approx(mc, abs=3e-3)
    assert weighted_chi2_sf(-1.0, lam) == 1.0
    z2 = z[:, :2] ** 2 @ np.array([3.0, 0.7])
    assert weighted_chi2_sf(4.0, [3.0, 0.7]) == pytest.approx(np.mean(z2 > 4.0), abs=3e-3)


def test_the_mean_bound_holds_at_both_extremes_of_correlation():
    for dof in (2, 3, 6):
        for t in (1.5 * dof, 2 * dof, 4 * dof):
            bound = mean_chi2_bound(t, dof)
            assert bound >= chi2.sf(t, dof)  # perfectly correlated postures: T is one chi^2_dof
            assert bound >= chi2.sf(50 * t, 50 * dof)  # 50 independent postures
            assert bound <= 1.0
        assert mean_chi2_bound(dof, dof) == 1.0
    assert mean_chi2_bound(40.0, 3) < 0.05


def test_significance_of_zero_and_of_a_large_change():
    M, D = 30, 2
    C = np.kron(np.eye(M), np.diag([1.0, 4.0])) * 1e-8
    zero = significance(np.zeros((M, D)), C)
    assert zero.statistic == 0.0 and zero.p_value == 1.0 and zero.method == "joint"
    assert zero.effective_dof == pytest.approx(M * D)
    big = significance(np.full((M, D), 1e-3), C)
    assert big.p_value < 1e-12
    bound = significance(np.full((M, D), 1e-3), None, C.reshape(M, D, M, D)[np.arange(M), :, np.arange(M), :])
    assert bound.method == "bound" and bound.statistic == pytest.approx(big.statistic) and bound.p_value < 0.01


def test_the_joint_null_is_calibrated_under_correlated_postures():
    """d ~ N(0, C) with strongly correlated postures: p-values uniform (the rejection rate at 0.05 near 5%),
    where treating the postures as independent would reject far more often."""
    rng = np.random.default_rng(1)
    M, D = 20, 2
    x = np.linspace(0, 1, M)
    K = np.exp(-((x[:, None] - x[None]) ** 2) / 0.5)
    C = np.kron(K, np.eye(D)) + 1e-9 * np.eye(M * D)
    Lc = np.linalg.cholesky(C)
    draws = [(Lc @ rng.standard_normal(M * D)).reshape(M, D) for _ in range(300)]
    p = np.array([significance(d, C).p_value for d in draws])
    assert 0.02 < np.mean(p < 0.05) < 0.09
    blocks = _blocks(C, M, D)
    naive = np.array([chi2.sf(M * significance(d, None, blocks).statistic, M * D) for d in draws])
    assert np.mean(naive < 0.05) > 0.1
    assert np.all(np.array([significance(d, None, blocks).p_value for d in draws[:50]]) >= p[:50] - 1e-9)


# --- the covariance across postures ------------------------------------------------------------------------------
def _blocks(C, M, D):
    return C.reshape(M, D, M, D)[np.arange(M), :, np.arange(M), :]


@pytest.fixture(scope="module")
def kernel_models():
    q, y = measure(real_arm(), 40, 5, noise=1e-4)
    lin = DiffeoLinearCalibrator(NOMINAL, sigma=1e-3).fit(q, y)
    hyb = ParametricThenDiffeoLinear(NOMINAL, sigma=1e-3).fit(q, y)
    return lin, hyb


def test_joint_covariance_blocks_are_the_predictive_covariance(models, kernel_models):
    q = np.random.default_rng(3).uniform(-np.pi, np.pi, (7, 2))
    for cal in (models["a"], *kernel_models):
        C = joint_covariance(cal, q)
        assert C.shape == (14, 14)
        np.testing.assert_allclose(_blocks(C, 7, 2), cal.predictive_covariance(q), rtol=1e-8, atol=1e-22)
        np.testing.assert_allclose(C, C.T, atol=1e-22)
        assert np.linalg.eigvalsh(C).min() > -1e-9 * np.abs(C).max()


def test_pose_model_covariance_in_metres_and_radians():
    from diffeocal.core.so3 import np_transform_to_pose
    from diffeocal.robots.simulated import ElastoGeometricArm

    real = ElastoGeometricArm(seed=0)
    q = real.sample(40, seed=1)
    y = np_transform_to_pose(real(q, poses=True))
    cal = ParametricCalibrator(load_robot("ur5e"), task="pose").fit(q, y)
    qs = real.sample(5, seed=2)
    C = joint_covariance(cal, qs)
    # All DH parameters of a UR5e: some barely identifiable, metres of std, whose cancellation leaves rounding
    # at 1e-4 of the blocks (predictive_covariance's own einsum is no more exact)
    P = cal.predictive_covariance(qs)
    np.testing.assert_allclose(_blocks(C, 5, 6), P, rtol=0, atol=1e-3 * np.abs(P).max())
    rep = compare_models(cal, cal, samples=20)
    assert rep.change.shape == (20, 6) and np.all(rep.angle_deg == 0) and not rep.drifted


def test_a_joint_offset_that_trades_off_is_named_without_a_std(tmp_path):
    """From positions a UR5e's joint offsets trade off against its d's (by a few thousandths), so they have no
    std: an exploratory user's 0.05 deg encoder change was in the JSON with z 0.0 and never named. It is
    listed among the changes without a std (z None), and the command line names it."""
    import jax

    r = load_robot("ur5e")
    q = np.random.default_rng(3).uniform(-np.pi, np.pi, (60, 6))
    moved = replace(r, theta=np.asarray(r.theta) + np.r_[0, 0, 9e-4, 0, 0, 0], tool=np.array([0.01, 0.0, 0.03]))
    rng = np.random.default_rng(4)
    fits = {}
    for name, real in (("a", replace(r, tool=np.array([0.01, 0.0, 0.03]))), ("b", moved)):
        y = np.asarray(jax.vmap(real.fk)(q)) + rng.normal(0, 2e-6, (60, 3))
        fits[name] = ParametricCalibrator(r).fit(q, y)
        fits[name].save(tmp_path / f"{name}.dcal")
    rep = compare_models(fits["a"], fits["b"], samples=40)
    (theta,) = [p for p in rep.parameters if p.label == "theta[2]"]
    assert theta.z is None and theta.change == pytest.approx(9e-4, rel=0.05)
    # those without a std (z None, JSON null: not 0) come after those with one
    z = [p.z for p in rep.parameters]
    assert all((p.z is None) == (not np.isfinite(p.std)) for p in rep.parameters) and None in z and any(z)
    assert z == sorted(z, key=lambda v: v is None)
    r = runner.invoke(app, ["drift", "--model", str(tmp_path / "a.dcal"), "--model", str(tmp_path / "b.dcal"),
                            "--samples", "40"])
    text = _flat(r)
    assert r.exit_code == 1 and "parameters without a std (they trade off against others" in text and "theta[2] +0.0009" in text
    assert "+0.0 sigma" not in text


def test_models_without_uncertainty_fall_back_to_the_threshold(models):
    nominal = NominalModel(NOMINAL).fit(*measure(real_arm(), 10, 0))
    rep = compare_models(models["a"], nominal, samples=50)
    assert rep.significance.method == "none" and rep.sigma is None and not rep.drifted
    assert any("threshold alone" in n for n in rep.notes)
    rep = compare_models(models["a"], nominal, samples=50, threshold=1e-4)  # the nominal arm is 1 mm off
    assert rep.drifted and "only the threshold decides" in rep.reason


# --- compare_models ------------------------------------------------------------------------------------------------
def test_a_model_against_itself_has_no_change(models):
    rep = compare_models(models["a"], models["a"], samples=60)
    assert np.all(rep.change == 0) and rep.significance.statistic == 0 and rep.significance.p_value == 1.0
    assert not rep.drifted and not rep.significant


def test_independent_calibrations_of_one_robot_are_not_drifted(models):
    rep = compare_models(models["a"], models["b"], samples=100)
    assert not rep.drifted and rep.significance.p_value > 0.01
    assert rep.significance.method == "joint" and rep.significance.dof == 2
    assert rep.stats(rep.position)["max"] < 1e-4  # tens of microns: noise


def test_a_longer_link_is_detected_and_located(models):
    rep = compare_models(models["a"], models["changed"], samples=100)
    assert rep.drifted and rep.significance.p_value < 1e-6
    # link 1 0.1 mm longer: the tip moves 0.1 mm along link 1, in every posture
    assert rep.stats(rep.position)["mean"] == pytest.approx(1e-4, rel=0.3)
    assert [p.label for p in rep.parameters][0] == "lengths[0]"
    assert rep.parameters[0].change == pytest.approx(1e-4, rel=0.3) and abs(rep.parameters[0].z) > 5
    # the threshold: a change under it does not count, however significant
    big = compare_models(models["a"], models["changed"], samples=100, threshold=1e-3)
    assert big.significant and not big.exceeds and not big.drifted
    assert big.reason.startswith("no drift beyond --threshold 0.001 m: the position change is significant (p = ")


def test_postures_are_seeded_and_within_the_limits(models):
    r1 = compare_models(models["a"], models["b"], samples=40, seed=4)
    r2 = compare_models(models["a"], models["b"], samples=40, seed=4)
    np.testing.assert_array_equal(r1.q, r2.q)
    assert r1.significance.p_value == r2.significance.p_value
    assert np.all(np.abs(r1.q) <= np.pi)
    r3 = compare_models(models["a"], models["b"], samples=40, seed=5)
    assert not np.array_equal(r1.q, r3.q)


def test_models_of_different_robots_are_refused(models):
    other = ParametricCalibrator(PlanarChain((1.0, 0.5, 0.2))).fit(*measure(PlanarChain((1.0, 0.5, 0.2)), 30, 0))
    with pytest.raises(ValueError, match="x.dcal and y.dcal are not calibrations of one robot: 2 against 3 joints"):
        check_same_robot(models["a"], other, ("x.dcal", "y.dcal"))
    with pytest.raises(ValueError, match="alpha"):
        compare_models(models["a"], models["b"], alpha=1.5)
    with pytest.raises(ValueError, match="threshold"):
        compare_models(models["a"], models["b"], threshold=-1.0)
    with pytest.raises(ValueError, match="frame base"):
        compare_models(models["a"], models["b"], frame="base")


def test_joint_regions_find_the_joint_the_change_depends_on():
    rng = np.random.default_rng(0)
    q = rng.uniform(-np.pi, np.pi, (600, 3))
    change = 1e-4 * (1 + np.cos(q[:, 1]))  # largest near q2 = 0
    regions = joint_regions(q, change, ["j1", "j2", "j3"])
    assert regions[0].name == "j2" and regions[0].eta2 > 0.9 and max(r.eta2 for r in regions[1:]) < 0.05
    assert regions[0].lo <= 0.0 <= regions[0].hi


# --- the diffeomorphisms themselves ---------------------------------------------------------------------------------
def test_field_distance_is_the_energy_norm_of_the_momenta_difference():
    """Same postures and kernels: |v_b - v_a|^2 = (P_b - P_a)^T G (P_b - P_a), G the induced Gram."""
    import jax.numpy as jnp

    from diffeocal.core.linear import induced_gram

    q, y1 = measure(real_arm(), 30, 7, noise=1e-4)
    y2 = y1 + 1e-4 * np.random.default_rng(8).standard_normal(y1.shape)
    a = DiffeoLinearCalibrator(NOMINAL, sigma=1e-3).fit(q, y1)
    b = DiffeoLinearCalibrator(NOMINAL, sigma=1e-3).fit(q, y2)
    fd = field_distance(a, b)
    G = np.asarray(induced_gram(NOMINAL, a.deformation, jnp.asarray(q)))
    dP = (np.asarray(b.P_) - np.asarray(a.P_)).reshape(-1)
    assert fd.value == pytest.approx(np.sqrt(dP @ G @ dP), rel=1e-8)
    assert fd.norm_a == pytest.approx(np.sqrt(np.asarray(a.P_).reshape(-1) @ G @ np.asarray(a.P_).reshape(-1)),
                                      rel=1e-8)
    assert field_distance(a, a).value == pytest.approx(0.0, abs=1e-12 * fd.norm_a)
    other = DiffeoLinearCalibrator(NOMINAL, sigma=1e-3, task_width=0.5).fit(q, y2)
    undefined = field_distance(a, other)
    assert undefined.value is None and "different kernels (task_width" in undefined.reason


def test_field_distance_needs_kernel_stages(models, kernel_models):
    fd = field_distance(models["a"], kernel_models[1])
    assert fd.value is None and "a has no diffeomorphic" in fd.reason
    rep = compare_models(kernel_models[1], kernel_models[1], samples=30)
    assert rep.field.value == pytest.approx(0.0, abs=1e-12) and not rep.drifted
    assert not [n for n in rep.notes if "fitted alike" in n]


def test_models_fitted_differently_are_compared_with_a_note(models, kernel_models):
    """Their uncertainties come from different models of the error (an unchanged UR5e, dense on 200 postures
    against control points on 3000, gave p = 0.006): the report says so."""
    rep = compare_models(models["a"], kernel_models[1], samples=30)
    (note,) = [n for n in rep.notes if "fitted alike" in n]
    assert "a is a parametric model and b a parametric+diffeo one" in note
    # a diffeo stage's uncertainty is its linearization's, flow or not: no note between the two
    from diffeocal.calibrators.drift import _how_fitted

    assert _how_fitted(kernel_models[1]) == "parametric+diffeo"


# --- validate ---------------------------------------------------------------------------------------------------
def test_validate_fresh_data_of_the_unchanged_and_the_changed_robot(models):
    ok = validate(models["a"], *measure(real_arm(), 80, 11))
    assert ok.ok and ok.significance.p_value > 0.01 and ok.significance.method == "joint"
    assert 0.5 < ok.within["1"] < 0.85 and ok.within["2"] > 0.85
    bad = validate(models["a"], *measure(real_arm(1e-4), 80, 12))
    assert not bad.ok and bad.significance.p_value < 1e-6 and bad.within["2"] < 0.5
    lenient = validate(models["a"], *measure(real_arm(1e-4), 80, 12), threshold=1e-3)
    assert lenient.ok and lenient.significant and not lenient.exceeds
    assert lenient.reason.startswith("within calibration to --threshold 0.001 m: the position error is significant")
    nominal = NominalModel(NOMINAL).fit(*measure(real_arm(), 10, 0))
    rep = validate(nominal, *measure(real_arm(), 20, 13))
    assert rep.within is None and rep.significance.method == "none" and rep.ok  # threshold 0: nothing decides
    with pytest.raises(ValueError, match="shape"):
        validate(models["a"], np.zeros((3, 2)), np.zeros((3, 3)))


# --- the command line --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def files(models, tmp_path_factory):
    d = tmp_path_factory.mktemp("drift")
    for k, m in models.items():
        m.save(d / f"{k}.dcal")
    for k, robot, seed in (("same", real_arm(), 21), ("moved", real_arm(1e-4), 22)):
        q, y = measure(robot, 60, seed)
        write_csv(d / f"{k}.csv", {"q1": q[:, 0], "q2": q[:, 1], "x": y[:, 0], "y": y[:, 1]})
    (d / "garbage.dcal").write_bytes(b"not a model file at all")
    return d


def test_cli_drift_exit_status_and_evidence(files, tmp_path):
    js, png = tmp_path / "same.json", tmp_path / "same.png"
    r = runner.invoke(app, ["drift", "--model", str(files / "a.dcal"), "--model", str(files / "b.dcal"),
                            "--samples", "80", "--json", str(js), "--plot", str(png), "--units", "mm"])
    assert r.exit_code == 0, r.output
    assert "no significant drift" in _flat(r) and "p = " in _flat(r)
    assert "the models' covariances across 80 postures ..." in _flat(r)  # its phases as they start
    ev = json.loads(js.read_text())
    assert ev["drifted"] is False and ev["significance"]["method"] == "joint" and ev["postures"] == 80
    assert ev["significance"]["p_value"] > 0.01 and ev["unit"] == "m"
    assert len(ev["per_posture"]["change"]) == 80 and ev["regions"][0]["joint"] in ("q1", "q2")
    assert ev["field_distance"]["value"] is None and "b.dcal have no diffeomorphic" in ev["field_distance"]["reason"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    js2 = tmp_path / "moved.json"
    r = runner.invoke(app, ["drift", "--model", str(files / "a.dcal"), "--model", str(files / "changed.dcal"),
                            "--samples", "80", "--json", str(js2)])
    assert r.exit_code == 1, r.output
    assert "drifted: p = " in _flat(r)
    ev = json.loads(js2.read_text())
    assert ev["drifted"] is True and ev["parameters"][0]["label"] == "lengths[0]"
    r = runner.invoke(app, ["drift", "--model", str(files / "a.dcal"), "--model", str(files / "changed.dcal"),
                            "--samples", "80", "--threshold", "0.001"])
    assert r.exit_code == 0 and "no drift beyond --threshold 0.001 m: the position change is significant" in _flat(r)


@pytest.mark.parametrize("args,message", [
    (["--model", "{d}/a.dcal"], "give two model files"),
    (["--model", "{d}/a.dcal", "--model", "{d}/garbage.dcal"], "garbage.dcal"),
    (["--model", "{d}/a.dcal", "--model", "{d}/missing.dcal"], "missing.dcal"),
    (["--model", "{d}/a.dcal", "--model", "{d}/b.dcal", "--alpha", "2"], "alpha must be in (0, 1)"),
    (["--model", "{d}/a.dcal", "--model", "{d}/b.dcal", "--frame", "base"], "frame base needs"),
])
def test_cli_drift_errors_exit_2(files, args, message):
    r = runner.invoke(app, ["drift", *[a.format(d=files) for a in args]])
    assert r.exit_code == 2, r.output
    assert message in r.output


def test_cli_drift_refuses_models_of_two_robots(files, tmp_path):
    arm3 = PlanarChain((1.0, 0.5, 0.2))
    ParametricCalibrator(arm3).fit(*measure(arm3, 30, 0)).save(tmp_path / "arm3.dcal")
    r = runner.invoke(app, ["drift", "--model", str(files / "a.dcal"), "--model", str(tmp_path / "arm3.dcal")])
    assert r.exit_code == 2
    assert "a.dcal and" in _flat(r) and "arm3.dcal are not calibrations of one robot" in _flat(r)


def test_cli_validate_exit_status_and_evidence(files, tmp_path):
    js = tmp_path / "v.json"
    r = runner.invoke(app, ["validate", "--model", str(files / "a.dcal"), "--data", str(files / "same.csv"),
                            "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert "within calibration" in _flat(r) and "within 1 sigma" in _flat(r)
    ev = json.loads(js.read_text())
    assert ev["ok"] is True and ev["n"] == 60 and len(ev["rows"]) == 60 and ev["rows"][0]["line"] == 2
    assert set(ev["within"]) == {"1", "2"} and ev["significance"]["p_value"] > 0.01
    r = runner.invoke(app, ["validate", "--model", str(files / "a.dcal"), "--data", str(files / "moved.csv"),
                            "--json", str(js)])
    assert r.exit_code == 1, r.output
    assert "out of calibration" in _flat(r) and json.loads(js.read_text())["ok"] is False


def test_cli_validate_errors_exit_2(files, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("q1,q2,x\n0,0,1\n")
    r = runner.invoke(app, ["validate", "--model", str(files / "a.dcal"), "--data", str(bad)])
    assert r.exit_code == 2 and "bad.csv" in _flat(r)
    r = runner.invoke(app, ["validate", "--model", str(files / "garbage.dcal"), "--data", str(files / "same.csv")])
    assert r.exit_code == 2 and "garbage.dcal" in _flat(r)
    r = runner.invoke(app, ["validate", "--model", str(files / "a.dcal"), "--data", str(files / "same.csv"),
                            "--json", str(files / "same.csv")])
    assert r.exit_code == 2  # never over an input


def test_cli_drift_spatial_models(tmp_path):
    """A UR5e calibrated twice (parametric, positions): no drift, in the sensor and the base frame; measured again
    with the tracker moved: drift in the sensor frame, none in the base frame (the split of the base rotation
    against the first joint, which the data cannot tell, differs between fits: that is no drift); against a
    changed arm: drift in the base frame."""
    from scipy.spatial.transform import Rotation

    from diffeocal.robots.simulated import ElastoGeometricArm, measurement_noise

    real = replace(ElastoGeometricArm(seed=0), sag=0.0, gear_deg=(0.0, 0.0))  # geometry only: parametric is exact
    changed = replace(real)
    e = {k: np.array(v, dtype=float) for k, v in real.errors.items()}
    e["a"][1] -= 2e-4
    object.__setattr__(changed, "errors", e)
    robot = load_robot("ur5e")
    moved = Rotation.from_rotvec([0.01, -0.02, 0.3]).as_matrix()
    for name, arm, seed, tracker in (("a", real, 1, False), ("b", real, 2, False), ("c", changed, 3, True),
                                     ("d", real, 4, True)):
        q = arm.sample(60, seed=seed)
        y = measurement_noise(arm(q), sigma=NOISE, seed=seed + 10)
        if tracker:
            y = y @ moved.T + np.array([0.5, -0.2, 0.1])
        ParametricCalibrator(robot).fit(q, y).save(tmp_path / f"{name}.dcal")
    base = ["drift", "--model", str(tmp_path / "a.dcal"), "--samples", "60"]
    for frame in ("sensor", "base"):
        r = runner.invoke(app, [*base, "--model", str(tmp_path / "b.dcal"), "--frame", frame])
        assert r.exit_code == 0, r.output
    r = runner.invoke(app, [*base, "--model", str(tmp_path / "d.dcal")])
    assert r.exit_code == 1, r.output
    r = runner.invoke(app, [*base, "--model", str(tmp_path / "d.dcal"), "--frame", "base"])
    assert r.exit_code == 0 and "is taken out" in _flat(r), r.output
    r = runner.invoke(app, [*base, "--model", str(tmp_path / "c.dcal"), "--frame", "base"])
    assert r.exit_code == 1, r.output
    assert "base frame" in _flat(r)


@pytest.mark.slow
def test_benchmark_runs_end_to_end(tmp_path):
    from benchmarks import drift as bench

    assert bench.main(["--quick", "--seeds", "0", "--samples", "40", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "drift.json").read_text())
    assert res["summary"]["seeds"] == 1 and res["summary"]["false_alarm"]["trials"] == 3
    assert "false alarms" in (tmp_path / "drift.md").read_text()


def test_drift_figure_shows_the_whole_reference_histogram(tmp_path, monkeypatch):
    """An unchanged robot's changes sit inside their std under no change: the histogram's range holds both (the
    std's histogram was cut off at the largest change)."""
    from diffeocal import plots

    kept = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: kept.append(fig) or path)
    rng = np.random.default_rng(0)
    change, sigma = np.abs(rng.normal(0, 1e-5, 200)), np.full(200, 4e-5)
    plots.drift_figure(change, sigma, 0.0, [], "t", tmp_path / "d.png")
    ax = kept[0].axes[0]
    assert ax.get_xlim()[1] >= 4e-5 * 1e3
