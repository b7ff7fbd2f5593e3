"""Predictive uncertainty of the kernel stage: the posterior covariance of kernel ridge regression
(docs/method.md section 15).

The linearized model ``k1 = k0 + G(., x) P`` with ``P = A^-1 r``, ``A = G + S`` (``G`` the induced Gram,
``S = diag(sigma^2 / w_i)`` repeated over the ``m`` coordinates of measurement ``i``, ``r = y - k0(x)``) is the
posterior mean of a Gaussian process with prior covariance ``s^2 G`` and noise covariance ``s^2 S``. The ridge
sigma^2 fixes only the ratio of noise to signal; the amplitude ``s^2`` is estimated from the data
(:func:`loo_amplitude`, the default, or :func:`ml_amplitude`). At a posture ``xi`` the posterior covariance of
the model (``m x m``, tangent coordinates) is

    ``Sigma(xi) = s^2 [G(xi, xi) - G(xi, x) A^-1 G(x, xi)]``,

and with a mean that is itself fitted by generalized least squares, ``k0 = k(.; p)`` with ``p`` from
``min r^T A^-1 r`` (universal kriging: the hybrids ``parametric+diffeo``), it gains

    ``s^2 R^T (H^T A^-1 H)^+ R``,  ``R = h(xi) - H^T A^-1 G(x, xi)``,

``H = dk/dp`` at the measurements ``(N m, p)`` and ``h(xi) = dk/dp`` at ``xi`` (``m, p``). Everything here is
NumPy/SciPy on arrays the callers build (the Gram matrices come from :mod:`diffeocal.core.linear`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.linalg import cho_solve, solve_triangular

from diffeocal.core.linear import cross_gram, cross_gram_jit

AMPLITUDES = ("loo", "ml")


def posterior_covariance(prior: np.ndarray, cross: np.ndarray, L: np.ndarray, H: np.ndarray | None = None,
                         h: np.ndarray | None = None, rcond: float = 1e-10) -> np.ndarray:
    """Blocks ``(M, m, m)`` of ``K(xi, xi) - K(xi, x) A^-1 K(x, xi)`` (unit amplitude).

    ``prior: (M, m, m)``, the prior covariance blocks ``K(xi_j, xi_j)``; ``cross: (N m, M m)``, ``K(x, xi)`` with
    rows ordered (measurement, coordinate) and columns (posture, coordinate); ``L``: the lower Cholesky factor
    of ``A = K(x, x) + S``. With ``H: (N m, p)`` and ``h: (M, m, p)`` the universal-kriging term
    ``R^T (H^T A^-1 H)^+ R`` is added, the pseudo-inverse cut at ``rcond`` times the largest eigenvalue after
    scaling the columns of ``H`` to unit norm (directions of ``p`` that no measurement sees carry no
    information, and would carry infinite variance: they are left out, as the parametric fit leaves them at
    their nominal values). The result is symmetrized and its diagonal clipped at zero (rounding only: the
    exact blocks are positive semi-definite)."""
    M, m = prior.shape[0], prior.shape[1]
    V = solve_triangular(L, cross, lower=True)  # (N m, M m): A^-1 = L^-T L^-1
    Vb = V.reshape(V.shape[0], M, m)
    cov = prior - np.einsum("kia,kib->iab", Vb, Vb)
    if H is not None:
        if h is None or h.shape[:2] != (M, m) or h.shape[2] != H.shape[1]:
            raise ValueError(f"h must have shape ({M}, {m}, {H.shape[1]}) to go with H {H.shape}")
        norms = np.linalg.norm(H, axis=0)
        d = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 0.0)
        W = solve_triangular(L, H * d, lower=True)  # L^-1 H D
        F = W.T @ W  # D H^T A^-1 H D
        lam, U = np.linalg.eigh(F)
        keep = lam > rcond * max(lam.max(initial=0.0), 0.0)
        R = (h.reshape(M * m, -1) * d).T - W.T @ V  # (p, M m)
        Z = (U[:, keep] / np.sqrt(lam[keep])).T @ R  # (r, M m): R^T F^+ R = Z^T Z
        Zb = Z.reshape(Z.shape[0], M, m)
        cov = cov + np.einsum("kia,kib->iab", Zb, Zb)
    return rounded_blocks(cov)


def rounded_blocks(cov: np.ndarray) -> np.ndarray:
    """Covariance blocks ``(M, m, m)`` symmetrized and their diagonal clipped at zero: the rounding of a
    difference of positive semi-definite terms, which the exact blocks do not have."""
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    idx = np.arange(cov.shape[1])
    cov[:, idx, idx] = np.maximum(cov[:, idx, idx], 0.0)
    return cov


def _precision(L: np.ndarray, m: int, H: np.ndarray | None = None, rcond: float = 1e-10):
    """``(B, apply)``: the ``m x m`` diagonal blocks ``B_i`` of the precision ``Q`` and ``apply(r) = Q r``.

    ``Q = A^-1`` (``A = L L^T``), or with a mean fitted by generalized least squares on the columns of ``H``
    (universal kriging) ``Q = A^-1 - A^-1 H (H^T A^-1 H)^+ H^T A^-1``, whose leave-one-out residuals refit the
    mean without the held-out measurement too (the pseudo-inverse as in :func:`posterior_covariance`)."""
    N = L.shape[0] // m
    Linv = solve_triangular(L, np.eye(L.shape[0]), lower=True)
    Lb = Linv.reshape(L.shape[0], N, m)
    B = np.einsum("kia,kib->iab", Lb, Lb)
    if H is None:
        return B, lambda r: cho_solve((L, True), r)
    norms = np.linalg.norm(H, axis=0)
    d = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 0.0)
    W = Linv @ (H * d)
    lam, V = np.linalg.eigh(W.T @ W)
    keep = lam > rcond * max(lam.max(initial=0.0), 0.0)
    U = (Linv.T @ W) @ (V[:, keep] / np.sqrt(lam[keep]))  # A^-1 H D F^-1/2: Q = A^-1 - U U^T
    Ub = U.reshape(N, m, -1)
    B = B - np.einsum("iak,ibk->iab", Ub, Ub)
    return B, lambda r: cho_solve((L, True), r) - U @ (U.T @ r)


def loo_amplitude(L: np.ndarray, r: np.ndarray, H: np.ndarray | None = None) -> float:
    """``s^2`` from the leave-one-out residuals: ``mean_i e_i^T B_i e_i / m``.

    Under the model, the leave-one-out residual of measurement ``i`` (held out with its ``m`` coordinates),
    ``e_i = B_i^-1 c_i`` with ``c = Q r`` and ``B_i`` the diagonal blocks of the precision ``Q = A^-1``
    (:func:`diffeocal.core.hyper.loo_from_factor`), has covariance ``s^2 B_i^-1``; so
    ``e_i^T B_i e_i = c_i^T B_i^-1 c_i`` has mean ``m s^2``. With ``H`` (a mean fitted by generalized least
    squares on its columns) ``Q`` is universal kriging's precision (:func:`_precision`): the held-out
    measurement leaves the mean's fit too, without which its residual would look smaller than a new
    posture's. This is the amplitude that makes the intervals hold on held-out measurements, the quantity the
    kernels were selected on; the maximum-likelihood amplitude (:func:`ml_amplitude`) is right only where the
    kernels are the data's true prior."""
    n, m = r.shape
    B, apply = _precision(L, m, H)
    c = apply(r.reshape(-1)).reshape(n, m)
    q = np.einsum("ia,ia->i", c, np.linalg.solve(B, c[..., None])[..., 0])
    return float(np.mean(q) / m)


