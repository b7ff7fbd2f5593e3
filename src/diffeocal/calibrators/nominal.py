"""The uncalibrated model ``k0`` as an estimator, so that the baseline goes through the same code as the others."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from diffeocal.calibrators.base import Calibrator
from diffeocal.core.so3 import np_transform_to_pose

_fk = jax.jit(lambda robot, q: jax.vmap(robot.fk)(q))
_dfk = jax.jit(lambda robot, q: jax.vmap(jax.jacfwd(robot.fk))(q))
_transforms = jax.jit(lambda robot, q: jax.vmap(robot.transform)(q))


class NominalModel(Calibrator):
    """``k0`` itself: ``fit`` learns nothing; positions, or full poses with ``task="pose"``."""

    method = "nominal"
    supports_pose = True

    def __init__(self, robot, task: str = "position", orientation_scale: float = 0.1):
        self.robot, self.task, self.orientation_scale = robot, task, orientation_scale
        self._check_task()

    def fit(self, q, y):
        self.fitted_ = True
        return self

    def predict(self, q, return_std: bool = False):
        """``k0(q)``; ``return_std`` raises ``UncertaintyUnavailable``: nothing was fitted that knows the error."""
        qj = jnp.asarray(self._check_q(q))
        if self.task == "pose":
            y = np_transform_to_pose(np.asarray(_transforms(self.robot, qj)))
        else:
            y = np.asarray(_fk(self.robot, qj))
        return self._mean_std(y, q, return_std)

    def jacobian(self, q):
        return np.asarray(_dfk(self.robot, jnp.asarray(self._check_q(q))))
