"""The ``auto`` method: spatial folds, blocked cross-validation, and the choice of the first stage."""

import numpy as np
import pytest

from diffeocal import PlanarChain
from diffeocal.calibrators.auto import (AutoCalibrator, box_spread, joint_embedding, loo_spread, spatial_folds,
                                       workspace_error, workspace_sample)
from diffeocal.compare import make_calibrator, resolve_method
from diffeocal.datasets import rr_paper


def test_spatial_folds_are_deterministic_compact_clusters():
    rng = np.random.default_rng(3)
    q = rng.uniform(-np.pi, np.pi, size=(200, 2))
    z = joint_embedding((True, True), q)
    a, b = spatial_folds(z, 4, seed=0), spatial_folds(z, 4, seed=0)
    assert np.array_equal(a, b) and set(a) == {0, 1, 2, 3} and a[0] == 0
    # Clusters, not a random split: each point is nearer its own centre than any other one's.
    centres = np.stack([z[a == f].mean(0) for f in range(4)])
    d = ((z[:, None] - centres[None]) ** 2).sum(-1)
    assert np.array_equal(np.argmin(d, 1), a)
    # The embedding has no seam at +-pi: angles just either side of it land in one fold.
    z2 = joint_embedding((True,), np.array([[-np.pi + 1e-3], [np.pi - 1e-3], [0.0], [0.1]]))
    lab = spatial_folds(z2, 2)
    assert lab[0] == lab[1] and lab[2] == lab[3] and lab[0] != lab[2]
    with pytest.raises(ValueError, match="folds"):
        spatial_folds(z[:3], 4)


@pytest.fixture(scope="module")
def half_workspace():
    """12x12 grid restricted to x1 in [-pi/2, pi/2] (84 points); test on x1 outside."""
    b = rr_paper(n_grid=12, n_test=400)
    h = np.abs(b.x_train[:, 0]) <= np.pi / 2 + 1e-12
    o = np.abs(b.x_test[:, 0]) > np.pi / 2
    return b.x_train[h], b.y_train[h], b.x_test[o], b.y_test[o]


@pytest.mark.slow  # the extrapolation study at benchmark size (25 s)
def test_auto_drops_the_parametric_stage_when_it_extrapolates_badly(half_workspace):
    # Identified on half the torus, the parametric model extrapolates worse than the nominal one,
    # and the blocked cross-validation sees it (held-out test errors 8.7e-4 without, 1.6e-3 with).
    qtr, ytr, qte, yte = half_workspace
    robot = PlanarChain((1.0, 0.5))
    est = make_calibrator("auto", robot, diffeo_options={"auto": True, "nonlinear": False}).fit(qtr, ytr)
    c = est.choice_
    assert c["base"] == "nominal" and c["method"] == "diffeo-linear"
    assert c["workspace_error"]["nominal"] < c["workspace_error"]["parametric"]
    assert "blocked cross-validation" in c["reason"] and "joint limits" in c["reason"]
    test = {b: np.linalg.norm(m.predict(qte) - yte, axis=1).mean() for b, m in est.candidates_.items()}
    assert test["nominal"] < test["parametric"]  # the choice is the better one on data it never saw
    np.testing.assert_array_equal(est.predict(qte), est.candidates_["nominal"].predict(qte))


def _gram_setup(n=12, seed=5):
    import jax.numpy as jnp

    from diffeocal.core.cbd import Deformation
    from diffeocal.core.kernels import GaussianKernel, TorusKernel
    from diffeocal.core.linear import induced_gram

    robot = PlanarChain((1.0, 0.5))
    d = Deformation(TorusKernel(jnp.array([1.0, 1.0]), 8.0, (True, True)), GaussianKernel(1.0))
    q = np.random.default_rng(seed).uniform(-np.pi, np.pi, (n, 2))
    return robot, d, q, np.asarray(induced_gram(robot, d, jnp.asarray(q)))


