"""Two-stage calibration: identify the geometry first, then correct what geometry cannot model.

Stage 1 is :class:`ParametricCalibrator`; its identified model ``robot_`` becomes the nominal ``k0``
of stage 2 (a GP residual, or Calibration by Diffeomorphisms). The composite predicts with stage 2.
Both stages go into one model file: stage configs, reports and arrays under the prefixes
``parametric.`` and ``second.``.
"""

from __future__ import annotations

import time
from typing import ClassVar, Sequence

import numpy as np

from diffeocal.calibrators.base import Calibrator
from diffeocal.calibrators.diffeo import DiffeoCalibrator
from diffeocal.calibrators.gp import GPResidualCalibrator
from diffeocal.calibrators.linear import DiffeoLinearCalibrator
from diffeocal.calibrators.parametric import ParametricCalibrator

_P1, _P2 = "parametric.", "second."


class ParametricThen(Calibrator):
    """``parametric`` then ``second`` (the class attribute): stage 2 is fitted on the parametric model.

    Parameters
    ----------
    robot : the nominal model.
    params : the parametric stage's selection (see :class:`ParametricCalibrator`).
    parametric : other options of the parametric stage (``rcond``, ``tol``, ``max_nfev``).
    **options : options of the second stage (e.g. ``sigma=1e-3`` for diffeo).

    Attributes after ``fit``: ``parametric_`` and ``second_`` (the fitted stages), ``robot_`` (the
    identified model), ``fit_seconds_``.
    """

    second: ClassVar[type[Calibrator]]

    @property
    def supports_pose(self) -> bool:  # type: ignore[override]
        return self.second.supports_pose

    def __init__(self, robot, params: Sequence[str] | None = None, *, parametric: dict | None = None, **options):
        self.robot = robot
        self.params = params
        self.parametric = dict(parametric or {})
        self.options = options
        # The task space (positions or full poses) is the data's, so both stages share it.
        self.task = options.get("task", self.parametric.get("task", "position"))
        self.orientation_scale = float(options.get("orientation_scale", self.parametric.get("orientation_scale", 0.1)))
        if self.task != "position":
            for stage in (self.parametric, self.options):
                stage.setdefault("task", self.task)
                stage.setdefault("orientation_scale", self.orientation_scale)
        # Building both stages checks every option now, not after a long first stage.
        self.get_config()

    def _stage1(self) -> ParametricCalibrator:
        return ParametricCalibrator(self.robot, self.params, **self.parametric)

    def get_config(self) -> dict:
        # Fitted stages know what they were fitted with (a stage may choose its own hyperparameters).
        if getattr(self, "fitted_", False):
            return {"parametric": self.parametric_.get_config(), "second": self.second_.get_config()}
        return {"parametric": self._stage1().get_config(),
                "second": self.second(self.robot, **self.options).get_config()}

    def fit(self, q, y) -> "ParametricThen":
        t0 = time.perf_counter()
        q = self._check_q(q)
        y = self._check_y(y, rows=q.shape[0])
        self.parametric_ = self._stage1().fit(q, y)
        self.second_ = self.second(self.parametric_.robot_, **self.options).fit(q, y)
        self.fit_seconds_ = time.perf_counter() - t0
        self.fitted_ = True
        return self

    @property
    def robot_(self):
        self._check_fitted()
        return self.parametric_.robot_

    @property
    def sensor_from_base_(self) -> np.ndarray:
        """The first stage's sensor-from-base motion: stage 2 works in the measurements' frame."""
        self._check_fitted()
        return self.parametric_.sensor_from_base_

    def report_dict(self) -> dict:
        d = {"parametric": self.parametric_.report_dict(), "second": self.second_.report_dict()}
        if hasattr(self, "fit_seconds_"):
            d["fit_seconds"] = self.fit_seconds_
        return d

    def _state(self) -> dict:
        out = {_P1 + k: v for k, v in self.parametric_._state().items()}
        out.update({_P2 + k: v for k, v in self.second_._state().items()})
        return out

    @classmethod
    def _restore(cls, robot, config, report, arrays):
        def stage(prefix):
            return {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}

        p_cfg = dict(config["parametric"])
        first = ParametricCalibrator._restore(robot, p_cfg, report.get("parametric", {}), stage(_P1))
        second = cls.second._restore(first.robot_, config["second"], report.get("second", {}), stage(_P2))
        est = cls(robot, p_cfg.pop("params"), parametric=p_cfg, **config["second"])
        est.parametric_, est.second_ = first, second
        est.fitted_ = True
        return est

    def predict(self, q) -> np.ndarray:
        self._check_fitted()
        return self.second_.predict(q)

    def jacobian(self, q) -> np.ndarray:
        self._check_fitted()
        return self.second_.jacobian(q)

    def ik(self, y, q0=None, **options) -> tuple[np.ndarray, np.ndarray]:
        """The second stage's IK: its model is the whole calibrated map (for diffeo, the exact
        ``chi^-1 o IK0 o psi^-1`` with the identified model's analytic IK where it has one)."""
        self._check_fitted()
        return self.second_.ik(y, q0, **options)


class ParametricThenGP(ParametricThen):
    """Parametric identification, then a GP on the identified model's residual."""

    method = "parametric+gp"
    second = GPResidualCalibrator


class ParametricThenDiffeo(ParametricThen):
    """Parametric identification, then Calibration by Diffeomorphisms with the identified model as k0."""

    method = "parametric+diffeo"
    second = DiffeoCalibrator


class ParametricThenDiffeoLinear(ParametricThen):
    """Parametric identification, then the linearized Calibration by Diffeomorphisms on the identified model."""

    method = "parametric+diffeo-linear"
    second = DiffeoLinearCalibrator
