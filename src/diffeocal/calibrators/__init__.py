"""Calibrators: one estimator interface for every method.

Configured in the constructor; ``fit(q, y)`` returns ``self``; fitted state in attributes ending
in ``_``; ``predict(q)``, ``jacobian(q)``, ``save(path)``; :func:`load_model` reads any of them.
Methods: ``diffeo``, ``parametric``, ``gp``, ``parametric+gp``, ``parametric+diffeo``.
"""

from diffeocal.calibrators.base import METHODS, Calibrator, load_model
from diffeocal.calibrators.diffeo import DiffeoCalibrator
from diffeocal.calibrators.gp import GPResidualCalibrator
from diffeocal.calibrators.hybrid import ParametricThen, ParametricThenDiffeo, ParametricThenGP
from diffeocal.calibrators.parametric import ParametricCalibrator

__all__ = ["METHODS", "Calibrator", "DiffeoCalibrator", "GPResidualCalibrator", "ParametricCalibrator",
           "ParametricThen", "ParametricThenDiffeo", "ParametricThenGP", "load_model"]
