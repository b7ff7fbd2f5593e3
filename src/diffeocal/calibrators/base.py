"""The estimator protocol shared by every calibration method, and the method registry."""

from __future__ import annotations

import functools
import inspect
from pathlib import Path
from typing import ClassVar

import numpy as np

from diffeocal import methods
from diffeocal.calibrators.checks import choice, number
from diffeocal.core.cbd import is_spatial
from diffeocal.core.so3 import np_apply_frame, np_point_to_pose, np_pose_to_point
from diffeocal.io.modelfile import ModelFileError, read_model

class UncertaintyUnavailable(ValueError):
    """A model without a predictive uncertainty: the nominal model, or a model file written before it."""


class Calibrator:
    """Base class: ``fit(q, y) -> self``, ``predict(q) -> y`` (``predict(q, return_std=True) -> (y, std)``),
    ``jacobian(q) -> (M, m, n)``.

    Subclasses set ``method`` (the name in model files and on the command line) and implement
    ``fit``, ``predict``, ``jacobian``, ``_state`` (arrays to save) and ``_restore``.
    """

    method: ClassVar[str] = ""  # the name in diffeocal.methods, the model files and the command line

    # --- constructor parameters (scikit-learn's protocol: sklearn.base.clone, GridSearchCV, cross_val_score) --
    def __init_subclass__(cls, **kwargs):
        """Record the arguments of the outermost ``__init__`` call: constructors normalise some of them (a
        ``None`` loss, the rigid stage's default selection), and ``clone`` must see what the user passed."""
        super().__init_subclass__(**kwargs)
        init = cls.__dict__.get("__init__")
        if init is None:
            return
        signature = inspect.signature(init)

        @functools.wraps(init)
        def recording(self, *args, **kw):
            outermost = "_init_params" not in self.__dict__
            if outermost:
                bound = signature.bind(self, *args, **kw)
                bound.apply_defaults()
                params = {}
                for name, value in list(bound.arguments.items())[1:]:
                    kind = signature.parameters[name].kind
                    params.update(value if kind is inspect.Parameter.VAR_KEYWORD else {name: value})
                self.__dict__["_init_params"] = params
            try:
                init(self, *args, **kw)
            except BaseException:
                if outermost:
                    self.__dict__.pop("_init_params", None)
                raise

        cls.__init__ = recording

    # A class whose constructor passes ``**options`` on to this class's (DiffeoLinearCalibrator to DiffeoCalibrator):
    # get_params then lists that constructor's parameters with their defaults, as scikit-learn expects.
    OPTIONS_OF: type | None = None

    def get_params(self, deep: bool = True) -> dict:
        """The constructor's arguments as given, and the defaults of those it did not get (scikit-learn's
        ``get_params``; no nested estimators)."""
        given = dict(self.__dict__.get("_init_params", {}))
        return {**given, **{k: v for k, v in self._defaults().items() if k not in given}}

    @classmethod
    def _defaults(cls) -> dict:
        """The default of every named constructor parameter, those of ``OPTIONS_OF`` included."""
        out = {}
        for c in (cls.OPTIONS_OF, cls):
            if c is None:
                continue
            for p in list(inspect.signature(c.__init__).parameters.values())[1:]:
                if p.default is not inspect.Parameter.empty and p.kind not in (inspect.Parameter.VAR_KEYWORD,
                                                                               inspect.Parameter.VAR_POSITIONAL):
                    out[p.name] = p.default
        return out

    def set_params(self, **params) -> "Calibrator":
        """A fresh, unfitted estimator of these arguments in place (scikit-learn's ``set_params``); unknown
        names raise a ``ValueError`` naming them, unless the constructor takes further options."""
        signature = inspect.signature(type(self).__init__)
        open_ended = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in signature.parameters.values())
        unknown = sorted(set(params) - set(self.get_params()))
        if unknown and not open_ended:
            raise ValueError(f"{type(self).__name__} has no parameter {', '.join(map(repr, unknown))}: its "
                             f"parameters are {', '.join(self.get_params())}")
        try:
            fresh = type(self)(**{**self.get_params(), **params})
        except TypeError as e:  # an option no stage takes
            known = ", ".join(self.get_params())
            what = f"has no parameter {', '.join(map(repr, unknown))}" if unknown else f"refused them ({e})"
            raise ValueError(f"{type(self).__name__} {what}: its parameters are {known}") from None
        self.__dict__.clear()
        self.__dict__.update(fresh.__dict__)
        return self

    def __sklearn_tags__(self):
        """A multi-output regressor of joint positions to positions or poses (scikit-learn >= 1.6 asks)."""
        from sklearn.utils import RegressorTags, Tags, TargetTags

        return Tags(estimator_type="regressor", regressor_tags=RegressorTags(),
                    target_tags=TargetTags(required=True, two_d_labels=True, multi_output=True, single_output=False))

    def __repr__(self) -> str:
        defaults = self._defaults()
        shown = [f"robot=<{type(self.robot).__name__}, {self.robot.n_joints} joints>"]
        shown += [f"{k}={v!r}" for k, v in self.get_params().items()
                  if k != "robot" and (k not in defaults or defaults[k] is not v)]
        return f"{type(self).__name__}({', '.join(shown)})"

    # --- fitted-state helpers -------------------------------------------------------------
    def _stored_uncertainty(self, what: str, unless: str) -> dict:
        """``uncertainty_`` (what the fit stored for the standard deviations), or an
        :class:`UncertaintyUnavailable` saying why there is none: ``what`` it lacks, ``unless`` the fit's reason."""
        u = getattr(self, "uncertainty_", None)
        if u is None:
            raise UncertaintyUnavailable(
                f"this {self.method} model has no {what}: its model file was written before diffeocal stored one "
                f"(or {unless}); refit it with diffeocal calibrate to get standard deviations")
        return u

    def _check_fitted(self):
        if not getattr(self, "fitted_", False):
            raise RuntimeError(f"this {type(self).__name__} is not fitted yet: call fit(q, y) first")

    def _check_q(self, q) -> np.ndarray:
        if np.iscomplexobj(q) or np.asarray(q).dtype == bool:  # (NumPy would drop the imaginary part, or read 0/1)
            raise ValueError(f"configurations must be real numbers, got an array of {np.asarray(q).dtype}")
        q = np.asarray(q, dtype=np.float64)
        n = self.robot.n_joints
        if q.ndim != 2 or q.shape[1] != n:
            one = " (one posture: q.reshape(1, -1))" if q.shape == (n,) else ""
            raise ValueError(f"configurations must have shape (M, {n}), got {q.shape}{one}")
        if not np.all(np.isfinite(q)):
            raise ValueError("configurations hold NaN or infinite values")
        return q

    def _check_units(self, q: np.ndarray, y: np.ndarray, fit: bool = True) -> None:
        """Measurements in the units the model works in, as the command line's reader checks them: revolute
        angles within a turn, or the joint's limits where wider (else degrees?), positions within ten reaches
        (and a metre) of the base (else millimetres?). A fit on the wrong units runs, and its lengths absorb
        the factor. For a ``fit``, repeated configurations are warned about (:meth:`_warn_repeats`)."""
        from diffeocal.io.data import angle_limit, angle_turns, point_lengths

        rev = np.asarray(self.robot.revolute, dtype=bool)
        turn = angle_turns(angle_limit(self.robot), q.shape[1])
        over = np.abs(q[:, rev]) > turn[rev] + 1e-6
        if over.any():
            i, j = np.argwhere(over)[0]
            col = int(np.flatnonzero(rev)[j])
            raise ValueError(f"configurations: q[{i}, {col}] = {q[i, col]:g} rad is beyond a full turn and the "
                             f"joint's limits: are the angles in degrees? Convert them with np.radians")
        d, k = self.robot.dim, getattr(self.robot, "n_points", 1)
        reach = float(getattr(self.robot, "reach", np.inf))
        far = point_lengths(y[:, :d].reshape(-1, d // k))
        if far.size and far.max() > 10 * reach + 1.0:
            i = int(np.argmax(far)) // k
            raise ValueError(f"positions: row {i} lies {far.max():g} m from the origin of their frame, but the robot "
                             f"reaches about {reach:g} m: are the positions in millimetres? Divide them by 1000")
        if fit:
            self._warn_repeats(q, y)

    def _warn_repeats(self, q: np.ndarray, y: np.ndarray) -> None:
        """A warning where ``q`` repeats a joint configuration (the command line refuses them): the fit averages
        their measurements, and an API user had two sets 5 cm apart fitted without a word. Its text is fixed, so
        that Python shows it once per place (a hybrid's stages and auto's folds fit the same rows again)."""
        import warnings

        from diffeocal.io.data import repeated_configurations

        if repeated_configurations(q, self.robot.revolute):
            warnings.warn("the configurations q repeat some joint configurations: the fit averages their "
                          "measurements; remove or average repeated measurements "
                          "(diffeocal.io.data.repeated_configurations(q, robot.revolute) lists the rows)",
                          UserWarning, stacklevel=_outside_frames())

    def score(self, q, y) -> float:
        """``-RMS`` of the position errors ``|k1(q_i) - y_i|`` (metres; several points: their RMS), scikit-learn's
        higher-is-better score, so that ``cross_val_score`` and ``GridSearchCV`` work without ``scoring=``.
        (A regressor's usual R^2 is 0.99999 for any calibration: the positions vary over metres, the errors
        over microns.)"""
        from diffeocal.core.errors import error_norms

        q = self._check_q(q)
        y = self._check_y(y, rows=q.shape[0])
        d = self.robot.dim
        e = error_norms(self.predict(q)[:, :d] - y[:, :d], 0.0, getattr(self.robot, "n_points", 1))
        return -float(np.sqrt(np.mean(e ** 2)))

    @staticmethod
    def _check_weights(sample_weight, rows: int) -> np.ndarray:
        """``sample_weight`` as ``(rows,)`` non-negative finite floats (ones when ``None``)."""
        if sample_weight is None:
            return np.ones(rows)
        w = np.asarray(sample_weight, dtype=np.float64)
        if w.shape != (rows,):
            raise ValueError(f"sample_weight must have shape ({rows},), got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError("sample_weight must be finite and non-negative")
        return w

    # --- task space: positions (M, m), or poses (M, 7) = (x, y, z, qw, qx, qy, qz) ------------------
    # Estimators that calibrate full poses set supports_pose and take task / orientation_scale (m/rad).
    supports_pose: ClassVar[bool] = False
    task: str = "position"
    orientation_scale: float = 0.1

    @property
    def task_space(self):
        from diffeocal.core.taskspace import task_space

        return task_space(self.task, self.orientation_scale)

    @property
    def output_dim(self) -> int:
        """Columns of a measurement: the robot's position dimension, or 7 for full poses."""
        return 7 if self.task == "pose" else self.robot.dim

    @property
    def tangent_dim(self) -> int:
        """Coordinates of a residual: the robot's position dimension, or 6 for full poses (position and
        rotation vector)."""
        return 6 if self.task == "pose" else self.robot.dim

    def _check_task(self):
        choice("task", self.task, ("position", "pose"))
        self.orientation_scale = number("orientation_scale (m/rad)", self.orientation_scale)
        if self.task == "pose" and not (self.supports_pose and is_spatial(self.robot) and self.robot.dim == 3):
            raise ValueError(f"full-pose calibration needs a method that supports it and a spatial robot with "
                             f"transform(q) (DH, URDF, PoE) measured at one point; got {type(self).__name__} on {type(self.robot).__name__}")

    @property
    def _error_dims(self) -> int | None:
        """The residual's coordinates that make a training error: 3 for poses (the position's), else all."""
        return 3 if self.task == "pose" else None

    def _to_points(self, y: np.ndarray) -> np.ndarray:
        """Validated measurements as the task space's points (poses: ``(p, vec R)``, unit quaternions checked)."""
        if self.task != "pose":
            return y
        norm = np.linalg.norm(y[:, 3:7], axis=1)
        bad = np.flatnonzero(np.abs(norm - 1.0) > 1e-3)
        if bad.size:
            raise ValueError(f"quaternions (qw, qx, qy, qz) must have unit norm: row {bad[0]} has norm "
                             f"{norm[bad[0]]:.6g} ({bad.size} such rows)")
        return np_pose_to_point(y)

    def _from_points(self, z) -> np.ndarray:
        z = np.asarray(z)
        return np_point_to_pose(z) if self.task == "pose" else z

    def _tangent_jacobian(self, J) -> np.ndarray:
        """Jacobians ``(M, m, n)`` from tangent coordinates to user units: poses give ``(v, omega)`` rows
        (the base-frame linear and angular velocity, the robotics "hybrid" Jacobian)."""
        J = np.array(J)
        if self.task == "pose":
            J[:, 3:] /= self.orientation_scale
        return J

    def _check_y(self, y, rows: int | None = None) -> np.ndarray:
        y = np.asarray(y, dtype=np.float64)
        m = self.output_dim
        what = "poses (x, y, z, qw, qx, qy, qz)" if m == 7 else "positions"
        if y.ndim != 2 or y.shape[1] != m or (rows is not None and y.shape[0] != rows):
            want = f"({rows if rows is not None else 'M'}, {m})"
            one = " (one: y.reshape(1, -1))" if y.shape == (m,) else ""
            raise ValueError(f"{what} must have shape {want}, got {y.shape}{one}")
        if not np.all(np.isfinite(y)):
            raise ValueError(f"{what} hold NaN or infinite values")
        return y

    # --- frames and inverse kinematics (shared by every method) -----------------------------
    @property
    def sensor_from_base_(self) -> np.ndarray:
        """Rigid motion ``(4, 4)`` from the robot's base frame to the measurements' (sensor) frame. Identity
        unless a stage identified it (``rigid``, ``parametric`` with ``base``, and the hybrids built on them)."""
        return np.eye(4)

    def predict_in(self, q, frame: str = "sensor") -> np.ndarray:
        """``predict(q)`` in the ``"sensor"`` frame (the measurements', the default) or the robot's ``"base"``
        frame: ``S^-1 y`` with ``S = sensor_from_base_`` (positions, or full poses)."""
        y = self.predict(q)
        S = self._frame_motion(frame)
        return y if S is None else np_apply_frame(np.linalg.inv(S), y)

    def jacobian_in(self, q, frame: str = "sensor") -> np.ndarray:
        """``jacobian(q)`` in the ``"sensor"`` or the robot's ``"base"`` frame: each 3-row block (the linear and,
        for full poses, the angular velocity) turned by ``R^T``, ``R`` the rotation of ``sensor_from_base_``."""
        J = np.array(self.jacobian(q), dtype=float)
        S = self._frame_motion(frame)
        if S is not None:
            for k in range(0, J.shape[1], 3):
                J[:, k:k + 3] = np.einsum("ba,kbn->kan", S[:3, :3], J[:, k:k + 3])
        return J

    def _frame_motion(self, frame: str) -> np.ndarray | None:
        """``sensor_from_base_`` for the base frame, None for the sensor frame (where predictions already are)."""
        if frame == "sensor":
            return None
        if frame != "base":
            raise ValueError(f"frame must be 'sensor' or 'base', got {frame!r}")
        if not is_spatial(self.robot):
            raise NotImplementedError("frames are defined for spatial (3-D) models only")
        return np.asarray(self.sensor_from_base_, dtype=float)

    def ik(self, y, q0=None, **options) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions reaching the positions ``y: (M, m)`` (sensor frame) on this calibrated model:
        damped least squares on ``predict``/``jacobian`` (``calibrators.ik.dls_ik``; ``options`` go there)
        from ``q0: (M, n)``, by default from the nominal model's own DLS solution started mid-range.
        Returns ``(q, converged)``."""
        from diffeocal.calibrators.ik import dls_ik, nominal_ik

        self._check_fitted()
        y = self._check_y(y)
        if self.task == "pose":
            return self._pose_ik(y, q0, **options)
        if getattr(self.robot, "n_points", 1) > 1:
            from diffeocal.robots.markers import where_points

            raise ValueError(f"ik needs a model of one measured point; this model predicts {self.robot.n_points} "
                             f"points per posture ({where_points(self.robot)})")
        given = q0 is not None
        if q0 is None:
            q0 = nominal_ik(self.robot, y, frame=self.sensor_from_base_ if y.shape[1] == 3 else None).q
        q0 = self._check_q(np.atleast_2d(q0))
        res = dls_ik(self.predict, self.jacobian, y, q0, **options)
        return self._within_turns(res.q, y, q0 if given else None, options), _reached(res, options)

    def _within_turns(self, q: np.ndarray, y: np.ndarray, start, options: dict) -> np.ndarray:
        """``q`` with its revolute angles within half a turn of ``start`` (a given start: a program's posture keeps
        its turn) or of the middle of their range ([-pi, pi] without limits), where the prediction stays as close
        to ``y`` (damped least squares may wander many turns: 104 rad on a planar arm); bounds given to the solver
        are its own. ``calibrators.ik.solve_targets`` (the command line's ``ik``) also restarts and keeps limits."""
        from diffeocal.calibrators.ik import _wrap_turns, joint_limits, target_errors

        if "lower" in options or "upper" in options:
            return q
        errors, tol = target_errors(self, y), options.get("tol", IK_TOL)
        lo, hi = joint_limits(self.robot)
        return _wrap_turns(self, np.asarray(q, dtype=float), *errors(q), lo, hi, errors, tol, 1e-7, start)[0]

    def _pose_ik(self, y, q0=None, **options) -> tuple[np.ndarray, np.ndarray]:
        """Full-pose IK: damped least squares on the pose residual in tangent coordinates ``(dp, L dtheta)``,
        from ``q0`` or from the nominal position IK of the target positions."""
        from diffeocal.calibrators.ik import dls_ik, nominal_ik

        given = q0 is not None
        if q0 is None:
            q0 = nominal_ik(self.robot, y[:, :3], frame=self.sensor_from_base_).q
        q0 = self._check_q(np.atleast_2d(q0))
        f, jac, minus = self._pose_residual()
        res = dls_ik(f, jac, self._to_points(y), q0, minus=minus, **options)
        return self._within_turns(res.q, y, q0 if given else None, options), _reached(res, options)

    def _pose_residual(self):
        """``(f, jacobian, minus)`` of damped least squares on full poses: the prediction as task points, its
        Jacobian in tangent coordinates ``(v, L omega)``, and the task space's difference in them."""
        from diffeocal.calibrators.ik import _minus

        space = self.task_space
        scale = np.concatenate([np.ones(3), np.full(3, self.orientation_scale)])
        return (lambda q: self._to_points(np.asarray(self.predict(q), dtype=float)),
                lambda q: np.array(self.jacobian(q), dtype=float) * scale[:, None],
                lambda a, b: np.asarray(_minus(space, a, b)))

    # --- predictive uncertainty (docs/method.md section 15) -----------------------------------
    def predict_std(self, q, noise: bool = False) -> np.ndarray:
        """The posterior standard deviation of the prediction at each posture, per coordinate: ``(M, d)``
        with ``d`` the position's coordinates (metres), and for full poses then the rotation's about the
        sensor frame's x, y, z axes (radians, the tangent of the orientation error). ``noise=True`` adds the
        model's estimate of the measurement noise: the spread of a new measurement around the prediction
        (what held-out measurements are compared with), rather than of the model's error alone."""
        cov = self.predictive_covariance(q, noise=noise)
        return np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))

    def predictive_covariance(self, q, noise: bool = False, frame: str = "sensor") -> np.ndarray:
        """``(M, d, d)`` posterior covariance blocks of the prediction (units as :meth:`predict_std`), of
        :meth:`predict_in` ``(q, frame)``: in the robot's ``"base"`` frame, of ``S^-1 y``, which does not depend on
        the sensor frame's parameters (they are held: a parametric stage's base motion trades off against its
        first joints, so the sensor-frame covariance turned by ``R^T`` understated it), each 3-block turned by
        ``R^T`` as :meth:`jacobian_in` turns the Jacobian."""
        self._check_fitted()
        q = self._check_q(q)
        S = self._frame_motion(frame)
        cov = np.array(self._tangent_covariance(q, frame), dtype=np.float64)
        if noise:
            d = cov.shape[1]
            cov[:, np.arange(d), np.arange(d)] += self._noise_variance()
        if self.task == "pose":  # tangent (v, L omega) -> (v, omega)
            cov[:, 3:, :] /= self.orientation_scale
            cov[:, :, 3:] /= self.orientation_scale
        if S is not None:
            R = np.zeros((cov.shape[1],) * 2)
            for k in range(0, cov.shape[1], 3):
                R[k:k + 3, k:k + 3] = S[:3, :3].T
            cov = np.einsum("ab,kbc,dc->kad", R, cov, R)
        return cov

    def predict_std_in(self, q, frame: str = "sensor", noise: bool = False) -> np.ndarray:
        """:meth:`predict_std` in the ``"sensor"`` frame or the robot's ``"base"`` frame
        (:meth:`predictive_covariance`). In the base frame it warns (:class:`UndeterminedFrameWarning`) where the
        predictions depend on combinations of parameters the measurements did not determine
        (:meth:`undetermined_motion`), which no std counts."""
        cov = self.predictive_covariance(q, noise=noise, frame=frame)
        text = self.undetermined_warning(q) if frame == "base" else None
        if text:
            import warnings

            warnings.warn(UndeterminedFrameWarning(text), stacklevel=2)
        return np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0))

    def undetermined_warning(self, q, what: str = "predictions", std: bool = True, advice: str | None = None
                             ) -> str | None:
        """The warning for base-frame ``what`` at postures ``q`` (``"predictions"``, or ``"positions these joint
        targets reach"``) where they depend on what the measurements did not determine
        (:meth:`undetermined_motion` above ``UNDETERMINED_TOL``), ending with ``advice`` (default: which frame to
        use); None where they do not."""
        moved = self.undetermined_motion(q, "base")
        if not (moved.size and moved.max() > UNDETERMINED_TOL):
            return None
        n = int(np.sum(moved > UNDETERMINED_TOL))
        return (f"in the robot's base frame, {what} at {n} of {moved.size} postures depend on how the sensor frame "
                f"splits against the first joints, which the measurements do not determine; the fit keeps the "
                f"nominal model's split, so a 1 mm or 1 mrad error of the nominal there (in the first joint's d "
                f"or theta, say) moves them by up to {float(moved.max()):.3g} mm"
                f"{', which the std does not count' if std else ''}. " + (advice or (
                    "Where the measurements were taken in the robot's base frame, use their frame (--frame sensor, "
                    "the default); elsewhere the base frame is known only as well as the nominal first joints")))

    def undetermined_motion(self, q, frame: str = "base") -> np.ndarray:
        """``(M,)``: how far the predicted position moves (m) per unit error (1 m or 1 rad) of the nominal model
        along combinations of parameters the measurements did not determine; zero for a model without a
        parametric stage (its geometry is the nominal one)."""
        return np.zeros(np.shape(q)[0])

    def position_std(self, q, noise: bool = False) -> np.ndarray:
        """``(M,)``: the RMS length of the position error, ``sqrt(tr Sigma_pos)`` (metres), one number per
        posture (the per-axis stds of :meth:`predict_std` combined; for ``P`` measured points, of all of them:
        ``sqrt(P)`` times their RMS)."""
        from diffeocal.core.uncertainty import radius

        return radius(self.predictive_covariance(q, noise=noise), self.robot.dim)

    def extrapolation_ratio(self, q) -> np.ndarray:
        """``(M,)``: :meth:`position_std` over its value inside the measured region (the 95th percentile over the
        measurements of the std each would have without its own measurement; for the parametric model, of
        its std at the measurements). Above ``core.uncertainty.EXTRAPOLATION_FACTOR`` (3) a posture counts as
        far outside the measured region."""
        ref = self._reference_std()
        return self.position_std(q) / max(ref, 1e-300)

    def _tangent_covariance(self, q: np.ndarray, frame: str = "sensor") -> np.ndarray:
        """``(M, m, m)`` in the task space's tangent coordinates (poses: ``(v, L omega)``), in the sensor frame's
        axes; ``frame="base"``: of ``S^-1 y``, the sensor frame's parameters held (only a parametric stage's
        covariance changes). Each estimator with an uncertainty model overrides it."""
        raise UncertaintyUnavailable(f"the {self.method} model has no predictive uncertainty")

    def _noise_variance(self):
        """The measurement noise variance per tangent coordinate (a scalar or ``(m,)``)."""
        raise UncertaintyUnavailable(f"the {self.method} model has no noise estimate")

    def _reference_std(self) -> float:
        """The model's position std inside the measured region (see :meth:`extrapolation_ratio`)."""
        raise UncertaintyUnavailable(f"the {self.method} model has no predictive uncertainty")

    def _mean_std(self, y, q, return_std: bool):
        """``predict``'s result: ``y``, or ``(y, predict_std(q))`` (scikit-learn's ``return_std``)."""
        return (y, self.predict_std(q)) if return_std else y

    # --- what the fit found -------------------------------------------------------------------
    def summary(self):
        """What the fit chose and found, as one record whatever the method
        (:class:`~diffeocal.calibrators.summary.FitSummary`; its ``notes()`` say it in sentences)."""
        from diffeocal.calibrators.summary import FitSummary

        self._check_fitted()
        return FitSummary(method=self.method, task=self.task, fit_seconds=getattr(self, "fit_seconds_", None))

    @property
    def has_sensor_frame(self) -> bool:
        """Whether a stage identified the measurements' frame (``sensor_from_base_``), so that the model also
        predicts in the robot's base frame (``predict_in(q, "base")``)."""
        return False

    # --- persistence ----------------------------------------------------------------------
    def get_config(self) -> dict:
        raise NotImplementedError(f"{type(self).__name__} ({getattr(self, 'method', '?')}) has no model file")

    def save(self, path: str | Path) -> None:
        from diffeocal.io.modelfile import write_model

        self._check_fitted()
        write_model(path, self.method, self.robot.to_spec(), self.get_config(), self.report_dict(),
                    self._state())

    def report_dict(self) -> dict:
        return {}


