"""Calibration by Diffeomorphisms as an estimator: ``k1 = psi o k0 o chi``, flows of kernel fields fitted by
shooting (stationary by default, or geodesic)."""

from __future__ import annotations

import dataclasses
import inspect
import time
import warnings
from dataclasses import dataclass
from typing import Callable, ClassVar, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from diffeocal.calibrators.base import Calibrator
from diffeocal.core.uncertainty import REFERENCE_PERCENTILE
from diffeocal.calibrators.outliers import robust_fit_weights
from diffeocal.core.cbd import FLOWS, CalibratedKinematics, Deformation
from diffeocal.core.fit import FitReport, fit_momenta, linearization_defect
from diffeocal.core.hyper import (MAX_SELECTION_POINTS, Selection, at_width_floor, default_limits, describe_limits,
                                  estimate_noise, relaxed_limits, select_hyperparameters)
from diffeocal.core.kernels import GaussianKernel, TorusKernel
from diffeocal.core.robust import MOST_OFF, RobustWeights, breaks_down, check_loss
from diffeocal.calibrators.checks import choice, flag, number
from diffeocal.core.shooting import TABLEAUS
from diffeocal.resources import check_fit_memory
from diffeocal.robots.markers import n_points

# Compiled once per shape; models are pytrees, so a new model with the same shapes reuses them.
_build = jax.jit(CalibratedKinematics.build)
_k1 = jax.jit(lambda m, q: m(q))
_dk1 = jax.jit(lambda m, q: m.jacobian(q))
_chi = jax.jit(lambda m, q: m.chi(q))
_chi_inv = jax.jit(lambda m, q: m.chi_inv(q))
_psi = jax.jit(lambda m, y: m.psi(y))
_psi_inv = jax.jit(lambda m, y: m.psi_inv(y))
_dchi = jax.jit(lambda m, q: m.jacobian_chi(q))
_dpsi = jax.jit(lambda m, y: m.jacobian_psi(y))


def _same(a: dict, b: dict) -> bool:
    return all(np.allclose(np.asarray(a[k], dtype=float), np.asarray(b[k], dtype=float), rtol=1e-12, atol=0)
               for k in ("joint_width", "task_width", "gamma"))


@jax.jit
def _newton_polish(model: CalibratedKinematics, q, y):
    """Newton steps on ``k1(q) = y`` (square case): remove the integrator's inverse error, which
    wide kernels make larger than RK's local error suggests (quadratic convergence: 6 steps spare)."""
    for _ in range(6):
        r = model.deform.task.minus(model(q), y)
        q = q - jnp.linalg.solve(model.jacobian(q), r[..., None])[..., 0]
    return q


# What auto=True selects from the data (the constructor's values of them are then unused).
KERNEL_OPTIONS = ("joint_width", "task_width", "gamma", "sigma")

# Time steps of the flow (and continuation stages) at most: a mistyped or corrupt value fails with its name
# rather than in the compilation of a loop that long.
MAX_STEPS = 1000


@dataclass(frozen=True)
class _Defaults:
    """The paper's hyperparameters (its section 5), except sigma: see ``DiffeoCalibrator``."""

    joint_width: float = 1.0186
    task_width: float = 1.0270
    gamma: float = 8.0