def ml_amplitude(L: np.ndarray, r: np.ndarray, dof: int | None = None) -> float:
    """``s^2 = r^T A^-1 r / dof`` (``dof`` default ``N m``): the Gaussian process's maximum-likelihood amplitude
    for the prior ``s^2 K`` and noise ``s^2 S`` (with ``dof = N m - p`` the restricted one of a fitted mean)."""
    r = r.reshape(-1)
    c = cho_solve((L, True), r)
    return float(r @ c / (dof if dof is not None else r.size))


def loo_model_std(L: np.ndarray, s2_rows: np.ndarray, m: int, k: int | None = None,
                  H: np.ndarray | None = None) -> np.ndarray:
    """``(N,)`` RMS radius of the model's posterior std at each measurement without that measurement, over its
    first ``k`` coordinates (default all; unit amplitude): ``sqrt(tr(B_i^-1 - S_i)[:k, :k])``, as the
    leave-one-out predictive covariance is ``B_i^-1`` (``B_i`` as in :func:`loo_amplitude`, with ``H`` the
    universal-kriging one) and ``S_i`` its noise. They are what the model's std is inside the measured
    region: the reference of the extrapolation rule (:data:`EXTRAPOLATION_FACTOR`)."""
    k = m if k is None else k
    Binv = np.linalg.inv(_precision(L, m, H)[0])
    tr = np.trace(Binv[:, :k, :k], axis1=1, axis2=2) - np.asarray(s2_rows).reshape(-1, m)[:, :k].sum(axis=1)
    return np.sqrt(np.maximum(tr, 0.0))


