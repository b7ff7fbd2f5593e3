"""Two-stage calibration: identify the geometry first, then correct what geometry cannot model.

Stage 1 is :class:`ParametricCalibrator`; its identified model ``robot_`` becomes the nominal ``k0``
of stage 2 (a GP residual, or Calibration by Diffeomorphisms). Before a diffeo stage the geometry is
re-identified by generalized least squares under that stage's kernels (:func:`generalized`), so that the
flows do not carry what least squares moved into the parameters. The composite predicts with stage 2.
Both stages go into one model file: stage configs, reports and arrays under the prefixes
``parametric.`` and ``second.``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import ClassVar, Sequence

import numpy as np

from diffeocal.calibrators.base import Calibrator, progress_of
from diffeocal.calibrators.checks import number, stage_config
from diffeocal.calibrators.diffeo import KERNEL_OPTIONS, DiffeoCalibrator
from diffeocal.calibrators.gp import GPResidualCalibrator
from diffeocal.calibrators.linear import DiffeoLinearCalibrator, linear_loo
from diffeocal.core.hyper import weighted_rms
from diffeocal.core.robust import EXCLUDED
from diffeocal.calibrators.parametric import ParametricCalibrator
from diffeocal.calibrators.rigid import RigidFrames

_P1, _P2, _LS = "parametric.", "second.", "least_squares."


def generalized(par: ParametricCalibrator, lin: DiffeoLinearCalibrator, q, y) -> ParametricCalibrator:
    """``par`` re-identified by generalized least squares under the covariance of the residual that
    ``lin`` (fitted on ``par.robot_``) models: ``min r^T C^-1 r``,
    ``C = G + sigma^2 W^-1`` with ``G`` its induced Gram, ``W`` its robust weights.

    Ordinary least squares lets the geometric parameters absorb whatever part of an unmodelled error
    they can mimic; the kernel stage then models the rest, that part's complement included. With
    kernels fitted to the data this hardly matters to the linearized model (a Gaussian-process mean by
    least squares or by GLS: 4.34e-8 and 4.37e-8 m on the 4x-error RR arm) but it does to the flows,
    which then carry a large correction and its compensation, and compose them with second-order error.
    On that arm, joint compliance under gravity moved the least-squares base 0.2 m off the true offset
    (y = -0.265 m, true -0.06); GLS, which charges the residual by the kernel's own prior, puts it at
    -0.063, and the geodesic model at the same kernels falls from 1.95x to 1.09x its linearization's
    error (``benchmarks/studies/rr_large_errors_sweep.py --generalized``).

    The GLS stage is kept unless its fit fails (then ``par``); ``report_["generalized_check"]`` of the
    returned stage has both stages' leave-one-out errors under ``lin``. (A guard that kept ``par`` where the
    GLS stage's error exceeded 1.5x never fired in the ablation of issue 18, ``benchmarks/studies/ablation.py``,
    and went.) Under the paper's fixed kernels on its RR benchmark GLS helped too (linearized model noise-free
    2.9e-9 against 3.5e-9 m; ``git show 5dae3a5:docs/results/rr_compare_fixed_kernels.md``, ``..._at_1207cb6.md``).
    """
    q = np.asarray(q, dtype=np.float64)
    if par.task != lin.task or (par.task == "pose" and par.orientation_scale != lin.orientation_scale):
        raise ValueError("the parametric and the diffeo stage must share the task space and orientation_scale")
    z = lin._to_points(y)
    e, w, L = linear_loo(lin, par.robot_, q, z)
    loo_ols = weighted_rms(e, w)
    check = {"loo_least_squares": loo_ols}
    try:
        gls = type(par)(par.robot, **par.get_config()).fit(q, y, init=par.delta_, whiten=L)
        loo_gls = weighted_rms(*linear_loo(lin, gls.robot_, q, z)[:2])
    except (np.linalg.LinAlgError, FloatingPointError) as exc:
        par.report_["generalized_check"] = {**check, "kept": False, "reason": f"GLS fit failed: {exc}"}
        return par
    keep = bool(np.isfinite(loo_gls))
    check.update(loo_generalized=loo_gls, kept=keep)
    (gls if keep else par).report_["generalized_check"] = check
    if keep:
        # The GLS geometry is right beneath the kernel stage, not alone: a wide kernel takes over what is nearly
        # constant over the workspace (a UR5e's GLS geometry erred 1.10 mm held out, its least-squares fit 0.21
        # mm, 200 postures). It keeps the least-squares fit for what uses the geometry alone (export).
        gls.least_squares_ = par
    return gls if keep else par


def kriging_uncertainty(par: ParametricCalibrator, second: DiffeoCalibrator, q, y) -> None:
    """The kernel stage's amplitude and reference std redone for universal kriging (docs/method.md section 15):
    its leave-one-out residuals refit the geometry without the held-out measurement too
    (``core.uncertainty.loo_amplitude`` with ``H``). Without it the parameters absorb part of each held-out
    residual, and the intervals came out narrow: 90.8% of the 6-axis arm's errors within 2 sigma at N = 50
    (``benchmarks/uncertainty.py`` at 1346dd7), 93.3% with it (at aba9f99)."""
    q = np.asarray(q, dtype=np.float64)
    H = par.parameter_jacobian(q)
    # The factor of G + S does not depend on H: the one the stage's fit made serves (same kernels and weights).
    L, second._unc_factor = getattr(second, "_unc_factor", None), None
    second._fit_uncertainty(q, second._to_points(np.asarray(y, dtype=np.float64)), H.reshape(-1, H.shape[2]),
                            factor=L)


def refit_on(lin: DiffeoLinearCalibrator, par: ParametricCalibrator, q, y) -> DiffeoLinearCalibrator:
    """``lin`` refitted on ``par``'s identified model with its hyperparameters, weights and selection (the
    momenta change, the choices do not; the selection's leave-one-out error becomes the one on this model,
    which ``generalized`` measured). ``lin`` itself where it was fitted on that model already."""
    robot = par.robot_
    if lin.robot is robot:
        return lin
    new = DiffeoLinearCalibrator(robot, **{**lin.get_config(), "auto": False})
    new.fit(q, y, robust=lin.robust_)
    new.auto = lin.auto
    choice = getattr(lin, "kernel_choice_", None)
    if choice is not None:
        loo = par.report_.get("generalized_check", {}).get("loo_generalized")
        if loo is not None:
            choice = dataclasses.replace(choice, selection=dataclasses.replace(choice.selection, loo_rms=float(loo)))
        new._adopt(choice)
        new.noise_ = lin.noise_  # the robust scale where the linearization's loss was robust
    return new


def generalized_stage(par: ParametricCalibrator, q, y, options: dict):
    """``(stage, lin)``: the linearized diffeo model (``options``) on ``par``, the stage re-identified under
    its kernels (:func:`generalized`), and the linearization refitted on the stage kept (:func:`refit_on`)."""
    lin = DiffeoLinearCalibrator(par.robot_, **{k: v for k, v in options.items() if k != "callback"}).fit(q, y)
    if lin.sparse_:
        # Its residuals' covariance is the dense model's, (N m)^2: the least-squares geometry stays, identified
        # again without the measurements that the kernel stage left out (their gross errors bias it).
        check = {"kept": False, "reason": "control points: the generalized least squares needs the dense "
                                          "leave-one-out"}
        par.report_["generalized_check"] = check
        left = np.flatnonzero(np.asarray(lin.weights_) <= EXCLUDED)
        soft = lin.robust_.loss in ("huber", "cauchy")  # robust weights: the geometry is weighted by them too
        if left.size or soft:
            what = (f"with the kernel stage's {lin.robust_.loss} weights" if soft else
                    f"without the {left.size} measurement(s) that the kernel stage left out")
            progress_of(options)(f"{par.method} stage again {what}, then the kernel stage on it")
            w = np.array(lin.weights_, dtype=np.float64) if soft else np.ones(np.shape(q)[0])
            w[left] = 0.0
            par = type(par)(par.robot, **par.get_config()).fit(q, y, sample_weight=w, init=par.delta_)
            par.report_["generalized_check"] = {**check, "left_out": [int(i) for i in left],
                                                **({"weighted": lin.robust_.loss} if soft else {})}
            lin = refit_on(lin, par, q, y)
        return par, lin
    progress_of(options)("generalized least squares of the geometry under the selected kernels")
    par = generalized(par, lin, q, y)
    return par, refit_on(lin, par, q, y)


def nonlinear_from(lin: DiffeoLinearCalibrator, q, y, options: dict) -> DiffeoCalibrator:
    """The flow model on ``lin``'s nominal model, at its hyperparameters and robust weights (its selection and
    noise estimate reported as the model's where ``lin`` selected them)."""
    h = lin.hyperparameters
    # auto=False would also switch the default loss to squared: keep the linearization's.
    opts = {**options, **{k: h[k] for k in ("joint_width", "task_width", "gamma", "sigma")},
            "auto": False, "loss": lin.loss}
    nl = DiffeoCalibrator(lin.robot, **opts)
    # The measurements were judged once, by the linearization's selection with the flagged ones left out.
    nl.fit(q, y, robust=lin.robust_)
    if options.get("auto") and getattr(lin, "kernel_choice_", None) is not None:  # fitted with the selection of its linearization
        nl.auto = True
        nl._adopt(lin.kernel_choice_)
        nl.noise_ = lin.noise_
    return nl


