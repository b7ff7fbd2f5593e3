"""Baseline calibrators (parametric, GP residual, hybrids) and the comparison, on cases with known answers."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffeocal
from diffeocal import DHChain, PlanarChain
from diffeocal.calibrators import (GPResidualCalibrator, ParametricCalibrator, ParametricThenDiffeo,
                                   ParametricThenGP, load_model)
from diffeocal.compare import METHOD_NAMES, compare_methods, format_markdown, format_table, plot_compare
from diffeocal.datasets import rr_paper
from diffeocal.io.modelfile import read_model

RNG = np.random.default_rng(20240611)


def positions(robot, q):
    return np.asarray(jax.vmap(robot.fk)(jnp.asarray(q)))


def planar(lengths, offsets=None, base=None):
    arr = lambda v: None if v is None else jnp.asarray(v, dtype=jnp.float64)  # noqa: E731
    return PlanarChain(arr(lengths), arr(offsets), arr(base))


# --- parametric ------------------------------------------------------------------------------------

NOMINAL3 = planar([1.0, 0.5, 0.3])
TRUE3 = planar([1.03, 0.47, 0.31], [0.01, -0.02, 0.03], [0.01, -0.02, 0.015])
Q3 = RNG.uniform(-np.pi, np.pi, (40, 3))


@pytest.mark.parametrize("params", [None, ["lengths", "offsets[1]", "offsets[2]", "base"]])
def test_parametric_recovers_planar_geometry(params):
    # What is not identified stays nominal in the truth: offsets[0] in one case, the base angle in the other.
    if params:
        truth = dataclasses.replace(TRUE3, offsets=TRUE3.offsets.at[0].set(0.0))
    else:
        truth = dataclasses.replace(TRUE3, base=TRUE3.base.at[2].set(0.0))
    est = ParametricCalibrator(NOMINAL3, params).fit(Q3, positions(truth, Q3))
    want = dict(zip(est.parameterization.labels, np.concatenate([truth.lengths, truth.offsets, truth.base])))
    assert est.params_, "no parameter identified"
    for label, value in est.params_.items():
        assert abs(value - want[label]) < 1e-9, (label, value, want[label])
    assert est.identifiability_["rank"] == len(est.params_)
    assert est.identifiability_["unidentifiable"] == []
    assert all(np.isfinite(v) for v in est.std_.values())
    assert isinstance(est.robot_, PlanarChain)
    np.testing.assert_allclose(est.predict(Q3), positions(truth, Q3), atol=1e-12)


def test_identifiability_never_forms_the_left_singular_vectors(monkeypatch):
    """identifiability needs the p x p right singular vectors only: tall Jacobians take the thin SVD (the full one
    formed an (N m) x (N m) U, 7.2 GB at N = 1e4 of a 6-axis arm), wide ones (fewer rows than parameters) the full
    one, and both give the rank, singular values and null space of a direct computation."""
    from diffeocal.calibrators import parametric

    rng = np.random.default_rng(0)
    calls, svd = [], np.linalg.svd
    monkeypatch.setattr(parametric.np.linalg, "svd", lambda a, **kw: calls.append((a.shape, kw)) or svd(a, **kw))
    for rows in (300, 3):  # tall, then wide
        J = rng.normal(size=(rows, 5))
        J[:, 4] = J[:, 0] - 2.0 * J[:, 1]  # one redundant combination
        info = parametric.identifiability(J, ["a", "b", "c", "d", "e"], 1e-10)
        assert info["_V"].shape == (5, 5) and info["rank"] == min(rows, 4)
        scaled = J / np.linalg.norm(J, axis=0)
        _, s, Vt = svd(scaled, full_matrices=True)
        np.testing.assert_allclose(info["singular_values"][:s.size], s, rtol=1e-12, atol=1e-14)
        null, ours = Vt[info["rank"]:], info["_V"][:, info["rank"]:]  # the same null space: the same projector
        np.testing.assert_allclose(ours @ ours.T, null.T @ null, atol=1e-9)
    assert [kw.get("full_matrices") for _, kw in calls] == [False, True]


def test_fit_evaluates_the_jacobian_once_per_step_and_once_at_the_solution(monkeypatch):
    """The full-data Jacobian is the fit's cost at N = 1e5 (2.6 s each on a 6-axis arm): the LM's own evaluations,
    then one at the solution for the identifiability, the outlier flags and the uncertainty (it took three). The
    LM's Jacobian of the selected columns (a product, not a copy of them) still leads it to the exact geometry."""
    import scipy.optimize

    from diffeocal.calibrators import parametric

    dh = DHChain(a=jnp.array([0.3, 0.25, 0.1]), alpha=jnp.array([np.pi / 2, 0.0, -np.pi / 2]),
                 d=jnp.array([0.2, 0.0, 0.1]), theta=jnp.zeros(3), revolute=(True,) * 3,
                 tool=jnp.array([0.0, 0.0, 0.05]))
    truth = dataclasses.replace(dh, a=dh.a + 1e-3, theta=dh.theta + 2e-3)
    q = RNG.uniform(-2.0, 2.0, (60, 3))
    evaluations, steps, after_lm, lsq = [], [], [], scipy.optimize.least_squares
    jac = parametric._jacobian_jit
    monkeypatch.setattr(parametric, "_jacobian_jit", lambda *a: evaluations.append(1) or jac(*a))

    def counted(fun, x0, jac, **kw):
        def step(z):
            J = jac(z)
            steps.append(J)
            return J
        sol = lsq(fun, x0, jac=step, **kw)
        after_lm.append(len(evaluations))
        return sol

    monkeypatch.setattr(scipy.optimize, "least_squares", counted)
    est = ParametricCalibrator(dh).fit(q, positions(truth, q))
    rep = est.report_
    assert len(after_lm) == rep["rounds"] + rep["settled"] + ("settle_refused" in rep) and steps
    assert len(evaluations) - after_lm[-1] <= 1, (len(evaluations), after_lm)  # the solution's, if the LM had not
    assert est.selected != est.parameterization.labels  # tool_rpy left out for positions: a true column subset
    np.testing.assert_allclose(est.predict(q), positions(truth, q), atol=1e-10)


