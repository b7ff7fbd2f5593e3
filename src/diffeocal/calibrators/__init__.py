"""Calibrators: one estimator interface for every method.

Configured in the constructor; ``fit(q, y)`` returns ``self``; fitted state in attributes ending
in ``_``; ``predict(q)``, ``jacobian(q)``, ``save(path)``; :func:`load_model` reads any of them.
"""

from diffeocal.calibrators.base import Calibrator, load_model
from diffeocal.calibrators.diffeo import DiffeoCalibrator

__all__ = ["Calibrator", "DiffeoCalibrator", "load_model"]
