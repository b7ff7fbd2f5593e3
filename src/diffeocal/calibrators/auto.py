"""The default method: which pipeline to fit is decided by the training data.

Candidates are Calibration by Diffeomorphisms on the nominal model (``diffeo``) and on the model a
parametric first stage identifies (``parametric+diffeo``, where the robot has a parameterization).
The parametric stage removes most of a large error, which the nonlinear fit needs to converge (an
arm with 4x the paper's errors: Newton-Krylov from the nominal model stalls), and sharpens
interpolation; but identified on part of the workspace it can extrapolate worse than the nominal
model (benchmarks/rr_compare.py, extrapolation: 2.6e-2 m after it, 2.4e-4 m without), and a
residual stage does not repair that.

Leave-one-out cannot see this (it held out one point among its neighbours); a spatially blocked
cross-validation can: the measurements are split into ``folds`` clusters in joint space (k-means on
``(cos q, sin q)`` for revolute joints), and each cluster is predicted from the others, so every
prediction is an extrapolation into a region without data. Both candidates are scored with their
cheap linearized model ``k0 + G P``, ``P = (G + sigma^2 I)^-1 (y - k0)`` (closed form, the
hyperparameters chosen once by leave-one-out on all the data), the parametric stage re-identified
without the held-out cluster. The lower mean held-out error picks the first stage; then the
nonlinear fit runs on it (with the same hyperparameters), and if it does not converge, its
linearization (already fitted, and the model the cross-validation scored) is the model, with the
reason in the report. Where Newton-Krylov does not converge at leave-one-out's kernels, or converges only
with momenta far larger than its linearization's, the fit tries the selection moved into narrower limits
(``DiffeoCalibrator._fit_narrowing``). A converged nonlinear model is then
checked against its linearization by leave-one-out (its own to first order about its solution, the
linearization's exact), where the two can differ: it is kept if its error is within ``check_ratio`` of
the linearization's, else the linearization is the model.

Measured (benchmarks/rr_compare.py, N = 256, mean test error): noise-free 7.3e-11 m (parametric
chosen), noise 1e-4 5.6e-5 (nominal), noise 1e-3 4.2e-4 (parametric), extrapolation 2.2e-4
(nominal; GP 8.3e-3); the learning curve N = 16..256 chose the parametric stage throughout (at commit
040cc79, before the nonlinear check). Cost:
two leave-one-out selections instead of one, plus ``folds`` closed-form solves per candidate, plus the
nonlinear model's leave-one-out check where it differs from its linearization (``N m`` JVPs: 15 s of a
27.9 s noise-free fit at commit 62b48a7).

The parametric candidate's geometry is re-identified by generalized least squares under the selected
kernels (``hybrid.generalized``) before the cross-validation; the refits on the folds
are plain least squares from that start (the linearized model they score predicts alike after either).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import jax.numpy as jnp
import numpy as np

from diffeocal.calibrators.base import Calibrator
from diffeocal.calibrators.diffeo import DiffeoCalibrator
from diffeocal.calibrators.hybrid import (ParametricThenDiffeo, ParametricThenDiffeoLinear, generalized_stage,
                                         nonlinear_from)
from diffeocal.calibrators.linear import DiffeoLinearCalibrator, linear_loo
from diffeocal.core.hyper import weighted_rms
from diffeocal.calibrators.parametric import ParametricCalibrator, parameterization
from diffeocal.core.cbd import nominal_jit as _nominal
from diffeocal.core.fit import nonlinear_loo_residuals
from diffeocal.core.linear import cross_gram_jit as _cross_gram
from diffeocal.io.modelfile import write_model


def joint_embedding(revolute: Sequence[bool], q: np.ndarray) -> np.ndarray:
    """Coordinates in which Euclidean distance is joint-space distance: ``(cos q_j, sin q_j)`` for a
    revolute joint (the torus has no seam at +-pi), ``2 q_j / range_j`` for a prismatic one."""
    q = np.asarray(q, dtype=np.float64)
    cols = []
    for j, rev in enumerate(revolute):
        if rev:
            cols += [np.cos(q[:, j]), np.sin(q[:, j])]
        else:
            span = float(np.ptp(q[:, j])) or 1.0
            cols.append(2.0 * q[:, j] / span)
    return np.stack(cols, axis=1)


def spatial_folds(z: np.ndarray, k: int, seed: int = 0, n_init: int = 4) -> np.ndarray:
    """Fold labels ``(N,)`` in ``0..k-1``: k-means clusters of the points ``z: (N, d)`` (scikit-learn's
    ``KMeans``, k-means++ starts from ``seed``, the best of ``n_init``), numbered by first appearance.
    Deterministic for a given seed."""
    from sklearn.cluster import KMeans  # here: loading scikit-learn takes seconds of a command's start-up

    z = np.asarray(z, dtype=np.float64)
    n = z.shape[0]
    if not 2 <= k <= n:
        raise ValueError(f"need 2 <= folds <= number of points, got {k} folds for {n} points")
    if np.unique(z, axis=0).shape[0] < k:  # KMeans would warn and leave a fold empty
        raise ValueError(f"the configurations have fewer than {k} distinct values")
    labels = KMeans(n_clusters=k, n_init=n_init, random_state=seed).fit(z).labels_
    used, first = np.unique(labels, return_index=True)
    rank = np.argsort(np.argsort(first))
    return rank[np.searchsorted(used, labels)]


def cv_linear(robot, deform, sigma: float, q: np.ndarray, z: np.ndarray, labels: np.ndarray,
              first_stage=None, weights: np.ndarray | None = None) -> np.ndarray:
    """Held-out errors ``|k1(q_i) - z_i|`` ``(N,)`` of the linearized model, each fold (``labels``, blocked
    or random) predicted from the others: ``k1 = k0 + G(., x_tr) (G(x_tr, x_tr) + sigma^2 W^-1)^-1 (z_tr - k0(x_tr))``.

    ``z``: the task space's points (positions; for poses, the tangent residuals and retraction of
    ``deform.task`` are used). ``first_stage(train) -> k0`` re-identifies the nominal model on the
    training folds, ``train: (N,)`` a boolean mask (the parametric stage); ``None`` keeps ``robot``. The
    kernels ``deform`` stay fixed. ``weights`` (a robust data term) make ``sigma_i^2 = sigma^2 / w_i``."""
    q, z = np.asarray(q, dtype=np.float64), np.asarray(z, dtype=np.float64)
    task = deform.task
    s2 = float(sigma) ** 2 * (np.ones(q.shape[0]) if weights is None else 1.0 / np.asarray(weights, dtype=float))
    errors = np.empty(q.shape[0])
    qj, zj = jnp.asarray(q), jnp.asarray(z)
    G = y0 = r = None
    for f in np.unique(labels):
        test, train = labels == f, labels != f
        if first_stage is not None or G is None:
            k0 = robot if first_stage is None else first_stage(train)
            # The Gram of all points once per model (one compiled shape), sliced per fold.
            G = np.asarray(_cross_gram(k0, deform, qj, qj))
            y0 = _nominal(k0, qj, task)[0]
            r = np.asarray(task.minus(zj, y0))  # (N, m) in tangent coordinates
        m = r.shape[1]
        rows_tr, rows_te = np.repeat(train, m), np.repeat(test, m)
        A = G[np.ix_(rows_tr, rows_tr)] + np.diag(np.repeat(s2[train], m))
        c = np.linalg.solve(A, r[train].reshape(-1))
        step = (G[np.ix_(rows_te, rows_tr)] @ c).reshape(-1, m)
        pred = task.retract(y0[jnp.asarray(np.flatnonzero(test))], jnp.asarray(step))
        errors[test] = np.linalg.norm(np.asarray(task.minus(pred, zj[jnp.asarray(np.flatnonzero(test))])), axis=1)
    return errors


class AutoCalibrator(Calibrator):
    """``auto``: ``diffeo`` or ``parametric+diffeo``, whichever blocked cross-validation of the
    linearized model prefers (module docstring); falls back to the linearized model of the chosen
    pipeline when the nonlinear fit does not converge, or when its leave-one-out error is more than
    ``check_ratio`` times its linearization's (``_check_nonlinear``).

    Parameters
    ----------
    robot : the nominal model.
    params, parametric : the parametric stage's selection and options (as for ``parametric+diffeo``).
    folds : number of spatial clusters of the blocked cross-validation (4: each held-out block is a
        quarter of the data, far enough from the rest to test extrapolation).
    nonlinear : fit the nonlinear model on the chosen first stage (else stop at its linearization).
    **options : options of the diffeo stage; ``auto`` (hyperparameters by leave-one-out) defaults to True.

    Attributes after ``fit``: ``chosen_`` (the fitted estimator of the chosen pipeline, a
    ``DiffeoCalibrator``, ``DiffeoLinearCalibrator`` or their ``parametric+`` hybrids), ``choice_``
    (what was chosen and why: the cross-validation errors of each candidate, the nonlinear outcome),
    ``candidates_`` (base -> the fitted linearized pipeline of each candidate).
    A saved model is the chosen pipeline's own model file (the choice in its report).
    """

    method = "auto"
    supports_pose = True  # both candidates do; the task options go to both stages
    # A converged nonlinear model is kept while its leave-one-out error is within check_ratio of its
    # linearization's (``_check_nonlinear``; inf: always kept); the check runs where the two models differ by
    # more than check_departure times that error. Leave-one-out is biased against the geodesic model on
    # grids: a removed node leaves a hole twice the spacing, which it bridges worse than it interpolates
    # between nodes. benchmarks/studies/rr_loo_check.py (RR arms, 11 converged cases): leave-one-out ratios up to
    # 2.7 where the held-out ratio was at most 1.05 (0.63 at a ratio of 2.1), and 4.4 and 14 in the two
    # cases where the nonlinear model was worse (held-out 1.36 and 2.53). Only a clear gap overrules the
    # method's own model. (Measured with the geodesic flow, before the stationary one became the default.)
    check_ratio: float = 3.0
    check_departure: float = 0.1
    check_points: int = 500
    check_max_unknowns: int = 1200

    def __init__(self, robot, params: Sequence[str] | None = None, *, parametric: dict | None = None,
                 folds: int = 4, nonlinear: bool = True, **options):
        self.robot = robot
        self.params = params
        self.parametric = dict(parametric or {})
        self.folds = int(folds)
        self.nonlinear = bool(nonlinear)
        self.options = {"auto": True, **options}
        # The task space (positions or full poses) is the data's, so every stage shares it.
        self.task = self.options.get("task", self.parametric.get("task", "position"))
        self.orientation_scale = float(self.options.get("orientation_scale",
                                                        self.parametric.get("orientation_scale", 0.1)))
        if self.task != "position":
            for stage in (self.parametric, self.options):
                stage.setdefault("task", self.task)
                stage.setdefault("orientation_scale", self.orientation_scale)
        if self.folds < 2:
            raise ValueError(f"folds must be at least 2, got {folds!r}")
        DiffeoCalibrator(robot, **self.options)  # checks every option now, not after a long first stage
        try:
            parameterization(robot)
            self.has_parametric = True
        except NotImplementedError:
            self.has_parametric = False

    def get_config(self) -> dict:
        if getattr(self, "fitted_", False):
            return self.chosen_.get_config()
        opts = {k: v for k, v in self.options.items() if k not in ("callback", "progress")}
        return {"params": self.params, "parametric": self.parametric, "folds": self.folds,
                "nonlinear": self.nonlinear, **opts}

    # --- fitting ----------------------------------------------------------------------------
    def _stage1(self) -> ParametricCalibrator:
        return ParametricCalibrator(self.robot, self.params, **self.parametric)

    def fit(self, q, y) -> "AutoCalibrator":
        t0 = time.perf_counter()
        q = self._check_q(q)
        y = self._check_y(y, rows=q.shape[0])
        lin_opts = {k: v for k, v in self.options.items() if k != "callback"}
        say = self.options.get("progress") or (lambda message: None)
        cands = {}  # base -> (parametric stage or None, linearized model)
        if self.has_parametric:
            say("candidate 1 of 2: the parametric stage, then the linearized model on it")
        par = self._stage1().fit(q, y) if self.has_parametric else None
        nominal_opts = lin_opts
        if par is not None:
            # The geometry re-identified under the selected kernels (hybrid.generalized).
            par, lin = generalized_stage(par, q, y, lin_opts)
            cands["parametric"] = (par, lin)
            if lin.loss == "auto":
                # Outliers are a property of the measurements: judged once, by the candidate that fits them
                # better (the least-squares stage can only lower the training residual). The nominal model's
                # own tails are model error, and reweighting them cost 3/4 of the time at N = 500.
                nominal_opts = {**lin_opts, "loss": lin.robust_.loss}
        say("candidate 2 of 2: the linearized model on the nominal model" if par is not None else
            "the linearized model on the nominal model")
        cands["nominal"] = (None, DiffeoLinearCalibrator(self.robot, **nominal_opts).fit(q, y))
        choice = {"candidates": list(cands), "folds": self.folds}
        if len(cands) == 1:
            base = "nominal"
            choice["reason"] = "the robot has no parameterization: the nonlinear fit on the nominal model"
        else:
            base, why = self._cross_validate(q, y, cands, choice)
            choice["reason"] = why
        par, lin = cands[base]
        choice["base"] = base
        second = lin
        if self.nonlinear:
            say(f"the flows on the {'parametric' if par is not None else 'nominal'} model")
            nl = nonlinear_from(lin, q, y, self.options)
            rep = nl.report_
            choice["nonlinear"] = {"converged": bool(rep.converged), "message": rep.message}
            if nl.narrowing_ is not None:
                choice["nonlinear"]["narrowing"] = nl.narrowing_
            if rep.converged:
                check = self._check_nonlinear(q, y, lin, nl)
                keep = "ratio" not in check or check["ratio"] <= self.check_ratio
                choice["nonlinear"].update(check=check, kept=keep)
                if keep:
                    second = nl
                if nl.narrowing_:
                    choice["reason"] += "; " + nl.narrowing_summary()
                if "ratio" in check:
                    choice["reason"] += (f"; leave-one-out error of the nonlinear model {check['ratio']:.3g}x its "
                                         f"linearization's: the model is "
                                         + ("the nonlinear one" if keep else "its linearization"))
            else:
                choice["reason"] += ("; the nonlinear fit did not converge (" + rep.message
                                     + "): the model is its linearization")
        self.candidates_ = {b: self._pipeline(p, m) for b, (p, m) in cands.items()}
        self.chosen_ = self._pipeline(par, second)
        choice["method"] = self.chosen_.method
        self.choice_ = choice
        self.fit_seconds_ = time.perf_counter() - t0
        self.fitted_ = True
        return self

    def _check_nonlinear(self, q, y, lin, nl) -> dict:
        """The converged nonlinear model against its linearization by leave-one-out: ``{"departure",
        "loo_linear", "loo_nonlinear", "ratio", "seconds"}``, or ``"skipped": why`` in place of the last
        three. Errors are weighted RMS of ``|e_i|`` in the task space's tangent coordinates (metres for
        positions; for poses, metres and ``orientation_scale`` times radians), weighted by the
        linearization's robust weights (the nonlinear fit's own enter its residual).

        Leave-one-out chose the kernels for the linearization; the geodesic model interpolates differently
        wherever it departs from it (4x-error RR arm, noise-free: 1.7x to 4.7x worse at the same kernels
        where gamma >= 8, benchmarks/studies/rr_large_errors_sweep.py). Its own leave-one-out, to first order about
        its solution (``core.fit.nonlinear_loo_residuals``, exact for the linear model), is set against the
        linearization's exact one. That costs ``N m`` JVPs through the integrator, so it runs only where the
        two fitted models differ, away from the data, by more than ``check_departure`` times the
        linearization's leave-one-out error (RMS over ``check_points`` configurations drawn uniformly in the
        box of the measured ones); elsewhere either is as good as the other. Beyond ``check_max_unknowns``
        (``N m``) the JVPs would cost minutes (RR arm: 15 s for 512), and the check is skipped, saying so.
        """
        if self.check_ratio == float("inf"):
            return {"skipped": "check_ratio is inf"}
        z = jnp.asarray(lin._to_points(y))
        hn, space = nl.hyperparameters, lin.deformation.task
        # The linearization's exact leave-one-out on all the data (the selection may have used a subset).
        e_lin, w, _ = linear_loo(lin, lin.robot, q, z)
        loo_lin = weighted_rms(e_lin, w)
        box = np.random.default_rng(0).uniform(q.min(axis=0), q.max(axis=0), size=(self.check_points, q.shape[1]))
        gap = space.minus(jnp.asarray(nl._to_points(nl.predict(box))), jnp.asarray(lin._to_points(lin.predict(box))))
        departure = float(np.sqrt(np.mean(np.sum(np.asarray(gap) ** 2, axis=1))))
        info = {"departure": departure, "loo_linear": loo_lin}
        if departure <= self.check_departure * loo_lin:
            return {**info, "skipped": (f"the two models differ by {departure:.1e} (RMS away from the data), "
                                        f"within {self.check_departure:g}x the leave-one-out error {loo_lin:.1e}")}
        if e_lin.size > self.check_max_unknowns:
            return {**info, "skipped": (f"{e_lin.size} unknowns: the Jacobian for the leave-one-out check would take "
                                        f"{e_lin.size} JVPs (at most {self.check_max_unknowns})")}
        t0 = time.perf_counter()
        if nl.progress is not None:
            nl.progress(f"checking the flows against their linearization by leave-one-out ({e_lin.size} JVPs)")
        ladder = nl.narrowing_ or []
        kept_first = ladder and not any(s.get("adopted") for s in ladder)
        known = ladder[0].get("loo_nonlinear", np.nan) if kept_first else np.nan
        if np.isfinite(known):  # the fit kept is the first of the narrowing, which scored it with these weights
            loo_nl = known
        else:
            wn = None if nl.loss == "squared" else nl.weights_
            try:
                e = nonlinear_loo_residuals(nl.robot, nl.deformation, nl.model_.x, z, nl.model_.P, hn["sigma"],
                                            weights=wn)
            except (np.linalg.LinAlgError, FloatingPointError) as exc:  # a singular Jacobian: no verdict
                return {**info, "skipped": f"leave-one-out of the nonlinear model failed ({exc})"}
            loo_nl = weighted_rms(e, w)
        return {**info, "loo_nonlinear": loo_nl, "ratio": loo_nl / max(loo_lin, 1e-300),
                "seconds": time.perf_counter() - t0}

    def _cross_validate(self, q, y, cands, choice) -> tuple[str, str]:
        """Blocked cross-validation of each candidate's linearized model; returns (base, reason)."""
        n = q.shape[0]
        n_par = int(self._stage1().mask.sum())
        k = self.folds
        # Each training split must still identify the parameters with room to spare (2x the
        # equations); with fewer points the parametric stage is kept, as its prior value is largest there.
        n_train = n - int(np.ceil(n / k))  # a training split, roughly
        if n < 2 * k or n_train * y.shape[1] < 2 * n_par:
            return "parametric", (f"too few measurements ({n}) for {k}-fold blocked cross-validation: "
                                  "the parametric first stage by default")
        if self.options.get("progress"):
            self.options["progress"](f"{k}-fold blocked cross-validation of the two candidates")
        try:
            labels = spatial_folds(joint_embedding(self.robot.revolute, q), k)
        except ValueError as e:
            return "parametric", f"no blocked cross-validation ({e}): the parametric first stage by default"
        # One set of measurements scored for every candidate: those any of them left out as outliers do not
        # count (their held-out errors are their own), so that flagging more cannot win by itself.
        scored = np.ones(n)
        for _, lin in cands.values():
            if lin.robust_.loss != "squared":
                scored[lin.outliers_] = 0.0
        scores = {}
        for base, (par, lin) in cands.items():
            # The parametric stage is refitted on the training folds, from the user's measurements; the
            # held-out fold gets weight zero rather than being cut out, so every refit has one shape, and
            # each starts from the fit on all the data.
            stage = None if par is None else (
                lambda train, par=par: self._stage1().fit(q, y, sample_weight=train.astype(float),
                                                          init=par.delta_).robot_)
            w = None if getattr(lin, "loss", "squared") == "squared" else lin.weights_
            try:
                e = cv_linear(self.robot, lin.deformation, lin.hyperparameters["sigma"], q, lin._to_points(y),
                              labels, stage, weights=w)
                scores[base] = float(np.sum(scored * e) / np.sum(scored))
            except (ValueError, np.linalg.LinAlgError) as exc:
                scores[base] = float("inf")
                choice.setdefault("errors", {})[base] = f"{type(exc).__name__}: {exc}"
        choice["cv_mean_error"] = scores
        choice["fold_sizes"] = np.bincount(labels).tolist()
        if not all(np.isfinite(v) for v in scores.values()):
            # A comparison with one side missing says nothing; keep the stage that helps small data sets most.
            return "parametric", ("blocked cross-validation failed for a candidate: the parametric first stage "
                                  "by default")
        base = min(scores, key=lambda b: (scores[b], b != "parametric"))
        other = "nominal" if base == "parametric" else "parametric"
        where = {"parametric": "after the parametric stage", "nominal": "on the nominal model"}
        return base, (f"{k}-fold spatially blocked cross-validation of the linearized model: mean held-out "
                      f"error {scores[base]:.2e} m {where[base]} against {scores[other]:.2e} m {where[other]}")

    def _pipeline(self, par, second) -> Calibrator:
        """The chosen pipeline as the estimator of its own method (so that it saves as one)."""
        if par is None:
            return second
        cls = ParametricThenDiffeo if type(second) is DiffeoCalibrator else ParametricThenDiffeoLinear
        opts = {k: v for k, v in second.get_config().items()}
        est = cls(self.robot, self.params, parametric=self.parametric, **opts)
        est.parametric_, est.second_ = par, second
        est.fitted_ = True
        return est

    # --- the chosen model -------------------------------------------------------------------
    @property
    def report_(self):
        """The nonlinear solver's report when the model is the nonlinear fit (else ``None``)."""
        if not getattr(self, "fitted_", False):
            return None
        return getattr(getattr(self.chosen_, "second_", self.chosen_), "report_", None)

    @property
    def selection_(self):
        stage = getattr(self.chosen_, "second_", self.chosen_)
        return getattr(stage, "selection_", None)

    @property
    def noise_(self):
        stage = getattr(self.chosen_, "second_", self.chosen_)
        return getattr(stage, "noise_", None)

    @property
    def robot_(self):
        self._check_fitted()
        return getattr(self.chosen_, "robot_", self.robot)

    @property
    def sensor_from_base_(self) -> np.ndarray:
        self._check_fitted()
        return self.chosen_.sensor_from_base_

    @property
    def has_sensor_frame(self) -> bool:
        return self.chosen_.has_sensor_frame

    def summary(self):
        """The chosen pipeline's summary, with what was chosen and why."""
        self._check_fitted()
        return dataclasses.replace(self.chosen_.summary(), choice=self.choice_.get("reason", ""),
                                   fit_seconds=self.fit_seconds_)

    def report_dict(self) -> dict:
        self._check_fitted()
        return {**self.chosen_.report_dict(), "auto": self.choice_, "fit_seconds": self.fit_seconds_}

    def save(self, path) -> None:
        """The chosen pipeline's model file (its method, config and arrays), with the choice in its report."""
        self._check_fitted()
        write_model(path, self.chosen_.method, self.robot.to_spec(), self.chosen_.get_config(), self.report_dict(),
                    self.chosen_._state())

    def _state(self) -> dict:
        return self.chosen_._state()

    @classmethod
    def _restore(cls, robot, config, report, arrays):
        raise ValueError("an auto model is saved as the pipeline it chose; this file names no such pipeline")

    def predict(self, q) -> np.ndarray:
        self._check_fitted()
        return self.chosen_.predict(q)

    def jacobian(self, q) -> np.ndarray:
        self._check_fitted()
        return self.chosen_.jacobian(q)

    def ik(self, y, q0=None, **options):
        self._check_fitted()
        return self.chosen_.ik(y, q0, **options)
