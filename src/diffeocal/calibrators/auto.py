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
without the held-out cluster. The lower mean held-out error picks the first stage.

Then the rule for the model is one sentence: the flows are fitted on the chosen first stage at the
linearization's hyperparameters, and they are the model if they converge with momenta within
``max_momentum_growth`` of their linearization's (narrowing the kernels where they do not,
``DiffeoCalibrator._fit_narrowing``); else the linearization (already fitted, and the model the
cross-validation scored) is the model, with the reason in the report. A leave-one-out check of the
converged flows against their linearization used to follow; leave-one-out of an interpolant misjudged
the flows in extrapolation (the held-out error 1.36x what it is without, and no case better: the ablation of
issue 18,
``benchmarks/studies/ablation.py``), so it went.

Cost: two leave-one-out selections instead of one, plus ``folds`` closed-form solves per candidate.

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

from diffeocal.calibrators.base import Calibrator, progress_of
from diffeocal.calibrators.diffeo import DiffeoCalibrator
from diffeocal.calibrators.ik import joint_limits
from diffeocal.calibrators.hybrid import (ParametricThenDiffeo, ParametricThenDiffeoLinear, generalized_stage,
                                         kriging_uncertainty, nonlinear_from)
from diffeocal.calibrators.linear import DiffeoLinearCalibrator, linear_loo
from diffeocal.calibrators.parametric import ParametricCalibrator, parameterization
from diffeocal.core.cbd import nominal_jit as _nominal
from diffeocal.core.linear import cross_gram_jit as _cross_gram
from diffeocal.io.modelfile import write_model

WORKSPACE_SAMPLES = 1000  # postures on which the candidates' expected error is averaged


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


def workspace_sample(robot, q: np.ndarray, n: int = WORKSPACE_SAMPLES, seed: int = 0) -> np.ndarray:
    """``n`` seeded postures ``(n, d)`` uniform in the robot's joint limits: a revolute joint without limits
    spans one turn, a prismatic one without limits the measured range."""
    lo, hi = joint_limits(robot)
    rev = np.asarray(robot.revolute, dtype=bool)
    qmin, qmax = np.min(q, axis=0), np.max(q, axis=0)
    lo = np.where(np.isfinite(lo), lo, np.where(rev, -np.pi, qmin))
    hi = np.where(np.isfinite(hi), hi, np.where(rev, np.pi, qmax))
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, lo.shape[0]))


def _prior_variance(k0, deform, q: np.ndarray, chunk: int = 256) -> np.ndarray:
    """``diag G(q, q)`` ``(N m,)``, a chunk of postures at a time (the full ``G`` is not needed)."""
    out = []
    for i in range(0, q.shape[0], chunk):
        qi = jnp.asarray(q[i:i + chunk])
        out.append(np.diag(np.asarray(_cross_gram(k0, deform, qi, qi))))
    return np.concatenate(out)


def _per_point(v: np.ndarray, m: int) -> np.ndarray:
    """Row variances ``(N m,)`` as one spread per posture ``(N,)``: the root of their mean, floored at 0."""
    return np.sqrt(np.maximum(v.reshape(-1, m).mean(axis=1), 0.0))


def loo_spread(L: np.ndarray, s2: np.ndarray, m: int) -> np.ndarray:
    """Posterior standard deviation ``(N,)`` of the correction at each measurement given all the others (what
    leave-one-out predicted it from), from the lower Cholesky factor ``L`` of ``C = G + diag(s2)``: the
    posterior covariance of point ``i`` is ``B_i^-1 - diag(s2_i)``, ``B_i`` the ``i``-th ``m x m`` block of
    ``C^-1``."""
    import scipy.linalg

    n = L.shape[0] // m
    Linv = scipy.linalg.solve_triangular(L, np.eye(L.shape[0]), lower=True).reshape(-1, n, m)
    B = np.einsum("kia,kib->iab", Linv, Linv)
    v = np.einsum("iaa->ia", np.linalg.inv(B)).reshape(-1) - s2
    return _per_point(v, m)


