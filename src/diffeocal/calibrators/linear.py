"""The linearized Calibration by Diffeomorphisms (first-order, "affine" CbD) as a method of its own.

``k1(x) = k0(x) + sum_j [K_W(k0 x, k0 x_j) P_j + J0(x) K_V(x, x_j) J0(x_j)^T P_j]`` with
``P = (G + sigma^2 I)^-1 (y - k0(x))``: kernel ridge regression with the induced kernel, closed form,
the same kernels, hyperparameters and model file as ``diffeo``. It is the first Newton step of the
nonlinear fit, and the model that leave-one-out selection scores.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from diffeocal.calibrators.base import Calibrator
from diffeocal.calibrators.diffeo import DiffeoCalibrator
from diffeocal.core.cbd import nominal_jit
from diffeocal.core.hyper import loo_from_factor
from diffeocal.core.linear import induced_gram_jit, linear_predict, ridge_cholesky
from diffeocal.core.robust import (EXCLUDED, MOST_OFF, OUTLIER_FLOOR, RobustWeights, breaks_down, judged,
                                   median_scale, outlier_threshold)
from diffeocal.core.uncertainty import REFERENCE_PERCENTILE, rounded_blocks
from diffeocal.methods import check_control_points, control_point_count, default_control_points
from diffeocal.robots.markers import n_points


_predict = jax.jit(linear_predict)
def _tangent_jacobian(k0, d, x, P, q):
    def point(p):
        z = linear_predict(k0, d, x, P, p[None])[0]
        return z, z

    Jz, z = jax.vmap(jax.jacfwd(point, has_aux=True))(q)  # one pass gives the points and their Jacobian
    return jax.vmap(d.task.tangent)(z, Jz)


_jacobian = jax.jit(_tangent_jacobian)
_minus = jax.jit(lambda d, a, b: d.task.minus(a, b))


def linear_loo(lin: "DiffeoLinearCalibrator", robot, q, z) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact leave-one-out residuals ``e: (N, m)`` of ``lin``'s linearized model (its kernels, sigma and robust
    weights ``w``) on the nominal model ``robot`` for the task points ``z``, with ``w: (N,)`` and the lower
    Cholesky factor of ``C = G + sigma^2 W^-1`` there (``G`` the induced Gram of ``q``)."""
    d = lin.deformation
    qj = jnp.asarray(q)
    r = d.task.minus(jnp.asarray(z), nominal_jit(robot, qj, d.task)[0])
    w = np.ones(r.shape[0]) if lin.robust_.loss == "squared" else np.asarray(lin.weights_, dtype=np.float64)
    s2 = np.repeat(float(lin.hyperparameters["sigma"]) ** 2 / w, r.shape[1])
    L = ridge_cholesky(induced_gram_jit(robot, d, qj), s2)
    return np.asarray(loo_from_factor(jnp.asarray(L), r)), w, L


def selection_count(count: int, n: int, dim: int, m: int) -> int:
    """Control points of the k-fold selection of a ``count``-point fit to ``n`` measurements: the default count
    for the at most ``core.sparse.MAX_KFOLD_POINTS`` measurements that it scores (``count`` if fewer). More
    would cost ``(M m)^3`` per evaluation to resolve detail that so few measurements do not show; the final
    fit over all ``n`` then uses all ``count``."""
    from diffeocal.core.sparse import MAX_KFOLD_POINTS

    return int(min(count, default_control_points(min(n, MAX_KFOLD_POINTS), dim, m)))