def test_identifiability_flags_base_angle_with_first_offset():
    est = ParametricCalibrator(NOMINAL3, ["lengths", "offsets", "base"]).fit(Q3, positions(TRUE3, Q3))
    info = est.identifiability_
    assert info["n_params"] == 9 and info["rank"] == 8
    assert info["condition_number"] is None or info["condition_number"] > 1e12
    (combo,) = info["unidentifiable"]
    assert set(combo["coefficients"]) == {"offsets[0]", "base.angle"}
    c = combo["coefficients"]
    assert abs(abs(c["offsets[0]"]) - 1) < 1e-9 and abs(c["offsets[0]"] + c["base.angle"]) < 1e-9
    assert "offsets[0]" in combo["combination"] and "base.angle" in combo["combination"]
    assert set(info["non_estimable"]) == {"offsets[0]", "base.angle"}
    assert est.std_["offsets[0]"] == np.inf and np.isfinite(est.std_["lengths[1]"])
    # The redundant direction is held, not blown up: the fit is still exact, the sum is recovered
    # and the split stays near the nominal (zero) values.
    np.testing.assert_allclose(est.predict(Q3), positions(TRUE3, Q3), atol=1e-12)
    total = est.params_["offsets[0]"] + est.params_["base.angle"]
    assert abs(total - (0.01 + 0.015)) < 1e-9
    assert abs(est.params_["offsets[0]"]) < 0.025 and abs(est.params_["base.angle"]) < 0.025
    for i, v in enumerate([1.03, 0.47, 0.31]):
        assert abs(est.params_[f"lengths[{i}]"] - v) < 1e-9


DH3 = DHChain(a=[0.1, 0.4, 0.3], alpha=[np.pi / 2, np.pi / 3, -np.pi / 2], d=[0.3, 0.1, 0.05],
              theta=[0.0, 0.0, 0.0], revolute=(True, True, True), tool=[0.05, 0.02, 0.03])
Q_DH = np.random.default_rng(3).uniform(-np.pi, np.pi, (30, 3))


def test_parametric_recovers_dh_parameters():
    rng = np.random.default_rng(4)
    pert = lambda v, k: v + jnp.asarray(rng.normal(0, 0.01, 3) * k)  # noqa: E731
    # Position-only measurements see 3 numbers of the last link + tool, not 4: alpha[2] stays nominal.
    truth = dataclasses.replace(DH3, a=pert(DH3.a, 1), alpha=pert(DH3.alpha, np.array([1, 1, 0])),
                                d=pert(DH3.d, 1), theta=pert(DH3.theta, 1))
    est = ParametricCalibrator(DH3, ["a", "alpha[0]", "alpha[1]", "d", "theta"]).fit(Q_DH, positions(truth, Q_DH))
    assert est.identifiability_["rank"] == 11 and est.identifiability_["condition_number"] < 1e3
    for label, value in est.params_.items():
        name, i = label[:-3], int(label[-2])
        assert abs(value - float(getattr(truth, name)[i])) < 1e-9, label
    assert isinstance(est.robot_, DHChain)
    np.testing.assert_allclose(est.predict(Q_DH), positions(truth, Q_DH), atol=1e-12)


