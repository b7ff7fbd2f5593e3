"""The linearized model, closed-form leave-one-out, noise estimate, control points and the energy solver."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffeocal
from diffeocal.calibrators import DiffeoLinearCalibrator
from diffeocal.core.cbd import Deformation, predict_at
from diffeocal.core.hyper import default_limits, loo_mean_square, loo_residuals, select_hyperparameters
from diffeocal.core.kernels import GaussianKernel, TorusKernel
from diffeocal.core.linear import induced_gram, linear_predict
from diffeocal.datasets import rr_paper
from diffeocal.core.errors import error_norms


def _deform(b=1.0186, a=1.027, gamma=8.0):
    return Deformation(TorusKernel(jnp.array([b, b]), gamma, (True, True)), GaussianKernel(a))


def test_loo_residuals_equal_refitting_without_each_point(rng, rr):
    x = jnp.asarray(rng.uniform(-np.pi, np.pi, (9, 2)))
    r = jnp.asarray(0.01 * rng.normal(size=(9, 2)))
    G = np.asarray(induced_gram(rr, _deform(), x))
    s2 = 1e-4
    e = np.asarray(loo_residuals(jnp.asarray(G), r, s2))
    for i in range(9):
        keep = np.setdiff1d(np.arange(9), [i])
        rows = np.concatenate([[2 * k, 2 * k + 1] for k in keep])
        c = np.linalg.solve(G[np.ix_(rows, rows)] + s2 * np.eye(16), np.asarray(r)[keep].reshape(-1))
        pred_i = G[2 * i:2 * i + 2, rows] @ c
        np.testing.assert_allclose(e[i], np.asarray(r)[i] - pred_i, rtol=1e-8, atol=1e-14)


@pytest.mark.parametrize("m", [1, 2, 3])
def test_loo_mean_square_gradient_matches_autodiff_and_finite_differences(rng, m):
    """The written-out gradient of the leave-one-out objective against the one traced through the Cholesky
    factor, and against central differences along a random symmetric direction."""
    n = 6
    X = rng.normal(size=(n * m, n * m))
    A = jnp.asarray(X @ X.T + np.eye(n * m))
    r, w = jnp.asarray(rng.normal(size=(n, m))), jnp.asarray(rng.uniform(0.2, 1.0, n))

    def traced(A, r, w):
        e = loo_residuals(A, r, 0.0)
        return jnp.sum(w * jnp.sum(e * e, axis=1)) / jnp.sum(w)

    v, (gA, gr, gw) = jax.value_and_grad(loo_mean_square, argnums=(0, 1, 2))(A, r, w)
    v0, (gA0, gr0, gw0) = jax.value_and_grad(traced, argnums=(0, 1, 2))(A, r, w)
    np.testing.assert_allclose(v, v0, rtol=1e-12)
    np.testing.assert_allclose(gA, 0.5 * (gA0 + gA0.T), rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(gA0))))
    np.testing.assert_allclose(gr, gr0, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(gw, gw0, rtol=1e-9, atol=1e-14)
    D = rng.normal(size=A.shape)
    D = jnp.asarray(D + D.T)
    h = 1e-6
    fd = (loo_mean_square(A + h * D, r, w) - loo_mean_square(A - h * D, r, w)) / (2 * h)
    np.testing.assert_allclose(float(jnp.sum(gA * D)), float(fd), rtol=1e-6)


def test_linear_model_is_the_first_newton_step(rr, small_bench):
    """diffeo-linear predicts k0 + G P, and its P is the nonlinear solver's starting point."""
    lin = DiffeoLinearCalibrator(rr).fit(small_bench.x_train, small_bench.y_train)
    d = lin.deformation
    G = induced_gram(rr, d, jnp.asarray(small_bench.x_train))
    r = small_bench.y_train - np.asarray(jax.vmap(rr.fk)(small_bench.x_train))
    P = np.linalg.solve(np.asarray(G) + lin.sigma**2 * np.eye(G.shape[0]), r.reshape(-1)).reshape(-1, 2)
    np.testing.assert_allclose(np.asarray(lin.P_), P, rtol=1e-6, atol=1e-10)
    q = small_bench.x_test[:50]
    np.testing.assert_allclose(lin.predict(q), linear_predict(rr, d, lin.x_, lin.P_, jnp.asarray(q)), rtol=0, atol=1e-15)
    # the linearization of the nonlinear model at P = 0 in the direction P
    f = lambda t: predict_at(rr, d, lin.x_, t * lin.P_, jnp.asarray(q))  # noqa: E731
    tangent = jax.jvp(f, (0.0,), (1.0,))[1]
    np.testing.assert_allclose(np.asarray(jax.vmap(rr.fk)(q)) + np.asarray(tangent), lin.predict(q), atol=1e-12)


def test_linear_save_load_and_jacobian(rr, small_bench, tmp_path):
    lin = DiffeoLinearCalibrator(rr).fit(small_bench.x_train, small_bench.y_train)
    lin.save(tmp_path / "l.dcal")
    back = diffeocal.load_model(tmp_path / "l.dcal")
    assert type(back) is DiffeoLinearCalibrator
    np.testing.assert_array_equal(back.predict(small_bench.x_test), lin.predict(small_bench.x_test))
    q = small_bench.x_test[:4]
    J, h = lin.jacobian(q), 1e-6
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        np.testing.assert_allclose(J[:, :, j], (lin.predict(q + e) - lin.predict(q - e)) / (2 * h), rtol=1e-5, atol=1e-8)
    with pytest.raises(NotImplementedError, match="no flows"):
        lin.chi(small_bench.x_test[:2])