def radius(cov: np.ndarray, k: int) -> np.ndarray:
    """``sqrt(tr Sigma[:k, :k])`` per posture: the RMS length of the error over the first ``k`` coordinates
    (``E|e|^2 = tr Sigma``): one number for a position's uncertainty."""
    return np.sqrt(np.maximum(np.trace(cov[:, :k, :k], axis1=1, axis2=2), 0.0))


# A posture counts as far outside the measured region where the model's predicted position std exceeds
# EXTRAPOLATION_FACTOR times the REFERENCE_PERCENTILE-th percentile of the measurements' leave-one-out stds
# (docs/method.md section 15). The leave-one-out stds are distributed like those of held-out postures from the
# measured region (measured once on the planar arm, 60 random postures in a box: 95th percentiles 0.69 and
# 0.70 mm, maxima 2.0 and 2.0 mm), so in-region postures stay under the threshold (2.1 mm there), and postures
# 0.3 to 0.7 rad outside the box reach a median 3.8 mm; benchmarks/uncertainty.py flags none of the 6-axis
# arm's 2000 test postures.
REFERENCE_PERCENTILE = 95.0
EXTRAPOLATION_FACTOR = 3.0


def coverage(errors: np.ndarray, std: np.ndarray, k: float) -> float:
    """Fraction of the coordinates with ``|error| <= k std`` (``errors``, ``std``: same shape). For Gaussian
    errors of that std, 0.683 at ``k = 1`` and 0.954 at ``k = 2``."""
    errors, std = np.asarray(errors, dtype=float), np.asarray(std, dtype=float)
    if errors.shape != std.shape:
        raise ValueError(f"errors {errors.shape} and std {std.shape} must have the same shape")
    return float(np.mean(np.abs(errors) <= k * std))



def _prior_blocks(k0, deform, xi):
    """``G(xi_j, xi_j)``: (M, m, m), each posture's own induced prior covariance."""
    return jax.vmap(lambda p: cross_gram(k0, deform, p[None], p[None]))(xi)


_prior_jit = jax.jit(_prior_blocks)
CHUNK = 512  # postures per block of G(x, xi): N m x 512 m doubles (6 MB at N = 500, m = 3)


def kernel_covariance(k0, deform, x, L: np.ndarray, xi, H: np.ndarray | None = None, h_of=None,
                      chunk: int = CHUNK) -> np.ndarray:
    """``(M, m, m)``: :func:`posterior_covariance` of the induced kernel ``G`` of ``(k0, deform)`` with the
    measurements at ``x: (N, n)`` and the factor ``L`` of ``G(x, x) + S``, at the postures ``xi: (M, n)``
    (unit amplitude), in blocks of ``chunk`` postures. ``H`` and ``h_of(xi_block) -> (B, m, p)`` add the
    universal-kriging term of a mean fitted by generalized least squares."""
    xi = np.asarray(xi, dtype=np.float64)
    xj = jnp.asarray(x)
    m = L.shape[0] // xj.shape[0]
    out = [np.zeros((0, m, m))]
    for s in range(0, xi.shape[0], chunk):
        b = jnp.asarray(xi[s:s + chunk])
        prior = np.asarray(_prior_jit(k0, deform, b))
        cross = np.asarray(cross_gram_jit(k0, deform, xj, b))
        out.append(posterior_covariance(prior, cross, L, H, None if H is None else h_of(xi[s:s + chunk])))
    return np.concatenate(out, axis=0)
