"""The ``auto`` method: spatial folds, blocked cross-validation, and the choice of the first stage."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffeocal import PlanarChain
from diffeocal.calibrators.auto import (AutoCalibrator, coverage_ratio, joint_embedding, spatial_folds,
                                       workspace_sample)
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
    assert c["scored_by"] == "blocked cross-validation" and c["coverage_ratio"] > 1.5
    assert c["cv_mean_error"]["nominal"] < c["cv_mean_error"]["parametric"]
    assert "blocked cross-validation" in c["reason"] and "uncovered" in c["reason"]
    test = {b: np.linalg.norm(m.predict(qte) - yte, axis=1).mean() for b, m in est.candidates_.items()}
    assert test["nominal"] < test["parametric"]  # the choice is the better one on data it never saw
    np.testing.assert_array_equal(est.predict(qte), est.candidates_["nominal"].predict(qte))


def test_coverage_ratio_tells_a_covered_workspace_from_a_half_empty_one():
    """Uniform measurements score about 1 (in 2 and in 6 dimensions), a grid below 1, measurements on half of
    the first joint's range well above the limit."""
    from diffeocal.calibrators.auto import MAX_COVERAGE_RATIO

    rng = np.random.default_rng(4)
    for d, n in ((2, 256), (6, 400)):
        rev = (True,) * d
        q = rng.uniform(-np.pi, np.pi, (n, d))
        box = rng.uniform(-np.pi, np.pi, (2000, d))
        assert 0.7 < coverage_ratio(rev, q, box) < 1.3
        half = q.copy()
        half[:, 0] = rng.uniform(-np.pi / 2, np.pi / 2, n)
        assert coverage_ratio(rev, half, box) > MAX_COVERAGE_RATIO
    g = np.linspace(-np.pi, np.pi, 16, endpoint=False)
    grid = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    box = rng.uniform(-np.pi, np.pi, (2000, 2))
    assert coverage_ratio((True, True), grid, box) < 1.0
    # A prismatic joint: the same in its own units.
    qp = np.column_stack([rng.uniform(-np.pi, np.pi, 300), rng.uniform(0.0, 0.5, 300)])
    boxp = np.column_stack([rng.uniform(-np.pi, np.pi, 2000), rng.uniform(0.0, 1.0, 2000)])
    assert coverage_ratio((True, False), qp, boxp) > MAX_COVERAGE_RATIO


def test_workspace_sample_stays_within_the_limits():
    robot = PlanarChain((1.0, 0.5))
    q = np.array([[0.0, 0.0], [0.5, 0.5]])
    z = workspace_sample(robot, q, n=500, seed=1)
    assert z.shape == (500, 2) and np.all(np.abs(z) <= np.pi)  # no limits: one turn per revolute joint
    assert np.array_equal(z, workspace_sample(robot, q, n=500, seed=1))


@pytest.mark.slow  # two linearized pipelines on the paper's 256 grid points
def test_auto_keeps_the_parametric_stage_where_the_data_cover_the_workspace():
    """A full grid of the torus, noise-free: the measurements cover the workspace, leave-one-out decides, and
    the parametric stage it keeps is the better one on random postures of the torus (the blocked folds, each
    a quarter of the torus without data, would have judged extrapolation instead)."""
    b = rr_paper(n_test=400)  # the 16x16 grid (on a 10x10 grid the two differ by 1.35x, the other way)
    est = AutoCalibrator(PlanarChain((1.0, 0.5)), nonlinear=False).fit(b.x_train, b.y_train)
    c = est.choice_
    test = {k: np.linalg.norm(m.predict(b.x_test) - b.y_test, axis=1).mean() for k, m in est.candidates_.items()}
    assert c["scored_by"] == "leave-one-out" and "cv_mean_error" not in c
    assert c["base"] == "parametric" and test["parametric"] < test["nominal"], (c, test)


def test_auto_is_a_method_of_its_own():
    robot = PlanarChain((1.0, 0.5))
    assert resolve_method("auto", robot) == "auto"
    with pytest.warns(UserWarning, match="the given sigma is not used"):  # auto selects sigma itself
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


def test_too_few_measurements_for_the_parametric_stage_leave_the_kernel_stage_alone():
    """Three postures of a 3-joint planar arm give 6 equations for its 8 parameters: the parametric stage alone
    refuses them, so auto fits the kernel stage on the nominal model and says why (before, the default refused
    the file)."""
    from diffeocal.calibrators import ParametricCalibrator

    robot, real = PlanarChain((1.0, 0.5, 0.3)), PlanarChain((1.01, 0.49, 0.305), offsets=(0.01, -0.02, 0.0))
    q = np.random.default_rng(2).uniform(-np.pi, np.pi, (4, 3))
    y = np.asarray(jax.vmap(real.fk)(jnp.asarray(q)))
    with pytest.raises(ValueError, match="6 equations for 8 parameters"):
        ParametricCalibrator(robot).fit(q[:3], y[:3])
    messages = []
    est = AutoCalibrator(robot, nonlinear=False, progress=messages.append).fit(q[:3], y[:3])
    c = est.choice_
    assert c["base"] == "nominal" and c["candidates"] == ["nominal"] and c["method"] == "diffeo-linear"
    assert "3 measurements give 6 equations for the parametric stage's 8 parameters; 4 would do" in c["reason"]
    assert any("the parametric stage is left out" in m for m in messages), messages
    nominal = np.linalg.norm(np.asarray(jax.vmap(robot.fk)(jnp.asarray(q[:3]))) - y[:3], axis=1).mean()
    assert np.linalg.norm(est.predict(q[:3]) - y[:3], axis=1).mean() < nominal
    four = AutoCalibrator(robot, nonlinear=False).fit(q, y)
    assert "parametric" in four.choice_["candidates"]  # 8 equations: the parametric candidate is tried
    # Parameters the user chose are not dropped: refused, as the parametric stage would
    with pytest.raises(ValueError, match=r"6 equations for the parametric stage's 8 parameters \(params "):
        AutoCalibrator(robot, params=["lengths", "offsets", "base.x", "base.y"], nonlinear=False).fit(q[:3], y[:3])


def test_too_few_measurements_in_another_frame_are_refused():
    """Five postures of the UR5e seen from a tracker a metre away: kernels alone fit such a frame poorly, so auto
    refuses, naming the frames-first method, where five postures would otherwise leave out the parametric stage."""
    from diffeocal.robots import load_robot
    from diffeocal.core.so3 import np_apply_frame

    robot = load_robot("ur5e")
    q = np.random.default_rng(3).uniform(-2.0, 2.0, (5, 6))
    S = np.eye(4)
    S[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    S[:3, 3] = [1.0, -0.5, 0.2]
    y = np_apply_frame(S, np.asarray(jax.vmap(robot.fk)(jnp.asarray(q))))
    with pytest.raises(ValueError, match=r"in another frame .*method rigid\+diffeo-linear"):
        AutoCalibrator(robot, nonlinear=False).fit(q, y)