# Calibrator.ik calls a target reached within this (metres, or the pose residual's tangent units) unless given a
# tol: damped least squares iterates to its own 1e-10, which float64 kinematics reaches only to 1e-10 to 2e-10 m,
# and calling those solutions failures was wrong.
IK_TOL = 1e-9
# Motion (m per unit step) along undetermined combinations above which base-frame predictions are incomplete:
# 1 um per mm or mrad, far above what the report's rounded coefficients leave (1e-6) and far below a structural
# trade-off (a sensor frame's height against the first joint's d: 1).
UNDETERMINED_TOL = 1e-3


class UndeterminedFrameWarning(UserWarning):
    """Base-frame predictions depend on combinations of parameters the measurements did not determine."""


def _reached(res, options: dict) -> np.ndarray:
    """Whether each target of a damped-least-squares result ``res`` is reached: within ``options["tol"]`` where
    given, else :data:`IK_TOL`."""
    return np.asarray(res.error) <= options.get("tol", IK_TOL)


def progress_of(options: dict):
    """The ``progress(message)`` callback among a stage's options (the diffeo stages take one), or a no-op."""
    return options.get("progress") or (lambda message: None)


def build(name: str, robot, *, params=None, parametric: dict | None = None, diffeo: dict | None = None,
          gp: dict | None = None, task: str | dict | None = None):
    """The estimator of method ``name`` for ``robot``. Options of a stage apply wherever that stage appears
    (``sigma`` for diffeo and parametric+diffeo alike): ``parametric`` to the geometric stage (with ``params``,
    its selection), ``diffeo`` or ``gp`` to the kernel stage; ``task`` (``"pose"`` or ``"position"``, or a dict
    such as ``{"task": "pose", "orientation_scale": 0.1}``) to every stage that takes it (all but the GP).

    The kernel stages keep their constructors' fixed kernels unless ``diffeo={"auto": True}`` (what
    ``diffeocal calibrate --method name`` fits: the kernels selected from the data)."""
    if isinstance(task, str):
        task = {"task": task}
    elif task is not None and not isinstance(task, dict):
        raise TypeError(f"task must be 'pose', 'position' or a dict of task options, got {type(task).__name__}")
    method = methods.get(name)
    if method.spatial_only and not is_spatial(robot):
        then = f", then {method.kernel}" if method.kernel else ""
        raise ValueError(f"method {name} (sensor frame and marker offset{then}) needs a spatial robot (a URDF or "
                         f"DH chain), not {type(robot).__name__}")
    if (task or {}).get("task", "position") != "position" and not method.poses:
        raise NotImplementedError(f"{name} fits positions only")
    t = dict(task or {})
    cls = method.estimator_class()
    kernel = {"gp": dict(gp or {}), None: {}}.get(method.kernel, {**t, **(diffeo or {})})
    if method.first is None:
        return cls(robot, **(kernel if method.kernel else t))
    first = {**t, **(parametric or {})}
    if method.kernel is None:
        return cls(robot, params, **first)
    return cls(robot, params, parametric=first, **kernel)