def test_dh_default_selection_names_structural_redundancies():
    truth = dataclasses.replace(DH3, a=DH3.a + 0.01, d=DH3.d - 0.005, tool=DH3.tool + 0.002)
    est = ParametricCalibrator(DH3).fit(Q_DH, positions(truth, Q_DH))
    info = est.identifiability_
    combos = [c["combination"] for c in info["unidentifiable"]]
    # Joint 1 turns about the base z axis, so its d and theta duplicate a base shift and turn about z;
    # the last link and the tool point together show only 3 numbers (radius, height, phase) of 7.
    assert "d[0] - base.tz" in combos and "theta[0] - base.rz" in combos
    assert info["n_params"] == 21 and info["rank"] == 15, combos
    tool_combos = [c for c in info["unidentifiable"] if any(k.startswith("tool.") for k in c["coefficients"])]
    assert len(tool_combos) == 4
    np.testing.assert_allclose(est.predict(Q_DH), positions(truth, Q_DH), atol=1e-10)
    assert all(np.isfinite(v) for v in est.params_.values())
    assert est.std_["base.tz"] == np.inf and np.isfinite(est.std_["a[1]"])


def test_parametric_rejects_bad_input():
    with pytest.raises(ValueError, match="unknown parameter"):
        ParametricCalibrator(NOMINAL3, ["lengths", "elbow"])
    with pytest.raises(ValueError, match="equations for"):
        ParametricCalibrator(NOMINAL3).fit(Q3[:3], positions(TRUE3, Q3[:3]))
    with pytest.raises(ValueError, match="shape"):
        ParametricCalibrator(NOMINAL3).fit(Q3[:, :2], positions(TRUE3, Q3))
    with pytest.raises(NotImplementedError):
        ParametricCalibrator(object())
    with pytest.raises(RuntimeError, match="not fitted"):
        ParametricCalibrator(NOMINAL3).predict(Q3)


# --- GP residual ------------------------------------------------------------------------------------

def test_gp_recovers_known_smooth_residual():
    robot = planar([1.0, 0.5])
    bump = lambda q: 0.01 * np.stack([np.sin(q[:, 0]) * np.cos(q[:, 1]), np.cos(q[:, 0] - q[:, 1])], axis=1)  # noqa
    g = np.linspace(-np.pi, np.pi, 10, endpoint=False)
    q = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    q_test = np.random.default_rng(5).uniform(-np.pi, np.pi, (300, 2))
    est = GPResidualCalibrator(robot).fit(q, positions(robot, q) + bump(q))
    err = np.linalg.norm(est.predict(q_test) - positions(robot, q_test) - bump(q_test), axis=1)
    assert err.max() < 1e-5, err.max()

    # The JAX prediction is scikit-learn's formula (its kernel object, the saved alpha), from the saved
    # state alone; and a scikit-learn GP refitted with the saved hyperparameters predicts the same.
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    s = {k: np.asarray(v) for k, v in est.state_.items()}
    kern = ConstantKernel(float(s["constant"])) * RBF(s["length_scale"]) + WhiteKernel(float(s["noise_level"]))
    phi = np.concatenate([np.cos(q_test), np.sin(q_test)], axis=1)
    want = positions(robot, q_test) + s["y_mean"] + s["y_std"] * (kern(phi, s["X"]) @ s["alpha"])
    # Rounding in k(phi, Phi) is amplified by |alpha| (K is ill-conditioned): allow some ulps of that.
    tol = 1e-13 * float(np.max(s["y_std"]) * np.max(np.sum(np.abs(s["alpha"]), axis=0)))
    np.testing.assert_allclose(est.predict(q_test), want, rtol=0, atol=max(tol, 1e-14))
    r = (bump(q) - s["y_mean"]) / s["y_std"]
    ref = GaussianProcessRegressor(kern, alpha=est.jitter, optimizer=None).fit(s["X"], r)
    refit = positions(robot, q_test) + s["y_mean"] + s["y_std"] * ref.predict(phi)
    np.testing.assert_allclose(est.predict(q_test), refit, rtol=0, atol=1e-7)  # K is ill-conditioned


