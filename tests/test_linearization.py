"""The linearization defect that guards the choice of wide kernels (core.fit.linearization_defect)."""

import jax.numpy as jnp
import numpy as np

from diffeocal.core.cbd import Deformation, nominal
from diffeocal.core.hyper import Selection, at_width_floor, default_limits, relaxed_limits
from diffeocal.core.kernels import GaussianKernel, TorusKernel
from diffeocal.core.fit import linearization_defect
from diffeocal.datasets import rr_paper
from diffeocal.robots import load_robot


def test_defect_is_first_order_in_the_correction():
    """k1 - klin = O(|P|^2) while klin - k0 = O(|P|): the ratio falls linearly with the residual."""
    b, robot = rr_paper(n_grid=8), load_robot("planar-rr")
    d = Deformation(TorusKernel(jnp.array([1.0186] * 2), 8.0, (True, True)), GaussianKernel(1.027))
    x = jnp.asarray(b.x_train)
    y0 = nominal(robot, x)[0]
    r = jnp.asarray(b.y_train) - y0
    defects = [float(linearization_defect(robot, d, x, y0 + eps * r, 1e-3)) for eps in (1.0, 0.1, 0.01)]
    assert 0 < defects[2] < defects[1] < defects[0] < 0.5
    np.testing.assert_allclose([defects[0] / defects[1], defects[1] / defects[2]], [10.0, 10.0], rtol=0.15)


def test_relaxed_limits_lower_only_the_revolute_floor():
    rev = (True, False, True)
    q = np.random.default_rng(0).uniform(-1, 1, size=(20, 3))
    lim = default_limits(rev, q, q)
    wide = relaxed_limits(lim, rev)
    lo, lo_w = np.broadcast_to(lim["joint_width"][0], 3), np.asarray(wide["joint_width"][0])
    assert lo_w[0] == lo_w[2] < lo[0] and lo_w[1] == lo[1]
    assert wide["task_width"] == lim["task_width"] and wide["gamma"] == lim["gamma"]
    sel = lambda b: Selection(tuple(b), 1.0, 1.0, 1e-3, 1e-3, 1, True)  # noqa: E731
    assert at_width_floor(sel([0.2, 1.0, 3.0]), lim, rev) and not at_width_floor(sel([0.5, lo[1], 3.0]), lim, rev)
