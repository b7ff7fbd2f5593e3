"""The linearized Calibration by Diffeomorphisms (first-order, "affine" CbD) as a method of its own.

``k1(x) = k0(x) + sum_j [K_W(k0 x, k0 x_j) P_j + J0(x) K_V(x, x_j) J0(x_j)^T P_j]`` with
``P = (G + sigma^2 I)^-1 (y - k0(x))``: kernel ridge regression with the induced kernel, closed form,
the same kernels, hyperparameters and model file as ``diffeo``. It is the first Newton step of the
nonlinear fit, and the model that leave-one-out selection scores.
"""

from __future__ import annotations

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


class DiffeoLinearCalibrator(DiffeoCalibrator):
    """First-order CbD: closed form, no geodesic shooting. Same parameters as ``DiffeoCalibrator``
    (``integrator`` and ``steps`` serve only the check that wider kernels keep the geodesic near its
    linearization, ``DiffeoCalibrator._select``; ``flow`` is kept for the model file); ``auto=True``
    selects widths, gamma and sigma by leave-one-out, which is exact for this model."""

    method = "diffeo-linear"

    def fit(self, q, y, *, robust=None) -> "DiffeoLinearCalibrator":
        """``P = (G + sigma^2 W^-1)^-1 (y - k0)`` for ``q: (N, d)``, ``y: (N, m)``; ``robust``: the data term's
        weights judged elsewhere, used as they are."""
        t0 = time.perf_counter()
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
        err = np.linalg.norm(np.asarray(_minus(d, fitted, jnp.asarray(y))), axis=1)
        self.report_ = None
        self.train_rms_ = float(np.sqrt(np.mean(err**2)))
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    def _set_state(self, x, P):
        self.x_, self.P_ = x, P

    def _state(self) -> dict:
        return {"x": np.asarray(self.x_), "P": np.asarray(self.P_), **self._uncertainty_state()}

    def _train_x(self) -> np.ndarray:
        return np.asarray(self.x_)

    def report_dict(self) -> dict:
        d = super().report_dict()
        if hasattr(self, "train_rms_"):
            d["train_rms"] = self.train_rms_
        return d

    def predict(self, q, return_std: bool = False) -> np.ndarray:
        """``k0(q) + G(q, x) P``; with ``return_std``, also ``predict_std(q)`` (its posterior)."""
        self._check_fitted()
        y = self._from_points(_predict(self.robot, self.deformation, self.x_, self.P_, jnp.asarray(self._check_q(q))))
        return self._mean_std(y, q, return_std)

    def jacobian(self, q) -> np.ndarray:
        self._check_fitted()
        return self._tangent_jacobian(_jacobian(self.robot, self.deformation, self.x_, self.P_,
                                                jnp.asarray(self._check_q(q))))

    def _no_flows(self, *_, **__):
        raise NotImplementedError("the linearized model has no flows chi, psi (and so no exact inverse); "
                                  "use --method diffeo for them (ik works: damped least squares on k1)")

    chi = psi = jacobian_chi = jacobian_psi = inverse_consistency = _no_flows
    ik = Calibrator.ik  # no flows to invert: damped least squares on k1 itself