def box_spread(k0, deform, L: np.ndarray, q: np.ndarray, q_box: np.ndarray) -> np.ndarray:
    """Posterior standard deviation ``(M,)`` of the correction at the postures ``q_box`` given the measurements
    at ``q`` (``L``: the lower Cholesky factor of ``G(q, q) + diag(s2)``): ``diag G_bb - |L^-1 G_qb|^2``."""
    import scipy.linalg

    V = scipy.linalg.solve_triangular(L, np.asarray(_cross_gram(k0, deform, jnp.asarray(q), jnp.asarray(q_box))),
                                      lower=True)
    m = L.shape[0] // q.shape[0]
    return _per_point(_prior_variance(k0, deform, q_box) - np.sum(V * V, axis=0), m)


def workspace_error(spread: np.ndarray, errors: np.ndarray, weights: np.ndarray, spread_box: np.ndarray) -> float:
    """Mean predicted error over a workspace sample: the held-out ``errors`` (leave-one-out and blocked folds
    together) regressed on the posterior standard deviation ``spread`` they were predicted with, as a
    non-decreasing function (isotonic regression; constant beyond the largest spread), evaluated at the
    sample's spreads ``spread_box``. A held-out point surrounded by measurements has a small spread, one at
    the edge of a removed block a large one, whatever its distance to the nearest measurement."""
    from sklearn.isotonic import IsotonicRegression

    iso = IsotonicRegression(increasing=True, out_of_bounds="clip")
    iso.fit(spread, errors, sample_weight=weights)
    return float(np.mean(iso.predict(spread_box)))


