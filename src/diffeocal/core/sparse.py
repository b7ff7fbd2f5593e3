"""The linearized model with its momenta on control points apart from the measurements (issue 21).

The dense linearized model (:mod:`diffeocal.core.linear`, docs/method.md section 10) puts one momentum on
every measurement and factors the ``(N m) x (N m)`` induced Gram. Here the momenta ``P: (M, m)`` live on
``M << N`` control points ``c``:

    k1(x) = k0(x) + G(x, c) P

and ``P`` minimizes the energy with its data term over all ``N`` measurements and its kernel norm over the
``M`` control points,

    E(P) = sum_i w_i |r_i - G(x_i, c) P|^2 / sigma^2 + P^T G(c, c) P,       r_i = y_i - k0(x_i),

whose normal equations are

    (G_cx W G_xc + sigma^2 G_cc) P = G_cx W r.

``G_cx W G_xc`` and ``G_cx W r`` are sums over the measurements, so they are accumulated over fixed-size chunks
of ``B`` rows (padding rows of weight 0): for the final fit chunk by chunk on the host with BLAS's symmetric
rank-k update (:func:`normal_equations`), for the differentiable k-fold objective in a ``lax.scan`` (one
compilation per chunk count, :func:`accumulate`).
Nothing of size ``N x N`` or ``N x M`` is formed: memory ``O(B m M m + (M m)^2)``, time
``O(N M^2 m^3 + (M m)^3)``. With ``c = x`` (``M = N``) and ``G`` invertible, ``G (W G + sigma^2) P = G W r``
gives the dense model's ``P = (G + sigma^2 W^-1)^-1 r`` exactly.

The solve is a Cholesky factorization of the (symmetric positive definite) normal matrix with a relative
jitter of :data:`JITTER` times its mean diagonal. The normal equations square the condition number of the
least-squares problem; the jitter keeps the factorization defined where ``G_cc`` is nearly singular (close
control points, wide kernels) at a relative perturbation far below the data's precision. (A QR of the stacked
``[W^1/2 G_xc; sigma R_cc]`` would not square the conditioning, but the k-fold selection below needs the
normal matrix minus one fold's share, which a QR cannot downdate cheaply.)

Hyperparameters: the closed-form leave-one-out of :mod:`diffeocal.core.hyper` needs the diagonal blocks of an
``(N m) x (N m)`` inverse. :func:`kfold_objective` uses K-fold cross-validation instead: with the normal matrix
and right-hand side accumulated per fold (``A_k``, ``b_k``, and ``s_k = sum_{i in k} w_i |r_i|^2``), the fit
without fold ``k`` solves ``(A - A_k + sigma^2 G_cc) P_k = b - b_k`` and its weighted squared error on fold
``k`` is ``s_k - 2 P_k^T b_k + P_k^T A_k P_k``, with no second pass over the data: ``O(N M^2 m^3)`` for
the accumulation and ``O(K (M m)^3)`` for the solves per evaluation, differentiable by JAX autodiff.
"""

from __future__ import annotations

from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from diffeocal.core.cbd import Deformation, Robot
from diffeocal.core.linear import cross_gram

JITTER = 1e-12  # relative to the mean diagonal of the normal matrix
DEFAULT_CHUNK = 256  # measurements per chunk: B m x M m kernel blocks (M = 1000, m = 3: 18 MB)
FOLDS = 5


