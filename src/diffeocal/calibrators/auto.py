"""The default method: which pipeline to fit is decided by the training data.

Candidates are Calibration by Diffeomorphisms on the nominal model (``diffeo``) and on the model a
parametric first stage identifies (``parametric+diffeo``, where the robot has a parameterization).
The parametric stage removes most of a large error, which the nonlinear fit needs to converge, and
sharpens interpolation; but identified on part of the workspace it can extrapolate worse than the nominal
model (benchmarks/rr_compare.py, extrapolation: 2.3e-2 m after it, 2.4e-4 m without), and a residual
stage does not repair that.

The rule, in one sentence: **the candidates' linearized models are compared by leave-one-out where the
measurements cover the joint limits, and by spatially blocked cross-validation where they do not; the flows
fitted on the better one are the model if they converge with momenta near their linearization's and stay
within twice its leave-one-out error of it between the measurements, else the linearization is.**

Leave-one-out sees interpolation only (each point is predicted from its neighbours); a spatially blocked
cross-validation (``folds`` k-means clusters in joint space, each predicted from the others) sees
extrapolation only. Which one the workspace needs depends on how well the measurements cover it, which
:func:`coverage_ratio` measures on postures sampled within the joint limits (uniformly spread measurements
give about 1, a region without any much more). On 256 random postures of the 4x-error planar arm the blocked
folds chose the nominal model, 15x worse on held-out postures of the same workspace; on half the workspace
leave-one-out chose the parametric stage, 90x worse outside it (``benchmarks/studies/auto_choice.py``: the
coverage decides right on every case there). The linearized models are cheap (``k0 + G P``,
``P = (G + sigma^2 I)^-1 (y - k0)``, closed form, the hyperparameters chosen once by leave-one-out on all
the data); in the blocked folds the parametric stage is re-identified without each held-out cluster.

The flows: Newton-Krylov from the linearization at its hyperparameters, without continuation in sigma (the
linearization is the fallback, and continuation cost minutes where it failed); kept when converged with
momenta within ``DiffeoCalibrator.max_momentum_growth`` of the linearization's and departing from it, at the
midpoints between neighbouring measurements, by at most ``MAX_FLOW_DEPARTURE`` times its mean leave-one-out
error (past that the flow's own error there exceeds the linearization's: on 256 random postures of the 4x-error
planar arm the converged flows were 14x worse on held-out postures than their linearization). Narrowing the
kernels where they did not converge went: it changed no result of the ablation (``benchmarks/studies/ablation.py``) and
made a 4x-error arm 3800x worse than its linearization (a 4x narrower flow on 256 random postures).

The parametric candidate's geometry is re-identified by generalized least squares under the selected
kernels (``hybrid.generalized``) before the cross-validation; the refits on the folds are plain least
squares from that start (the linearized model they score predicts alike after either).

A third candidate, the parametric stage with joint compliance under gravity (``elastic``: its parameters plus
``compliance``, :func:`diffeocal.calibrators.parametric.elastic_stage`), is tried where a gravity model is
available: a spatial robot whose file carries link masses (URDF ``<inertial>``, ``mass``/``com`` in a DH or PoE
file) or a fit given ``gravity``/``payload`` (``--gravity``, ``--payload``); and only where each training split
has twice the equations its parameters need. It is scored by the same rule as the other two and kept only where
its score is the lowest (ties go to the geometric stage). Elsewhere nothing is added: an elastic fit costs a
gravity model's Jacobians per iteration, and a robot without masses would need the lumped products, too many
parameters to try unasked. Elasticity is a large error on real arms that a kernel correction learns poorly from
hundreds of postures in many joints (issue 19); the gravity torques give it in closed form.

A fourth candidate, link bending on top (``lateral``: the elastic candidate's parameters plus ``lateral``, one
lateral compliance per joint, ``--params ...,compliance,lateral``), is fitted only where the elastic candidate's
score beat the geometric one's (bending is tried on an arm whose joint compliance helped; elsewhere it costs
nothing), it has a mass model (the lumped stage has no bending), and each training split has twice the equations
its parameters need. It is scored by the same rule as the others and kept where its score is the lowest; ties go
to the elastic stage before it (``PREFERENCE``). A blocked check on top of leave-one-out (the stages
re-identified without each held-out cluster) was tried and dropped: on three simulated 4-joint arms (rigid, joint
compliance only, bending) leave-one-out favoured the lateral candidate each time and was right each time on
held-out postures, by 15-20% where the arm does not bend (the four terms absorb what the geometric selection
leaves), while the blocked folds rejected it twice. ``choice_["lateral"]`` says whether it was tried, why not,
and whether it was kept.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import jax.numpy as jnp
import numpy as np

from diffeocal.calibrators.base import Calibrator, progress_of
from diffeocal.calibrators.checks import flag, number
from diffeocal.calibrators.diffeo import KERNEL_OPTIONS, DiffeoCalibrator
from diffeocal.calibrators.ik import joint_limits
from diffeocal.calibrators.hybrid import (ParametricThenDiffeo, ParametricThenDiffeoLinear, generalized_stage,
                                         kriging_uncertainty, nonlinear_from)
from diffeocal.calibrators.linear import DiffeoLinearCalibrator, linear_loo
from diffeocal.calibrators.parametric import (ELASTIC, LATERAL, ParametricCalibrator, elastic_stage,
                                              parameterization, wants_elastic)
from diffeocal.core.cbd import is_spatial, nominal_jit as _nominal
from diffeocal.core.linear import cross_gram_jit as _cross_gram
from diffeocal.io.modelfile import write_model
from diffeocal.resources import relieve_mappings
from diffeocal.robots.gravity import has_masses

WORKSPACE_SAMPLES = 2000  # postures within the joint limits on which the coverage is measured
COVERAGE_QUANTILE = 0.95
# Uniformly spread measurements give a ratio near 1 in any dimension (the distance from a random posture to the
# nearest measurement is distributed like that from a measurement to its nearest other one); a grid gives less.
# Half the planar workspace without measurements gives 3.35, 256 random postures 1.20, an 8x8 grid 0.61
# (benchmarks/studies/auto_choice.py).
MAX_COVERAGE_RATIO = 1.5
# The flows are kept only if, between the measurements, they depart from their linearization by at most this
# multiple of its mean leave-one-out error. The linearization's error there is about that leave-one-out error e_L,
# so a flow departing by D has an error of at least D - e_L: past 2 e_L it cannot be the better model (triangle
# inequality; no constant fitted to a benchmark).
MAX_FLOW_DEPARTURE = 2.0
# Options of the parametric stage that belong to its elastic stage only (ParametricCalibrator refuses them
# without 'compliance' in params); given to auto without it, they go to the elastic candidate.
ELASTIC_OPTIONS = ("gravity", "payload", "elastic_mode", "deflection_steps")
# Exact ties of the cross-validation go to the earlier candidate: the parametric stage (the larger prior value on
# small data sets), then the nominal model, then the elastic stage, then the elastic stage with link bending (more
# parameters each: kept only where they help).
PREFERENCE = ("parametric", "nominal", "elastic", "lateral")
WHERE = {"parametric": "after the parametric stage", "nominal": "on the nominal model",
         "elastic": "after the parametric stage with joint compliance",
         "lateral": "after the parametric stage with joint compliance and link bending"}
EXTRA = ("elastic", "lateral")  # the candidates added where they apply: one that fails leaves out only itself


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


def _nearest_ratio(z: np.ndarray, z_box: np.ndarray, quantile: float) -> float:
    from scipy.spatial import cKDTree

    tree = cKDTree(z)
    d_data = tree.query(z, k=2)[0][:, 1]
    d_box = tree.query(z_box)[0]
    return float(np.quantile(d_box, quantile) / max(np.quantile(d_data, quantile), 1e-300))


def coverage_ratio(revolute: Sequence[bool], q: np.ndarray, q_box: np.ndarray,
                   quantile: float = COVERAGE_QUANTILE) -> float:
    """How far postures of the workspace ``q_box: (M, d)`` are from the measurements ``q: (N, d)``, relative to
    how far the measurements are from each other: the ``quantile`` of the distance from each sample to its
    nearest measurement over that from each measurement to its nearest other one, in the embedding of
    :func:`joint_embedding`; the largest of this ratio for all the joints together and for each joint alone
    (its distinct values: a grid repeats them), since in many dimensions every posture is far from the
    others and a joint range without measurements shows only in that joint. About 1 for measurements spread
    uniformly over the workspace, below 1 for a grid, well above 1 where a region has no measurements."""
    q, q_box = np.asarray(q, dtype=np.float64), np.asarray(q_box, dtype=np.float64)
    ratios = [_nearest_ratio(joint_embedding(revolute, q), joint_embedding(revolute, q_box), quantile)]
    for j, rev in enumerate(revolute):
        qj = np.unique(q[:, j])
        if qj.size < 2:
            continue
        span = float(np.ptp(q[:, j])) or 1.0  # the prismatic embedding's scale, the same for both sets
        emb = (lambda v: np.stack([np.cos(v), np.sin(v)], axis=1)) if rev else (lambda v: (2.0 * v / span)[:, None])
        ratios.append(_nearest_ratio(emb(qj), emb(q_box[:, j]), quantile))
    return max(ratios)


def between_measurements(revolute: Sequence[bool], q: np.ndarray) -> np.ndarray:
    """The midpoint ``(N, d)`` between each measurement and its nearest other one (in the embedding of
    :func:`joint_embedding`; revolute joints the short way round): where leave-one-out tests a model."""
    from scipy.spatial import cKDTree

    q = np.asarray(q, dtype=np.float64)
    nn = cKDTree(joint_embedding(revolute, q)).query(joint_embedding(revolute, q), k=2)[1][:, 1]
    step = q[nn] - q
    rev = np.asarray(revolute, dtype=bool)
    step[:, rev] = np.angle(np.exp(1j * step[:, rev]))
    return q + 0.5 * step


def flow_departure(lin, nl, q: np.ndarray) -> float:
    """Mean distance ``|k1_flow - k1_lin|`` (task tangent coordinates: metres, orientation scaled) at
    :func:`between_measurements` of ``q``, between the flow model ``nl`` and its linearization ``lin``."""
    mid = between_measurements(lin.robot.revolute, q)
    za, zb = (jnp.asarray(m._to_points(m.predict(mid))) for m in (nl, lin))
    return float(np.mean(np.linalg.norm(np.asarray(lin.task_space.minus(za, zb)), axis=1)))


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
    """``auto``: ``diffeo`` or ``parametric+diffeo`` (with joint compliance too, where the robot has a gravity
    model, and link bending on top where the joint compliance helped), whichever linearized model has the lower held-out error (leave-one-out where the measurements cover
    the joint limits, else blocked cross-validation; module docstring); falls back to the linearized model of
    the chosen pipeline when the flows do not converge, converge only with momenta grown past
    ``DiffeoCalibrator.max_momentum_growth``, or depart from the linearization by more than
    ``MAX_FLOW_DEPARTURE`` times its leave-one-out error.

    Parameters
    ----------
    robot : the nominal model.
    params, parametric : the parametric stage's selection and options (as for ``parametric+diffeo``). Without
        ``compliance`` in ``params``, the elastic options ``gravity``, ``payload`` and ``elastic_mode`` in
        ``parametric`` go to the elastic candidate (and make one be tried on a robot without link masses).
    folds : number of spatial clusters of the blocked cross-validation (4: each held-out block is a
        quarter of the data, far enough from the rest to test extrapolation).
    nonlinear : fit the nonlinear model on the chosen first stage (else stop at its linearization).
    **options : options of the diffeo stage; ``auto`` (hyperparameters by leave-one-out) defaults to True.

    Attributes after ``fit``: ``chosen_`` (the fitted estimator of the chosen pipeline, a
    ``DiffeoCalibrator``, ``DiffeoLinearCalibrator`` or their ``parametric+`` hybrids), ``choice_``
    (what was chosen and why: the cross-validation errors of each candidate, the nonlinear outcome; under
    ``"elastic"`` whether the elastic candidate was tried, its parameters and mode, or why not; under ``"lateral"``
    the same for link bending, with ``kept``),
    ``candidates_`` (base -> the fitted linearized pipeline of each candidate: ``parametric``, ``elastic``,
    ``nominal``, ``lateral``; ``nominal`` alone where the measurements give fewer equations than the parametric stage's
    default parameters, ``choice_["reason"]`` saying so).
    A saved model is the chosen pipeline's own model file (the choice in its report).
    """

    method = "auto"
    supports_pose = True  # both candidates do; the task options go to both stages
    def __init__(self, robot, params: Sequence[str] | None = None, *, parametric: dict | None = None,
                 folds: int = 4, nonlinear: bool = True, **options):
        self.robot = robot
        self.params = params
        self.parametric = dict(parametric or {})
        self.folds = number("folds", folds, low=2, inclusive=True, integer=True)
        self.nonlinear = flag("nonlinear", nonlinear)
        self.options = {"auto": True, **options}
        # The task space (positions or full poses) is the data's, so every stage shares it.
        self.task = self.options.get("task", self.parametric.get("task", "position"))
        self.orientation_scale = number("orientation_scale (m/rad)", self.options.get(
            "orientation_scale", self.parametric.get("orientation_scale", 0.1)))
        if self.task != "position":
            for stage in (self.parametric, self.options):
                stage.setdefault("task", self.task)
                stage.setdefault("orientation_scale", self.orientation_scale)
        DiffeoCalibrator(robot, **self.options)  # checks every option now, not after a long first stage
        # The geometric candidate's options; the elastic ones, where params does not ask for the stage itself,
        # are the elastic candidate's.
        self._geometric = dict(self.parametric)
        self.elastic_options = ({} if wants_elastic(params) else
                                {k: self._geometric.pop(k) for k in ELASTIC_OPTIONS if k in self._geometric})
        try:
            parameterization(robot)
            self.has_parametric = True
        except NotImplementedError:
            self.has_parametric = False
        self.elastic_plan = self._elastic_plan()
        self.lateral_plan = self._lateral_plan()
        if self.elastic_options and "params" not in self.elastic_plan:
            raise ValueError(f"{', '.join(self.elastic_options)} set auto's elastic candidate, which "
                             f"{self.elastic_plan['skipped']}")

    def get_config(self) -> dict:
        if getattr(self, "fitted_", False):
            return self.chosen_.get_config()
        opts = {k: v for k, v in self.options.items() if k not in ("callback", "progress")}
        return {"params": self.params, "parametric": self.parametric, "folds": self.folds,
                "nonlinear": self.nonlinear, **opts}

    # --- fitting ----------------------------------------------------------------------------
    def _stage1(self, base: str = "parametric") -> ParametricCalibrator:
        """The (unfitted) parametric stage of candidate ``base`` (``parametric``, ``elastic`` or ``lateral``)."""
        if base in EXTRA:
            return ParametricCalibrator(self.robot, self._plan(base)["params"], **self._geometric,
                                        **self.elastic_options)
        return ParametricCalibrator(self.robot, self.params, **self._geometric)

    def _plan(self, base: str) -> dict:
        return self.elastic_plan if base == "elastic" else self.lateral_plan

    def _elastic_plan(self) -> dict:
        """Whether the elastic candidate applies to this robot and these options: ``{"params", "mode",
        "n_params"}`` (its selection: the parametric candidate's plus ``compliance``; the mode; the count of
        elastic coefficients), else ``{"skipped": why}``. The data's size is judged in ``fit``."""
        if not self.has_parametric:
            return {"skipped": "needs a robot with a parameterization"}
        if wants_elastic(self.params):
            return {"skipped": "is not needed: the parametric candidate has the elastic stage (compliance in params)"}
        if not is_spatial(self.robot):
            return {"skipped": f"needs a spatial robot (a DH or URDF chain), not {type(self.robot).__name__}"}
        if elastic_stage(self.robot, self.task) is None:
            return {"skipped": f"needs a DH or URDF chain, not {type(self.robot).__name__}"}
        if not (has_masses(self.robot) or self.elastic_options):
            return {"skipped": "needs a gravity model: the robot has no link masses (URDF <inertial>, mass and com "
                               "in a DH or PoE file) and no gravity or payload was given"}
        params = [*(["default"] if self.params is None else self.params), ELASTIC]
        stage = ParametricCalibrator(self.robot, params, **self._geometric, **self.elastic_options)
        n_el = sum(lab.startswith(ELASTIC) for lab in stage.selected)
        return {"params": params, "mode": stage.model0.mode, "n_params": int(n_el),
                "n_stage_params": int(stage.mask.sum())}

    def _lateral_plan(self) -> dict:
        """Whether the lateral candidate (the elastic candidate's selection plus ``lateral``: link bending) applies:
        ``{"params", "n_params", "n_stage_params"}``, else ``{"skipped": why}``. It needs the elastic candidate and a
        mass model; the data's size is judged in ``fit``, and it is fitted only where the elastic candidate's
        cross-validation beat the geometric one's (``_try_lateral``)."""
        plan = self.elastic_plan
        if "params" not in plan:
            return {"skipped": f"needs the elastic candidate, which {plan['skipped']}"}
        if plan["mode"] != "masses":
            return {"skipped": "needs a mass model (link masses or a payload): the lumped elastic stage has no link "
                               "bending"}
        params = [*plan["params"], LATERAL]
        try:
            stage = ParametricCalibrator(self.robot, params, **self._geometric, **self.elastic_options)
        except ValueError as exc:
            return {"skipped": f"does not apply ({exc})"}
        n_lat = sum(lab.startswith(LATERAL + "[") for lab in stage.selected)
        return {"params": params, "n_params": int(n_lat), "n_stage_params": int(stage.mask.sum())}

    def fit(self, q, y) -> "AutoCalibrator":
        t0 = time.perf_counter()
        q = self._check_q(q)
        y = self._check_y(y, rows=q.shape[0])
        self._check_units(q, y)
        lin_opts = {k: v for k, v in self.options.items() if k != "callback"}
        say = progress_of(self.options)
        elastic = self._elastic_for(q.shape[0], y.shape[1])
        lateral = self._elastic_for(q.shape[0], y.shape[1], "lateral")
        too_few = self._too_few_for_parametric(q, y)
        use_parametric = self.has_parametric and too_few is None
        tried = [b for b, on in (("parametric", use_parametric), ("elastic", "params" in elastic),
                                 ("nominal", True)) if on]

        def step(base: str, what: str) -> None:
            relieve_mappings()  # candidate after candidate in one process: clear of the kernel's mapping limit
            say(f"candidate {tried.index(base) + 1} of {len(tried)}: {what}" if len(tried) > 1 else what)

        cands = {}  # base -> (parametric stage or None, linearized model)
        if use_parametric:
            step("parametric", "the parametric stage, then the linearized model on it")
        elif too_few:
            say(too_few)
        par = self._stage1().fit(q, y) if use_parametric else None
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
        if "params" in elastic:
            step("elastic", "the parametric stage with joint compliance under gravity, then the linearized model "
                            "on it")
            try:
                # The same judgement of the outliers as the other candidates (nominal_opts), so that the
                # cross-validation compares models, not weightings.
                el, el_lin = generalized_stage(self._stage1("elastic").fit(q, y), q, y, nominal_opts)
                cands["elastic"] = (el, el_lin)
                elastic["non_estimable"] = list(el.report_["elastic"]["non_estimable"])
            except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
                # A failed extra candidate leaves the comparison of the other two as it was.
                elastic["error"] = f"{type(exc).__name__}: {exc}"
        step("nominal", "the linearized model on the nominal model")
        cands["nominal"] = (None, DiffeoLinearCalibrator(self.robot, **nominal_opts).fit(q, y))

        def try_lateral(scores: dict, scored_by: str) -> dict:
            """The lateral candidate ``{"lateral": (stage, lin)}``, fitted only where the elastic candidate's score
            beat the geometric one's (else ``{}``, ``lateral["skipped"]`` saying why): link bending is tried on top of
            the joint compliance that helped, never on an arm where the compliance did not."""
            if "params" not in lateral:
                return {}
            e, g = scores.get("elastic", float("inf")), scores.get("parametric", float("inf"))
            if not (np.isfinite(e) and e < g):
                why = ("the elastic candidate failed" if "elastic" not in cands or not np.isfinite(e) else
                       f"the elastic candidate's {scored_by} error ({e:.2e} m) is not below the geometric one's "
                       f"({g:.2e} m)")
                lateral.clear()
                lateral["skipped"] = f"is not tried: {why}"
                return {}
            tried.append("lateral")
            step("lateral", "the parametric stage with joint compliance and link bending under gravity, then the "
                            "linearized model on it")
            try:
                la, la_lin = generalized_stage(self._stage1("lateral").fit(q, y), q, y, nominal_opts)
            except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
                lateral["error"] = f"{type(exc).__name__}: {exc}"
                return {}
            lateral["non_estimable"] = list(la.report_["elastic"]["non_estimable"])
            return {"lateral": (la, la_lin)}

        choice = {"candidates": list(cands), "folds": self.folds, "elastic": elastic, "lateral": lateral}
        if len(cands) == 1:
            base = "nominal"
            choice["reason"] = (f"{too_few}: the kernel stage on the nominal model" if too_few else
                                "the robot has no parameterization: the nonlinear fit on the nominal model")
        else:
            base, why = self._cross_validate(q, y, cands, choice, more=try_lateral)
            choice["reason"] = why
            choice["candidates"] = list(cands)
        if "params" in lateral and "lateral" not in cands and "error" not in lateral:
            lateral.clear()
            lateral["skipped"] = ("is not tried: it needs a cross-validation in which the elastic candidate beats the "
                                  "geometric one, and there was none")
        par, lin = cands[base]
        choice["base"] = base
        second = lin
        if self.nonlinear:
            say(f"the flows on the {base} model")
            nl = nonlinear_from(lin, q, y, {"continuation": 0, **self.options})
            record, why_not = self._judge_flows(lin, nl, q, y, choice.get("loo_mean_error", {}).get(base))
            choice["nonlinear"] = record
            if why_not:
                choice["reason"] += f"; {why_not}: the model is its linearization"
            else:
                second = nl
        if par is not None:  # universal kriging's amplitude for the pipeline kept
            kriging_uncertainty(par, second, q, y)
        self.candidates_ = {b: self._pipeline(b, p, m) for b, (p, m) in cands.items()}
        self.chosen_ = self._pipeline(base, par, second)
        choice["method"] = self.chosen_.method
        self.choice_ = choice
        self.fit_seconds_ = time.perf_counter() - t0
        self.fitted_ = True
        return self

    @staticmethod
    def _judge_flows(lin, nl, q, y, loo: float | None) -> tuple[dict, str | None]:
        """Whether the flows ``nl`` replace their linearization ``lin``: converged, momenta within
        ``max_momentum_growth`` of the linearization's, and departing from it between the measurements by at
        most ``MAX_FLOW_DEPARTURE`` times its mean leave-one-out error ``loo`` (computed if not given).
        Returns the record for ``choice_["nonlinear"]`` and the reason they were not kept (None if kept)."""
        rep = nl.report_
        record = {"converged": bool(rep.converged), "message": rep.message, "kept": False}
        if not rep.converged:
            return record, f"the nonlinear fit did not converge ({rep.message})"
        if not nl._acceptable(rep):
            return record, f"the flows converged only with momenta {rep.momentum_growth:.3g}x their linearization's"
        if loo is None:
            loo = float(np.mean(np.linalg.norm(linear_loo(lin, lin.robot, q, lin._to_points(y))[0], axis=1)))
        departure = flow_departure(lin, nl, q)
        record.update(departure=departure, linear_loo_mean_error=loo)
        if departure > MAX_FLOW_DEPARTURE * loo:
            return record, (f"the flows converged but depart from their linearization by {departure:.2e} m between "
                            f"the measurements, over {MAX_FLOW_DEPARTURE:g}x its mean leave-one-out error "
                            f"({loo:.2e} m)")
        record["kept"] = True
        return record, None

    def _too_few_for_parametric(self, q, y) -> str | None:
        """Why the measurements cannot identify the parametric candidate (fewer equations than its default
        parameters), or None: then the kernel stage on the nominal model is the only candidate, where the
        parametric stage alone would refuse the data (five postures of a 4-joint DH arm: 15 equations for 25
        parameters). Parameters the user chose, and measurements in another frame than the nominal model's (which
        kernels alone fit poorly: 26 mm where the frames alone fit five postures exactly), are refused instead."""
        if not self.has_parametric:
            return None
        stage = self._stage1()
        n = q.shape[0]
        n_eq, n_par = n * stage.tangent_dim, int(stage.mask.sum())
        if n_eq >= n_par:
            return None
        need = -(-n_par // stage.tangent_dim)
        short = f"{n} measurements give {n_eq} equations for the parametric stage's {n_par} parameters"
        if self.params is not None:
            raise ValueError(f"{short} (params {self.params!r}): measure at least {need} configurations or identify "
                             f"fewer parameters")
        from diffeocal.calibrators.frames import other_frame_evidence

        evidence = other_frame_evidence(self.robot, q, y)
        if evidence:
            raise ValueError(f"{short}, and the measurements look like they are in another frame ({evidence}), which "
                             f"the kernel stage alone fits poorly: measure at least {need} configurations, or fit the "
                             f"frames first (method rigid+diffeo-linear)")
        return f"the parametric stage is left out ({short}; {need} would do)"

    def _elastic_for(self, n: int, m: int, base: str = "elastic") -> dict:
        """``elastic_plan`` (``lateral_plan`` for ``base="lateral"``) for ``n`` measurements of ``m`` coordinates:
        skipped where a training split of the blocked folds would have fewer than twice the equations the stage's
        parameters need (the rule that keeps the parametric stage by default in ``_cross_validate``)."""
        plan = dict(self._plan(base))
        if "params" not in plan:
            return plan
        k = self.folds
        n_train = n - int(np.ceil(n / k))
        if n < 2 * k or n_train * m < 2 * plan["n_stage_params"]:
            return {"skipped": f"needs more measurements: {n} give a training split {n_train * m} equations for "
                               f"{plan['n_stage_params']} parameters (at least twice as many needed)"}
        return plan

    def _cross_validate(self, q, y, cands, choice, more=None) -> tuple[str, str]:
        """Leave-one-out (covered joint limits) or blocked cross-validation of each candidate's linearized model;
        returns (base, reason). ``more(scores, scored_by) -> {base: (stage, lin)}``: candidates to add once the
        others are scored (the lateral one, on the elastic one's score); they are scored alike and ``cands`` gets
        them."""
        n = q.shape[0]
        n_par = int(self._stage1().mask.sum())
        k = self.folds
        # Each training split must still identify the parameters with room to spare (2x the
        # equations); with fewer points the parametric stage is kept, as its prior value is largest there.
        n_train = n - int(np.ceil(n / k))  # a training split, roughly
        if n < 2 * k or n_train * y.shape[1] < 2 * n_par:
            return "parametric", (f"too few measurements ({n}) for {k}-fold blocked cross-validation: "
                                  "the parametric first stage by default")
        progress_of(self.options)(f"cross-validation of the {len(cands)} candidates")
        try:
            labels = spatial_folds(joint_embedding(self.robot.revolute, q), k)
        except ValueError as e:
            return "parametric", f"no blocked cross-validation ({e}): the parametric first stage by default"
        ratio = coverage_ratio(self.robot.revolute, q, workspace_sample(self.robot, q))
        covered = ratio <= MAX_COVERAGE_RATIO
        scored_by = "leave-one-out" if covered else "blocked cross-validation"
        loo_e, blocked_e = {}, {}  # base -> held-out errors (N,) by leave-one-out, by the blocked folds

        def failed(base, exc):
            choice.setdefault("errors", {})[base] = f"{type(exc).__name__}: {exc}"
            return np.full(n, np.inf)

        def by_loo(base, par, lin):
            try:
                loo_e[base] = np.linalg.norm(linear_loo(lin, self.robot if par is None else par.robot_, q,
                                                        lin._to_points(y))[0], axis=1)
            except (ValueError, np.linalg.LinAlgError) as exc:
                loo_e[base] = failed(base, exc)

        def by_folds(base, par, lin):
            # The parametric stage is refitted on the training folds, from the user's measurements; the
            # held-out fold gets weight zero rather than being cut out, so every refit has one shape, and
            # each starts from the fit on all the data.
            stage = None if par is None else (
                lambda train: self._stage1(base).fit(
                    q, y, sample_weight=train.astype(float), settle=False,  # (its predictions alone count)
                    init=getattr(par, "least_squares_", par).delta_).robot_)  # (a least-squares fit, as the fold's)
            w = None if getattr(lin, "loss", "squared") == "squared" else lin.weights_
            try:
                blocked_e[base] = cv_linear(self.robot, lin.deformation, lin.hyperparameters["sigma"], q,
                                            lin._to_points(y), labels, stage, weights=w)
            except (ValueError, np.linalg.LinAlgError) as exc:
                blocked_e[base] = failed(base, exc)

        def held_out(base, par, lin):
            by_loo(base, par, lin)
            if not covered:  # only the score that decides is computed
                by_folds(base, par, lin)

        def mean(errors: dict) -> dict:
            # One set of measurements scored for every candidate: those any of them left out as outliers do not
            # count (their held-out errors are their own), so that flagging more cannot win by itself.
            scored = np.ones(n)
            for _, lin in cands.values():
                if lin.robust_.loss != "squared":
                    scored[lin.outliers_] = 0.0
            # (a failed candidate's errors are inf: 0 * inf would be NaN where the row does not count)
            return {b: float(np.sum(np.where(scored > 0, e, 0.0)) / np.sum(scored)) for b, e in errors.items()}

        for base, (par, lin) in cands.items():
            held_out(base, par, lin)
        if more is not None:
            added = more(mean(loo_e if covered else blocked_e), scored_by)
            for base, (par, lin) in added.items():
                cands[base] = (par, lin)
                progress_of(self.options)(f"cross-validation of the {base} candidate")
                held_out(base, par, lin)
        loo, blocked = mean(loo_e), mean(blocked_e)
        scores = loo if covered else blocked
        choice["coverage_ratio"] = ratio
        choice["scored_by"] = scored_by
        choice["loo_mean_error"] = loo
        if blocked:
            choice["cv_mean_error"] = blocked
        choice["fold_sizes"] = np.bincount(labels).tolist()
        # An extra candidate that failed: the comparison of the others stands without it.
        scores = {b: v for b, v in scores.items() if b not in EXTRA or np.isfinite(v)}
        if "lateral" in cands:  # kept below only where it wins
            choice["lateral"]["kept"] = False
        if not all(np.isfinite(v) for v in scores.values()):
            # A comparison with one side missing says nothing; keep the stage that helps small data sets most.
            return "parametric", ("cross-validation failed for a candidate: the parametric first stage "
                                  "by default")
        rank = lambda b: (scores[b], PREFERENCE.index(b))  # noqa: E731
        base = min(scores, key=rank)
        if "lateral" in cands:
            choice["lateral"]["kept"] = base == "lateral"
        others = " and ".join(f"{scores[b]:.2e} m {WHERE[b]}" for b in scores if b != base)
        how = ("the measurements cover the joint limits (coverage ratio {:.2f}): leave-one-out".format(ratio) if covered
               else "the measurements leave part of the joint limits uncovered (coverage ratio {:.2f}): {}-fold "
                    "spatially blocked cross-validation".format(ratio, k))
        return base, (f"{how} of the linearized model, mean held-out error {scores[base]:.2e} m {WHERE[base]} "
                      f"against {others}")

    def _pipeline(self, base: str, par, second) -> Calibrator:
        """The pipeline of candidate ``base`` as the estimator of its own method (so that it saves as one)."""
        if par is None:
            return second
        cls = ParametricThenDiffeo if type(second) is DiffeoCalibrator else ParametricThenDiffeoLinear
        # (auto selected the kernels: they are second_'s, and a refit selects them again)
        opts = {k: v for k, v in second.get_config().items() if not (second.auto and k in KERNEL_OPTIONS)}
        if base in EXTRA:
            params, parametric = self._plan(base)["params"], {**self._geometric, **self.elastic_options}
        else:
            params, parametric = self.params, self._geometric
        est = cls(self.robot, params, parametric=parametric, **opts)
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

    def undetermined_motion(self, q, frame: str = "base") -> np.ndarray:
        self._check_fitted()
        return self.chosen_.undetermined_motion(q, frame)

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

    def _tangent_covariance(self, q, frame: str = "sensor") -> np.ndarray:
        return self.chosen_._tangent_covariance(q, frame)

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