def test_spreads_are_the_posterior_standard_deviations_of_refits():
    """loo_spread: the posterior std at each measurement from the others, as a refit without it gives;
    box_spread: the posterior std at new postures, zero at a measurement without noise, the prior's far away."""
    robot, d, q, G = _gram_setup()
    n, m = q.shape[0], 2
    s2 = np.full(n * m, 1e-4)
    L = np.linalg.cholesky(G + np.diag(s2))
    got = loo_spread(L, s2, m)
    for i in range(n):
        rows = np.setdiff1d(np.arange(n * m), [2 * i, 2 * i + 1])
        Gi = G[np.ix_([2 * i, 2 * i + 1], rows)]
        post = G[2 * i:2 * i + 2, 2 * i:2 * i + 2] - Gi @ np.linalg.solve(G[np.ix_(rows, rows)] + np.diag(s2[rows]),
                                                                            Gi.T)
        np.testing.assert_allclose(got[i], np.sqrt(np.trace(post) / m), rtol=1e-8)
    tiny = np.full(n * m, 1e-14)
    Lt = np.linalg.cholesky(G + np.diag(tiny))
    assert np.all(box_spread(robot, d, Lt, q, q[:3]) < 1e-5)
    q_new = np.array([[0.3, -1.2], [2.0, 2.5]])
    both = box_spread(robot, d, L, q, q_new)
    assert np.all(both > 0)
    alone = box_spread(robot, d, np.linalg.cholesky(G[:2, :2] + np.diag(s2[:2])), q[:1], q_new)
    assert np.all(alone >= both - 1e-12)  # more measurements never widen the posterior


def test_workspace_error_follows_the_spread_of_the_workspace():
    """Held-out errors grow with the spread they were predicted at: a workspace sampled where the data are
    dense scores near leave-one-out's errors, one far from them near the blocked folds'."""
    spread = np.array([0.1, 0.1, 0.2, 1.0, 2.0])
    errors = np.array([1e-6, 2e-6, 3e-6, 1e-3, 2e-3])
    w = np.ones(5)
    assert workspace_error(spread, errors, w, np.full(10, 0.1)) == pytest.approx(1.5e-6)
    assert workspace_error(spread, errors, w, np.full(10, 5.0)) == pytest.approx(2e-3)  # constant beyond
    assert workspace_error(spread, errors, w, np.full(10, 0.0)) == pytest.approx(1.5e-6)
    # Non-decreasing even where the held-out errors are not.
    e2 = np.array([1e-3, 1e-6, 3e-6, 1e-3, 2e-3])
    assert workspace_error(spread, e2, w, np.array([0.1])) <= workspace_error(spread, e2, w, np.array([0.2]))


def test_workspace_sample_stays_within_the_limits():
    robot = PlanarChain((1.0, 0.5))
    q = np.array([[0.0, 0.0], [0.5, 0.5]])
    z = workspace_sample(robot, q, n=500, seed=1)
    assert z.shape == (500, 2) and np.all(np.abs(z) <= np.pi)  # no limits: one turn per revolute joint
    assert np.array_equal(z, workspace_sample(robot, q, n=500, seed=1))


@pytest.mark.slow  # two linearized pipelines on 100 points (about 40 s)
def test_auto_keeps_the_parametric_stage_where_the_data_cover_the_workspace():
    """A full grid of the torus, noise-free: the test postures (random, the whole torus) are all
    interpolation, and the candidate the workspace score picks is the better one on them."""
    b = rr_paper(n_grid=10, n_test=400)
    est = AutoCalibrator(PlanarChain((1.0, 0.5)), nonlinear=False).fit(b.x_train, b.y_train)
    c = est.choice_
    test = {k: np.linalg.norm(m.predict(b.x_test) - b.y_test, axis=1).mean() for k, m in est.candidates_.items()}
    assert c["base"] == "parametric" and test["parametric"] < test["nominal"], (c, test)


def test_auto_is_a_method_of_its_own():
    robot = PlanarChain((1.0, 0.5))
    assert resolve_method("auto", robot) == "auto"
    est = make_calibrator("auto", robot, diffeo_options={"sigma": 1e-3})
    assert isinstance(est, AutoCalibrator) and est.options["auto"] is True
    with pytest.raises(ValueError, match="unknown method"):
        resolve_method("magic", robot)
    with pytest.raises(ValueError, match="folds"):
        AutoCalibrator(robot, folds=1)


def test_converged_flows_are_the_model():
    """Small errors and noise: the flows converge with momenta near their linearization's, so they are the
    model (no other check follows)."""
    from diffeocal import PlanarChain
    from diffeocal.calibrators.auto import AutoCalibrator
    from diffeocal.datasets import rr_paper

    b = rr_paper(n_grid=8, n_test=10, noise=1e-4, scale=0.05)
    est = AutoCalibrator(PlanarChain((1.0, 0.5))).fit(b.x_train, b.y_train)
    c = est.choice_
    assert c["nonlinear"]["converged"] and c["nonlinear"]["kept"] and c["method"].endswith("diffeo")
    stage = getattr(est.chosen_, "second_", est.chosen_)  # a parametric+ pipeline or the flows alone
    assert "check" not in c["nonlinear"] and stage.report_.momentum_growth <= 10