class DiffeoLinearCalibrator(DiffeoCalibrator):
    """First-order CbD: closed form, no geodesic shooting. Same parameters as ``DiffeoCalibrator``
    (``integrator`` and ``steps`` serve only the check that wider kernels keep the geodesic near its
    linearization, ``DiffeoCalibrator._select``; ``flow`` is kept for the model file); ``auto=True``
    selects widths, gamma and sigma by leave-one-out, which is exact for this model.

    ``control_points``: ``"auto"`` (the default, as on the command line: dense up to ``methods.DENSE_LIMIT``
    measurements, the default count of control points above), ``"dense"`` (one momentum per measurement at any
    size), or a number ``M``: the momenta live on ``M`` control points chosen by k-means among
    the measurements, fitted by the chunked least squares of :mod:`diffeocal.core.sparse` (memory
    ``O(M^2)``, time ``O(N M^2)``), hyperparameters by 5-fold cross-validation (started from the dense
    leave-one-out choice on a subset). A control-point fit flags outliers by every measurement's exact
    leave-one-out residual and, with ``loss="auto"``, leaves them out; ``"huber"`` and ``"cauchy"`` reweight
    them (a pass over the data per round); its predictive standard deviations are those of
    :mod:`diffeocal.core.sparse`'s posterior."""

    method = "diffeo-linear"

    OPTIONS_OF = DiffeoCalibrator

    def __init__(self, robot, *, control_points="auto", **options):
        self.control_points = control_points
        super().__init__(robot, **options)

    def _validate(self):
        super()._validate()
        check_control_points(self.control_points)

    def get_config(self) -> dict:
        cp = self.control_points
        return {**super().get_config(), "control_points": cp if isinstance(cp, str) else int(cp)}

    def fit(self, q, y, *, robust=None) -> "DiffeoLinearCalibrator":
        """``P = (G + sigma^2 W^-1)^-1 (y - k0)`` for ``q: (N, d)``, ``y: (N, m)``; ``robust``: the data term's
        weights judged elsewhere, used as they are. With control points: :meth:`_fit_control_points`."""
        t0 = time.perf_counter()
        count = control_point_count(self.control_points, self._check_q(q).shape[0], self.robot.n_joints,
                                    self.tangent_dim)
        self.fit_size_ = None
        if count is not None:
            return self._fit_control_points(q, y, count, robust, t0)
        q, y = self._prepare(q, y, robust)
        d, qj = self.deformation, jnp.asarray(q)
        w = np.ones(q.shape[0]) if self.robust_.loss == "squared" else np.asarray(self.weights_, dtype=np.float64)
        # One Gram and one factor for the momenta, the training residual and the uncertainty (each a compiled
        # function of its own would cost seconds to compile on a 7-axis arm).
        G = np.asarray(induced_gram_jit(self.robot, d, qj))
        try:
            L = ridge_cholesky(G, self._noise_rows(w))
        except np.linalg.LinAlgError:
            raise FloatingPointError("the induced Gram G + sigma^2 I is not positive definite: increase sigma") from None
        y0 = nominal_jit(self.robot, qj, d.task)[0]
        r = np.asarray(d.task.minus(jnp.asarray(y), y0))
        P = scipy.linalg.cho_solve((L, True), r.reshape(-1))
        self._set_state(qj, jnp.asarray(P.reshape(r.shape)))
        self._fit_uncertainty(q, y, factor=L)
        self.fitted_ = True
        fitted = d.task.retract(y0, jnp.asarray((G @ P).reshape(r.shape)))
        err = np.linalg.norm(np.asarray(_minus(d, fitted, jnp.asarray(y)))[:, :self._error_dims], axis=1) / np.sqrt(
            n_points(self.robot))
        self.report_ = None
        self.train_rms_ = float(np.sqrt(np.mean(err[w > EXCLUDED] ** 2)))  # of the measurements in the fit
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    def _set_state(self, x, P):
        self.x_, self.P_ = x, P

    def _state(self) -> dict:
        extra = {} if getattr(self, "fit_size_", None) is None else {"control_point_fit": np.array([self.fit_size_])}
        return {"x": np.asarray(self.x_), "P": np.asarray(self.P_), **self._uncertainty_state(), **extra}

    # --- control points (core.sparse) -------------------------------------------------------------
    LET_BACK_ROUNDS = 3  # of the outlier exclusion: each a rank update of the sums, no pass over the data
    # Chunk of measurements per kernel block (B m x M m entries).
    chunk: int = 256

    @property
    def sparse_(self) -> bool:
        """Whether the fitted model's momenta sit on control points (``x_`` are then the control points)."""
        return getattr(self, "fit_size_", None) is not None

    def _fit_control_points(self, q, y, count: int, robust, t0) -> "DiffeoLinearCalibrator":
        """The control-point model: ``count`` control points by k-means among ``q``
        (:func:`~diffeocal.core.sparse.choose_control_points`), with ``auto`` the hyperparameters by leave-one-out
        on at most ``MAX_SELECTION_POINTS`` measurements then 5-fold cross-validation of this model
        (:func:`~diffeocal.core.sparse.select_kfold`), and ``P`` by the chunked normal equations. Then every
        measurement's exact leave-one-out residual (:func:`~diffeocal.core.sparse.loo_residuals`) flags outliers
        as densely (``core.robust.flag``'s rule); with ``loss="auto"`` the flagged ones are left out, the
        kernels selected again without them, the model refitted, and those that the model of the others no
        longer flags let back in. ``robust`` (judged elsewhere: a refit on a re-identified geometry) gives the
        weights as they are."""
        from diffeocal.core import sparse
        from diffeocal.resources import check_control_point_memory, describe_estimate

        q = self._check_q(q)
        y = self._to_points(self._check_y(y, rows=q.shape[0]))
        self._check_units(q, y)
        n, m = q.shape[0], self.tangent_dim
        n_sel = selection_count(count, n, self.robot.n_joints, m)
        need, seconds = check_control_point_memory(n, m, count, chunk=self.chunk, select=bool(self.auto),
                                                   selection_count=n_sel)
        self._say(f"{count} control points for {n} measurements: {describe_estimate(need, seconds)}")
        self.hyperparameters_ = None
        c = jnp.asarray(q[sparse.choose_control_points(q, count, self.robot.revolute, seed=0)])
        c_sel = c if n_sel == count else jnp.asarray(q[sparse.choose_control_points(q, n_sel, self.robot.revolute,
                                                                                      seed=0)])
        start = None
        if self.auto:
            self._say("leave-one-out selection of the kernels on a subset, then 5-fold cross-validation with "
                      f"{n_sel} control points")
            # The dense selection's start, its relaxed width floor without the geodesic check (this model has no
            # flow): the wider kernels were the dense model's choice on the 6-axis arm (N = 1000: 674 um held out
            # with them; the control points at the default floor 882 um, docs/results/scale.md).
            start = self._select(q, y, check_defect=False)
            self._select_control_points(q, y, c_sel, start, start.selection.hyperparameters, None)
        given = robust is not None and np.shape(robust.weights) == (n,)
        w = np.array(robust.weights, dtype=np.float64) if given else np.ones(n)
        r, fit = self._solve_control_points(q, y, c, w)
        e, v = sparse.loo_residuals(self.robot, self.deformation, c, fit.P, fit.factor, q, r, w,
                                    progress=self._quarters("leave-one-out check"))
        rw = self._flags(e, v, w, scale=robust.scale if given else None)
        if self.loss in ("huber", "cauchy") and not given:
            r, fit, e, v, rw = self._irls_control_points(q, y, c, c_sel, start, r, fit, e, v, w)
            w = rw.weights
        elif self.loss == "auto" and rw.outliers and not given:
            out = np.asarray(rw.outliers)
            w[out] = EXCLUDED
            again = ", kernels selected again without them" if self.auto else ""
            self._say(f"{out.size} measurement(s) flagged by their leave-one-out residuals (over "
                      f"{rw.threshold * rw.scale:.3g} m): left out of the fit{again}")
            if self.auto:
                self._select_control_points(q, y, c_sel, start, self.hyperparameters, w)
                r, fit = self._solve_control_points(q, y, c, w)
            else:
                fit = sparse.reweighted(self.robot, self.deformation, c, fit, q[out], r[out], w[out] - 1.0)
            # Kept out only while the model of the others still flags it (a gross error pulls its neighbours'
            # leave-one-out residuals over the threshold too); those let back in are added to the sums.
            for _ in range(self.LET_BACK_ROUNDS):
                e[out], v[out] = sparse.loo_residuals(self.robot, self.deformation, c, fit.P, fit.factor, q[out],
                                                      r[out], w[out])
                rw = self._flags(e, v, w, scale=rw.scale)
                back = np.setdiff1d(out, rw.outliers)
                if back.size == 0:
                    break
                w[back] = 1.0
                fit = sparse.reweighted(self.robot, self.deformation, c, fit, q[back], r[back],
                                        np.full(back.size, 1.0 - EXCLUDED))
                out = np.setdiff1d(out, back)
            rw = self._flags(e, v, w, scale=rw.scale)
            self._say(f"{len(rw.outliers)} measurement(s) left out: their predictions from the others are off too")
        if self.noise is not None and self.loss != "squared" and not given and breaks_down(len(rw.outliers), n):
            # As core.robust.irls: a robust fit that would leave out or down-weight most of the data (a noise level
            # below the data's: every row left out, a NaN training error) judges nothing.
            w = np.ones(n)
            r, fit = self._solve_control_points(q, y, c, w)
            e, v = sparse.loo_residuals(self.robot, self.deformation, c, fit.P, fit.factor, q, r, w)
            rw = dataclasses.replace(self._flags(e, v, w), loss=rw.loss, outliers=[], iterations=0, unjudged=MOST_OFF)
        P, Lh, quad = fit.P, fit.factor, fit.quad
        self.robust_, self.weights_, self.outliers_ = rw, rw.weights, list(rw.outliers)
        self._set_state(c, P)
        self.fit_size_ = n
        self._fit_sparse_uncertainty(q, r, Lh, quad, w)
        self.fitted_ = True
        self.report_ = None
        res = _minus(self.deformation, jnp.asarray(sparse.predict(self.robot, self.deformation, c, P, q)), y)
        err2 = np.sum(np.asarray(res)[:, :self._error_dims] ** 2, axis=1) / n_points(self.robot)  # (points: their RMS)
        self.train_rms_ = float(np.sqrt(np.mean(err2[w > EXCLUDED])))
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    IRLS_ROUNDS = 8  # passes of the robust weights with control points (each a pass over the data)
    IRLS_TOL = 0.02  # largest change of a weight that ends them

    def _irls_control_points(self, q, y, c, c_sel, start, r, fit, e, v, w):
        """Huber or Cauchy weights with control points: ``core.robust.irls``'s fixed point ``w = w(u(w))`` on
        every measurement's exact leave-one-out residual, one pass over the data per round (the normal equations
        and the leave-one-out residuals); Cauchy from the Huber fixed point (convex: unique). With ``auto`` the
        kernels are selected again under the weights, and the weights iterated once more from there.
        Returns ``(r, fit, e, v, RobustWeights)``."""
        from diffeocal.core import robust, sparse

        def rounds(loss, w, r, fit, e, v):
            k = robust.default_constant(loss, robust.point_dimension(e.shape[1], n_points(self.robot)))
            for i in range(1, self.IRLS_ROUNDS + 1):
                rw = self._flags(e, v, w)
                w_new = np.maximum(robust.weights(rw.residuals, loss, k), 1e-10)
                delta = float(np.max(np.abs(w_new - w)))
                w = w_new
                r, fit = self._solve_control_points(q, y, c, w)
                e, v = sparse.loo_residuals(self.robot, self.deformation, c, fit.P, fit.factor, q, r, w)
                self._say(f"{loss} weights, round {i}: largest change {delta:.3g}, {int(np.sum(w < 0.5))} "
                          "measurement(s) below half weight")
                if delta < self.IRLS_TOL:
                    break
            rw = self._flags(e, v, w)
            return w, r, fit, e, v, dataclasses.replace(rw, loss=loss, constant=k, weights=w, iterations=i,
                                                        converged=delta < self.IRLS_TOL)

        w = np.array(w, dtype=np.float64)
        for loss in (("huber", "cauchy") if self.loss == "cauchy" else ("huber",)):
            w, r, fit, e, v, rw = rounds(loss, w, r, fit, e, v)
        if self.auto:
            self._say(f"the kernels selected again under the {self.loss} weights")
            self._select_control_points(q, y, c_sel, start, self.hyperparameters, w)
            r, fit = self._solve_control_points(q, y, c, w)
            e, v = sparse.loo_residuals(self.robot, self.deformation, c, fit.P, fit.factor, q, r, w)
            w, r, fit, e, v, rw = rounds(self.loss, w, r, fit, e, v)
        return r, fit, e, v, rw

    def summary(self):
        """As :meth:`DiffeoCalibrator.summary`; with control points, the measurements left out or flagged."""
        from diffeocal.calibrators.diffeo import _saved_summary

        s = super().summary()
        rw = getattr(self, "robust_", None)
        if isinstance(getattr(self, "saved_report_", None), dict):  # read from its file: its report's record
            rw = _saved_summary(self.saved_report_)[1]
        if (not self.sparse_ or rw is None or not rw.outliers or rw.loss in ("huber", "cauchy")
                or s.robust == ("unjudged", ())):
            return s
        left = bool(np.all(np.asarray(rw.weights)[rw.outliers] <= EXCLUDED))
        return dataclasses.replace(s, robust=("left out" if left else "flagged", tuple(rw.outliers)))

    def _select_control_points(self, q, y, c_sel, start, from_hyper: dict, w) -> None:
        """:func:`~diffeocal.core.sparse.select_kfold` from ``from_hyper`` in ``start``'s search box, with the
        data term's weights ``w`` (None: all 1), adopted."""
        from diffeocal.core import sparse

        sel = sparse.select_kfold(self.robot, q, y, c_sel, from_hyper, start.limits, weights=w,
                                  per_joint=start.selection.per_joint, task=self.task_space, chunk=self.chunk,
                                  progress=self._say)
        self._adopt(dataclasses.replace(start, selection=sel))

    def _quarters(self, what: str):
        """A ``progress(done, total)`` that says ``what: done of total chunks`` at each quarter (8 chunks or more)."""
        def progress(done: int, total: int) -> None:
            if total >= 8 and done in {round(total * k / 4) for k in (1, 2, 3)}:
                self._say(f"{what}: {done} of {total} chunks")

        return progress

    def _solve_control_points(self, q, y, c, w):
        """``(r, fit)``: the residuals of ``k0`` and :func:`~diffeocal.core.sparse.control_point_fit` with the
        weights ``w`` at the current hyperparameters."""
        from diffeocal.core import sparse

        d, n = self.deformation, q.shape[0]
        r = sparse.residuals(self.robot, d.task, q, y)
        xs, rs, ws, mask, _ = sparse.chunked(q, min(self.chunk, n), r, w)
        self._say(f"normal equations of the {c.shape[0]} control points over {n} measurements ({xs.shape[0]} "
                  "chunks)")
        fit = sparse.control_point_fit(self.robot, d, c, jnp.asarray(xs), jnp.asarray(rs), jnp.asarray(ws * mask),
                                       float(self.hyperparameters["sigma"]) ** 2,
                                       progress=self._quarters("normal equations"))
        if not bool(jnp.all(jnp.isfinite(fit.P))):
            raise FloatingPointError("the control points' normal matrix is not positive definite: increase sigma")
        return r, fit

    def _flags(self, e: np.ndarray, v: np.ndarray, w: np.ndarray, scale: float | None = None) -> RobustWeights:
        """The leave-one-out residuals ``e`` (inflation ``v``) judged as ``core.robust.irls`` judges them with the
        squared loss: ``u = |e| / (s sqrt v)``, ``s`` the known ``noise``, ``scale``, or the median estimate over
        the measurements in the fit (``w``), flagged above the Bonferroni threshold and ``OUTLIER_FLOOR`` (a
        measurement left out by its prediction's residual from the others); several measured points by their
        RMS (``core.robust.judged``)."""
        z, errors, m = judged(e, v, n_points(self.robot))
        inside = w > EXCLUDED
        s = (float(self.noise) if self.noise is not None else scale if scale is not None
             else median_scale(z[inside], m))
        u = z / max(s, 1e-300)
        thr = outlier_threshold(m, e.shape[0])
        flags = (u > thr) & (errors > OUTLIER_FLOOR)
        return RobustWeights("squared", float("inf"), s, w, u, [int(i) for i in np.flatnonzero(flags)], thr, 1, True,
                             v, errors)

    def _fit_sparse_uncertainty(self, q, r, Lh: np.ndarray, quad: float, w: np.ndarray) -> None:
        """``uncertainty_`` of the control-point model (``core.sparse``'s DTC posterior): the amplitude ``s^2`` from
        the exact leave-one-out residuals (``core.sparse.loo_blocks``) of at most
        ``core.sparse.MAX_UNCERTAINTY_POINTS`` of the measurements in the fit (evenly spread), as
        ``core.uncertainty.loo_amplitude`` does densely, and the 95th percentile of their leave-one-out position
        stds (the reference of the extrapolation rule); the maximum-likelihood amplitude from the fit's
        ``r^T C^-1 r`` over all of them."""
        from diffeocal.core import sparse

        inside = np.flatnonzero(w > EXCLUDED)  # the measurements in the fit
        n, m = inside.size, r.shape[1]
        keep = inside[np.unique(np.linspace(0, n - 1, min(n, sparse.MAX_UNCERTAINTY_POINTS)).round().astype(int))]
        self._unc_factors = Lh, np.asarray(sparse.nystrom_factor(self.robot, self.deformation, self.x_))
        if not (np.all(np.isfinite(Lh)) and np.all(np.isfinite(self._unc_factors[1]))):
            self.uncertainty_, self._unc_factors = None, None
            return
        self._say(f"predictive uncertainty: leave-one-out residuals of {keep.size} measurements")
        nys, D, corr = sparse.posterior_blocks(self.robot, self.deformation, self.x_, self.P_, *self._unc_factors,
                                               q[keep])
        s2 = float(self.hyperparameters["sigma"]) ** 2
        e, C = sparse.loo_blocks(nys, D, r[keep] - corr, w[keep], s2)
        amp = float(np.mean(np.einsum("ja,ja->j", e, np.linalg.solve(C, e[..., None])[..., 0])) / m)
        k = self.robot.dim
        model = np.trace(C[:, :k, :k], axis1=1, axis2=2) - k * s2
        ref = float(np.percentile(np.sqrt(np.maximum(model, 0.0)), REFERENCE_PERCENTILE))
        self.uncertainty_ = {"amplitude": amp, "amplitude_ml": quad / (n * m),
                             "reference_std": float(np.sqrt(amp)) * ref, "weights": None, "factor": Lh}

    def _sparse_factors(self) -> tuple[np.ndarray, np.ndarray]:
        """The factors of ``H`` (stored) and ``G_cc`` (recomputed from the control points), cached."""
        from diffeocal.core import sparse

        if getattr(self, "_unc_factors", None) is None:
            self._unc_factors = (self._uncertainty()["factor"],
                                 np.asarray(sparse.nystrom_factor(self.robot, self.deformation, self.x_)))
        return self._unc_factors

    def _tangent_covariance(self, q, frame: str = "sensor") -> np.ndarray:
        if not self.sparse_:
            return super()._tangent_covariance(q, frame)
        from diffeocal.core import sparse

        u = self._uncertainty()
        nys, D, _ = sparse.posterior_blocks(self.robot, self.deformation, self.x_, self.P_, *self._sparse_factors(),
                                            self._check_q(q))
        return rounded_blocks(u["amplitude"] * (nys + float(self.hyperparameters["sigma"]) ** 2 * D))

    def _joint_covariance(self, q) -> np.ndarray:
        """``(M m, M m)``: the control-point model's posterior covariance across the postures ``q`` (tangent
        coordinates, :func:`diffeocal.core.sparse.joint_posterior` times the amplitude)."""
        from diffeocal.core import sparse

        s2 = float(self.hyperparameters["sigma"]) ** 2
        return self._uncertainty()["amplitude"] * sparse.joint_posterior(
            self.robot, self.deformation, self.x_, *self._sparse_factors(), s2, self._check_q(q))

    def _uncertainty_state(self) -> dict:
        u = getattr(self, "uncertainty_", None)
        if not self.sparse_ or u is None:
            return super()._uncertainty_state()
        Lh = u["factor"]
        # The factor's lower triangle, packed: half of the (M m)^2 doubles (36 MB at the default cap M m = 3000).
        return {"uncertainty": np.array([u["amplitude"], u["amplitude_ml"], u["reference_std"]]),
                "uncertainty_factor": Lh[np.tril_indices(Lh.shape[0])]}

    def _restore_uncertainty(self, arrays: dict) -> None:
        packed = arrays.get("uncertainty_factor")
        if packed is None:
            return super()._restore_uncertainty(arrays)
        u = arrays.get("uncertainty")
        mm = self.x_.shape[0] * self.tangent_dim
        if u is None or u.shape != (3,) or packed.shape != (mm * (mm + 1) // 2,) or u[0] <= 0:
            raise ValueError(f"arrays uncertainty and uncertainty_factor {packed.shape} do not match the model "
                             f"({self.x_.shape[0]} control points: a packed {mm} x {mm} triangle and a positive "
                             "amplitude)")
        Lh = np.zeros((mm, mm))
        Lh[np.tril_indices(mm)] = packed
        if np.any(np.diag(Lh) <= 0):
            raise ValueError("array uncertainty_factor is not a Cholesky factor (its diagonal must be positive)")
        self.uncertainty_ = {"amplitude": float(u[0]), "amplitude_ml": float(u[1]), "reference_std": float(u[2]),
                             "weights": None, "factor": Lh}
        self._unc_factors = None

    @classmethod
    def _restore(cls, robot, config, report, arrays):
        est = DiffeoCalibrator._restore.__func__(cls, robot, config, report, arrays)
        fit = arrays.get("control_point_fit")
        est.fit_size_ = None if fit is None else int(fit.reshape(-1)[0])
        return est

    def _train_x(self) -> np.ndarray:
        return np.asarray(self.x_)

    def report_dict(self) -> dict:
        d = super().report_dict()
        if hasattr(self, "train_rms_"):
            d["train_rms"] = self.train_rms_
        if self.sparse_:
            d["control_points"] = {"count": int(self.x_.shape[0]), "measurements": int(self.fit_size_)}
        return d

    def predict(self, q, return_std: bool = False) -> np.ndarray:
        """``k0(q) + G(q, x) P``; with ``return_std``, also ``predict_std(q)`` (its posterior)."""
        self._check_fitted()
        q_ = self._check_q(q)
        if self.sparse_:  # in chunks: G(q, c) of all q at once would be N x M
            from diffeocal.core.sparse import predict

            z = predict(self.robot, self.deformation, self.x_, self.P_, q_)
            return self._mean_std(self._from_points(jnp.asarray(z)), q, return_std)
        y = self._from_points(_predict(self.robot, self.deformation, self.x_, self.P_, jnp.asarray(q_)))
        return self._mean_std(y, q, return_std)

    def jacobian(self, q) -> np.ndarray:
        self._check_fitted()
        if self.sparse_:
            from diffeocal.core.sparse import predict

            return self._tangent_jacobian(predict(self.robot, self.deformation, self.x_, self.P_, self._check_q(q),
                                                  jacobian=True))
        return self._tangent_jacobian(_jacobian(self.robot, self.deformation, self.x_, self.P_,
                                                jnp.asarray(self._check_q(q))))

    def _no_flows(self, *_, **__):
        raise NotImplementedError("the linearized model has no flows chi, psi (and so no exact inverse); "
                                  "use --method diffeo for them (ik works: damped least squares on k1)")

    chi = psi = jacobian_chi = jacobian_psi = inverse_consistency = _no_flows
    ik = Calibrator.ik  # no flows to invert: damped least squares on k1 itself