def test_gp_is_deterministic_and_rejects_bad_options():
    robot = planar([1.0, 0.5])
    q = np.random.default_rng(6).uniform(-np.pi, np.pi, (30, 2))
    y = positions(planar([1.02, 0.49]), q)
    a = GPResidualCalibrator(robot).fit(q, y).predict(q)
    b = GPResidualCalibrator(robot).fit(q, y).predict(q)
    assert np.array_equal(a, b)
    with pytest.raises(ValueError, match="noise_bounds"):
        GPResidualCalibrator(robot, noise_bounds=(1.0, 0.1))


# --- every method: persistence and Jacobians --------------------------------------------------------

FITTED = ["diffeo", "gp", "parametric", "parametric+diffeo", "parametric+gp"]


@pytest.fixture(scope="module")
def rr_small():
    return rr_paper(n_grid=8, n_test=200, seed=1)


@pytest.fixture(scope="module")
def compared(rr_small):
    """One comparison of every method; its fitted models serve the persistence and Jacobian tests."""
    messages = []
    res, models = compare_methods(planar([1.0, 0.5]), rr_small.x_train, rr_small.y_train, rr_small.x_test,
                                  rr_small.y_test, progress=messages.append, on_error="raise", return_models=True)
    return res, models, messages


@pytest.fixture(scope="module")
def fitted(compared):
    return compared[1]


def test_every_method_is_registered():
    """One registry (diffeocal.methods): each entry's estimator class carries the entry's name, so a model file
    written by that class loads back through the entry."""
    from diffeocal.methods import REGISTRY

    assert set(REGISTRY) >= set(METHOD_NAMES)
    for name, m in REGISTRY.items():
        assert m.estimator_class().method == name, name
    assert REGISTRY["parametric+gp"].estimator_class() is ParametricThenGP
    assert REGISTRY["parametric+diffeo"].estimator_class() is ParametricThenDiffeo


@pytest.mark.parametrize("name", FITTED)
def test_save_load_round_trip_is_bit_identical(name, fitted, rr_small, tmp_path):
    est = fitted[name]
    path = tmp_path / f"{name}.dcal"
    est.save(path)
    meta, arrays = read_model(path)
    assert meta["method"] == name
    for k, v in est._state().items():
        assert np.array_equal(arrays[k], np.asarray(v)), k
    back = load_model(path)
    assert type(back) is type(est)
    q = rr_small.x_test
    assert np.array_equal(back.predict(q), est.predict(q))
    assert np.array_equal(back.jacobian(q[:20]), est.jacobian(q[:20]))
    back.save(tmp_path / "again.dcal")
    assert np.array_equal(load_model(tmp_path / "again.dcal").predict(q), est.predict(q))
    if "+" in name:
        assert any(k.startswith("parametric.") for k in arrays) and any(k.startswith("second.") for k in arrays)
        assert back.robot_.to_spec() == est.robot_.to_spec()


@pytest.mark.parametrize("name", FITTED)
def test_jacobian_matches_finite_differences(name, fitted, rr_small):
    est = fitted[name]
    q = rr_small.x_test[:8]
    J = est.jacobian(q)
    assert J.shape == (8, 2, 2)
    # Fourth-order central differences at h = 1e-3 (truncation ~h^4): a second-order one needs h ~1e-6, where a
    # GP's prediction, solved through an ill-conditioned Gram matrix, rounds at ~1e-13 and its quotient at ~1e-7.
    h = 1e-3
    f = lambda d: est.predict(q + d)  # noqa: E731
    fd = np.stack([(8 * (f(h * e) - f(-h * e)) - (f(2 * h * e) - f(-2 * h * e))) / (12 * h) for e in np.eye(2)],
                  axis=-1)
    np.testing.assert_allclose(J, fd, atol=1e-7)


def test_hybrid_uses_the_parametric_model_as_nominal(fitted):
    for name in ("parametric+gp", "parametric+diffeo"):
        est = fitted[name]
        assert est.second_.robot is est.parametric_.robot_
    # The GP's first stage is plain least squares; before a diffeo stage it is re-identified by GLS where the
    # linearized model's leave-one-out error allows (hybrid.generalized), and the report says which.
    assert fitted["parametric+gp"].robot_.to_spec() == fitted["parametric"].robot_.to_spec()
    stage = fitted["parametric+diffeo"].parametric_
    check = stage.report_["generalized_check"]
    assert stage.report_["generalized"] == check["kept"]
    assert check["loo_least_squares"] > 0 and np.isfinite(check["loo_generalized"])
    assert (stage.robot_.to_spec() == fitted["parametric"].robot_.to_spec()) != check["kept"]