def chunked(x: np.ndarray, chunk: int, *rest: np.ndarray, fold: np.ndarray | None = None):
    """Measurements as padded chunks: ``x: (N, d)`` and each of ``rest`` (``(N, ...)``) reshaped to
    ``(C, chunk, ...)``, plus the weight mask ``(C, chunk)`` (1 on real rows, 0 on padding) and the fold of each
    chunk ``(C,)``. With ``fold: (N,)`` (ids ``0..K-1``) the rows are grouped by fold and each fold is padded
    on its own, so that every chunk belongs to one fold. Padding repeats the first row (finite kernels)."""
    x = np.asarray(x, dtype=np.float64)
    fold = np.zeros(x.shape[0], dtype=int) if fold is None else np.asarray(fold, dtype=int)
    idx, ids = [], []
    for k in range(int(fold.max()) + 1):
        rows = np.flatnonzero(fold == k)
        pad = -len(rows) % chunk
        idx.append(np.concatenate([rows, np.full(pad, -1)]))
        ids.append(np.full((len(rows) + pad) // chunk, k))
    idx, ids = np.concatenate(idx), np.concatenate(ids)
    real = idx >= 0
    take = np.where(real, idx, 0)

    def shape(a):
        a = np.asarray(a, dtype=np.float64)[take]
        return a.reshape(-1, chunk, *a.shape[1:])

    return (shape(x), *(shape(a) for a in rest), real.astype(np.float64).reshape(-1, chunk), ids)


def _terms(k0: Robot, deform: Deformation, c: Array, xb: Array, rb: Array, wb: Array):
    """One chunk's share: ``G_cx W G_xc``, ``G_cx W r`` and ``sum w |r|^2``."""
    G = cross_gram(k0, deform, xb, c)  # (B m, M m)
    Gw = G * jnp.repeat(wb, rb.shape[1])[:, None]
    return Gw.T @ G, Gw.T @ rb.reshape(-1), jnp.sum(wb * jnp.sum(rb * rb, axis=1))


@partial(jax.jit, static_argnums=7)
def accumulate(k0: Robot, deform: Deformation, c: Array, xs: Array, rs: Array, ws: Array, fold: Array,
               n_folds: int = 1):
    """The normal equations' sums per fold: ``A: (K, M m, M m)``, ``b: (K, M m)``, ``s: (K,)`` from the
    chunks ``xs: (C, B, d)``, residuals ``rs: (C, B, m)`` and weights ``ws: (C, B)`` (:func:`chunked`), each
    chunk in fold ``fold[j]``. A scan over the chunks. A gradient keeps each chunk's kernel block for the
    backward pass (``N m x M m`` in all): the selection runs on at most :data:`MAX_KFOLD_POINTS` measurements,
    where that is at most 144 MB, and recomputing them (``jax.checkpoint``) cost a quarter more time."""
    mm = c.shape[0] * rs.shape[-1]
    terms = partial(_terms, k0, deform, c)

    def body(carry, inp):
        A, b, s = carry
        xb, rb, wb, f = inp
        dA, db, ds = terms(xb, rb, wb)
        return (A.at[f].add(dA), b.at[f].add(db), s.at[f].add(ds)), None

    init = (jnp.zeros((n_folds, mm, mm)), jnp.zeros((n_folds, mm)), jnp.zeros(n_folds))
    return jax.lax.scan(body, init, (xs, rs, ws, fold))[0]


def _cholesky(H: Array, jitter: float = JITTER) -> Array:
    """The lower Cholesky factor of ``H + jitter mean(diag H) I`` (NaN where that is not positive definite)."""
    return jnp.linalg.cholesky(H + jitter * jnp.trace(H) / H.shape[0] * jnp.eye(H.shape[0]))


def solve(A: Array, b: Array, Gcc: Array, s2) -> Array:
    """``P = (A + s2 G_cc + jitter)^-1 b`` by Cholesky (module docstring), ``(M m,)``; NaN where the matrix is
    not positive definite."""
    return jax.scipy.linalg.cho_solve((_cholesky(A + s2 * Gcc), True), b)


@jax.jit
def _weighted_block(k0: Robot, deform: Deformation, c: Array, xb: Array, rb: Array, wb: Array):
    """One chunk's ``W^1/2 G_xc: (B m, M m)`` and ``G_cx W r: (M m,)``."""
    G = cross_gram(k0, deform, xb, c)
    w = jnp.repeat(wb, rb.shape[1])
    return jnp.sqrt(w)[:, None] * G, G.T @ (w * rb.reshape(-1))


def normal_equations(k0: Robot, deform: Deformation, c: Array, xs: Array, rs: Array, ws: Array,
                     progress=None) -> tuple[np.ndarray, np.ndarray]:
    """``A = G_cx W G_xc: (M m, M m)`` and ``b = G_cx W r: (M m,)`` from the chunked data (:func:`chunked`, one
    fold), chunk by chunk on the host: each chunk's kernel block by JAX, its share of ``A`` by BLAS's symmetric
    rank-k update (``syrk``, half the products of ``Gw^T G``). On the CPU XLA's matrix product ran 3.7x slower
    than the BLAS that NumPy links, and syrk 5.3x (docs/decisions.md); elsewhere (an accelerator) the jitted
    :func:`accumulate` does it. ``progress(done, total)`` is called after each chunk."""
    if jax.default_backend() != "cpu":
        A, b, _ = accumulate(k0, deform, c, xs, rs, ws, jnp.zeros(xs.shape[0], dtype=int), 1)
        return np.asarray(A[0]), np.asarray(b[0])
    from scipy.linalg.blas import dsyrk

    xs, rs, ws = np.asarray(xs), np.asarray(rs), np.asarray(ws)  # chunks sliced on the host
    mm = c.shape[0] * rs.shape[-1]
    A, b = np.zeros((mm, mm), order="F"), np.zeros(mm)
    for j in range(xs.shape[0]):
        Gs, bj = _weighted_block(k0, deform, c, xs[j], rs[j], ws[j])
        # Gs^T Gs into the upper triangle, in place: Gs.T is Fortran-ordered, so BLAS reads it without a copy.
        A = dsyrk(1.0, np.asarray(Gs).T, beta=1.0, c=A, trans=0, lower=0, overwrite_c=1)
        b += np.asarray(bj)
        if progress is not None:
            progress(j + 1, xs.shape[0])
    return np.asarray(_symmetric(A)), b


@jax.jit
def _symmetric(U: Array) -> Array:
    """The symmetric matrix whose upper triangle is ``U``'s (in XLA: NumPy's transpose of the lower half took
    0.8 s at 3000 x 3000, as long as five chunks' updates)."""
    return jnp.triu(U) + jnp.triu(U, 1).T


@jax.jit
def _momenta(k0: Robot, deform: Deformation, c: Array, A: Array, b: Array, s2) -> tuple[Array, Array]:
    L = _cholesky(A + s2 * cross_gram(k0, deform, c, c))
    return jax.scipy.linalg.cho_solve((L, True), b), L


class ControlPointFit(NamedTuple):
    """A solved control-point model: momenta ``P: (M, m)``, the lower Cholesky factor of
    ``H = A + s2 G_cc`` (the posterior's, :func:`posterior_blocks`), the sums ``A = G_cx W G_xc``,
    ``b = G_cx W r`` and ``s = sum w |r|^2``, and ``s2 = sigma^2``."""

    P: Array
    factor: np.ndarray
    A: np.ndarray
    b: np.ndarray
    s: float
    s2: float

    @property
    def quad(self) -> float:
        """``r^T C^-1 r`` with ``C = G_xc G_cc^-1 G_cx + s2 W^-1`` the data's covariance under the model's prior
        (unit amplitude), by Woodbury ``(s - b^T P) / s2``: the maximum-likelihood amplitude's numerator."""
        return (self.s - float(self.b @ np.asarray(self.P).reshape(-1))) / self.s2


def _solved(k0, deform, c, A, b, s, s2, m: int) -> ControlPointFit:
    P, L = _momenta(k0, deform, c, jnp.asarray(A), jnp.asarray(b), s2)
    return ControlPointFit(P.reshape(c.shape[0], m), np.asarray(L), A, b, float(s), float(s2))


def control_point_fit(k0: Robot, deform: Deformation, c: Array, xs: Array, rs: Array, ws: Array, s2,
                      progress=None) -> ControlPointFit:
    """The control-point model from the chunked data (:func:`chunked`, one fold): :func:`normal_equations`,
    then :func:`solve`."""
    A, b = normal_equations(k0, deform, c, xs, rs, ws, progress)
    rs, ws = np.asarray(rs), np.asarray(ws)
    return _solved(k0, deform, c, A, b, np.sum(ws * np.sum(rs * rs, axis=-1)), s2, rs.shape[-1])


def reweighted(k0: Robot, deform: Deformation, c: Array, fit: ControlPointFit, x: np.ndarray, r: np.ndarray,
               dw: np.ndarray) -> ControlPointFit:
    """``fit`` with the weights of the measurements ``(x, r)`` changed by ``dw: (n,)``: their rows added to the
    sums (``A + G_cx dW G_xc``, a rank-``n m`` update) and the model solved again, without a pass over the
    other measurements."""
    G = np.asarray(cross_gram(k0, deform, jnp.asarray(x, dtype=jnp.float64), c))  # (n m, M m)
    r = np.asarray(r, dtype=np.float64)
    dws = np.repeat(np.asarray(dw, dtype=np.float64), r.shape[1])
    A = fit.A + G.T @ (dws[:, None] * G)
    b = fit.b + G.T @ (dws * r.reshape(-1))
    return _solved(k0, deform, c, A, b, fit.s + float(dws @ (r.reshape(-1) ** 2)), fit.s2, r.shape[1])


def control_point_momenta(k0: Robot, deform: Deformation, c: Array, xs: Array, rs: Array, ws: Array, s2,
                          progress=None) -> Array:
    """``P: (M, m)`` of the control-point model (:func:`control_point_fit`)."""
    return control_point_fit(k0, deform, c, xs, rs, ws, s2, progress).P


# --- predictive uncertainty -------------------------------------------------------------------------
# The control-point model is the posterior mean of "deterministic training conditional" (DTC) Gaussian process
# regression (Quinonero-Candela and Rasmussen 2005): the prior f = G(., c) P with P ~ N(0, s^2 G_cc^-1) explains
# the measurements, whose noise is s^2 sigma^2 / w_i, and a posture's prior variance is the exact G(xi, xi).
# The posterior of P has covariance s^2 sigma^2 H^-1 (H the normal matrix), so at a posture xi
#
#     Sigma(xi) = s^2 [G(xi, xi) - G(xi, c) G_cc^-1 G(c, xi) + sigma^2 G(xi, c) H^-1 G(c, xi)],
#
# the Nystrom residual (what the control points cannot represent: the prior's, far from them) plus the
# momenta's posterior. With c = x it is the dense posterior exactly (docs/method.md section 15).
# G_cc^-1 only enters the Nystrom residual: a jitter larger than the fit's keeps its factor well conditioned
# and can only widen the residual, by about NYSTROM_JITTER of the prior variance.
NYSTROM_JITTER = 1e-8
# Measurements (an evenly spread subset) whose leave-one-out residuals set the amplitude and the reference std:
# each costs two triangular solves of m (M m)^2 flops, and a mean of 1000 m-dof terms is known to a few per cent.
MAX_UNCERTAINTY_POINTS = 1000
COVARIANCE_CHUNK = 256  # postures per block: G(c, xi) of M m x 256 m doubles (18 MB at M m = 3000, m = 3)


@jax.jit
def nystrom_factor(k0: Robot, deform: Deformation, c: Array) -> Array:
    """The lower Cholesky factor of ``G_cc + NYSTROM_JITTER mean(diag G_cc) I``."""
    return _cholesky(cross_gram(k0, deform, c, c), NYSTROM_JITTER)


@jax.jit
def _prior_blocks(k0: Robot, deform: Deformation, xb: Array) -> Array:
    """The prior blocks ``G(x_j, x_j): (B, m, m)``."""
    return jax.vmap(lambda p: cross_gram(k0, deform, p[None], p[None]))(xb)


@jax.jit
def _rows(k0: Robot, deform: Deformation, c: Array, xb: Array, P: Array):
    """``G(xb, c): (B m, M m)`` and the correction ``G(xb, c) P: (B, m)``."""
    G = cross_gram(k0, deform, xb, c)
    return G, (G @ P.reshape(-1)).reshape(xb.shape[0], -1)


def _lower_solve(Lf: np.ndarray, Gt: np.ndarray) -> np.ndarray:
    """``L^-1 G`` for the Fortran-ordered lower factor ``Lf`` and ``Gt = G(xb, c)^T: (M m, B m)`` (the transpose
    of a C-ordered block: Fortran-ordered, read by BLAS without a copy). BLAS's trsm directly: scipy's
    ``solve_triangular`` copied both and took a quarter longer (0.097 against 0.078 s per chunk of 256
    measurements, M m = 3000, 2-core VM)."""
    from scipy.linalg.blas import dtrsm

    return dtrsm(1.0, Lf, Gt, lower=1)


def _diagonal_blocks(V: np.ndarray, m: int) -> np.ndarray:
    """The ``(B, m, m)`` diagonal blocks of ``V^T V`` for ``V: (K, B m)``."""
    Vb = V.reshape(V.shape[0], -1, m)
    return np.einsum("kia,kib->iab", Vb, Vb)


def posterior_blocks(k0: Robot, deform: Deformation, c: Array, P: Array, Lh: np.ndarray, Lc: np.ndarray,
                     x: np.ndarray, chunk: int = COVARIANCE_CHUNK) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At the postures ``x: (N, d)``, in chunks: the Nystrom residuals ``G(x_j, x_j) - G(x_j, c) G_cc^-1
    G(c, x_j)`` and the momenta's share ``D_j = G(x_j, c) H^-1 G(c, x_j)`` (both ``(N, m, m)``, unit amplitude;
    ``Lh``, ``Lc`` the factors of ``H`` and ``G_cc``), and the corrections ``G(x_j, c) P: (N, m)``. The posterior
    covariance is ``nystrom + sigma^2 D`` (module comment above); triangular solves by the host's BLAS."""
    m = P.shape[1]
    xs, mask, _ = chunked(x, max(1, min(chunk, np.shape(x)[0])))  # padded: one compilation whatever N
    Lhf, Lcf = np.asfortranarray(Lh), np.asfortranarray(Lc)
    out = ([np.zeros((0, m, m))], [np.zeros((0, m, m))], [np.zeros((0, m))])
    for xb in map(jnp.asarray, xs):
        G, corr = (np.asarray(a) for a in _rows(k0, deform, c, xb, P))
        prior = np.asarray(_prior_blocks(k0, deform, xb))
        for acc, val in zip(out, (prior - _diagonal_blocks(_lower_solve(Lcf, G.T), m),
                                  _diagonal_blocks(_lower_solve(Lhf, G.T), m), corr)):
            acc.append(val)
    real = mask.reshape(-1) > 0
    return tuple(np.concatenate(a, axis=0)[real] for a in out)


def joint_posterior(k0: Robot, deform: Deformation, c: Array, Lh: np.ndarray, Lc: np.ndarray, s2: float,
                    x: np.ndarray) -> np.ndarray:
    """``(N m, N m)``: the posterior covariance across the postures ``x`` (unit amplitude, rows ordered
    (posture, coordinate)): ``G(x, x) - G(x, c) G_cc^-1 G(c, x) + s2 G(x, c) H^-1 G(c, x)``."""
    from scipy.linalg import solve_triangular

    xj = jnp.asarray(x, dtype=jnp.float64)
    G = np.asarray(cross_gram(k0, deform, c, xj))
    Vc, Vh = solve_triangular(Lc, G, lower=True), solve_triangular(Lh, G, lower=True)
    J = np.asarray(cross_gram(k0, deform, xj, xj)) - Vc.T @ Vc + s2 * (Vh.T @ Vh)
    return 0.5 * (J + J.T)  # exactly symmetric (the kernel's cross terms round apart)


def loo_residuals(k0: Robot, deform: Deformation, c: Array, P: Array, Lh: np.ndarray, x: np.ndarray,
                  r: np.ndarray, w: np.ndarray, chunk: int = COVARIANCE_CHUNK, progress=None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Exact leave-one-out residuals ``e: (N, m)`` of every measurement (:func:`loo_blocks`' Woodbury form,
    ``e_j = (I - w_j D_j)^-1 (r_j - G(x_j, c) P)``; for ``w_j = 0``, a measurement left out, its prediction's
    residual from the others) and their noise-variance inflation ``v_j = tr(I + w_j D_j (I - w_j D_j)^-1) / m``
    (the model's leave-one-out variance over the noise's, as ``core.robust.loo_standardized`` gives densely),
    in chunks: one triangular solve of ``m (M m)^2`` flops per measurement, as many as the normal equations'.
    ``progress(done, total)`` after each chunk."""
    r = np.asarray(r, dtype=np.float64)
    m = r.shape[1]
    # Padded to whole chunks (chunked): one compiled block function whatever N.
    xs, rs, ws, mask, _ = chunked(x, max(1, min(chunk, r.shape[0])), r, w)
    e, v = np.empty_like(rs), np.empty(ws.shape)
    Lf = np.asfortranarray(Lh)
    for k in range(xs.shape[0]):
        G, corr = (np.asarray(a) for a in _rows(k0, deform, c, jnp.asarray(xs[k]), P))
        wD = ws[k][:, None, None] * _diagonal_blocks(_lower_solve(Lf, G.T), m)
        inv = np.linalg.inv(np.eye(m) - wD)
        e[k] = np.einsum("jab,jb->ja", inv, rs[k] - corr)
        v[k] = 1.0 + np.trace(wD @ inv, axis1=1, axis2=2) / m
        if progress is not None:
            progress(k + 1, xs.shape[0])
    real = mask.reshape(-1) > 0
    return e.reshape(-1, m)[real], v.reshape(-1)[real]


def loo_blocks(nystrom: np.ndarray, D: np.ndarray, residual: np.ndarray, w: np.ndarray, s2: float):
    """Leave-one-out residuals ``e: (n, m)`` of measurements in the fit and their covariance ``C: (n, m, m)``
    (unit amplitude), from :func:`posterior_blocks` at them and their training residuals ``r_j - G(x_j, c) P``.

    Without measurement ``j`` the normal matrix loses ``w_j G(c, x_j) G(x_j, c)``; by Woodbury
    ``e_j = (I - w_j D_j)^-1 (r_j - G(x_j, c) P)`` exactly, the momenta's share becomes
    ``D_j (I - w_j D_j)^-1``, and ``C_j = nystrom_j + s2 D_j (I - w_j D_j)^-1 + s2 / w_j I`` adds the noise."""
    m = D.shape[1]
    eye = np.eye(m)
    w = np.asarray(w, dtype=np.float64)[:, None, None]
    inv = np.linalg.inv(eye - w * D)
    e = np.einsum("jab,jb->ja", inv, residual)
    return e, nystrom + s2 * (D @ inv) + (s2 / w) * eye


def kfold_objective(k0: Robot, deform: Deformation, c: Array, xs: Array, rs: Array, ws: Array, fold: Array,
                    n_folds: int, s2) -> Array:
    """The K-fold cross-validated mean squared error ``sum_k sum_{i in k} w_i |r_i - G(x_i, c) P_k|^2 / sum w``
    (module docstring: ``P_k`` fitted without fold ``k``, from the per-fold sums). Differentiable in the
    kernels (``deform``) and ``s2``. The expansion of each fold's error cancels about ``|r|^2 / |e|^2`` of its
    digits (1e4 for a millimetre error fitted to 10 micrometres): the callers floor the objective well above
    that rounding."""
    A, b, s = accumulate(k0, deform, c, xs, rs, ws, fold, n_folds)
    Gcc = cross_gram(k0, deform, c, c)
    At, bt = jnp.sum(A, axis=0), jnp.sum(b, axis=0)

    def held_out(Ak, bk, sk):
        Pk = solve(At - Ak, bt - bk, Gcc, s2)
        return sk - 2.0 * Pk @ bk + Pk @ (Ak @ Pk)

    return jnp.sum(jax.vmap(held_out)(A, b, s)) / jnp.sum(ws)


def fold_ids(n: int, n_folds: int = FOLDS, seed: int = 0) -> np.ndarray:
    """Fold of each of ``n`` measurements: a seeded random permutation dealt round-robin (sizes differ by at
    most one)."""
    if n < n_folds:
        raise ValueError(f"{n_folds}-fold cross-validation needs at least {n_folds} measurements, got {n}")
    ids = np.empty(n, dtype=int)
    ids[np.random.default_rng(seed).permutation(n)] = np.arange(n) % n_folds
    return ids


@partial(jax.jit, static_argnums=5)
def _predict_chunks(k0: Robot, deform: Deformation, c: Array, P: Array, xs: Array, tangent: bool) -> Array:
    """``k0(x) + G(x, c) P`` (or its tangent Jacobian ``(B, m, d)`` when ``tangent``) chunk by chunk."""
    from diffeocal.core.linear import linear_predict

    def point(p):
        z = linear_predict(k0, deform, c, P, p[None])[0]
        return z, z

    def one(xb):
        if not tangent:
            return linear_predict(k0, deform, c, P, xb)
        Jz, z = jax.vmap(jax.jacfwd(point, has_aux=True))(xb)
        return jax.vmap(deform.task.tangent)(z, Jz)

    return jax.lax.map(one, xs)


def predict(k0: Robot, deform: Deformation, c: Array, P: Array, x: np.ndarray, chunk: int = 4 * DEFAULT_CHUNK,
            jacobian: bool = False) -> np.ndarray:
    """The control-point model's task points ``k1(x)`` (or, with ``jacobian``, their tangent Jacobians
    ``(N, m, d)``), in chunks of ``chunk`` configurations: memory ``O(chunk m M m)`` whatever ``N``."""
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    chunk = max(1, min(chunk, n))
    xs, mask, _ = chunked(x, chunk)
    out = np.asarray(_predict_chunks(k0, deform, c, P, jnp.asarray(xs), jacobian))
    return out.reshape(-1, *out.shape[2:])[mask.reshape(-1) > 0]


def residuals(k0: Robot, task, x, y) -> np.ndarray:
    """``r = y - k0(x)`` in the task space's tangent coordinates."""
    from diffeocal.core.cbd import nominal_jit

    return np.asarray(task.minus(jnp.asarray(y), nominal_jit(k0, jnp.asarray(x), task)[0]))


# --- control points and their number ------------------------------------------------------------------
def _features(x: np.ndarray, revolute) -> np.ndarray:
    """Euclidean features of joint configurations for k-means: ``(cos q, sin q)`` for a revolute joint (the
    torus kernel's geometry: angles near +-pi are close), ``q`` for a prismatic one (metres)."""
    x = np.asarray(x, dtype=np.float64)
    rev = np.asarray(revolute, dtype=bool)
    return np.concatenate([np.cos(x[:, rev]), np.sin(x[:, rev]), x[:, ~rev]], axis=1)


def choose_control_points(x: np.ndarray, count: int, revolute, seed: int = 0) -> np.ndarray:
    """``count`` control points among the configurations ``x: (N, d)``: the indices (sorted, distinct) of the
    measurements nearest to the centres of a seeded k-means (scikit-learn, k-means++ start, one run) on
    :func:`_features`. ``count >= N`` returns every measurement.

    Snapped to measured configurations rather than the centres themselves: a centre of ``(cos, sin)`` features
    is not on the torus, a snapped point lies where the robot was measured (within its joint limits and the
    kernels' support), and ``count = N`` gives the dense model exactly. Two centres that snap to one
    measurement are merged, so fewer than ``count`` may come back (only on heavily duplicated data)."""
    n = x.shape[0]
    if count >= n:
        return np.arange(n)
    from sklearn.cluster import KMeans, MiniBatchKMeans

    f = _features(x, revolute)
    # Full Lloyd iterations cost N M d each; past 2e4 measurements mini-batches reach the same spread sooner.
    km = (KMeans(n_clusters=count, n_init=1, random_state=seed) if n <= 20000 else
          MiniBatchKMeans(n_clusters=count, n_init=1, random_state=seed, batch_size=4096))
    km.fit(f)
    from sklearn.metrics import pairwise_distances_argmin  # in blocks: no M x N distance matrix

    return np.unique(pairwise_distances_argmin(km.cluster_centers_, f))


# --- hyperparameters by K-fold cross-validation ----------------------------------------------------------
# Measurements a K-fold selection uses at most (an evenly spread subset): each evaluation with its gradient
# costs about 8 N m (M m)^2 flops (N = 1000, M = 300 control points: 9 s on the shared 2-core VM).
MAX_KFOLD_POINTS = 1000
CV_FLOOR = 1e-6  # the objective's floor relative to |r|^2: the expansion's rounding (kfold_objective)


def _kfold_log(theta, sigma, k0, c, xs, rs, ws, fold, floor2, group, revolute, task, fixed_sigma, n_folds):
    """``log max(K-fold mean squared error, floor2)`` at the log-parameters ``theta`` (layout of
    :func:`diffeocal.core.hyper._unpack`)."""
    from diffeocal.core.hyper import _unpack
    from diffeocal.core.kernels import GaussianKernel, TorusKernel

    b, a, g, s = _unpack(theta, sigma, group, fixed_sigma)
    d = Deformation(TorusKernel(b, g, revolute), GaussianKernel(a), task=task)
    return jnp.log(jnp.maximum(kfold_objective(k0, d, c, xs, rs, ws, fold, n_folds, s**2), floor2))


# Module level: compiled once per data shape, reused by every selection of a process.
kfold_value_and_grad = jax.jit(jax.value_and_grad(_kfold_log), static_argnums=(9, 10, 11, 12, 13))


def select_kfold(k0: Robot, x, y, c, start: dict, limits: dict, *, per_joint: bool, task, weights=None,
                 sigma: float | None = None, n_folds: int = FOLDS, seed: int = 0,
                 max_points: int | None = MAX_KFOLD_POINTS, chunk: int = DEFAULT_CHUNK, max_iter: int = 15,
                 progress: Callable[[str], None] | None = None):
    """The control-point model's hyperparameters by ``n_folds``-fold cross-validation (seeded folds): L-BFGS-B
    on :func:`kfold_objective`'s logarithm over the log-parameters of :func:`diffeocal.core.hyper._unpack`
    (widths per joint or per kind of joint, task width, gamma and, unless given, sigma), in the search box of
    :func:`diffeocal.core.hyper.select_hyperparameters` with ``limits`` (``default_limits``: the loosest box
    of the joints sharing a width; sigma in ``[1e-9, max(1, max |r|)]``), from ``start`` (a
    :class:`~diffeocal.core.hyper.Selection`'s hyperparameters, typically the dense leave-one-out choice on a
    subset). At most ``max_iter`` iterations: from the leave-one-out start the cross-validated error moved by
    2.5% in 13 iterations (6-axis arm, N = 1000, 100 control points), and each costs seconds.
    Gradients by autodiff through the chunked accumulation. With more than ``max_points``
    measurements an evenly spread subset of that many is used (each evaluation costs ``O(N M^2 m^3)``).
    ``progress(message)`` hears each iteration (each costs seconds at N = 5000).
    Returns a :class:`~diffeocal.core.hyper.Selection` whose ``loo_rms`` is the cross-validated RMS."""
    import scipy.optimize

    from diffeocal.core.hyper import MAX_LINE_SEARCH, Selection, _at_limits, _unpack, iteration_reporter

    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    w = np.ones(x.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    if max_points is not None and x.shape[0] > max_points:
        keep = np.unique(np.linspace(0, x.shape[0] - 1, max_points).round().astype(int))
        x, y, w = x[keep], y[keep], w[keep]
    n = x.shape[1]
    revolute = tuple(bool(v) for v in k0.revolute)
    r = residuals(k0, task, x, y)
    group = np.arange(n) if per_joint else np.unique(np.asarray(revolute), return_inverse=True)[1].reshape(n)
    nb = int(group.max()) + 1
    fixed_sigma = sigma is not None
    names = ["joint_width"] * nb + ["task_width", "gamma"] + ([] if fixed_sigma else ["sigma"])
    b0 = np.broadcast_to(np.asarray(start["joint_width"], dtype=float), (n,))
    lo, hi = (np.broadcast_to(np.asarray(v, dtype=float), (n,)) for v in limits["joint_width"])
    bounds = [(np.log(lo[group == i].min()), np.log(hi[group == i].max())) for i in range(nb)]
    bounds += [tuple(np.log(limits["task_width"])), tuple(np.log(limits["gamma"]))]
    theta0 = [*(np.log(b0[group == i]).mean() for i in range(nb)), np.log(start["task_width"]), np.log(start["gamma"])]
    if not fixed_sigma:
        bounds.append((np.log(1e-9), np.log(max(1.0, float(np.max(np.abs(r)))))))
        theta0.append(np.log(start["sigma"]))
    bounds = [(float(a), float(b)) for a, b in bounds]
    theta0 = np.clip(np.asarray(theta0, dtype=float), [a for a, _ in bounds], [b for _, b in bounds])

    xs, rs, ws, mask, fold = chunked(x, min(chunk, -(-x.shape[0] // n_folds)), r, w, fold=fold_ids(x.shape[0], n_folds, seed))
    args = (k0, jnp.asarray(c), jnp.asarray(xs), jnp.asarray(rs), jnp.asarray(ws * mask), jnp.asarray(fold))
    floor2 = jnp.float64(CV_FLOOR**2 * float(np.mean(np.sum(r * r, axis=1))))
    group_t = tuple(int(v) for v in group)
    sigma_arg = jnp.float64(sigma if fixed_sigma else 0.0)

    def fun(theta):
        v, g = kfold_value_and_grad(jnp.asarray(theta), sigma_arg, *args, floor2, group_t, revolute, task,
                                    fixed_sigma, n_folds)
        v, g = float(v), np.asarray(g)
        if not np.isfinite(v) or not np.all(np.isfinite(g)):
            return 1e10, np.zeros_like(theta)
        return v, g

    if max_iter == 0:
        res = scipy.optimize.OptimizeResult(x=theta0, fun=fun(theta0)[0], nit=0)
    else:
        said = None if progress is None else iteration_reporter(progress, f"{n_folds}-fold selection", max_iter,
                                                                "cross-validated")
        res = scipy.optimize.minimize(fun, theta0, jac=True, method="L-BFGS-B", bounds=bounds,
                                      options={"maxiter": max_iter, "maxls": MAX_LINE_SEARCH}, callback=said)
    b, a, g, s = _unpack(jnp.asarray(res.x), sigma_arg, group_t, fixed_sigma)
    return Selection(tuple(float(v) for v in np.asarray(b)), float(a), float(g), float(s),
                     float(np.sqrt(np.exp(res.fun))), int(res.nit), per_joint, float("nan"),
                     _at_limits(np.asarray(res.x), bounds, names, group))