def _estimate(stage: ParametricCalibrator, n: int) -> str:
    """``", about 1.2 GB and 40 s"`` for a stage long enough to say so (above ``methods.DENSE_LIMIT`` measurements)."""
    from diffeocal.methods import DENSE_LIMIT
    from diffeocal.resources import describe_estimate, parametric_estimate

    if n <= DENSE_LIMIT:
        return ""
    return ", " + describe_estimate(*parametric_estimate(n, stage.tangent_dim, int(stage.mask.sum())))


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
        self.orientation_scale = number("orientation_scale (m/rad)", options.get(
            "orientation_scale", self.parametric.get("orientation_scale", 0.1)))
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
        self._check_units(q, y)
        say = progress_of(self.options)
        stage1 = self._stage1()
        say(f"{stage1.method} stage: least squares{_estimate(stage1, q.shape[0])}")
        par = stage1.fit(q, y)
        say(f"{self.second.method} stage on the identified model")
        if issubclass(self.second, DiffeoCalibrator):
            # The geometry is re-identified under the kernel stage's covariance (generalized), on which
            # the linearization is refitted and the flows fitted at its choices.
            par, lin = generalized_stage(par, q, y, self.options)
            second = lin if self.second is DiffeoLinearCalibrator else nonlinear_from(lin, q, y, self.options)
            if not getattr(second, "sparse_", False):  # with control points the geometry stayed least squares
                kriging_uncertainty(par, second, q, y)
        else:
            second = self.second(par.robot_, **self.options).fit(q, y)
        self.parametric_, self.second_ = par, second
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

    @property
    def has_sensor_frame(self) -> bool:
        return self.parametric_.has_sensor_frame

    def undetermined_motion(self, q, frame: str = "base") -> np.ndarray:
        """The first stage's (:meth:`ParametricCalibrator.undetermined_motion`): the kernel stage works on top of
        its geometry in the measurements' frame."""
        self._check_fitted()
        return self.parametric_.undetermined_motion(q, frame)

    def summary(self):
        """The first stage's frames, parameters and flags, then the second stage's kernels and solver."""
        self._check_fitted()
        joined = self.parametric_.summary().join(self.second_.summary(), self.method)
        return dataclasses.replace(joined, fit_seconds=getattr(self, "fit_seconds_", None))

    def report_dict(self) -> dict:
        d = {"parametric": self.parametric_.report_dict(), "second": self.second_.report_dict()}
        if getattr(self.parametric_, "least_squares_", None) is not None:
            d["least_squares"] = self.parametric_.least_squares_.report_dict()
        if hasattr(self, "fit_seconds_"):
            d["fit_seconds"] = self.fit_seconds_
        return d

    def _state(self) -> dict:
        out = {_P1 + k: v for k, v in self.parametric_._state().items()}
        out.update({_P2 + k: v for k, v in self.second_._state().items()})
        if getattr(self.parametric_, "least_squares_", None) is not None:
            out.update({_LS + k: v for k, v in self.parametric_.least_squares_._state().items()})
        return out

    @classmethod
    def _restore(cls, robot, config, report, arrays):
        def stage(prefix):
            return {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}

        p_cfg = dict(stage_config(config, "parametric"))
        first = ParametricCalibrator._restore(robot, p_cfg, report.get("parametric", {}), stage(_P1))
        s_cfg = dict(stage_config(config, "second"))
        second = cls.second._restore(first.robot_, s_cfg, report.get("second", {}), stage(_P2))
        if s_cfg.get("auto") is True:  # the kernels were selected: a refit selects them again (the values are second_'s)
            s_cfg = {k: v for k, v in s_cfg.items() if k not in KERNEL_OPTIONS}
        if issubclass(cls.second, DiffeoCalibrator):  # files from before the flow option: geodesic models
            s_cfg.setdefault("flow", "geodesic")
        ls = stage(_LS)  # files before it (or a GLS stage not kept) have none: export falls back to the geometry
        est = cls(robot, p_cfg.pop("params"), parametric=p_cfg, **s_cfg)
        est.parametric_, est.second_ = first, second
        if ls:
            first.least_squares_ = ParametricCalibrator._restore(robot, dict(stage_config(config, "parametric")),
                                                                 report.get("least_squares", {}), ls)
        est.fitted_ = True
        return est

    def predict(self, q, return_std: bool = False) -> np.ndarray:
        """Stage 2's prediction; with ``return_std``, also ``predict_std(q)`` (:meth:`_tangent_covariance`)."""
        self._check_fitted()
        return self._mean_std(self.second_.predict(q), q, return_std)

    def _tangent_covariance(self, q, frame: str = "sensor") -> np.ndarray:
        """Both stages' uncertainty (docs/method.md section 15). Before a diffeo stage the geometry was fitted by
        generalized least squares under that stage's covariance (:func:`generalized`), which makes the
        pipeline universal kriging: the kernel stage's posterior plus ``s^2 R^T (H^T A^-1 H)^+ R``, the
        parameters' uncertainty as the kernel stage sees it (``core.uncertainty.posterior_covariance``).
        Before a GP, or a diffeo stage on control points (no generalized least squares there), the geometry is
        ordinary least squares, independent of the second stage's prior: the two covariances add
        (``J_p Cov J_p^T`` plus the second stage's posterior), which double-counts what both could explain and
        so errs on the wide side."""
        second, par = self.second_, self.parametric_
        if isinstance(second, DiffeoCalibrator) and not getattr(second, "sparse_", False):
            H = par.parameter_jacobian(second._train_x())  # (the fit's design: the training data's frame)
            return second._kernel_covariance(q, H.reshape(-1, H.shape[2]),
                                             lambda x: par.parameter_jacobian(x, frame))
        return second._tangent_covariance(q, frame) + par._tangent_covariance(q, frame)

    def _noise_variance(self):
        return self.second_._noise_variance()

    def _reference_std(self) -> float:
        return self.second_._reference_std()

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


class _RigidFirst:
    """The first stage is the rigid frames alone (:class:`RigidFrames`: the sensor-from-base motion and the
    measured point, with full poses the measured frame's turn): for measurements in a tracker's or a camera's
    frame, where the nominal geometry is trusted and only the frames are unknown."""

    def _stage1(self) -> ParametricCalibrator:
        return RigidFrames(self.robot, self.params, **self.parametric)


class RigidThenGP(_RigidFirst, ParametricThenGP):
    """The rigid frames, then a GP on the residual."""

    method = "rigid+gp"


class RigidThenDiffeo(_RigidFirst, ParametricThenDiffeo):
    """The rigid frames, then Calibration by Diffeomorphisms."""

    method = "rigid+diffeo"


class RigidThenDiffeoLinear(_RigidFirst, ParametricThenDiffeoLinear):
    """The rigid frames, then the linearized Calibration by Diffeomorphisms."""

    method = "rigid+diffeo-linear"
