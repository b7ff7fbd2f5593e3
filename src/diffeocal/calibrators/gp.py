"""Gaussian-process residual calibration: ``k1(q) = k0(q) + mean of a GP fitted to y - k0(q)``.

Features ``phi(q) = (cos q_r, sin q_r, q_p)`` (revolute joints on the circle, prismatic on the line),
kernel ``c * exp(-1/2 sum_j ((phi_j - phi'_j) / l_j)^2) + s * delta`` (ConstantKernel * ARD RBF +
WhiteKernel), one GP with that kernel shared by the ``m`` standardized output columns, hyperparameters
``(c, l, s)`` maximizing the log marginal likelihood (scikit-learn, seeded restarts). With standardized
residuals ``(r - mu) / sd`` and ``alpha = (K + (s + jitter) I)^-1 R``, the prediction is
``k1(q) = k0(q) + mu + sd * k(phi(q), Phi) alpha``. Only ``Phi``, ``alpha``, ``mu``, ``sd`` and the
hyperparameters are kept; prediction and its Jacobian are JAX (no scikit-learn object is stored).
"""

from __future__ import annotations

import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from diffeocal.calibrators.base import Calibrator
from diffeocal.calibrators.checks import number, vector
from diffeocal.core.uncertainty import REFERENCE_PERCENTILE
from diffeocal.resources import check_fit_memory
from diffeocal.robots.markers import n_points
from diffeocal.core.errors import error_norms


def features(revolute: tuple[bool, ...], q):
    """``phi(q) = (cos q_r, sin q_r, q_p)`` for ``q: (..., n)``: periodic in the revolute joints."""
    rev = [i for i, r in enumerate(revolute) if r]
    pri = [i for i, r in enumerate(revolute) if not r]
    parts = [jnp.cos(q[..., rev]), jnp.sin(q[..., rev])] if rev else []
    if pri:
        parts.append(q[..., pri])
    return jnp.concatenate(parts, axis=-1)


def _mean_one(robot, state, q):
    """GP-corrected position for one configuration ``q: (n,)``."""
    z = (features(robot.revolute, q)[None, :] - state["X"]) / state["length_scale"]
    k = state["constant"] * jnp.exp(-0.5 * jnp.sum(z * z, axis=1))
    return robot.fk(q) + state["y_mean"] + state["y_std"] * (k @ state["alpha"])


_predict = jax.jit(lambda robot, state, q: jax.vmap(lambda x: _mean_one(robot, state, x))(q))
_jacobian = jax.jit(lambda robot, state, q: jax.vmap(jax.jacfwd(lambda x: _mean_one(robot, state, x)))(q))

def _rbf(state, A, B):
    z = (A[:, None, :] - B[None, :, :]) / state["length_scale"]
    return state["constant"] * jnp.exp(-0.5 * jnp.sum(z * z, axis=-1))


@jax.jit
def _gp_factor(state, jitter):
    """The lower Cholesky factor of ``K(X, X) + (s + jitter) I``, the matrix ``alpha`` solved with."""
    X = state["X"]
    return jnp.linalg.cholesky(_rbf(state, X, X) + (state["noise_level"] + jitter) * jnp.eye(X.shape[0]))


@jax.jit
def _gp_variance(robot, state, L, q):
    """The latent GP's posterior variance ``c - k^T (K + (s + jitter) I)^-1 k`` (standardized units): (M,)."""
    k = _rbf(state, features(robot.revolute, q), state["X"])
    v = jax.scipy.linalg.solve_triangular(L, k.T, lower=True)
    return jnp.maximum(state["constant"] - jnp.sum(v * v, axis=0), 0.0)


_STATE = ("X", "alpha", "y_mean", "y_std", "length_scale", "constant", "noise_level")


