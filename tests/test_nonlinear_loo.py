"""Leave-one-out of the geodesic model to first order about its fit (core.fit.nonlinear_loo_residuals)
against refits without the point, and against the linearization's exact leave-one-out."""

import jax.numpy as jnp
import numpy as np
import pytest

from diffeocal import PlanarChain
from diffeocal.calibrators import DiffeoCalibrator
from diffeocal.core.cbd import nominal
from diffeocal.core.fit import nonlinear_loo_residuals
from diffeocal.core.hyper import loo_residuals
from diffeocal.core.linear import induced_gram
from diffeocal.datasets import rr_paper

H = dict(joint_width=1.0186, task_width=1.027, gamma=8.0, sigma=1e-3)


# The geodesic flow's variant (a third nonlinear fit and its refits) is in the slow tier.
@pytest.fixture(scope="module", params=[(1.0, "stationary"), (0.01, "stationary"),
                                        pytest.param((1.0, "geodesic"), marks=pytest.mark.slow)],
                ids=["paper-errors", "errors/100", "paper-errors-geodesic"])
def fitted(request):
    scale, flow = request.param
    b = rr_paper(n_grid=6, n_test=10, scale=scale)
    robot = PlanarChain((1.0, 0.5))
    est = DiffeoCalibrator(robot, flow=flow, **H).fit(b.x_train, b.y_train)
    assert est.report_.converged
    e = nonlinear_loo_residuals(robot, est.deformation, est.model_.x, jnp.asarray(b.y_train), est.model_.P, H["sigma"],
                                chunk=16)  # 72 unknowns: several chunks, one padded
    return scale, robot, b, est, e


def test_first_order_leave_one_out_matches_refits(fitted):
    scale, robot, b, est, e = fitted
    n = b.x_train.shape[0]
    # The first-order error is quadratic in the departure from the linear model: smaller with smaller errors.
    tol = 1e-2 if scale == 1.0 else 1e-3
    for i in (0, 20):
        keep = np.arange(n) != i
        refit = DiffeoCalibrator(robot, flow=est.flow, **H).fit(b.x_train[keep], b.y_train[keep])
        held_out = refit.predict(b.x_train[i:i + 1])[0] - b.y_train[i]
        assert np.linalg.norm(e[i] - held_out) <= tol * np.linalg.norm(held_out)


def test_small_errors_give_the_linearization_leave_one_out(fitted):
    scale, robot, b, est, e = fitted
    q, y = jnp.asarray(b.x_train), jnp.asarray(b.y_train)
    r = y - nominal(robot, q)[0]
    # loo_residuals returns y_i minus the held-out prediction, nonlinear_loo_residuals the opposite.
    lin = -np.asarray(loo_residuals(induced_gram(robot, est.deformation, q), r, H["sigma"] ** 2))
    rel = np.linalg.norm(e - lin) / np.linalg.norm(lin)
    if scale == 1.0:
        assert rel > 1e-2  # the paper's errors: the two models differ
    else:
        assert rel < 1e-2


@pytest.mark.slow  # an accuracy study on poses (48 s); the position tests above run by default
def test_first_order_leave_one_out_on_poses():
    """Full poses (SE(3) task space): the held-out residual in tangent coordinates matches a refit."""
    from diffeocal.robots.catalog import ur5e
    from diffeocal.core.so3 import np_transform_to_pose
    from diffeocal.robots.simulated import ElastoGeometricArm

    real = ElastoGeometricArm(seed=0)
    q = np.random.default_rng(5).uniform(real.lower, real.upper, size=(16, 6))
    y = np_transform_to_pose(real(q, poses=True))
    h = dict(joint_width=1.0, task_width=0.5, gamma=1.0, sigma=1e-4)
    est = DiffeoCalibrator(ur5e(), task="pose", **h).fit(q, y)
    assert est.report_.converged
    z = jnp.asarray(est._to_points(y))
    e = nonlinear_loo_residuals(est.robot, est.deformation, est.model_.x, z, est.model_.P, h["sigma"])
    assert e.shape == (16, 6)
    i = 3
    keep = np.arange(16) != i
    refit = DiffeoCalibrator(ur5e(), task="pose", **h).fit(q[keep], y[keep])
    space = est.task_space
    held_out = np.asarray(space.minus(jnp.asarray(refit._to_points(refit.predict(q[i:i + 1]))), z[i:i + 1]))[0]
    assert np.linalg.norm(e[i] - held_out) <= 1e-2 * np.linalg.norm(held_out)
