"""The estimator protocol shared by every calibration method, and the method registry."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

import numpy as np

from diffeocal.io.modelfile import ModelFileError, read_model

METHODS: dict[str, type["Calibrator"]] = {}


class Calibrator:
    """Base class: ``fit(q, y) -> self``, ``predict(q) -> y``, ``jacobian(q) -> (M, m, n)``.

    Subclasses set ``method`` (the name in model files and on the command line) and implement
    ``fit``, ``predict``, ``jacobian``, ``_state`` (arrays to save) and ``_restore``.
    """

    method: ClassVar[str] = ""

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        if cls.method:
            METHODS[cls.method] = cls

    # --- fitted-state helpers -------------------------------------------------------------
    def _check_fitted(self):
        if not getattr(self, "fitted_", False):
            raise RuntimeError(f"this {type(self).__name__} is not fitted yet: call fit(q, y) first")

    def _check_q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        n = self.robot.n_joints
        if q.ndim != 2 or q.shape[1] != n:
            raise ValueError(f"configurations must have shape (M, {n}), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("configurations hold NaN or infinite values")
        return q

    def _check_y(self, y, rows: int | None = None) -> np.ndarray:
        y = np.asarray(y, dtype=np.float64)
        m = self.robot.dim
        if y.ndim != 2 or y.shape[1] != m or (rows is not None and y.shape[0] != rows):
            want = f"({rows if rows is not None else 'M'}, {m})"
            raise ValueError(f"positions must have shape {want}, got {y.shape}")
        if not np.all(np.isfinite(y)):
            raise ValueError("positions hold NaN or infinite values")
        return y

    # --- frames and inverse kinematics (shared by every method) -----------------------------
    @property
    def sensor_from_base_(self) -> np.ndarray:
        """Rigid motion ``(4, 4)`` from the robot's base frame to the measurements' (sensor) frame. Identity
        unless a stage identified it (``rigid``, ``parametric`` with ``base``, and the hybrids built on them)."""
        return np.eye(4)

    def predict_in(self, q, frame: str = "sensor") -> np.ndarray:
        """``predict(q)`` in the ``"sensor"`` frame (the measurements', the default) or the robot's ``"base"``
        frame: ``S^-1 y`` with ``S = sensor_from_base_``."""
        y = self.predict(q)
        if frame == "sensor":
            return y
        if frame != "base":
            raise ValueError(f"frame must be 'sensor' or 'base', got {frame!r}")
        if y.shape[1] != 3:
            raise NotImplementedError("frames are defined for spatial (3-D) models only")
        S = self.sensor_from_base_
        return (y - S[:3, 3]) @ S[:3, :3]  # R^T (y - t), row by row

    def ik(self, y, q0=None, **options) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions reaching the positions ``y: (M, m)`` (sensor frame) on this calibrated model:
        damped least squares on ``predict``/``jacobian`` (``calibrators.ik.dls_ik``; ``options`` go there)
        from ``q0: (M, n)``, by default from the nominal model's own DLS solution started mid-range.
        Returns ``(q, converged)``."""
        from diffeocal.calibrators.ik import dls_ik, nominal_ik

        self._check_fitted()
        y = self._check_y(y)
        if q0 is None:
            q0 = nominal_ik(self.robot, y, frame=self.sensor_from_base_ if y.shape[1] == 3 else None).q
        res = dls_ik(self.predict, self.jacobian, y, self._check_q(np.atleast_2d(q0)), **options)
        return res.q, res.converged

    # --- persistence ----------------------------------------------------------------------
    def get_config(self) -> dict:
        raise NotImplementedError

    def save(self, path: str | Path) -> None:
        from diffeocal.io.modelfile import write_model

        self._check_fitted()
        write_model(path, self.method, self.robot.to_spec(), self.get_config(), self.report_dict(),
                    self._state())

    def report_dict(self) -> dict:
        return {}


def load_model(path: str | Path) -> Calibrator:
    """Load any saved calibrator; the file's ``method`` picks the class."""
    from diffeocal.robots import RobotSpecError, from_spec

    meta, arrays = read_model(path)
    cls = METHODS.get(meta.get("method"))
    if cls is None:
        raise ModelFileError(f"{path}: unknown calibration method {meta.get('method')!r} "
                             f"(this diffeocal knows {', '.join(sorted(METHODS))})")
    try:
        robot = from_spec(meta["robot"])
        return cls._restore(robot, meta["config"], meta.get("report", {}), arrays)
    except (KeyError, TypeError, ValueError, RobotSpecError) as e:
        raise ModelFileError(f"{path}: corrupt model file ({type(e).__name__}: {e})") from e
