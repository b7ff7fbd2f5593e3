"""A robust data term by iteratively reweighted least squares (IRLS) on the linearized model.

The weighted energy ``1/2 P^T G P + sum_i w_i |k1(x_i) - y_i|^2 / (2 sigma^2)`` is stationary at
``k1(x_i) + sigma_i^2 P_i = y_i`` with ``sigma_i^2 = sigma^2 / w_i``; for the linearized model
``k1 = k0 + G P`` that is the solve ``(G + diag(sigma_i^2)) P = y - k0``. A loss ``rho`` enters through
its weight ``w(u) = rho'(u) / u`` at the standardized residual ``u`` of each measurement:

* squared: ``w = 1``;
* Huber:   ``w = min(1, k / u)``        (``rho`` quadratic up to ``k``, linear beyond);
* Cauchy:  ``w = 1 / (1 + (u / c)^2)``   (``rho = c^2 / 2 log(1 + (u / c)^2)``, redescending).

The residual judged is the leave-one-out one, ``e_i = B_i^-1 c_i`` (``B_i`` the ``m x m`` diagonal block
of ``A^-1``, ``A = G + diag(sigma_i^2)``, ``c = A^-1 r``): near interpolation the training residual of an
outlier is tiny (the fit absorbs it), its prediction from the other measurements is not (with little
leverage, a strongly regularized fit, the two coincide and this is the classical IRLS). ``e_i = M_i r``
with ``M_i = B_i^-1 (A^-1)_{i,:}``, so under i.i.d. noise of unit variance its variance per coordinate is
``v_i = |M_i|_F^2 / m >= 1``; ``u_i = |e_i| / (s sqrt v_i)`` with the scale ``s`` per coordinate either a
known sensor noise or ``median |e_i| / sqrt v_i`` over ``sqrt(chi2_m.ppf(1/2))`` (robust: outliers cannot
inflate it), re-estimated at each step. Weights and fit are iterated to a fixed point. A measurement is
flagged as an outlier when ``u_i`` exceeds ``sqrt(chi2_m.ppf(1 - alpha / N))`` (Bonferroni over the N
measurements, as in :mod:`diffeocal.calibrators.outliers`) and ``|e_i|`` exceeds :data:`OUTLIER_FLOOR`.

With ``P`` measured points per posture (markers on one link, ``m = 3P``) a posture is judged by the RMS over
its points, ``|e_i| / sqrt(P)``, as one 3-D error (``m`` counts 3 in the constants, the threshold and the
median scale): the markers move with one link, so their residuals are one 3-D error, not ``3P`` independent
coordinates (judged as ``3P``, the TIAGo default with three markers had the Cauchy loss down-weight 5 of its 34
postures, none of which one marker flags).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import jax.numpy as jnp
import numpy as np
import scipy.linalg

from diffeocal.core.cbd import nominal_jit
from diffeocal.core.linear import induced_gram_jit, ridge_cholesky


def _chi2_ppf(p: float, m: int) -> float:
    """``chi2_m.ppf(p)``; scipy.stats loads here, not with the module (0.4 s of every command's start-up)."""
    from scipy.stats import chi2

    return float(chi2.ppf(p, m))


LOSSES = ("squared", "huber", "cauchy")
# The weight of a measurement left out: sigma_i = 1e15 sigma. Its pull on the fit is v / (v + sigma_i^2), v its
# predictive variance from the others (G's units, up to ~1e2): under 1e-8 down to sigma = 1e-9 m, the floor of
# the selection (1e-10 let a point back in at sigma = 1e-5). No share of the selection's score either.
EXCLUDED = 1e-30
# A leave-one-out residual below this (metres) flags nothing: it is rounding or the interpolation error of exact
# synthetic data, at a scale no position sensor resolves (laser trackers and CMMs: micrometres and up). Without
# it, the heavy tails of an interpolant's leave-one-out errors on noise-free data (a 256-posture planar arm:
# 5e-8 m) read as outliers and set off the whole robust cascade of calibrators.outliers.
OUTLIER_FLOOR = 1e-6


def default_constant(loss: str, m: int) -> float:
    """Tuning constant in units of the scale, for the norm of an ``m``-vector of Gaussian errors:
    Huber clips the largest 10% of clean residuals, Cauchy halves the weight at the 95% quantile."""
    check_loss(loss)
    if loss == "huber":
        return float(np.sqrt(_chi2_ppf(0.90, m)))
    if loss == "cauchy":
        return float(np.sqrt(_chi2_ppf(0.95, m)))
    return float("inf")


def check_loss(loss: str) -> str:
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {', '.join(LOSSES)}, got {loss!r}")
    return loss


def weights(u, loss: str, constant: float) -> np.ndarray:
    """``w(u) = rho'(u) / u`` for standardized residual norms ``u >= 0`` (module docstring)."""
    u = np.asarray(u, dtype=float)
    check_loss(loss)
    if loss == "squared":
        return np.ones_like(u)
    if loss == "huber":
        return np.minimum(1.0, constant / np.maximum(u, 1e-300))
    return 1.0 / (1.0 + (u / constant) ** 2)


def cauchy_nll(z, variance, constant: float, m: int) -> float:
    """Negative log-likelihood of residual ``m``-vectors ``e_i``, ``z_i = |e_i| / sqrt(v_i)`` with variance
    inflations ``v_i``, under isotropic multivariate Cauchy laws of scales ``c s sqrt(v_i)``, at the
    maximum-likelihood ``s`` (up to a constant)::

        min_s (m + 1) / 2 sum_i log(1 + (z_i / (c s))^2) + N m log s + m / 2 sum_i log v_i

    Bounded growth in ``z``: a few gross errors cost little, many moderate ones a lot. With ``s``
    profiled out and the inflations counted, fits with different hyperparameters and different
    measurements left out are compared on the same footing."""
    z, v = np.asarray(z, dtype=float), np.asarray(variance, dtype=float)
    a = 0.5 * (m + 1)

    def nll(log_s):
        return a * np.sum(np.log1p((z / (constant * np.exp(log_s))) ** 2)) + z.size * m * log_s

    mid = np.log(max(float(np.median(z)), 1e-300))
    import scipy.optimize  # here: 0.2 s of every command's start-up otherwise

    res = scipy.optimize.minimize_scalar(nll, bounds=(mid - 30.0, mid + 30.0), method="bounded",
                                         options={"xatol": 1e-10})
    return float(res.fun + 0.5 * m * np.sum(np.log(v)))


def outlier_threshold(m: int, n: int, alpha: float = 1e-3) -> float:
    """``sqrt(chi2_m.ppf(1 - alpha / n))``: the norm of an ``m``-vector of unit Gaussian errors that
    all ``n`` stay below with probability about ``1 - alpha``."""
    return float(np.sqrt(_chi2_ppf(1.0 - alpha / max(n, 1), m)))


def median_scale(z, m: int) -> float:
    """Scale per coordinate of ``m``-vectors of Gaussian errors from the median of their norms ``z``:
    ``median(z) / sqrt(chi2_m.ppf(1/2))`` (a gross error cannot inflate it)."""
    z = np.asarray(z, dtype=float)
    return float(np.median(z)) / float(np.sqrt(_chi2_ppf(0.5, m)))


def judged(e: np.ndarray, v: np.ndarray, points: int = 1) -> tuple[np.ndarray, np.ndarray, int]:
    """``(z, errors, m)``: the leave-one-out residuals ``e: (N, m P)`` (inflation ``v``) as a posture is judged
    with ``points`` measured points (module docstring): ``errors = |e_i| / sqrt(P)`` (metres of one point),
    ``z = errors / sqrt(v_i)``, and the dimension ``m`` of the error judged."""
    e = np.asarray(e, dtype=float)
    m = point_dimension(e.shape[1], points)
    errors = np.linalg.norm(e, axis=1) / np.sqrt(int(points))
    return errors / np.sqrt(np.asarray(v, dtype=float)), errors, m


def point_dimension(m: int, points: int = 1) -> int:
    """The dimension of the error judged per posture: ``m`` residual coordinates over ``points`` measured points."""
    points = int(points)
    if points < 1 or m % points:
        raise ValueError(f"{m} residual coordinates do not split into {points} measured points")
    return m // points


def loo_standardized(G: np.ndarray, r: np.ndarray, s2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leave-one-out residuals ``e: (N, m)`` of ``(G + diag(s2)) c = r`` (``s2: (N,)`` per measurement)
    and their noise-variance inflation ``v: (N,)`` (module docstring)."""
    r = np.asarray(r, dtype=float)
    n, m = r.shape
    d = np.repeat(np.broadcast_to(np.asarray(s2, dtype=float), (n,)), m)
    L = ridge_cholesky(G, d)
    Ainv = scipy.linalg.cho_solve((L, True), np.eye(n * m))
    rows = Ainv.reshape(n, m, n * m)
    B = rows.reshape(n, m, n, m)[np.arange(n), :, np.arange(n), :]
    M = np.linalg.solve(B, rows)  # (N, m, N m): e_i = M_i r
    e = np.einsum("iak,k->ia", M, r.reshape(-1))
    return e, np.sum(M * M, axis=(1, 2)) / m


def leave_one_out(J: np.ndarray, r: np.ndarray, m: int, rank: int | None = None) -> np.ndarray:
    """Leave-one-out residuals ``(N, m)`` (:mod:`diffeocal.calibrators.outliers`); ``inf`` where one measurement alone fixes
    a parameter (``I - H_ii`` singular)."""
    J, r = np.asarray(J, dtype=float), np.asarray(r, dtype=float).reshape(-1, m)
    U, s, _ = np.linalg.svd(J, full_matrices=False)
    k = int(np.sum(s > 1e-10 * s[0])) if rank is None else int(rank)
    Ui = U[:, :k].reshape(-1, m, k)
    A = np.eye(m) - Ui @ Ui.transpose(0, 2, 1)
    ok = np.linalg.cond(A) < 1e12
    e = np.full(r.shape, np.inf)
    if ok.any():
        e[ok] = np.linalg.solve(A[ok], r[ok][..., None])[..., 0]
    return e


MIN_ROWS_TO_FLAG = 8  # the median of fewer residuals is no noise scale: three exact rows flagged one "outlier"

def breaks_down(flagged: int, n: int) -> bool:
    """Whether ``flagged`` of ``n`` measurements is beyond a robust estimator's breakdown point (half the data):
    outliers are a minority, so a loss that would flag more judges nothing (:data:`MOST_OFF`)."""
    return 2 * int(flagged) > int(n)


# Why a robust loss judged nothing (RobustWeights.unjudged).
TOO_FEW = (f"fewer than {MIN_ROWS_TO_FLAG} measurements and no noise level given: the robust loss cannot tell an "
           f"outlier from the others")
MOST_OFF = ("most measurements are further from the model of the others than the given noise level allows: the noise "
            "level is smaller than these data's, or the measurements too few for the model to predict one from the "
            "others; outliers are a minority by definition, so the outlier check cannot judge them")
MISFIT = ("the robust fit predicted the other measurements worse than the squared loss (median leave-one-out error "
          "{robust:.3g} m against {squared:.3g} m): the large residuals look like error the model lacks, not outliers")


def flag(errors: np.ndarray, m: int, alpha: float = 1e-3, scale: float | None = None) -> dict:
    """Indices whose error norm exceeds the robust threshold (:mod:`diffeocal.calibrators.outliers`) and
    :data:`OUTLIER_FLOOR`, with the scale and threshold.
    ``scale`` (per coordinate, e.g. a known sensor noise) replaces the median estimate; without it, fewer than
    :data:`MIN_ROWS_TO_FLAG` finite errors flag nothing."""
    e = np.asarray(errors, dtype=float)
    N = e.shape[0]
    finite = e[np.isfinite(e)]
    if finite.size == 0 or (scale is None and finite.size < MIN_ROWS_TO_FLAG):
        return {"outliers": [], "scale": None, "threshold": None, "alpha": alpha}
    scale = median_scale(finite, m) if scale is None else float(scale)
    threshold = scale * outlier_threshold(m, N, alpha)
    over = np.isfinite(e) & (e > threshold) & (e > OUTLIER_FLOOR)
    return {"outliers": [int(i) for i in np.flatnonzero(over)], "scale": scale,
            "threshold": threshold, "alpha": alpha}


def outlier_report(loo: np.ndarray, m: int, alpha: float = 1e-3) -> dict:
    """``{"outliers": [i, ...], "loo_error": [|e_i|, ...], "scale", "threshold", "alpha"}`` (metres) from the
    leave-one-out residuals ``loo: (N, m)`` (:func:`leave_one_out`)."""
    e = np.linalg.norm(loo, axis=1)
    out = flag(e, m, alpha)
    out["loo_error"] = json_norms(e)
    return out


def json_norms(values) -> list:
    """Floats for JSON, ``None`` where infinite (a measurement that alone fixes a parameter)."""
    return [float(v) if np.isfinite(v) else None for v in values]


@dataclass
class RobustWeights:
    """Outcome of :func:`irls`: per-measurement ``weights`` (``sigma_i^2 = sigma^2 / w_i``), ``scale`` per
    coordinate (metres; the given noise or the robust estimate), standardized leave-one-out ``residuals``
    ``u_i``, flagged ``outliers`` (indices, the excluded ones among them), the flagging ``threshold`` on ``u``,
    the iteration count, the noise-variance ``inflation`` ``v_i`` of each leave-one-out residual and the
    residual norms ``errors`` ``|e_i|`` (metres). :meth:`flagged` is the test behind ``outliers``. ``unjudged``:
    why a robust loss left every measurement at full weight (:data:`TOO_FEW`, :data:`MOST_OFF`), else None."""

    loss: str
    constant: float
    scale: float
    weights: np.ndarray
    residuals: np.ndarray
    outliers: list[int]
    threshold: float
    iterations: int
    converged: bool
    inflation: np.ndarray | None = None
    errors: np.ndarray | None = None
    unjudged: str | None = None

    def flagged(self, i: int) -> bool:
        """Whether measurement ``i``'s leave-one-out residual says it is wrong: ``u_i`` over the threshold
        and ``|e_i|`` over :data:`OUTLIER_FLOOR` (for an excluded measurement: its prediction from the others)."""
        if self.unjudged:  # (nothing is judged: flagging one would contradict outliers == [])
            return False
        big = self.errors is None or self.errors[i] > OUTLIER_FLOOR
        return bool(self.residuals[i] > self.threshold and big)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["weights"] = [float(v) for v in self.weights]
        d["residuals"] = [float(v) for v in self.residuals]
        d["inflation"] = None if self.inflation is None else [float(v) for v in self.inflation]
        d["errors"] = None if self.errors is None else [float(v) for v in self.errors]
        d["n_outliers"] = len(self.outliers)
        return d


def irls(G, r, sigma2: float, loss: str = "cauchy", *, noise: float | None = None, constant: float | None = None,
         alpha: float = 1e-3, max_iter: int = 50, tol: float = 1e-6, min_weight: float = 1e-10,
         start: np.ndarray | None = None, excluded=(), points: int = 1) -> RobustWeights:
    """Weights of the robust data term for the linearized model (module docstring): fixed point of
    ``w = w(u(w))``. ``G: (N m, N m)`` the induced Gram, ``r: (N, m)`` the residual of ``k0``, ``sigma2`` the
    data-term scale ``sigma^2``. With ``loss="squared"`` one pass: weights 1 (``EXCLUDED`` for the
    excluded), outliers flagged.
    ``excluded`` measurements keep the weight ``EXCLUDED`` (left out of the fit and of the scale) and stay
    flagged; their residuals are their predictions' from the others.
    The Cauchy loss is not convex (its fixed points depend on the start), so unless ``start`` weights
    are given it starts from the Huber fixed point (convex: unique). ``min_weight`` keeps ``sigma_i^2``
    finite. ``points`` measured points per posture are judged by their RMS (module docstring). Without ``noise``,
    fewer than :data:`MIN_ROWS_TO_FLAG` measurements keep weight 1, none is flagged, and ``iterations`` is 0;
    with it, where a robust loss's fixed point would flag most measurements (the excluded ones counted), every
    weight is 1 and none is flagged (``unjudged`` says which)."""
    check_loss(loss)
    r = np.asarray(r, dtype=float)
    n, m = r.shape[0], point_dimension(r.shape[1], points)
    k = default_constant(loss, m) if constant is None else float(constant)
    thr = outlier_threshold(m, n, alpha)
    out = np.zeros(n, dtype=bool)
    out[list(excluded)] = True
    if start is not None:
        w = np.asarray(start, dtype=float).copy()
    elif loss == "cauchy":
        w = irls(G, r, sigma2, "huber", noise=noise, alpha=alpha, max_iter=max_iter, tol=tol,
                 min_weight=min_weight, excluded=excluded, points=points).weights
    else:
        w = np.ones(n)
    w[out] = EXCLUDED
    converged, it = loss == "squared", 0
    # As in flag: without a given noise, the median of so few residuals is no scale to judge them by (five exact
    # postures of a planar arm had one down-weighted to a 0.13 m training error), so they keep their weights.
    few = noise is None and n - int(out.sum()) < MIN_ROWS_TO_FLAG
    if few:
        w = np.where(out, EXCLUDED, 1.0)
        converged = True
    for it in range(1, max_iter + 1):
        e, v = loo_standardized(G, r, sigma2 / w)
        z, errors, _ = judged(e, v, points)
        s = float(noise) if noise is not None else median_scale(z[~out], m)
        s = max(s, 1e-300)
        u = z / s
        if loss == "squared" or few:
            break
        w_new = np.where(out, EXCLUDED, np.maximum(weights(u, loss, k), min_weight))
        delta = float(np.max(np.abs(w_new - w)))
        w = w_new
        if delta < tol:
            converged = True
            break
    flags = out if few else out | ((u > thr) & (errors > OUTLIER_FLOOR))
    unjudged = TOO_FEW if few and loss != "squared" else None
    if noise is not None and loss != "squared" and breaks_down(np.sum(flags), n):
        # A robust estimator breaks down beyond half the data: where most are off the given noise at its fixed
        # point (seven postures of a planar arm at 1 mm, the kernels' prediction of each from the others
        # centimetres off), weights would leave out the whole data set. Every weight is 1 (the excluded ones' too)
        # and nothing is flagged; the summary says why. (Not for the squared loss: a few gross errors pull its fit
        # so that most residuals exceed the noise, which the robust loss it leads to then sorts out.)
        w, flags, converged = np.ones(n), np.zeros(n, dtype=bool), True
        e, v = loo_standardized(G, r, sigma2 / w)
        z, errors, _ = judged(e, v, points)
        u, unjudged = z / s, MOST_OFF
    it = 0 if unjudged else it
    return RobustWeights(loss, k, s, w, u, [int(i) for i in np.flatnonzero(flags)], thr, it, converged, v, errors,
                         unjudged)


def robust_weights(k0, deform, x, y, sigma: float, loss: str, **options) -> RobustWeights:
    """:func:`irls` for the linearized model of ``k0`` with ``deform`` at the measurements ``(x, y)``:
    ``G`` the induced Gram, ``r = y - k0(x)`` (the task space's difference); ``options`` go to :func:`irls`."""
    x, y = jnp.asarray(x), jnp.asarray(y)
    task = getattr(deform, "task", None)
    y0 = nominal_jit(k0, x, task)[0] if task is not None else nominal_jit(k0, x)[0]
    r = task.minus(y, y0) if task is not None else y - y0
    G = induced_gram_jit(k0, deform, x)
    return irls(np.asarray(G), np.asarray(r), float(sigma) ** 2, loss, **options)
