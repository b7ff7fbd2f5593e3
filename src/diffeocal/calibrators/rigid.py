"""The rigid stage of a calibration: sensor frame and measured point only (``--method rigid``)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from diffeocal.calibrators.frames import rigid_params
from diffeocal.calibrators.parametric import ParametricCalibrator


class RigidFrames(ParametricCalibrator):
    """Only the rigid frames: the sensor-from-base motion (6) and the measured point on the last link (3), and
    with full poses (``task="pose"``) the measured frame's orientation there (3), started in closed form
    (``calibrators.frames``) and polished by Levenberg-Marquardt on the nominal model.

    ``sensor_from_base_`` (4x4) and ``tool_`` (3,) after ``fit``; ``predict(q)`` in the sensor frame,
    ``predict_in(q, "base")`` in the robot's. Any other option is :class:`ParametricCalibrator`'s.
    """

    method = "rigid"

    def __init__(self, robot, params: Sequence[str] | None = None, **options):
        # With full poses the measured frame's orientation on the last link is a rigid frame parameter too.
        allowed = rigid_params(robot, options.get("task", "position"))
        params = allowed if params is None else params
        if set([params] if isinstance(params, str) else params) - set(allowed):
            raise ValueError(f"RigidFrames identifies only {', '.join(allowed)}, got {params!r}; "
                             f"use ParametricCalibrator for more")
        super().__init__(robot, params, **options)

    @property
    def tool_(self) -> np.ndarray:
        self._check_fitted()
        # several markers: their points (P, 3) on the last link
        return np.asarray(getattr(self.robot_, "points", None) if hasattr(self.robot_, "n_points")
                          else self.robot_.tool, dtype=float)