def load_model(path: str | Path, *, verify: bool = False) -> Calibrator:
    """Load any saved calibrator; the file's ``method`` picks the class.

    :func:`~diffeocal.io.modelfile.read_model` checks the archive, the metadata's types and the arrays'
    dtypes; each method's ``_restore`` checks the arrays' shapes against the robot and each other. Any
    failure in restoring (an exception of any kind from the robot spec or ``_restore``) is a
    :class:`ModelFileError` naming the file. ``verify`` also predicts one configuration and requires a finite
    ``(1, m)`` result: a check of the restored model whatever the method, off by default as it costs a
    compilation (about 0.5 s for a planar arm's diffeo model, 2 s for an 8-joint URDF arm's)."""
    from diffeocal.io.files import one_line
    from diffeocal.robots import from_spec

    meta, arrays = read_model(path)
    known = sorted(n for n, m in methods.REGISTRY.items() if m.saved)
    if meta["method"] not in known:
        raise ModelFileError(f"{path}: unknown calibration method {one_line(repr(meta['method']), 60)} "
                             f"(this diffeocal knows {', '.join(known)})")
    cls = methods.REGISTRY[meta["method"]].estimator_class()
    try:
        robot = from_spec(meta["robot"])
        est = cls._restore(robot, meta["config"], meta.get("report", {}), arrays)
        if verify:  # one configuration (all joints at zero) predicted as a finite (1, m) array
            y = np.asarray(est.predict(np.zeros((1, est.robot.n_joints))))
            if y.shape != (1, est.output_dim):
                raise ValueError(f"the restored model predicts shape {y.shape} for one configuration, not "
                                 f"(1, {est.output_dim})")
            if not np.all(np.isfinite(y)):
                raise ValueError("the restored model predicts non-finite values for one configuration")
    except ModelFileError:
        raise
    except Exception as e:  # noqa: BLE001  (a corrupt file can make restoring fail in any way)
        raise ModelFileError(f"{path}: corrupt model file ({type(e).__name__}: {one_line(e)})") from e
    return est


def _outside_frames() -> int:
    """The ``stacklevel`` of the first caller outside diffeocal: a warning is the user's line's, once per line
    (a hybrid's stages and auto's folds, fitting the same rows again inside, add none)."""
    import inspect
    from pathlib import Path

    package = str(Path(__file__).resolve().parents[1])
    level, frame = 1, inspect.currentframe().f_back  # (from the caller of _outside_frames: the warning's site)
    while frame is not None and str(Path(frame.f_code.co_filename).resolve()).startswith(package):
        level, frame = level + 1, frame.f_back
    return level