class GPResidualCalibrator(Calibrator):
    """GP regression of the nominal model's residual ``y - k0(q)``.

    Parameters
    ----------
    robot : nominal model ``k0``.
    n_restarts : extra marginal-likelihood optimizations from random starts (``random_state`` seeds them).
    constant_bounds, length_scale_bounds, noise_bounds : hyperparameter bounds, in standardized units
        (features are in [-1, 1] for revolute joints; the noise level is a variance relative to the
        residual's variance, so its low bound lets the GP interpolate noise-free data).
    jitter : added to the kernel diagonal for the Cholesky factorization (scikit-learn's ``alpha``).

    Attributes after ``fit``: ``kernel_`` (the fitted kernel, as text), ``log_marginal_likelihood_``,
    ``noise_std_`` (the fitted white noise, metres per output), ``fit_seconds_``.
    """

    method = "gp"

    def __init__(self, robot, *, n_restarts: int = 2, random_state: int = 0,
                 constant_bounds: tuple[float, float] = (1e-3, 1e3),
                 length_scale_bounds: tuple[float, float] = (1e-2, 1e3),
                 noise_bounds: tuple[float, float] = (1e-15, 1.0), jitter: float = 1e-12):
        self.robot = robot
        self.n_restarts = number("n_restarts", n_restarts, inclusive=True, integer=True)
        self.random_state = number("random_state", random_state, low=None, integer=True)
        for name, bounds in (("constant_bounds", constant_bounds), ("length_scale_bounds", length_scale_bounds),
                             ("noise_bounds", noise_bounds)):
            b = tuple(vector(name, bounds))
            if len(b) != 2 or not (0 < b[0] < b[1]):
                raise ValueError(f"{name} must be (low, high) with 0 < low < high, got {bounds!r:.80}")
            setattr(self, name, b)
        self.jitter = number("jitter", jitter, inclusive=True)

    def get_config(self) -> dict:
        return {"n_restarts": self.n_restarts, "random_state": self.random_state,
                "constant_bounds": list(self.constant_bounds), "length_scale_bounds": list(self.length_scale_bounds),
                "noise_bounds": list(self.noise_bounds), "jitter": self.jitter}

    def _kernel(self, d: int):
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

        return (ConstantKernel(1.0, self.constant_bounds) * RBF(np.ones(d), self.length_scale_bounds)
                + WhiteKernel(1e-4, self.noise_bounds))

    def fit(self, q, y) -> "GPResidualCalibrator":
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.gaussian_process import GaussianProcessRegressor

        t0 = time.perf_counter()
        q = self._check_q(q)
        y = self._check_y(y, rows=q.shape[0])
        self._check_units(q, y)
        if q.shape[0] < 2:
            raise ValueError("a GP residual needs at least 2 measurements")
        check_fit_memory("gp", q.shape[0], y.shape[1])
        X = np.asarray(features(self.robot.revolute, jnp.asarray(q)))
        r = y - np.asarray(jax.vmap(self.robot.fk)(jnp.asarray(q)))
        # Standardize here rather than with normalize_y, so the saved mean/std are ours, not
        # scikit-learn's private attributes.
        mu = r.mean(axis=0)
        sd = r.std(axis=0)
        sd = np.where(sd > 0, sd, 1.0)
        gpr = GaussianProcessRegressor(self._kernel(X.shape[1]), alpha=self.jitter, normalize_y=False,
                                       n_restarts_optimizer=self.n_restarts, random_state=self.random_state)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConvergenceWarning)
            gpr.fit(X, (r - mu) / sd)
        kern = gpr.kernel_
        rbf_part, white = kern.k1, kern.k2
        self._set_state({
            "X": X, "alpha": np.asarray(gpr.alpha_, dtype=np.float64).reshape(X.shape[0], -1),
            "y_mean": mu, "y_std": sd,
            "length_scale": np.broadcast_to(np.asarray(rbf_part.k2.length_scale, dtype=float), (X.shape[1],)).copy(),
            "constant": np.asarray(rbf_part.k1.constant_value, dtype=float),
            "noise_level": np.asarray(white.noise_level, dtype=float),
        })
        self.kernel_ = str(kern)
        self.log_marginal_likelihood_ = float(gpr.log_marginal_likelihood_value_)
        self.fit_seconds_ = time.perf_counter() - t0
        err = error_norms(self.predict(q), y, n_points(self.robot))
        n_warn = sum(issubclass(w.category, ConvergenceWarning) for w in caught)
        self.report_ = {"kernel": self.kernel_, "log_marginal_likelihood": self.log_marginal_likelihood_,
                        "noise_std": self.noise_std_.tolist(), "optimizer_warnings": int(n_warn),
                        "train_rms": float(np.sqrt(np.mean(err**2))), "train_max": float(err.max()),
                        "fit_seconds": self.fit_seconds_}
        return self

    def _set_state(self, arrays: dict):
        self.state_ = {k: jnp.asarray(np.asarray(arrays[k], dtype=np.float64)) for k in _STATE}
        self.noise_std_ = np.sqrt(float(arrays["noise_level"])) * np.asarray(arrays["y_std"])
        self.fitted_ = True

    def report_dict(self) -> dict:
        return dict(getattr(self, "report_", {}))

    def _state(self) -> dict:
        return {k: np.asarray(v) for k, v in self.state_.items()}

    @classmethod
    def _restore(cls, robot, config, report, arrays):
        est = cls(robot, **{k: (tuple(v) if isinstance(v, list) else v) for k, v in config.items()})
        missing = [k for k in _STATE if k not in arrays]
        if missing:
            raise ValueError(f"GP model arrays missing: {', '.join(missing)}")
        X, alpha = arrays["X"], arrays["alpha"]
        d = np.asarray(features(robot.revolute, jnp.zeros((1, robot.n_joints)))).shape[1]
        shapes_ok = (X.ndim == 2 and X.shape[1] == d and alpha.shape == (X.shape[0], robot.dim)
                     and arrays["y_mean"].shape == (robot.dim,) and arrays["y_std"].shape == (robot.dim,)
                     and arrays["length_scale"].shape == (d,))
        if not shapes_ok:
            raise ValueError(f"GP arrays X {X.shape}, alpha {alpha.shape} do not match the robot "
                             f"({robot.n_joints} joints, {d} features, {robot.dim}-D positions)")
        est._set_state(arrays)
        est.report_ = dict(report)
        est.kernel_ = report.get("kernel")
        est.log_marginal_likelihood_ = report.get("log_marginal_likelihood")
        return est

    def predict(self, q, return_std: bool = False) -> np.ndarray:
        """``k0(q) + mu + sd * k(phi(q), Phi) alpha``: (M, m); with ``return_std``, also ``predict_std(q)``."""
        self._check_fitted()
        y = np.asarray(_predict(self.robot, self.state_, jnp.asarray(self._check_q(q))))
        return self._mean_std(y, q, return_std)

    # --- predictive uncertainty: the GP's own posterior (docs/method.md section 15) -------------------
    def _factor(self):
        if getattr(self, "_unc_factor", None) is None:
            self._unc_factor = _gp_factor(self.state_, self.jitter)
        return self._unc_factor

    def _loo(self) -> tuple[float, float]:
        """``(scale, reference)``: the amplitude factor that makes the leave-one-out residuals standard, and the
        95th percentile of the leave-one-out position stds (metres).

        With ``A = K + (s + jitter) I`` and ``B_i = (A^-1)_ii``, the leave-one-out residual of output ``a`` at
        measurement ``i`` is ``alpha_ia / B_i`` with predictive variance ``1 / B_i`` (standardized units), so
        ``scale = mean_ia alpha_ia^2 / B_i``. The marginal likelihood's own amplitude ``c`` is kept in the
        kernel's shape but rescaled by it, as for the induced kernel (``core.uncertainty.loo_amplitude``): on
        the planar arm with 1e-4 m noise the GP's own posterior std was 50x its actual error."""
        if getattr(self, "_unc_loo", None) is None:
            Linv = np.linalg.inv(np.asarray(self._factor()))
            B = np.sum(Linv**2, axis=0)
            alpha = np.asarray(self.state_["alpha"])
            scale = float(np.mean(alpha**2 / B[:, None]))
            loo = 1.0 / B - (float(self.state_["noise_level"]) + self.jitter)
            sd2 = float(np.sum(np.asarray(self.state_["y_std"]) ** 2))
            self._unc_loo = (scale, float(np.percentile(np.sqrt(np.maximum(loo, 0.0) * sd2 * scale), REFERENCE_PERCENTILE)))
        return self._unc_loo

    def _tangent_covariance(self, q, frame: str = "sensor") -> np.ndarray:
        """``scale sd_a^2 (c - k^T (K + s I)^-1 k)`` on the diagonal: one GP, shared by the standardized
        outputs, its amplitude rescaled by the leave-one-out residuals (:meth:`_loo`)."""
        var = np.asarray(_gp_variance(self.robot, self.state_, self._factor(), jnp.asarray(q)))
        sd2 = np.asarray(self.state_["y_std"]) ** 2
        return self._loo()[0] * var[:, None, None] * np.diag(sd2)[None]

    def _noise_variance(self):
        return self._loo()[0] * (float(self.state_["noise_level"]) + self.jitter) * np.asarray(self.state_["y_std"]) ** 2

    def _reference_std(self) -> float:
        return self._loo()[1]

    def jacobian(self, q) -> np.ndarray:
        """Its derivative in ``q`` by forward-mode autodiff: (M, m, n)."""
        self._check_fitted()
        return np.asarray(_jacobian(self.robot, self.state_, jnp.asarray(self._check_q(q))))