def test_whitened_fit_is_weighted_least_squares_for_a_diagonal_covariance(rr_small):
    """GLS with ``C = diag(1 / w)`` (``L = diag(w^-1/2)``) is least squares weighted by ``w``."""
    q, y = rr_small.x_train, rr_small.y_train
    w = np.random.default_rng(3).uniform(0.2, 3.0, q.shape[0])
    ols = ParametricCalibrator(PlanarChain((1.0, 0.5))).fit(q, y, sample_weight=w)
    gls = ParametricCalibrator(PlanarChain((1.0, 0.5))).fit(q, y, whiten=np.diag(np.repeat(w ** -0.5, 2)))
    np.testing.assert_allclose(gls.delta_, ols.delta_, atol=1e-10)
    np.testing.assert_allclose(gls.predict(q), ols.predict(q), atol=1e-10)
    with pytest.raises(ValueError, match="not both"):
        ParametricCalibrator(PlanarChain((1.0, 0.5))).fit(q, y, sample_weight=w, whiten=np.eye(2 * q.shape[0]))
    for bad in (np.eye(3), np.triu(np.ones((2 * q.shape[0],) * 2))):  # wrong shape; upper triangular
        with pytest.raises(ValueError, match="whiten must be"):
            ParametricCalibrator(PlanarChain((1.0, 0.5))).fit(q, y, whiten=bad)


# --- comparison ------------------------------------------------------------------------------------

def test_compare_methods_end_to_end(compared, tmp_path):
    res, models, messages = compared
    assert list(res["methods"]) == list(METHOD_NAMES)
    for name, r in res["methods"].items():
        assert set(r["test"]) == {"mean", "median", "p95", "max"}
        assert r["test"]["median"] <= r["test"]["p95"] <= r["test"]["max"]
        assert r["fit_seconds"] >= 0 and r["query_seconds"] > 0
    m = {k: v["test"]["mean"] for k, v in res["methods"].items()}
    assert 0.09 < m["nominal"] < 0.16  # docs/method.md section 9: mostly 0.1 to 0.15
    assert m["parametric"] < 0.5 * m["nominal"]
    assert max(m["gp"], m["diffeo"], m["parametric+gp"], m["parametric+diffeo"]) < m["parametric"]
    assert messages and any("diffeo" in s for s in messages)
    assert set(models) == set(METHOD_NAMES) and all(getattr(e, "fitted_", False) for e in models.values())
    assert "converged" not in res["methods"]["diffeo"]
    table = format_table(res)
    assert table.row_count == len(METHOD_NAMES)
    assert "| parametric+diffeo |" in format_markdown(res)
    png = plot_compare(res, tmp_path / "cmp.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import json

    json.dumps(res)  # the result is plain JSON


def test_compare_rejects_bad_input(rr_small):
    robot = planar([1.0, 0.5])
    with pytest.raises(ValueError, match="unknown method"):
        compare_methods(robot, rr_small.x_train, rr_small.y_train, rr_small.x_test, rr_small.y_test,
                        methods=["nominal", "magic"])
    with pytest.raises(ValueError, match="test positions"):
        compare_methods(robot, rr_small.x_train, rr_small.y_train, rr_small.x_test, rr_small.y_test[:5])


def test_package_exports():
    assert diffeocal.calibrators.ParametricCalibrator is ParametricCalibrator


@pytest.mark.parametrize("name", ["gp", "parametric", "parametric+gp"])
def test_python_ik_stays_within_a_turn_and_calls_reached_targets_reached(name, fitted, rr_small):
    """``cal.ik`` by damped least squares wandered up to 104 rad on this arm, and its 1e-10 m tolerance called
    targets reached to 2e-10 m failures; its angles are now within half a turn of zero (no limits: [-pi, pi])
    and the tolerance is IK_TOL."""
    from diffeocal.calibrators.base import IK_TOL

    est = fitted[name]
    y = rr_small.y_test[:20]
    q, ok = est.ik(y)
    err = np.linalg.norm(est.predict(q) - y, axis=1)
    assert np.all(np.abs(q) <= np.pi + 1e-9), np.abs(q).max()
    assert np.array_equal(ok, err <= IK_TOL) and ok.mean() >= 0.9, (ok.sum(), err.max())
    # from a given start (a program's posture a turn away), the answer keeps that turn
    q2, ok2 = est.ik(y, q0=q + 2 * np.pi)
    assert ok2.mean() >= 0.9 and np.all(np.abs(q2 - 2 * np.pi - q) < 1e-5), np.abs(q2 - 2 * np.pi - q).max()