class DiffeoCalibrator(Calibrator):
    """Fit ``k1 = psi o k0 o chi`` to measurements ``(q_i, y_i)``.

    Parameters
    ----------
    robot : nominal model (``PlanarChain``, ``DHChain``, ...), ``k0``.
    joint_width : von Mises concentration ``b`` of the joint-space kernel (scalar or per joint;
        for a prismatic joint, the squared length scale in m^2). Paper: 1.0186.
    task_width : ``a`` of the task-space kernel ``exp(-|y - y'|^2 / a)``, in m^2. Paper: 1.0270.
    gamma : joint-space kernel weight, how much of the correction goes to chi rather than psi. Paper: 8.
    sigma : data-term scale of the energy (16), in metres: the fit solves
        ``k1(x_i) + sigma^2 P_i = y_i``. The paper's sigma = 100 only made sense for its unconverged
        gradient descent; with a converging solver it would ignore the data, so the default is
        1e-5 (near interpolation, for precise measurements).
    integrator, steps : fixed-step scheme (``rk2``, ``rk4``, ``euler``) and step count T.
    tol, max_iter : Newton-Krylov stopping rule (max residual in metres) and step limit.
    callback : ``callback(iteration, max_residual, step)`` for progress reports of the Newton steps.
    progress : ``progress(message)``, called as each longer phase starts (a leave-one-out selection, the
        flows), so that a long fit says what it is doing.
    continuation : stages of continuation in sigma when Newton-Krylov from the linearization stalls
        (:func:`~diffeocal.core.fit.fit_momenta`); 0: none, the fit then reports that it did not converge.
    loss : data term, ``"squared"``, ``"huber"`` or ``"cauchy"`` (robust: iteratively reweighted,
        ``sigma_i^2 = sigma^2 / w_i``; :mod:`diffeocal.core.robust`), or ``"auto"``: squared unless
        that flags outliers, then Cauchy. Default: ``"auto"`` when ``auto`` (hyperparameters from the
        data), else ``"squared"``.
    noise : known sensor noise per coordinate (metres), the scale of the robust loss and of the
        outlier flags; default: estimated robustly from the leave-one-out residuals.
    flow : ``"stationary"`` (the default: the time-independent field of the initial momenta, whose flow is
        the group exponential; :func:`diffeocal.core.shooting.stationary`) or ``"geodesic"`` (the paper's:
        momenta and control points evolve by Hamilton's equations). Both have the same linearization; the
        stationary flow's momenta do not feed back on themselves, so it converges where the geodesic
        stalls (4x-error RR arm from the nominal model) and costs about half as much
        (``benchmarks/rr_compare.py``, ``rr_large_errors.py``, ``spatial_6axis.py``).

    Attributes after ``fit``: ``model_`` (the :class:`CalibratedKinematics`), ``report_``
    (:class:`FitReport`), ``fit_seconds_``, ``weights_`` (per measurement, 1 for the squared loss),
    ``outliers_`` (indices of the measurements that look like outliers, whatever the loss).
    """

    method = "diffeo"

    def __init__(self, robot, *, joint_width: float | Sequence[float] = _Defaults.joint_width,
                 task_width: float = _Defaults.task_width, gamma: float = _Defaults.gamma, sigma: float = 1e-5,
                 integrator: str = "rk2", steps: int = 5, tol: float | None = None, max_iter: int = 20,
                 auto: bool = False, callback: Callable[[int, float, float], None] | None = None,
                 loss: str | None = None, noise: float | None = None, task: str = "position",
                 orientation_scale: float = 0.1, flow: str = "stationary",
                 progress: Callable[[str], None] | None = None, continuation: int = 8):
        self.robot = robot
        self.continuation = continuation
        self.progress = progress
        self.flow = flow
        self.task = task
        self.orientation_scale = orientation_scale
        self.auto = auto
        # With hyperparameters from the data, "auto" costs nothing on clean data (it flagged no point in any
        # clean study of benchmarks/rr_outliers.py) and saves 12x with 5% outliers; with fixed widths the
        # flags are less reliable (the paper's widths flag singular postures of noise-free grids).
        self.loss = loss if loss is not None else ("auto" if auto else "squared")
        self.noise = noise
        self.joint_width = joint_width
        self.task_width = task_width
        self.gamma = gamma
        self.sigma = sigma
        self.integrator = integrator
        self.steps = steps
        self.tol = tol
        self.max_iter = max_iter
        self.callback = callback
        self._validate()

    def _say(self, message: str) -> None:
        if self.progress is not None:
            self.progress(message)

    def _validate(self):
        choice("integrator", self.integrator, tuple(TABLEAUS))
        choice("flow", self.flow, FLOWS)
        self._check_task()
        self.steps = number("steps", self.steps, low=1, inclusive=True, high=MAX_STEPS, integer=True)
        self.continuation = number("continuation", self.continuation, inclusive=True, high=MAX_STEPS,
                                   integer=True)
        self.max_iter = number("max_iter", self.max_iter, low=1, inclusive=True, integer=True)
        self.tol = number("tol", self.tol, inclusive=True, none=True)
        self.auto = flag("auto", self.auto)
        joint = np.asarray(self.joint_width, dtype=object if isinstance(self.joint_width, (list, tuple)) else None)
        if joint.shape not in ((), (self.robot.n_joints,)):
            raise ValueError(f"joint_width must be one number or one per joint ({self.robot.n_joints}), got shape "
                             f"{joint.shape}")
        for w in joint.ravel():
            number("joint_width", w)
        for name in ("task_width", "gamma", "sigma"):
            number(name, getattr(self, name))
        if self.loss != "auto":
            check_loss(self.loss)
        self.noise = number("noise", self.noise, none=True)
        given = [k for k, v in self._kernel_defaults().items() if not np.all(np.asarray(getattr(self, k)) == v)]
        if self.auto and given:  # (the command line refuses the combination)
            warnings.warn(f"auto=True selects {', '.join(KERNEL_OPTIONS)} from the data: the given {', '.join(given)} "
                          f"{'is' if len(given) == 1 else 'are'} not used (auto=False fits with them)", UserWarning,
                          stacklevel=4)

    @staticmethod
    def _kernel_defaults() -> dict:
        """The constructor's defaults of :data:`KERNEL_OPTIONS` (the paper's widths and gamma, and sigma)."""
        defaults = inspect.signature(DiffeoCalibrator.__init__).parameters
        return {k: np.asarray(defaults[k].default) for k in KERNEL_OPTIONS}

    @property
    def hyperparameters(self) -> dict:
        """The widths, gamma and sigma in use: selected ones after an ``auto`` fit, else the constructor's."""
        return getattr(self, "hyperparameters_", None) or {
            "joint_width": self.joint_width, "task_width": self.task_width, "gamma": self.gamma, "sigma": self.sigma}

    @property
    def deformation(self) -> Deformation:
        return self._deformation(self.hyperparameters)

    def _deformation(self, h: dict) -> Deformation:
        """The kernels, integrator and task space of this estimator with the hyperparameters ``h``."""
        b = jnp.broadcast_to(jnp.asarray(h["joint_width"], dtype=jnp.float64), (self.robot.n_joints,))
        return Deformation(TorusKernel(b, jnp.float64(h["gamma"]), tuple(self.robot.revolute)),
                           GaussianKernel(jnp.float64(h["task_width"])), self.integrator, int(self.steps),
                           self.task_space, self.flow)

    supports_pose = True

    def get_config(self) -> dict:
        h = self.hyperparameters
        jw = np.asarray(h["joint_width"], dtype=float)
        return {"joint_width": jw.tolist(), "task_width": float(h["task_width"]), "gamma": float(h["gamma"]),
                "sigma": float(h["sigma"]), "integrator": self.integrator, "steps": int(self.steps),
                "tol": self.tol, "max_iter": int(self.max_iter), "auto": bool(self.auto), "loss": self.loss,
                "noise": None if self.noise is None else float(self.noise), "task": self.task,
                "orientation_scale": float(self.orientation_scale), "flow": self.flow,
                "continuation": int(self.continuation)}

    # --- fitting ----------------------------------------------------------------------------
    def _prepare(self, q, y, robust: RobustWeights | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Validated data, with the hyperparameters chosen from it when ``auto``, and the weights of the
        data term (``weights_``, ``outliers_``; see ``calibrators.outliers.robust_fit_weights``; ``robust``:
        weights judged elsewhere, used as they are)."""
        q = self._check_q(q)
        y = self._to_points(self._check_y(y, rows=q.shape[0]))
        self._check_units(q, y)
        # before any N x N matrix: XLA aborts the process when an allocation fails
        check_fit_memory(self.method, q.shape[0], self.tangent_dim)
        self.hyperparameters_ = self.kernel_choice_ = None
        self.robust_ = robust_fit_weights(self, q, y, given=robust)
        self.weights_, self.outliers_ = self.robust_.weights, list(self.robust_.outliers)
        if self.robust_.loss != "squared":  # the robust scale: the plain estimate counts the outliers too
            self.noise_ = self.robust_.scale
        return q, y

    def fit(self, q, y, *, robust: RobustWeights | None = None) -> "DiffeoCalibrator":
        """Fit the flows to ``q: (N, d)``, ``y: (N, m)`` at the hyperparameters (selected by leave-one-out
        with ``auto``): Newton-Krylov from the linearization, then ``continuation`` in sigma if it stalls.
        ``robust``: the data term's weights judged elsewhere (a linearization's,
        :class:`~diffeocal.core.robust.RobustWeights`), used as they are."""
        t0 = time.perf_counter()
        q, y = self._prepare(q, y, robust)
        weights = None if self.robust_.loss == "squared" else self.weights_
        P, report = self._momenta(q, y, self.hyperparameters, weights)
        if report.converged and not self._acceptable(report):
            report.message += (f"; momenta {report.momentum_growth:.3g}x their linearization's, over "
                               f"{self.max_momentum_growth:g}x")
        self._set_state(jnp.asarray(q), P)
        self._fit_uncertainty(q, y)
        self.report_: FitReport = report
        self.fit_seconds_ = time.perf_counter() - t0
        self.fitted_ = True
        return self

    def _momenta(self, q, y, h: dict, weights):
        return fit_momenta(self.robot, self._deformation(h), jnp.asarray(q), jnp.asarray(y), h["sigma"], tol=self.tol,
                           max_iter=self.max_iter, callback=self.callback, weights=weights,
                           continuation=int(self.continuation), points=n_points(self.robot),
                           error_dims=self._error_dims)

    # A converged fit whose momenta grew past this many times their linearization's interpolates the data but
    # oscillates between them: 4x-error RR arm, noise-free, stationary flow, leave-one-out's widths but for b2
    # (0.31 selected): growth 91x and 44x (b2 0.31, 0.5) gave 11x and 5.2x the linearization's held-out error,
    # 4.6x (b2 0.8) 1.07x; the paper arm's fits grow 0.66x to 1x (no more than the linearization's momenta).
    # ``auto`` then keeps the linearization.
    max_momentum_growth: ClassVar[float] = 10.0

    def _acceptable(self, rep) -> bool:
        """Converged, with momenta within ``max_momentum_growth`` of their linearization's (NaN: not)."""
        return bool(rep.converged) and bool(rep.momentum_growth <= self.max_momentum_growth)

    # The nonlinear fit keeps its linearization's accuracy while linearization_defect is small; 0.065 was
    # measured where both agree (planar RR, noise 1e-4: 5.2e-5 vs 5.3e-5), 2.5 where the geodesic blew up.
    max_defect: ClassVar[float] = 0.1

    def _select(self, q, y, weights=None, start: "KernelChoice | None" = None,
                check_defect: bool = True) -> "KernelChoice":
        """The kernel widths, gamma and sigma by leave-one-out (see core.hyper; ``weights`` of a robust data term
        weigh the fit and the score), as a record that :meth:`_adopt` makes the model's.

        Without ``start`` the selection runs within ``default_limits``; when a revolute width ends on its floor,
        it is redone with the floor lowered (``relaxed_limits``) and the wider kernels are kept if their
        leave-one-out error is lower and the geodesic stays near its linearization
        (``linearization_defect <= max_defect``; ``check_defect=False``: lower leave-one-out alone, for a model
        without flows). With ``start`` (a robust fit's reweighting) it continues from
        that choice within the limits it settled on.
        """
        revolute = tuple(self.robot.revolute)
        n = min(q.shape[0], MAX_SELECTION_POINTS)
        self._say(f"leave-one-out selection of the kernels on {n} measurements"
                  + ("" if weights is None else " (robust weights)"))

        def run(lim, init, second_start=True):
            return select_hyperparameters(self.robot, jnp.asarray(q), jnp.asarray(y), limits=lim, weights=weights,
                                          init=init, task=self.task_space, second_start=second_start,
                                          progress=self.progress)

        if start is not None:
            return dataclasses.replace(start, selection=run(start.limits, start.selection.hyperparameters))
        points = n_points(self.robot)  # several markers: the task kernel sees all of their coordinates
        limits = default_limits(revolute, q, y[:, :3 * points], points)
        choice = KernelChoice(run(limits, None), limits)
        if not at_width_floor(choice.selection, limits, revolute):
            return choice
        self._say("a joint width is on its floor: selecting again with a lower floor")
        # Continued from the first choice: the same optimum as two fresh starts (6-axis arm,
        # N = 500: leave-one-out equal to 9 digits) at a third of the cost.
        wide_limits = relaxed_limits(limits, revolute)
        wide = run(wide_limits, choice.selection.hyperparameters, second_start=False)
        if wide.loo_rms >= choice.selection.loo_rms:
            self._say(f"  kept the first choice: the wider kernels' leave-one-out rms {wide.loo_rms:.3e} m is no "
                      f"lower than {choice.selection.loo_rms:.3e} m")
            return choice
        if not check_defect:
            self._say(f"  the wider kernels: leave-one-out rms {wide.loo_rms:.3e} m against "
                      f"{choice.selection.loo_rms:.3e} m")
            return KernelChoice(wide, wide_limits, "relaxed")
        self._say("  the geodesic at the wider kernels against its linearization")
        defect = self._defect(q, y, wide.hyperparameters)
        if np.isfinite(defect) and defect <= self.max_defect:  # non-finite: the geodesic blew up
            self._say(f"  the wider kernels: leave-one-out rms {wide.loo_rms:.3e} m against "
                      f"{choice.selection.loo_rms:.3e} m")
            return KernelChoice(wide, wide_limits, "relaxed", defect)
        self._say(f"  kept the first choice: at the wider kernels the geodesic departs from its linearization "
                  f"(defect {defect:.3g} over {self.max_defect:g})")
        return dataclasses.replace(choice, width_defect=defect)

    def _adopt(self, choice: "KernelChoice") -> None:
        """Make the leave-one-out choice the model's: its hyperparameters and noise estimate."""
        self.kernel_choice_ = choice
        self.hyperparameters_ = choice.selection.hyperparameters
        self.noise_ = estimate_noise(choice.selection, self.tangent_dim)

    @property
    def selection_(self):
        """The leave-one-out selection of the kernels in use (None where they were given)."""
        choice = getattr(self, "kernel_choice_", None)
        return None if choice is None else choice.selection

    def _defect(self, q, y, h: dict) -> float:
        # Measured on the geodesic whatever the model's flow, so that the selection does not depend on it: the
        # stationary flow's smaller defect let leave-one-out widen the kernels on the planar extrapolation
        # study, which then extrapolated 38x worse (6.8e-2 m against 1.8e-3; benchmarks/rr_compare.py).
        d = dataclasses.replace(self._deformation(h), flow="geodesic")
        return linearization_defect(self.robot, d, jnp.asarray(q), jnp.asarray(y), h["sigma"])

    def summary(self):
        """The hyperparameters (and the selection that chose them), the solver's outcome, the robust loss."""
        from diffeocal.calibrators.summary import Kernels

        base = super().summary()
        h, sel = self.hyperparameters, getattr(self, "selection_", None)
        rep, robust, noise = getattr(self, "report_", None), getattr(self, "robust_", None), getattr(self, "noise_", None)
        saved = getattr(self, "saved_report_", None)
        if isinstance(saved, dict):  # a model read from its file: what the fit chose and found, from its report
            sel, robust, noise = _saved_summary(saved)
        limits = () if sel is None else describe_limits(sel, getattr(self.robot, "joint_names", None))
        kernels = Kernels(tuple(float(v) for v in np.broadcast_to(np.asarray(h["joint_width"], dtype=float),
                                                                 (self.robot.n_joints,))),
                          float(h["task_width"]), float(h["gamma"]), float(h["sigma"]),
                          # several markers: the selection's objective is over all 3P coordinates, printed per point
                          loo_rms=None if sel is None else sel.loo_rms / np.sqrt(n_points(self.robot)),
                          noise=None if sel is None else noise,
                          at_limits=tuple(t for t, worth in limits if worth),
                          bounded=tuple(t for t, worth in limits if not worth))
        # The squared loss's flags of kernels given, not selected, are not reported: with the paper's widths they
        # flag a fifth of a noise-free grid (its singular postures), which the user would take for bad data.
        # (with a given noise level the flags judge against it, and are reported)
        fixed = robust is not None and robust.loss == "squared" and sel is None and self.noise is None
        flags = () if robust is None or fixed else tuple(robust.outliers)
        # A robust loss that core.robust.irls left at full weight (too few measurements and no noise level to judge
        # them by, or most of them off the given one): said, as the loss asked for did nothing.
        unjudged = None if robust is None else getattr(robust, "unjudged", None)
        if (unjudged is None and robust is not None and robust.loss == "squared" and self.noise is not None
                and breaks_down(len(flags), len(robust.weights))):
            # (the squared loss flags what exceeds the noise however many: most means the noise level, not outliers)
            unjudged = MOST_OFF
        return dataclasses.replace(
            base, kernels=kernels, solver=None if rep is None else (bool(rep.converged), rep.message),
            robust=None if robust is None else ("unjudged", ()) if unjudged else (robust.loss, flags),
            unjudged=unjudged)

    def report_dict(self) -> dict:
        """The solver's report, the selection (with its search limits and the values on them), the robust fit."""
        d = self.report_.to_dict() if getattr(self, "report_", None) is not None else {}
        if getattr(self, "selection_", None) is not None:
            d["selection"] = self.kernel_choice_.to_dict()
            d["noise_estimate"] = self.noise_
        if getattr(self, "robust_", None) is not None:
            d["robust"] = self.robust_.to_dict()
        if hasattr(self, "fit_seconds_"):
            d["fit_seconds"] = self.fit_seconds_
        return d

    def _set_state(self, x, P):
        self.model_ = _build(self.robot, self.deformation, x, P)
        jax.block_until_ready(self.model_)

    def _state(self) -> dict:
        return {"x": np.asarray(self.model_.x), "P": np.asarray(self.model_.P), **self._uncertainty_state()}

    # --- predictive uncertainty (docs/method.md section 15) ---------------------------------
    # The flows' posterior is approximated by their linearization's, the kernel ridge regression
    # k0 + G(., x) P about the nominal model with the same kernels, sigma and robust weights: the two agree to
    # first order in P (section 10), and the fit keeps the flows near their linearization
    # (max_momentum_growth, the auto check of section 14).
    def _train_x(self) -> np.ndarray:
        return np.asarray(self.model_.x)

    def _noise_rows(self, w: np.ndarray) -> np.ndarray:
        """``sigma^2 / w_i`` repeated over the tangent coordinates: the diagonal of ``S`` in ``A = G + S``."""
        return np.repeat(float(self.hyperparameters["sigma"]) ** 2 / np.asarray(w, dtype=np.float64),
                         self.tangent_dim)

    def _fit_uncertainty(self, q, z, H: np.ndarray | None = None, factor: np.ndarray | None = None) -> None:
        """The amplitude ``s^2`` of the posterior (``core.uncertainty.loo_amplitude``; the maximum-likelihood one
        is kept beside it) and the 95th percentile of the leave-one-out position stds, from the measurements
        ``(q, z)`` (task points) and the fitted kernels and weights: ``uncertainty_``. ``H: (N m, p)``: the
        parameter Jacobian of a nominal model fitted by generalized least squares (universal kriging); ``factor``:
        the lower Cholesky factor of ``G + S`` where the caller has it."""
        from diffeocal.core.cbd import nominal_jit
        from diffeocal.core.linear import induced_gram_jit, ridge_cholesky
        from diffeocal.core.uncertainty import loo_amplitude, loo_model_std, ml_amplitude

        d, qj = self.deformation, jnp.asarray(q)
        r = np.asarray(d.task.minus(jnp.asarray(z), nominal_jit(self.robot, qj, d.task)[0]))
        robust = getattr(self, "robust_", None)
        w = (np.ones(q.shape[0]) if robust is None or robust.loss == "squared"
             else np.asarray(self.weights_, dtype=np.float64))
        s2 = self._noise_rows(w)
        try:
            L = factor if factor is not None else ridge_cholesky(induced_gram_jit(self.robot, d, qj), s2)
        except np.linalg.LinAlgError:
            self.uncertainty_ = None
            return
        amp = loo_amplitude(L, r, H)
        ref = float(np.percentile(loo_model_std(L, s2, self.tangent_dim, self.robot.dim, H), REFERENCE_PERCENTILE))
        self.uncertainty_ = {"amplitude": amp, "amplitude_ml": ml_amplitude(L, r),
                             "reference_std": float(np.sqrt(amp)) * ref, "weights": w}
        self._unc_factor = L

    def _uncertainty(self) -> dict:
        return self._stored_uncertainty("predictive uncertainty", "G + sigma^2 I was not positive definite")

    def _factor(self) -> np.ndarray:
        """The lower Cholesky factor of ``G(x, x) + S`` at the model's measurements (cached)."""
        from diffeocal.core.linear import induced_gram_jit, ridge_cholesky

        if getattr(self, "_unc_factor", None) is None:
            w = self._uncertainty()["weights"]
            G = induced_gram_jit(self.robot, self.deformation, jnp.asarray(self._train_x()))
            self._unc_factor = ridge_cholesky(G, self._noise_rows(w))
        return self._unc_factor

    def _kernel_covariance(self, q, H=None, h_of=None) -> np.ndarray:
        from diffeocal.core.uncertainty import kernel_covariance

        u = self._uncertainty()
        return u["amplitude"] * kernel_covariance(self.robot, self.deformation, self._train_x(), self._factor(), q,
                                                  H, h_of)

    def _tangent_covariance(self, q, frame: str = "sensor") -> np.ndarray:
        return self._kernel_covariance(q)  # (no sensor-frame parameters: the same in both frames)

    def _noise_variance(self):
        return self._uncertainty()["amplitude"] * float(self.hyperparameters["sigma"]) ** 2

    def _reference_std(self) -> float:
        return self._uncertainty()["reference_std"]

    def _uncertainty_state(self) -> dict:
        u = getattr(self, "uncertainty_", None)
        if u is None:
            return {}
        return {"uncertainty": np.array([u["amplitude"], u["amplitude_ml"], u["reference_std"]]),
                "uncertainty_weights": np.asarray(u["weights"], dtype=np.float64)}

    def _restore_uncertainty(self, arrays: dict) -> None:
        """``uncertainty_`` from a model file's arrays; absent in files written before it (then ``None``)."""
        u, w = arrays.get("uncertainty"), arrays.get("uncertainty_weights")
        n = self._train_x().shape[0]
        if u is None or w is None:
            self.uncertainty_ = None
            return
        if u.shape != (3,) or w.shape != (n,) or np.any(w <= 0) or u[0] <= 0:
            raise ValueError(f"arrays uncertainty {u.shape} and uncertainty_weights {w.shape} do not match the "
                             f"model ({n} measurements; a positive amplitude and weights)")
        self.uncertainty_ = {"amplitude": float(u[0]), "amplitude_ml": float(u[1]), "reference_std": float(u[2]),
                             "weights": w}

    @classmethod
    def _restore(cls, robot, config, report, arrays):
        # the saved widths are the ones the model was fitted with: never re-select on load. Files written
        # before the flow option hold geodesic models.
        est = cls(robot, **{"flow": "geodesic", **config, "auto": False})
        est.auto = flag("auto", config.get("auto", False))
        if est.auto:  # clone (a refit) selects the kernels again, as the fit did, from the constructor's defaults
            est._init_params.update(auto=True, **{k: v.tolist() for k, v in cls._kernel_defaults().items()})
        x, P = arrays["x"], arrays["P"]
        m = est.tangent_dim
        if x.ndim != 2 or x.shape[1] != robot.n_joints or P.shape != (x.shape[0], m):
            raise ValueError(f"arrays x {x.shape} and P {P.shape} do not match the robot "
                             f"({robot.n_joints} joints, {m}-D task tangents)")
        est._set_state(jnp.asarray(x), jnp.asarray(P))
        est._restore_uncertainty(arrays)
        est.report_ = None
        est.saved_report_ = report
        est.fitted_ = True
        return est

    # --- the calibrated model ---------------------------------------------------------------
    def predict(self, q, return_std: bool = False) -> np.ndarray:
        """``k1(q)``: (M, m); with ``return_std``, also ``predict_std(q)`` (the linearization's posterior)."""
        self._check_fitted()
        return self._mean_std(self._from_points(_k1(self.model_, jnp.asarray(self._check_q(q)))), q, return_std)

    def jacobian(self, q) -> np.ndarray:
        """``Dk1(q) = Dpsi J0 Dchi``: (M, m, n)."""
        self._check_fitted()
        return self._tangent_jacobian(_dk1(self.model_, jnp.asarray(self._check_q(q))))

    def chi(self, q, inverse: bool = False) -> np.ndarray:
        self._check_fitted()
        return np.asarray((_chi_inv if inverse else _chi)(self.model_, jnp.asarray(self._check_q(q))))

    def psi(self, y, inverse: bool = False) -> np.ndarray:
        self._check_fitted()
        z = self._to_points(self._check_y(y))
        return self._from_points((_psi_inv if inverse else _psi)(self.model_, jnp.asarray(z)))

    def jacobian_chi(self, q) -> np.ndarray:
        self._check_fitted()
        return np.asarray(_dchi(self.model_, jnp.asarray(self._check_q(q))))

    def jacobian_psi(self, y) -> np.ndarray:
        self._check_fitted()
        return np.asarray(_dpsi(self.model_, jnp.asarray(self._to_points(self._check_y(y)))))

    def ik(self, y, q0=None, elbow: int = 1, polish: bool = True, **options) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated inverse kinematics ``q = chi^-1(IK0(psi^-1(y)))`` (docs/method.md section 6).

        With a nominal analytic ``ik`` (2-link planar chains; ``elbow`` picks the branch) the exact
        composition is polished by Newton steps on ``k1(q) = y`` to remove the integrator's inverse
        error; returns ``(q: (M, n), reachable: (M,))``. Full poses: IK0 is damped least squares on the
        nominal poses, and the composition starts it on ``k1``. Otherwise (spatial arms, position only) IK0 is the
        nominal damped least squares, and the composition (or ``q0``) starts damped least squares on
        ``k1`` itself (``Calibrator.ik``, ``options`` go there); returns ``(q, converged)``.
        """
        self._check_fitted()
        if self.task == "pose":  # IK0: damped least squares on the nominal poses
            if q0 is None:
                from diffeocal.calibrators.ik import nominal_pose_ik

                z_nom = self._to_points(self.psi(self._check_y(y), inverse=True))
                q0 = self.chi(nominal_pose_ik(self.robot, z_nom, self.task_space).q, inverse=True)
            return self._pose_ik(self._check_y(y), q0, **options)
        from diffeocal.calibrators.ik import analytic_ik

        if q0 is not None or not analytic_ik(self.robot):
            if q0 is None:
                from diffeocal.calibrators.ik import nominal_ik

                y_nom = self.psi(self._check_y(y), inverse=True)
                q0 = self.chi(nominal_ik(self.robot, y_nom).q, inverse=True)
            return Calibrator.ik(self, y, q0, **options)
        y = jnp.asarray(self._check_y(y))
        y_nom = _psi_inv(self.model_, y)
        q_nom, reachable = self.robot.ik(y_nom, elbow=elbow)
        q = _chi_inv(self.model_, q_nom)
        if polish:
            q = _newton_polish(self.model_, q, y)
        q = np.asarray(jnp.angle(jnp.exp(1j * q)))  # wrap to (-pi, pi]
        return q, np.asarray(reachable)

    def inverse_consistency(self, q) -> float:
        """``max |chi^-1(chi(q)) - q|`` over a batch: the integrator's inverse error, in radians."""
        q = self._check_q(q)
        back = self.chi(self.chi(q), inverse=True)
        return float(np.max(np.abs(back - q)))


