"""Calibrators: one estimator interface for every method.

Configured in the constructor; ``fit(q, y)`` returns ``self``; fitted state in attributes ending
in ``_``; ``predict(q)``, ``jacobian(q)``, ``summary()``, ``save(path)``; :func:`load_model` reads any of them,
and :func:`build` makes any method of :mod:`diffeocal.methods` by name. Every method has ``ik(y)`` (damped
least squares, ``calibrators.ik``) and ``predict_in(q, frame)``, ``jacobian_in(q, frame)`` (sensor or robot
base frame).
"""

import diffeocal._x64  # noqa: F401  (float64 before any array is made)

from diffeocal.calibrators.base import Calibrator, build, load_model
from diffeocal.calibrators.diffeo import DiffeoCalibrator
from diffeocal.calibrators.gp import GPResidualCalibrator
from diffeocal.calibrators.linear import DiffeoLinearCalibrator
from diffeocal.calibrators.hybrid import (ParametricThen, ParametricThenDiffeo, ParametricThenDiffeoLinear,
                                          ParametricThenGP, RigidThenDiffeo, RigidThenDiffeoLinear, RigidThenGP)
from diffeocal.calibrators.nominal import NominalModel
from diffeocal.calibrators.parametric import ParametricCalibrator
from diffeocal.calibrators.rigid import RigidFrames

__all__ = ["Calibrator", "build", "DiffeoCalibrator", "DiffeoLinearCalibrator", "GPResidualCalibrator", "NominalModel",
           "ParametricCalibrator", "ParametricThen", "ParametricThenDiffeo", "ParametricThenDiffeoLinear",
           "ParametricThenGP", "RigidFrames", "RigidThenDiffeo", "RigidThenDiffeoLinear", "RigidThenGP", "load_model"]