@pytest.fixture(scope="module")
def noisy():
    return rr_paper(n_grid=16, noise=1e-3, seed=3, n_test=500)


@pytest.fixture(scope="module")
def auto_linear(rr, noisy):
    return DiffeoLinearCalibrator(rr, auto=True).fit(noisy.x_train, noisy.y_train)


def test_noise_estimate_recovers_a_known_level(auto_linear):
    assert abs(auto_linear.noise_ / 1e-3 - 1) < 0.2, auto_linear.noise_


def test_auto_selection_beats_the_paper_widths_with_noise(rr, noisy, auto_linear):
    hand = DiffeoLinearCalibrator(rr, sigma=1e-3).fit(noisy.x_train, noisy.y_train)
    e_auto = error_norms(auto_linear.predict(noisy.x_test), noisy.y_test).mean()
    e_hand = error_norms(hand.predict(noisy.x_test), noisy.y_test).mean()
    assert e_auto < 0.8 * e_hand, (e_auto, e_hand)
    assert e_auto < 1e-3  # below the noise of the measurements it was fitted to


def test_selection_is_deterministic_and_within_limits(rr, noisy, auto_linear):
    lim = default_limits((True, True), noisy.x_train, noisy.y_train)
    again = select_hyperparameters(rr, jnp.asarray(noisy.x_train), jnp.asarray(noisy.y_train), limits=lim)
    assert again == auto_linear.selection_
    assert all(lim["joint_width"][0][0] - 1e-12 <= b <= lim["joint_width"][1][0] + 1e-12 for b in again.joint_width)
    assert lim["gamma"][0] - 1e-12 <= again.gamma <= lim["gamma"][1] + 1e-12


def test_the_selection_says_its_iterations_and_they_do_not_change_it(rr, noisy, auto_linear, monkeypatch):
    """At N = 3000 on a 6-axis arm the dense selection ran ~20 s without a line: it now says its iterations
    (throttled to one line per PROGRESS_SECONDS; 0 here, so every one is said)."""
    import diffeocal.core.hyper as hyper

    monkeypatch.setattr(hyper, "PROGRESS_SECONDS", 0.0)
    lim = default_limits((True, True), noisy.x_train, noisy.y_train)
    said = []
    again = select_hyperparameters(rr, jnp.asarray(noisy.x_train), jnp.asarray(noisy.y_train), limits=lim,
                                   progress=said.append)
    assert again == auto_linear.selection_
    assert said[0].startswith("  start 1 of 2: iteration 1 of at most 200, leave-one-out rms ") and said[0].endswith(" m")
    assert any(m.startswith("  start 2 of 2: iteration 1 ") for m in said)
    assert len(said) <= 2 * 200
    clock = iter([0.0, 0.5, 1.0, 2.5, 3.0])  # the throttle: a line only where 2 s have passed since the last
    monkeypatch.setattr("time.perf_counter", lambda: next(clock))
    lines, say = [], hyper.iteration_reporter(lambda m: lines.append(m), "k", 9, "cv", every=2.0)
    for _ in range(4):
        say(type("R", (), {"fun": np.log(4.0)})())
    assert lines == ["k: iteration 3 of at most 9, cv rms 2.000e+00 m"]


def test_auto_choice_is_saved_and_not_redone_on_load(auto_linear, noisy, tmp_path):
    auto_linear.save(tmp_path / "a.dcal")
    back = diffeocal.load_model(tmp_path / "a.dcal")
    assert back.hyperparameters["gamma"] == auto_linear.hyperparameters["gamma"]
    np.testing.assert_array_equal(back.predict(noisy.x_test), auto_linear.predict(noisy.x_test))


def test_a_selection_is_a_frozen_record_that_only_adopt_makes_the_models(rr, noisy, auto_linear):
    import dataclasses

    q, y = noisy.x_train[::4], noisy.y_train[::4]  # a quarter of the data: two selections stay cheap
    est = DiffeoLinearCalibrator(rr, auto=True)
    choice = est._select(q, y)
    assert est.selection_ is None and est.hyperparameters["gamma"] == est.gamma  # selecting changed nothing
    with pytest.raises(dataclasses.FrozenInstanceError):
        choice.width_floor = "relaxed"
    lim = default_limits((True, True), q, y)
    assert choice.selection == select_hyperparameters(rr, jnp.asarray(q), jnp.asarray(y), limits=lim)
    est._adopt(choice)
    assert est.selection_ is choice.selection and est.hyperparameters == choice.selection.hyperparameters
    # a later selection continues from a record, within the limits it settled on, and leaves the record as it was
    again = est._select(q, y, start=choice)
    assert again.limits is choice.limits and est.kernel_choice_ is choice
    saved = auto_linear.report_dict()["selection"]
    assert saved["width_floor"] == "default" and saved["limits"]["gamma"] == [0.1, 100.0]