@dataclass(frozen=True)
class KernelChoice:
    """What a leave-one-out selection of the kernels settled (:meth:`DiffeoCalibrator._select`): the selection,
    the search box it was made in, whether its revolute width floor is the default or the relaxed one, and the
    linearization defect of the relaxed choice where it was measured (which decided it)."""

    selection: Selection
    limits: dict
    width_floor: str = "default"
    width_defect: float | None = None

    def to_dict(self) -> dict:
        return {**self.selection.to_dict(), "width_floor": self.width_floor, "width_defect": self.width_defect,
                "limits": _limits_json(self.limits)}


def _saved_summary(report: dict) -> tuple:
    """``(selection, robust, noise)`` of a model file's report (:meth:`DiffeoCalibrator.report_dict`): the
    :class:`~diffeocal.core.hyper.Selection`, the robust fit's loss, flags and reason (what the summary reads of
    a :class:`~diffeocal.core.robust.RobustWeights`) and the noise estimate; None where the file has none."""
    from types import SimpleNamespace

    sel = report.get("selection")
    sel = Selection.from_dict(sel) if isinstance(sel, dict) and "loo_rms" in sel else None
    rw = report.get("robust")
    rw = (SimpleNamespace(loss=rw.get("loss", "squared"), outliers=[int(i) for i in rw.get("outliers") or ()],
                          unjudged=rw.get("unjudged"), weights=rw.get("weights"))
          if isinstance(rw, dict) else None)
    noise = report.get("noise_estimate")
    return sel, rw, None if noise is None else float(noise)


def _limits_json(limits: dict | None) -> dict | None:
    """The search box ``{name: (low, high)}`` as JSON lists (per-joint arrays as lists)."""
    if limits is None:
        return None
    return {k: [np.asarray(lo, dtype=float).tolist(), np.asarray(hi, dtype=float).tolist()] for k, (lo, hi) in
            limits.items()}