def cv_linear(robot, deform, sigma: float, q: np.ndarray, z: np.ndarray, labels: np.ndarray,
              first_stage=None, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Held-out errors ``|k1(q_i) - z_i|`` ``(N,)``, and the posterior standard deviations ``(N,)`` they were
    predicted with, of the linearized model, each fold (``labels``, blocked
    or random) predicted from the others: ``k1 = k0 + G(., x_tr) (G(x_tr, x_tr) + sigma^2 W^-1)^-1 (z_tr - k0(x_tr))``.

    ``z``: the task space's points (positions; for poses, the tangent residuals and retraction of
    ``deform.task`` are used). ``first_stage(train) -> k0`` re-identifies the nominal model on the
    training folds, ``train: (N,)`` a boolean mask (the parametric stage); ``None`` keeps ``robot``. The
    kernels ``deform`` stay fixed. ``weights`` (a robust data term) make ``sigma_i^2 = sigma^2 / w_i``."""
    q, z = np.asarray(q, dtype=np.float64), np.asarray(z, dtype=np.float64)
    task = deform.task
    s2 = float(sigma) ** 2 * (np.ones(q.shape[0]) if weights is None else 1.0 / np.asarray(weights, dtype=float))
    import scipy.linalg

    errors, spread = np.empty(q.shape[0]), np.empty(q.shape[0])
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
        L = np.linalg.cholesky(A)
        c = scipy.linalg.cho_solve((L, True), r[train].reshape(-1))
        G_te = G[np.ix_(rows_te, rows_tr)]
        step = (G_te @ c).reshape(-1, m)
        V = scipy.linalg.solve_triangular(L, G_te.T, lower=True)
        spread[test] = _per_point(np.diag(G)[rows_te] - np.sum(V * V, axis=0), m)
        pred = task.retract(y0[jnp.asarray(np.flatnonzero(test))], jnp.asarray(step))
        errors[test] = np.linalg.norm(np.asarray(task.minus(pred, zj[jnp.asarray(np.flatnonzero(test))])), axis=1)
    return errors, spread


class AutoCalibrator(Calibrator):
    """``auto``: ``diffeo`` or ``parametric+diffeo``, whichever blocked cross-validation of the
    linearized model prefers (module docstring); falls back to the linearized model of the chosen
    pipeline when the flows do not converge, or converge only with momenta grown past
    ``DiffeoCalibrator.max_momentum_growth``.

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
        say = progress_of(self.options)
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
            keep = nl._acceptable(rep)
            choice["nonlinear"] = {"converged": bool(rep.converged), "message": rep.message, "kept": keep}
            if nl.narrowing_ is not None:
                choice["nonlinear"]["narrowing"] = nl.narrowing_
                choice["reason"] += "; " + nl.narrowing_summary()
            if keep:
                second = nl
            elif rep.converged:
                choice["reason"] += (f"; the flows converged only with momenta {rep.momentum_growth:.3g}x their "
                                     f"linearization's: the model is its linearization")
            else:
                choice["reason"] += ("; the nonlinear fit did not converge (" + rep.message
                                     + "): the model is its linearization")
        if par is not None:  # universal kriging's amplitude for the pipeline kept
            kriging_uncertainty(par, second, q, y)
        self.candidates_ = {b: self._pipeline(p, m) for b, (p, m) in cands.items()}
        self.chosen_ = self._pipeline(par, second)
        choice["method"] = self.chosen_.method
        self.choice_ = choice
        self.fit_seconds_ = time.perf_counter() - t0
        self.fitted_ = True
        return self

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
        progress_of(self.options)(f"{k}-fold blocked cross-validation of the two candidates")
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
        q_box = workspace_sample(self.robot, q)
        scores, blocked, loo = {}, {}, {}
        for base, (par, lin) in cands.items():
            # The parametric stage is refitted on the training folds, from the user's measurements; the
            # held-out fold gets weight zero rather than being cut out, so every refit has one shape, and
            # each starts from the fit on all the data.
            stage = None if par is None else (
                lambda train, par=par: self._stage1().fit(q, y, sample_weight=train.astype(float),
                                                          init=par.delta_).robot_)
            w = None if getattr(lin, "loss", "squared") == "squared" else lin.weights_
            k0 = self.robot if par is None else par.robot_
            try:
                z = lin._to_points(y)
                e_blk, s_blk = cv_linear(self.robot, lin.deformation, lin.hyperparameters["sigma"], q, z, labels,
                                         stage, weights=w)
                e_loo, w_loo, L = linear_loo(lin, k0, q, z)
                m = e_loo.shape[1]
                s2 = np.repeat(float(lin.hyperparameters["sigma"]) ** 2 / w_loo, m)
                e_loo = np.linalg.norm(e_loo, axis=1)
                if not (np.all(np.isfinite(e_blk)) and np.all(np.isfinite(e_loo))):
                    raise ValueError("non-finite held-out errors")
                blocked[base] = float(np.sum(scored * e_blk) / np.sum(scored))
                loo[base] = float(np.sum(scored * e_loo) / np.sum(scored))
                scores[base] = workspace_error(np.concatenate([loo_spread(L, s2, m), s_blk]),
                                               np.concatenate([e_loo, e_blk]), np.concatenate([scored, scored]),
                                               box_spread(k0, lin.deformation, L, q, q_box))
            except (ValueError, np.linalg.LinAlgError) as exc:
                scores[base] = float("inf")
                choice.setdefault("errors", {})[base] = f"{type(exc).__name__}: {exc}"
        choice["workspace_error"] = scores
        choice["cv_mean_error"] = blocked
        choice["loo_mean_error"] = loo
        choice["fold_sizes"] = np.bincount(labels).tolist()
        if not all(np.isfinite(v) for v in scores.values()):
            # A comparison with one side missing says nothing; keep the stage that helps small data sets most.
            return "parametric", ("cross-validation failed for a candidate: the parametric first stage "
                                  "by default")
        base = min(scores, key=lambda b: (scores[b], b != "parametric"))
        other = "nominal" if base == "parametric" else "parametric"
        where = {"parametric": "after the parametric stage", "nominal": "on the nominal model"}
        return base, (f"expected error over the joint limits (leave-one-out and {k}-fold blocked cross-validation "
                      f"of the linearized model, by posterior spread) {scores[base]:.2e} m {where[base]} "
                      f"against {scores[other]:.2e} m {where[other]}")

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

    def predict(self, q, return_std: bool = False) -> np.ndarray:
        self._check_fitted()
        return self.chosen_.predict(q, return_std=return_std)

    def _tangent_covariance(self, q) -> np.ndarray:
        return self.chosen_._tangent_covariance(q)

    def _noise_variance(self):
        return self.chosen_._noise_variance()

    def _reference_std(self) -> float:
        return self.chosen_._reference_std()

    def jacobian(self, q) -> np.ndarray:
        self._check_fitted()
        return self.chosen_.jacobian(q)

    def ik(self, y, q0=None, **options):
        self._check_fitted()
        return self.chosen_.ik(y, q0, **options)
