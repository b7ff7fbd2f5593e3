"""Drift checks: has the robot changed since it was calibrated? (``diffeocal drift`` and ``diffeocal validate``)

**Two calibrations** ``a`` and ``b`` of one robot (:func:`compare_models`) are compared at ``M`` postures
``q_j`` sampled uniformly (seeded) within the joint limits: the change ``d_j = k1_b(q_j) - k1_a(q_j)`` (the
position, and for full poses the rotation ``log(R_b R_a^T)`` in radians). Each calibration's prediction
carries its posterior covariance (docs/method.md section 15, the model's error alone, without measurement
noise); the two were fitted on independent measurements, so under "no change" ``d ~ N(0, C)`` with
``C = C_a + C_b`` (a first-order statement: the errors of the two models also share the robot's unmodelled
part, which makes ``C_a + C_b`` err on the wide side). The test statistic is the mean squared Mahalanobis
length of the change over the postures,

    ``T = (1/M) sum_j d_j^T C_jj^-1 d_j``,

``C_jj`` the ``D x D`` block of posture ``j`` (``D`` = 2 or 3 position coordinates, 6 for poses). Under no change
``E T = D`` whatever the correlation between postures; that correlation (neighbouring postures share their
errors: smooth fields) sets its spread. Where both models give the covariance across postures (the kernel
stages and the parametric stage: :func:`joint_covariance`), ``T`` is a weighted sum of chi-square variables,
``T = (1/M) sum_k lambda_k z_k^2`` with ``lambda`` the eigenvalues of ``W^1/2 C W^1/2`` (``W`` the blockwise
inverse), and its p-value is computed exactly (Imhof's integral, :func:`weighted_chi2_sf`). Where a model gives
its posture-wise covariance only (the GP residual), the p-value is a bound valid under any correlation:
``T`` is a mean of ``chi^2_D`` variables, so for every ``k < T``,
``P(T >= t) <= E(chi^2_D - k)_+ / (t - k)`` (Jensen: the mean is below a single variable in convex order;
:func:`mean_chi2_bound`), which is conservative. Where a model has no uncertainty at all (the nominal model, a
file written before it was stored) only the threshold decides, and the report says so.

The robot counts as **drifted** when the change is significant (``p < alpha``) and larger than the user's
``threshold`` (metres) somewhere: the largest position change over the postures inside both models' measured
regions (``extrapolation_ratio`` at most ``EXTRAPOLATION_FACTOR``) exceeds it (``threshold = 0``: any
significant change). The report also says where the change lies: for each joint, how much of the spread of
the position change its value explains (between-bin variance over total variance, 6 bins of its range: the
correlation ratio ``eta^2``) and the bin where the change is largest; and, where the models have them, the
differences of the parametric stages' parameters (with the combined standard deviation) and the kernel norm
of the difference of the kernel stages' fields (:func:`field_distance`).

**New measurements** against one calibration (:func:`validate`): the residuals ``e_i = y_i - k1(q_i)``
against the predictive covariance with the model's noise estimate (what a new measurement scatters by,
``predictive_covariance(q, noise=True)``): the fractions within 1 and 2 sigma per coordinate, the same
statistic ``T`` with the residuals' covariance across measurements (the model's error is shared, the
noise is not), its p-value, and the error statistics. Out of calibration when ``p < alpha`` and the largest
position error exceeds ``threshold``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from diffeocal.calibrators.base import UncertaintyUnavailable
from diffeocal.core.uncertainty import EXTRAPOLATION_FACTOR
from diffeocal.robots.coupled import couplings
from diffeocal.robots.limits import sampling_range
from diffeocal.robots.markers import n_points
from diffeocal.core.errors import error_norms

ALPHA = 0.01  # default significance level of both checks
COORDINATES = 900  # drift compares the models at COORDINATES // D postures by default (300 for 3-D positions, 150
#                    for poses): the exact null needs the eigenvalues of an (M D)-square matrix (3.5 s at 900 on
#                    one shared core), and neighbouring postures share their errors, so more add little
BINS = 6  # bins per joint range for the regions that changed most


# --------------------------------------------------------------------------------------------------------------
# Null distributions of the statistic
def weighted_chi2_sf(x: float, lam) -> float:
    """``P(sum_k lam_k z_k^2 > x)`` for independent standard normal ``z_k`` and ``lam_k >= 0`` (Imhof 1961):
    ``1/2 + (1/pi) int_0^inf sin(theta(u)) / (u rho(u)) du`` with ``theta = sum_k arctan(lam_k u) / 2 - x u / 2``,
    ``rho = prod_k (1 + lam_k^2 u^2)^(1/4)``. Eigenvalues below ``1e-12`` of the largest are dropped."""
    from scipy.integrate import quad

    lam = np.asarray(lam, dtype=float).ravel()
    if lam.size == 0 or lam.max() <= 0:
        return 1.0 if x < 0 else 0.0
    scale = lam.max()
    lam = lam[lam > 1e-12 * scale] / scale
    x = float(x) / scale
    if x <= 0:
        return 1.0
    if lam.size <= 2:  # Imhof's integrand decays like u^(-1 - K/2): too slowly for K < 3, where it is 1-D
        return _two_weights_sf(x, lam)
    l2 = lam**2
    half = 0.5 * x  # theta(u) = phi(u) - half u, phi(u) = sum_k arctan(lam_k u) / 2

    def phi_rho(u):
        return 0.5 * np.sum(np.arctan(lam * u)), 0.25 * np.sum(np.log1p(l2 * u * u))

    def integrand(u):
        if u == 0.0:
            return 0.5 * (lam.sum() - x)
        phi, logrho = phi_rho(u)
        return 0.0 if logrho > 700 else math.sin(phi - half * u) / (u * math.exp(logrho))

    def part(u, which):  # sin(phi - w u) = sin(phi) cos(w u) - cos(phi) sin(w u): the slowly varying factors
        phi, logrho = phi_rho(u)
        if logrho > 700:
            return 0.0
        return (math.sin(phi) if which == "cos" else -math.cos(phi)) / (u * math.exp(logrho))

    # The envelope 1 / (u rho(u)) falls below e^-34 (1e-15) at u_end. Where [0, u_end] holds few periods of the
    # oscillation (many weights: rho grows fast), quadrature over it in pieces of 20 periods, the rest dropped;
    # else (few weights, a slow tail) [0, u0] directly (u0: 1, or two periods where they are short) and beyond
    # it the oscillation cos/sin(half u) times smooth decaying factors: QUADPACK's Fourier integral on the
    # half-line (QAWF).
    u_end = 1.0
    while u_end < 1e7 and math.log(u_end) + phi_rho(u_end)[1] < 34.0:
        u_end *= 2.0
    period = 4 * np.pi / x
    if u_end / period <= 400:
        cuts = np.linspace(0.0, u_end, int(np.ceil(u_end / (20 * period))) + 2)
        total = sum(quad(integrand, lo, hi, limit=200, epsabs=1e-15, epsrel=1e-11)[0]
                    for lo, hi in zip(cuts[:-1], cuts[1:]))
    else:
        u0 = min(1.0, 2 * period)
        total = quad(integrand, 0.0, u0, limit=200, epsabs=1e-13, epsrel=1e-11)[0]
        for w in ("cos", "sin"):
            total += quad(part, u0, np.inf, args=(w,), weight=w, wvar=half, limlst=200, epsabs=1e-13)[0]
    return float(min(max(0.5 + total / np.pi, 0.0), 1.0))


def _two_weights_sf(x: float, lam) -> float:
    """``P(l1 z1^2 + l2 z2^2 > x)`` for one or two weights: ``P(z1^2 > x / l1) + int_0^(x/l1) P(z2^2 > (x - l1 t) / l2)
    f_1(t) dt`` (``t = s^2``, so that the integrand has no singularity)."""
    from scipy.integrate import quad
    from scipy.stats import chi2, norm

    l1 = float(lam.max())
    if lam.size == 1:
        return float(chi2.sf(x / l1, 1))
    l2 = float(lam.min())
    top = math.sqrt(x / l1)
    # t = s^2 with s ~ |z1|: density 2 phi(s) on s >= 0
    inner = quad(lambda s_: 2 * norm.pdf(s_) * chi2.sf(max(x - l1 * s_ * s_, 0.0) / l2, 1), 0.0, top,
                 epsabs=1e-13, epsrel=1e-10, limit=200)[0]
    return float(min(max(chi2.sf(x / l1, 1) + inner, 0.0), 1.0))


def mean_chi2_bound(t: float, dof: int) -> float:
    """An upper bound on ``P(T >= t)`` for ``T`` the mean of ``chi^2_dof`` variables under any dependence:
    ``min_{k < t} E(X - k)_+ / (t - k)``, ``X ~ chi^2_dof`` (Markov's inequality on ``(T - k)_+``, and
    ``E(T - k)_+ <= E(X - k)_+`` by Jensen's inequality), with ``E(X - k)_+ = dof sf_{dof+2}(k) - k sf_dof(k)``."""
    from scipy.optimize import minimize_scalar
    from scipy.stats import chi2

    if t <= dof:
        return 1.0

    def bound(k):
        return (dof * chi2.sf(k, dof + 2) - k * chi2.sf(k, dof)) / (t - k)

    res = minimize_scalar(bound, bounds=(0.0, t * (1 - 1e-9)), method="bounded", options={"xatol": 1e-10 * t})
    return float(min(1.0, bound(res.x), bound(0.0)))


# --------------------------------------------------------------------------------------------------------------
# Covariances across postures
def _inner(cal):
    """The fitted estimator behind ``cal`` (an ``auto`` estimator's chosen pipeline)."""
    return getattr(cal, "chosen_", cal)


def _kernel_joint(stage, q, H=None, h=None) -> np.ndarray:
    """``(M m, M m)``: the kernel stage's posterior covariance across the postures ``q`` (tangent coordinates;
    ``core.uncertainty.posterior_covariance`` without the restriction to diagonal blocks), with the
    universal-kriging term of a mean fitted on the columns of ``H: (N m, p)`` (``h: (M, m, p)`` at ``q``)."""
    import jax.numpy as jnp
    from scipy.linalg import solve_triangular

    from diffeocal.core.linear import cross_gram_jit

    u = stage._uncertainty()
    L = stage._factor()
    x = jnp.asarray(stage._train_x())
    qj = jnp.asarray(q)
    prior = np.asarray(cross_gram_jit(stage.robot, stage.deformation, qj, qj))
    cross = np.asarray(cross_gram_jit(stage.robot, stage.deformation, x, qj))
    V = solve_triangular(L, cross, lower=True)
    cov = prior - V.T @ V
    if H is not None:
        norms = np.linalg.norm(H, axis=0)
        dsc = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 0.0)
        W = solve_triangular(L, H * dsc, lower=True)
        lam, U = np.linalg.eigh(W.T @ W)
        keep = lam > 1e-10 * max(lam.max(initial=0.0), 0.0)
        R = (h.reshape(-1, h.shape[2]) * dsc).T - W.T @ V
        Z = (U[:, keep] / np.sqrt(lam[keep])).T @ R
        cov = cov + Z.T @ Z
    return u["amplitude"] * 0.5 * (cov + cov.T)


def joint_covariance(cal, q, frame: str = "sensor") -> np.ndarray | None:
    """``(M D, M D)``: the posterior covariance of ``cal``'s predictions at the postures ``q`` across postures
    (the model's error alone, no measurement noise; rows ordered (posture, coordinate), units of
    :meth:`Calibrator.predictive_covariance`: metres, and radians for a pose's rotation), or None where the
    method gives posture-wise blocks only (the GP residual). Raises :class:`UncertaintyUnavailable` where the
    model has no uncertainty. Its diagonal blocks are ``cal.predictive_covariance(q)``. ``frame="base"``: of
    ``predict_in(q, "base")`` in the sensor frame's axes (the sensor frame's parameters held, as
    :meth:`Calibrator.predictive_covariance` holds them; :func:`_rotate` then turns it)."""
    from diffeocal.calibrators.diffeo import DiffeoCalibrator
    from diffeocal.calibrators.hybrid import ParametricThen
    from diffeocal.calibrators.parametric import ParametricCalibrator

    est = _inner(cal)
    q = np.asarray(q, dtype=np.float64)
    if isinstance(est, ParametricThen) and getattr(est.second_, "sparse_", False):  # the two stages add
        h = est.parametric_.parameter_jacobian(q, frame)
        h = h.reshape(-1, h.shape[2])
        cov = est.second_._joint_covariance(q) + h @ est.parametric_._uncertainty()["covariance"] @ h.T
    elif getattr(est, "sparse_", False):
        cov = est._joint_covariance(q)
    elif isinstance(est, ParametricThen) and isinstance(est.second_, DiffeoCalibrator):
        par = est.parametric_
        H = par.parameter_jacobian(est.second_._train_x())
        cov = _kernel_joint(est.second_, q, H.reshape(-1, H.shape[2]), par.parameter_jacobian(q, frame))
    elif isinstance(est, DiffeoCalibrator):
        cov = _kernel_joint(est, q)
    elif isinstance(est, ParametricCalibrator):
        P = est._uncertainty()["covariance"]
        h = est.parameter_jacobian(q, frame)
        h = h.reshape(-1, h.shape[2])
        cov = h @ P @ h.T
    else:
        est.predictive_covariance(q[:1])  # raises UncertaintyUnavailable where there is none at all
        return None
    if est.task == "pose":  # tangent (v, L omega) -> (v, omega)
        s = np.tile(np.r_[np.ones(3), np.full(3, 1.0 / est.orientation_scale)], q.shape[0])
        cov = cov * s[:, None] * s[None, :]
    return cov


GAUGE_RCOND = 1e-8  # singular values of the column-scaled parameter Jacobian below this, relative: a gauge direction


def _gauge(cal, q) -> np.ndarray | None:
    """``(M D, k)``: how ``predict_in(q, "base")`` moves (sensor frame's axes, units of :func:`joint_covariance`)
    along the ``k`` directions of the parametric stage's parameters that move no sensor-frame prediction at
    ``q`` and mix the sensor frame with the robot's (a base rotation about the first joint's axis against that
    joint's offset, a shift along it against its ``d``). The data cannot tell those apart, so two calibrations
    of one unchanged robot split them differently (each from its own closed-form start of the sensor frame),
    and their base-frame predictions differ there. None without a parametric stage that identified a base."""
    from diffeocal.calibrators.parametric import ParametricCalibrator

    est = _inner(cal)
    par = est if isinstance(est, ParametricCalibrator) else getattr(est, "parametric_", None)
    if par is None or not any(lab.startswith("base.") for lab in par.selected):
        return None
    h = par.parameter_jacobian(q)
    h = h.reshape(-1, h.shape[2])
    norms = np.linalg.norm(h, axis=0)
    scale = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 0.0)
    _, sv, Vt = np.linalg.svd(h * scale, full_matrices=False)
    null = Vt[sv <= GAUGE_RCOND * max(sv.max(initial=0.0), 1e-300)] * scale  # (k, p), parameter units
    hb = par.parameter_jacobian(q, "base")
    A = hb.reshape(-1, hb.shape[2]) @ null.T
    A = A[:, np.linalg.norm(A, axis=0) > GAUGE_RCOND * max(np.linalg.norm(hb), 1e-300)]
    if est.task == "pose":  # tangent (v, L omega) -> (v, omega)
        A = A * np.tile(np.r_[np.ones(3), np.full(3, 1.0 / est.orientation_scale)], q.shape[0])[:, None]
    return A if A.shape[1] else None


def _without_gauge(models, q, d: np.ndarray, C: np.ndarray | None):
    """``(d, C, k)``: the base-frame changes ``d: (M, D)`` and their covariance without what a motion along the
    models' gauge directions (:func:`_gauge`, turned into the base frame) explains: ``P d`` and ``P C P`` with
    ``P`` the projector onto the complement (a least-squares fit of those motions taken out; under no change
    ``P d`` is zero-mean with covariance ``P C P`` whatever the split, so the test stays exact). ``k``: the
    directions taken out."""
    M, D = d.shape
    A = []
    for cal in models:
        g = _gauge(cal, q)
        if g is not None:
            A.append(np.einsum("ab,mbk->mak", _base_turn(cal, D), g.reshape(M, D, -1)).reshape(M * D, -1))
    if not A:
        return d, C, 0
    U, sv, _ = np.linalg.svd(np.hstack(A), full_matrices=False)
    U = U[:, sv > 1e-10 * sv.max()]
    flat = d.reshape(-1)
    flat = flat - U @ (U.T @ flat)
    if C is not None:
        CU = C @ U
        C = C - CU @ U.T - U @ CU.T + U @ (U.T @ CU) @ U.T
    return flat.reshape(M, D), C, U.shape[1]


def _blocks(C: np.ndarray, M: int, D: int) -> np.ndarray:
    """The ``(M, D, D)`` diagonal blocks of ``C: (M D, M D)``."""
    idx = np.arange(M)
    return C.reshape(M, D, M, D)[idx, :, idx, :]


def _block_pinv_sqrt(B: np.ndarray, rcond: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """``(W^1/2, rank)`` per block: the symmetric square root of the pseudo-inverse of each ``(D, D)`` block."""
    lam, U = np.linalg.eigh(B)
    keep = lam > rcond * np.maximum(lam.max(axis=1, keepdims=True), 1e-300)
    inv_sqrt = np.where(keep, 1.0 / np.sqrt(np.where(keep, lam, 1.0)), 0.0)
    return np.einsum("mab,mb,mcb->mac", U, inv_sqrt, U), keep.sum(axis=1)


@dataclass(frozen=True)
class Significance:
    """The statistic ``T`` (mean squared Mahalanobis length over ``n`` postures or measurements; ``dof`` its mean
    under the null: the coordinates per posture) and its p-value. ``method``: ``"joint"`` (the exact null with the
    covariance across postures), ``"bound"`` (posture-wise covariances only: a bound under any correlation) or
    ``"none"`` (no uncertainty: ``statistic`` and ``p_value`` are None). ``effective_dof``: the null's
    ``(sum lambda)^2 / sum lambda^2``, how many independent chi-square(1) terms ``T`` is worth (joint only)."""

    method: str
    statistic: float | None
    dof: int
    p_value: float | None
    n: int
    effective_dof: float | None = None
    mahalanobis: np.ndarray | None = field(default=None, repr=False)  # (n,) per posture, d_j^T C_jj^-1 d_j


def significance(d: np.ndarray, C: np.ndarray | None = None, blocks: np.ndarray | None = None) -> Significance:
    """:class:`Significance` of the changes ``d: (M, D)`` with covariance ``C: (M D, M D)`` across postures, or
    its blocks ``(M, D, D)`` alone (a bound, :func:`mean_chi2_bound`)."""
    d = np.asarray(d, dtype=float)
    M, D = d.shape
    B = _blocks(C, M, D) if C is not None else np.asarray(blocks, dtype=float)
    S, rank = _block_pinv_sqrt(B)
    w = np.einsum("mab,mb->ma", S, d)
    maha = np.einsum("ma,ma->m", w, w)
    T = float(maha.mean())
    dof = int(rank.max())
    if C is None:
        return Significance("bound", T, dof, mean_chi2_bound(T, dof), M, None, maha)
    Sb = np.zeros((M * D, M * D))
    for j in range(M):
        Sb[j * D:(j + 1) * D, j * D:(j + 1) * D] = S[j]
    lam = np.linalg.eigvalsh(Sb @ C @ Sb)
    lam = np.clip(lam, 0.0, None)
    eff = float(lam.sum() ** 2 / max(np.sum(lam**2), 1e-300))
    return Significance("joint", T, dof, weighted_chi2_sf(M * T, lam), M, eff, maha)


# --------------------------------------------------------------------------------------------------------------
# Where the change lies
@dataclass(frozen=True)
class JointRegion:
    """How much joint ``joint`` (0-based; ``name``) explains of the position change: ``eta2`` (between-bin over
    total variance of ``|d|`` over :data:`BINS` bins of the sampled range), the bin ``(lo, hi)`` where the mean
    change is largest (``peak``, metres) against the mean over all postures (``overall``), and the mean change
    per bin ``profile``."""

    joint: int
    name: str
    eta2: float
    lo: float
    hi: float
    peak: float
    overall: float
    edges: tuple[float, ...]
    profile: tuple[float, ...]


def joint_regions(q: np.ndarray, change: np.ndarray, names=None, bins: int = BINS) -> tuple[JointRegion, ...]:
    """:class:`JointRegion` of every joint, the largest ``eta2`` first. ``change: (M,)`` (metres)."""
    q, change = np.asarray(q, dtype=float), np.asarray(change, dtype=float)
    total = float(np.var(change))
    out = []
    for j in range(q.shape[1]):
        edges = np.linspace(q[:, j].min(), q[:, j].max(), bins + 1)
        k = np.clip(np.searchsorted(edges, q[:, j], side="right") - 1, 0, bins - 1)
        means = np.array([change[k == b].mean() if np.any(k == b) else np.nan for b in range(bins)])
        counts = np.bincount(k, minlength=bins)
        ok = counts > 0
        between = float(np.sum(counts[ok] * (means[ok] - change.mean()) ** 2) / change.size)
        b = int(np.nanargmax(means))
        out.append(JointRegion(j, names[j] if names else f"q{j + 1}", between / total if total > 0 else 0.0,
                               float(edges[b]), float(edges[b + 1]), float(means[b]), float(change.mean()),
                               tuple(float(e) for e in edges), tuple(float(v) for v in means)))
    return tuple(sorted(out, key=lambda r: -r.eta2))


# --------------------------------------------------------------------------------------------------------------
# The diffeomorphisms themselves
@dataclass(frozen=True)
class FieldDistance:
    """The kernel norm of the difference of the two models' kernel-stage fields, ``|v_b - v_a|`` in the RKHS of
    their common kernels (``value``; ``task`` and ``joint`` its squared parts, ``norm_a``, ``norm_b`` each field's
    own norm), or ``value`` None with ``reason`` where it is not defined."""

    value: float | None
    reason: str
    task: float | None = None
    joint: float | None = None
    norm_a: float | None = None
    norm_b: float | None = None


def _kernel_stage(cal):
    from diffeocal.calibrators.diffeo import DiffeoCalibrator

    est = _inner(cal)
    stage = getattr(est, "second_", est)
    return stage if isinstance(stage, DiffeoCalibrator) else None


def field_distance(a, b, names=("a", "b")) -> FieldDistance:
    """``|v_b - v_a|``: the kernel stages' initial velocity fields ``v = (v_W, v_V)``, ``v_W(y) = sum_i
    K_W(y, k0(x_i)) P_i`` on the task space and ``v_V(q) = sum_i K_V(q, x_i) J0(x_i)^T P_i`` on the joint space
    (``k0`` each stage's own nominal model: the parametric stage's identified one in a hybrid), in the norm of
    the energy (16), ``|v|^2 = |v_W|^2_W + |v_V|^2_V = P^T G P`` (docs/method.md section 10). For stationary
    flows ``v`` is the field whose flow is the diffeomorphism (its group logarithm): this is the log-Euclidean
    distance of the two diffeomorphisms; for geodesic flows it is the distance of their initial velocities,
    which equals the geodesic distance to first order. Defined where both models have a kernel stage with the
    same kernels (widths, gamma, task space); the parametric stages' differences are reported apart."""
    import jax.numpy as jnp

    from diffeocal.core.cbd import nominal

    sa, sb = _kernel_stage(a), _kernel_stage(b)
    if sa is None or sb is None:
        which = [n for n, s in zip(names, (sa, sb)) if s is None]
        return FieldDistance(None, f"not defined: {' and '.join(which)} {'have' if len(which) > 1 else 'has'} no "
                             f"diffeomorphic (kernel) stage")
    ha, hb = sa.hyperparameters, sb.hyperparameters
    for k in ("joint_width", "task_width", "gamma"):
        va, vb = np.asarray(ha[k], dtype=float), np.asarray(hb[k], dtype=float)
        if va.shape != vb.shape or not np.allclose(va, vb, rtol=1e-9, atol=0):
            return FieldDistance(None, f"not defined: the kernel stages have different kernels ({k} "
                                 f"{np.round(va, 6).tolist()} against {np.round(vb, 6).tolist()}), so their fields "
                                 f"lie in different RKHS; fit both with the same --joint-width, --task-width and "
                                 f"--gamma for this distance")
    if sa.task != sb.task or (sa.task == "pose" and sa.orientation_scale != sb.orientation_scale):
        return FieldDistance(None, "not defined: the kernel stages have different task spaces")
    d = sa.deformation

    def parts(sx, sy):
        x, y = jnp.asarray(sx._train_x()), jnp.asarray(sy._train_x())
        Px, Py = jnp.asarray(_momenta(sx)), jnp.asarray(_momenta(sy))
        zx, Jx = nominal(sx.robot, x, d.task)
        zy, Jy = nominal(sy.robot, y, d.task)
        task = float(jnp.einsum("ia,ij,ja->", Px, d.task_gram(zx, zy), Py))
        ux, uy = jnp.einsum("iak,ia->ik", Jx, Px), jnp.einsum("iak,ia->ik", Jy, Py)
        joint = float(jnp.einsum("ik,ij,jk->", ux, d.joint_kernel(x, y), uy))
        return task, joint

    taa, jaa = parts(sa, sa)
    tbb, jbb = parts(sb, sb)
    tab, jab = parts(sa, sb)
    task, joint = max(taa + tbb - 2 * tab, 0.0), max(jaa + jbb - 2 * jab, 0.0)
    return FieldDistance(float(np.sqrt(task + joint)), "the kernel norm of v_b - v_a (the kernels agree)", task, joint,
                         float(np.sqrt(max(taa + jaa, 0.0))), float(np.sqrt(max(tbb + jbb, 0.0))))


def _momenta(stage) -> np.ndarray:
    P = getattr(stage, "P_", None)
    return np.asarray(stage.model_.P if P is None else P)


@dataclass(frozen=True)
class ParameterChange:
    """One parameter of the parametric stages: values in ``a`` and ``b``, ``change = b - a``, ``std`` the combined
    standard deviation ``sqrt(std_a^2 + std_b^2)`` (inf where either is not estimable), ``z = change / std``
    (None where ``std`` is inf: a parameter that trades off against others has no std, and its change may be
    another's in the same combination)."""

    label: str
    a: float
    b: float
    change: float
    std: float
    z: float | None


def parameter_changes(a, b) -> tuple[ParameterChange, ...]:
    """The changes of the parameters both models' parametric stages identified: those with a std, the largest
    ``|z|`` first, then those without, the largest ``|change|`` first (empty where either has no parametric
    stage)."""
    from diffeocal.calibrators.parametric import ParametricCalibrator

    def stage(cal):
        est = _inner(cal)
        p = getattr(est, "parametric_", est)
        return p if isinstance(p, ParametricCalibrator) else None

    pa, pb = stage(a), stage(b)
    if pa is None or pb is None:
        return ()
    out = []
    for lab in pa.params_:
        if lab not in pb.params_:
            continue
        va, vb = pa.params_[lab], pb.params_[lab]
        s = float(np.hypot(pa.std_[lab], pb.std_[lab]))
        ch = vb - va
        out.append(ParameterChange(lab, va, vb, ch, s, ch / s if np.isfinite(s) and s > 0 else None))
    return tuple(sorted(out, key=lambda p: (p.z is None, -abs(p.change if p.z is None else p.z))))


# --------------------------------------------------------------------------------------------------------------
# The checks
@dataclass(frozen=True)
class DriftReport:
    """What :func:`compare_models` found. ``q: (M, n)`` the postures, ``change: (M, D)`` ``k1_b - k1_a`` (metres;
    poses: then the rotation vector of ``R_b R_a^T``, radians), ``position: (M,)`` its length (metres),
    ``angle_deg: (M,)`` the rotation's angle (poses, else None); ``inside: (M,)`` the postures inside both models'
    measured regions (the statistics and the threshold use these); ``sigma: (M,)`` the RMS length of the
    position change's standard deviation under no change (``sqrt tr (C_a + C_b)`` over the position block;
    None without uncertainty). ``drifted``: the decision; ``reason``: why, in a sentence."""

    q: np.ndarray
    change: np.ndarray
    position: np.ndarray
    angle_deg: np.ndarray | None
    inside: np.ndarray
    sigma: np.ndarray | None
    significance: Significance
    alpha: float
    threshold: float
    significant: bool
    exceeds: bool
    drifted: bool
    reason: str
    regions: tuple[JointRegion, ...]
    parameters: tuple[ParameterChange, ...]
    field: FieldDistance
    frame: str
    notes: tuple[str, ...] = ()

    def stats(self, values) -> dict:
        from diffeocal.core.errors import summary

        v = np.asarray(values)[self.inside]
        return summary(v) if v.size else {}


def _how_fitted(cal) -> str:
    """What a model's uncertainty comes from: its stages (a diffeo stage's is its linearization's, flow or not)
    and whether its kernel stage lives on control points."""
    inner = _inner(cal)
    stage = getattr(inner, "second_", inner)
    method = inner.method.replace("diffeo-linear", "diffeo")
    return f"{method}{' (control points)' if getattr(stage, 'sparse_', False) else ''}"


def check_same_robot(a, b, names=("a", "b")) -> None:
    """Refuse two models that are not of one robot: joint count, joint names, joint types, the coupling of the
    joints (mimic joints), task dimension and task space (positions or poses) must agree (a ``ValueError`` naming
    ``names``)."""
    ra, rb = a.robot, b.robot
    na, nb = names
    what = []
    if ra.n_joints != rb.n_joints:
        what.append(f"{ra.n_joints} against {rb.n_joints} joints")
    elif tuple(ra.revolute) != tuple(rb.revolute):
        what.append("different joint types (revolute/prismatic)")
    ja, jb = getattr(ra, "joint_names", None), getattr(rb, "joint_names", None)
    if ja and jb and tuple(ja) != tuple(jb):
        what.append(f"joint names {','.join(ja)} against {','.join(jb)}")
    if n_points(ra) != n_points(rb):
        what.append(f"{n_points(ra)} against {n_points(rb)} measured point(s) per posture")
    elif ra.dim != rb.dim:
        what.append(f"a {ra.dim}-D against a {rb.dim}-D task space")
    if not what and couplings(ra) != couplings(rb):
        what.append("different couplings of the joints (mimic joints or DH coupling rows)")
    if a.task != b.task:
        what.append(f"{a.task} against {b.task} calibration (full poses against positions)")
    if what:
        raise ValueError(f"{na} and {nb} are not calibrations of one robot: {'; '.join(what)}")


def joint_range(robot) -> tuple[np.ndarray, np.ndarray]:
    """The range drift samples postures in: the robot's joint limits (a URDF's; ``lower``/``upper``), revolute
    joints within one turn about their middle (two turns of ``+-2 pi`` repeat the same poses), else ``+-pi``."""
    n = robot.n_joints
    rev = np.asarray(robot.revolute, dtype=bool)
    lims = getattr(robot, "limits", None)
    if lims is not None:
        lo = np.array([float(v[0]) for v in lims])
        hi = np.array([float(v[1]) for v in lims])
    else:
        lo = np.asarray(getattr(robot, "lower", np.full(n, -np.pi)), dtype=float)
        hi = np.asarray(getattr(robot, "upper", np.full(n, np.pi)), dtype=float)
    lo, hi = sampling_range(lo, hi, rev)
    bad = np.flatnonzero(~np.isfinite(lo) | ~np.isfinite(hi) | (hi <= lo))
    if bad.size:
        raise ValueError(f"joint {int(bad[0]) + 1} has no finite limits to sample postures in (a prismatic joint "
                         f"without limits): give the postures")
    return lo, hi


def _differences(a, b, q, frame: str) -> np.ndarray:
    """``k1_b(q) - k1_a(q)``: positions, and for poses the rotation vector of ``R_b R_a^T`` (radians)."""
    ya, yb = a.predict_in(q, frame), b.predict_in(q, frame)
    d = a.robot.dim
    dp = yb[:, :d] - ya[:, :d]
    if a.task != "pose":
        return dp
    return np.concatenate([dp, _rotvec(yb[:, 3:7], ya[:, 3:7])], axis=1)


def _rotvec(qb, qa) -> np.ndarray:
    """The rotation vectors ``(M, 3)`` of ``R_b R_a^T`` for unit quaternions ``(M, 4)`` (scalar first): the
    rotation from ``a`` to ``b`` about the fixed (sensor) axes, radians."""
    from scipy.spatial.transform import Rotation

    rb = Rotation.from_quat(np.asarray(qb, dtype=float), scalar_first=True)
    ra = Rotation.from_quat(np.asarray(qa, dtype=float), scalar_first=True)
    return (rb * ra.inv()).as_rotvec()


def _base_turn(cal, D: int) -> np.ndarray:
    """``(D, D)``: each 3-block of a posture's ``D`` coordinates turned by ``R^T`` (``R`` the sensor-from-base
    rotation): from the sensor frame's axes to the robot's base frame."""
    return np.kron(np.eye(D // 3), np.asarray(cal.sensor_from_base_, dtype=float)[:3, :3].T)


def _rotate(C: np.ndarray, cal, frame: str, M: int, D: int) -> np.ndarray:
    """``C: (M D, M D)`` (sensor frame's axes) in the robot's base frame: each 3-block turned by ``R^T``."""
    if frame == "sensor":
        return C
    Rd = _base_turn(cal, D)
    return np.einsum("ab,mbnc,dc->mand", Rd, C.reshape(M, D, M, D), Rd).reshape(M * D, M * D)


def _covariances(models, q, frame, notes: list, names) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``(C, blocks)``: the sum of the models' covariances across postures (None where one gives blocks only),
    and its diagonal blocks (both None where a model has no uncertainty: a note says so)."""
    M = q.shape[0]
    joint, blocks = [], []
    for cal, name in zip(models, names):
        try:
            C = joint_covariance(cal, q, frame)
            B = cal.predictive_covariance(q, frame=frame) if C is None else None
        except UncertaintyUnavailable as e:
            notes.append(f"{name}: {e}; the decision rests on the threshold alone")
            return None, None
        D = (C.shape[0] // M) if C is not None else B.shape[1]
        if C is None:
            notes.append(f"{name}: its method gives each posture's covariance but not their correlation; the "
                         f"p-value is a bound valid under any correlation (conservative)")
            blocks.append(B)
        else:
            C = _rotate(C, cal, frame, M, D)
            joint.append(C)
            blocks.append(_blocks(C, M, D))
    Bsum = sum(blocks)
    Csum = sum(joint) if len(joint) == len(models) else None
    return Csum, Bsum


def _inside(models, q) -> np.ndarray:
    ok = np.ones(q.shape[0], dtype=bool)
    for cal in models:
        try:
            ok &= np.asarray(cal.extrapolation_ratio(q)) <= EXTRAPOLATION_FACTOR
        except UncertaintyUnavailable:
            pass
    return ok


def _decide(sig: Significance, alpha: float, largest: float, threshold: float, what: str, yes: str,
            no: str, within: str) -> tuple[bool, bool, bool, str]:
    """``(significant, exceeds, positive, reason)``; ``yes``, ``no`` and ``within`` (significant, yet within the
    threshold) open the reason."""
    exceeds = bool(largest > threshold)
    thr = f"{threshold:g} m" if threshold > 0 else "0"
    if sig.p_value is None:
        positive = exceeds and threshold > 0
        if threshold > 0:
            reason = (f"{yes if positive else no}: without uncertainty only the threshold decides: the largest {what} "
                      f"{largest:.3g} m is {'above' if exceeds else 'within'} --threshold {thr}")
        else:
            reason = (f"{no}: without uncertainty only the threshold decides, and --threshold is 0 (give one in "
                      f"metres)")
        return False, exceeds, positive, reason
    significant = bool(sig.p_value < alpha)
    positive = significant and exceeds
    p = f"p = {sig.p_value:.3g} {'<' if significant else '>='} alpha {alpha:g}"
    if significant and threshold > 0 and not exceeds:
        # (not "no significant ...: p < alpha": the change is significant, only smaller than what matters)
        return significant, exceeds, positive, (f"{within} --threshold {thr}: the {what} is significant ({p}), but "
                                                f"its largest, {largest:.3g} m, is within the threshold")
    parts = [p]
    if threshold > 0:
        parts.append(f"the largest {what} {largest:.3g} m is {'above' if exceeds else 'within'} --threshold {thr}")
    return significant, exceeds, positive, f"{yes if positive else no}: " + "; ".join(parts)


def compare_models(a, b, *, q=None, samples: int | None = None, seed: int = 0, alpha: float = ALPHA,
                   threshold: float = 0.0, frame: str = "sensor", names=("a", "b"),
                   progress: Callable[[str], None] | None = None) -> DriftReport:
    """Compare two calibrations of one robot (module docstring): at the postures ``q: (M, n)``, by default
    ``samples`` postures uniform in :func:`joint_range` (seeded by ``seed``). ``samples`` default
    ``COORDINATES // D`` (``D`` the coordinates per posture). ``threshold`` (metres): the change that matters; ``alpha``: the significance level; ``frame``: ``"sensor"`` (the measurements', the default)
    or ``"base"`` (the robot's: where the tracker moved between the calibrations; needs models with a sensor
    stage). ``names`` name the models in the report's sentences (file names); ``progress(message)`` hears each
    phase (the covariances across a few hundred postures take seconds)."""
    say = progress or (lambda message: None)
    check_same_robot(a, b, names)
    if not (0 < alpha < 1):
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    if not (threshold >= 0 and np.isfinite(threshold)):
        raise ValueError(f"threshold must be a non-negative length in metres, got {threshold}")
    if frame not in ("sensor", "base"):
        raise ValueError(f"frame must be 'sensor' or 'base', got {frame!r}")
    if frame == "base":
        for cal, name in zip((a, b), names):
            if not cal.has_sensor_frame:
                raise ValueError(f"frame base needs models with a sensor-to-base stage; {name} ({cal.method}) has none")
    robot = a.robot
    if q is None:
        if samples is None:
            samples = COORDINATES // (6 if a.task == "pose" else robot.dim)
        if samples < 2:
            raise ValueError(f"samples must be at least 2, got {samples}")
        lo, hi = joint_range(robot)
        q = np.random.default_rng(seed).uniform(lo, hi, size=(int(samples), robot.n_joints))
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != robot.n_joints or q.shape[0] < 2:
        raise ValueError(f"postures must have shape (M >= 2, {robot.n_joints}), got {q.shape}")
    notes: list[str] = []
    fitted = [_how_fitted(cal) for cal in (a, b)]
    if fitted[0] != fitted[1]:
        notes.append(f"{names[0]} is a {fitted[0]} model and {names[1]} a {fitted[1]} one: their uncertainties come "
                     f"from different models of the error, so the test may call a difference of method a change (an "
                     f"unchanged UR5e, dense on 200 postures against control points on 3000: p = 0.006); compare "
                     f"models fitted alike")
    say(f"both models' predictions at {q.shape[0]} postures")
    raw = _differences(a, b, q, frame)
    M, D = raw.shape
    change, k = raw, 0
    if frame == "base":
        change, _, k = _without_gauge((a, b), q, raw, None)
        if k:
            notes.append(f"base frame: the part of the change that {k} motion(s) of the sensor frame against the "
                         f"robot's own parameters explain (a rotation about the first joint's axis against its "
                         f"offset, say) is taken out: the measurements cannot tell those apart")
    dim, points = robot.dim, n_points(robot)
    pos = error_norms(change[:, :dim], 0.0, points)  # several markers: the RMS over them, metres of one point
    ang = np.degrees(np.linalg.norm(change[:, dim:], axis=1)) if a.task == "pose" else None
    inside = _inside((a, b), q)
    if not inside.any():
        notes.append("no posture lies inside both models' measured regions; all are used")
        inside = np.ones(M, dtype=bool)
    elif not inside.all():
        notes.append(f"{int((~inside).sum())} of {M} postures lie far outside a model's measured region (predicted "
                     f"std over {EXTRAPOLATION_FACTOR:g}x its value there) and are left out")
    qi, di = q[inside], change[inside]
    say(f"the models' covariances across {qi.shape[0]} postures")
    C, B = _covariances((a, b), qi, frame, notes, names)
    if frame == "base" and C is not None:
        di, C, _ = _without_gauge((a, b), qi, raw[inside], C)
        B = _blocks(C, int(inside.sum()), D)
    elif frame == "base" and B is not None and k:
        # Posture-wise covariances only: P C P has no blocks of its own, and the bound holds for the change as it
        # is, not for a projection judged by unprojected blocks.
        di = raw[inside]
        notes.append("base frame: without the covariance across postures the test judges the change with the "
                     "gauge part left in (the bound stays valid; it may call the split a change)")
    if B is None:
        sig, sigma = Significance("none", None, D, None, int(inside.sum())), None
    else:
        sig = significance(di, C, None if C is not None else B)
        sigma = np.full(M, np.nan)
        sigma[inside] = np.sqrt(np.trace(B[:, :dim, :dim], axis1=1, axis2=2) / points)
    largest = float(pos[inside].max())
    significant, exceeds, drifted, reason = _decide(sig, alpha, largest, threshold, "position change",
                                                    "drifted", "no significant drift", "no drift beyond")
    names_j = getattr(robot, "joint_names", None)
    regions = joint_regions(qi, pos[inside], names_j)
    say("the parameters' changes and the distance of the fields")
    return DriftReport(q, change, pos, ang, inside, sigma, sig, alpha, threshold, significant, exceeds, drifted,
                       reason, regions, parameter_changes(a, b), field_distance(a, b, names), frame, tuple(notes))


@dataclass(frozen=True)
class ValidationReport:
    """What :func:`validate` found on ``n`` new measurements. ``error: (n, D)`` the residuals ``y - k1(q)``
    (metres; poses then the rotation vector of ``R_y R_pred^T``), ``position``/``angle_deg`` their lengths,
    ``std: (n, D)`` the predicted std with the noise estimate (None without uncertainty), ``within``:
    ``{"1": f1, "2": f2}`` fractions of the position coordinates within 1 and 2 predicted stds (and
    ``within_orientation`` for poses), ``inside``: the measurements inside the measured region; ``ok``: within
    calibration."""

    error: np.ndarray
    position: np.ndarray
    angle_deg: np.ndarray | None
    std: np.ndarray | None
    within: dict | None
    within_orientation: dict | None
    inside: np.ndarray
    significance: Significance
    alpha: float
    threshold: float
    significant: bool
    exceeds: bool
    ok: bool
    reason: str
    notes: tuple[str, ...] = ()

    def stats(self, values) -> dict:
        from diffeocal.core.errors import summary

        return summary(np.asarray(values))


def validate(cal, q, y, *, alpha: float = ALPHA, threshold: float = 0.0) -> ValidationReport:
    """Whether the measurements ``(q, y)`` (positions, or poses for a model calibrated on poses; in the model's
    frame) still agree with the calibration ``cal`` within its predicted uncertainty (module docstring)."""
    from diffeocal.core.uncertainty import coverage

    if not (0 < alpha < 1):
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    if not (threshold >= 0 and np.isfinite(threshold)):
        raise ValueError(f"threshold must be a non-negative length in metres, got {threshold}")
    q = cal._check_q(np.asarray(q, dtype=np.float64))
    y = cal._check_y(y, rows=q.shape[0])
    cal._check_units(q, y, fit=False)
    n = q.shape[0]
    dim = cal.robot.dim
    pred = cal.predict(q)
    e = y[:, :dim] - pred[:, :dim]
    ang = None
    if cal.task == "pose":
        rv = _rotvec(y[:, 3:7], pred[:, 3:7])
        e = np.concatenate([e, rv], axis=1)
        ang = np.degrees(np.linalg.norm(rv, axis=1))
    pos = error_norms(e[:, :dim], 0.0, n_points(cal.robot))
    notes: list[str] = []
    inside = _inside((cal,), q)
    if not inside.all():
        notes.append(f"{int((~inside).sum())} of {n} measurements lie far outside the model's measured region "
                     f"(predicted std over {EXTRAPOLATION_FACTOR:g}x its value there); they are judged against "
                     f"that larger std")
    std = within = within_o = None
    try:
        noise_blocks = cal.predictive_covariance(q, noise=True)
        C = joint_covariance(cal, q)
    except UncertaintyUnavailable as ex:
        notes.append(f"{ex}; the decision rests on the threshold alone")
        sig = Significance("none", None, e.shape[1], None, n)
    else:
        D = e.shape[1]
        std = np.sqrt(np.maximum(np.diagonal(noise_blocks, axis1=1, axis2=2), 0.0))
        within = {str(k): coverage(e[:, :dim], std[:, :dim], k) for k in (1, 2)}
        if cal.task == "pose":
            within_o = {str(k): coverage(e[:, dim:], std[:, dim:], k) for k in (1, 2)}
        if C is None:
            notes.append(f"the {cal.method} model gives each posture's covariance but not their correlation; the "
                         f"p-value is a bound valid under any correlation (conservative)")
            sig = significance(e, None, noise_blocks)
        else:
            noise = noise_blocks - _blocks(C, n, D)  # the noise estimate, per measurement, diagonal
            Cn = C.copy()
            for j in range(n):
                Cn[j * D:(j + 1) * D, j * D:(j + 1) * D] += noise[j]
            sig = significance(e, Cn)
    largest = float(pos.max())
    significant, exceeds, bad, reason = _decide(sig, alpha, largest, threshold, "position error",
                                                "out of calibration", "within calibration", "within calibration to")
    return ValidationReport(e, pos, ang, std, within, within_o, inside, sig, alpha, threshold, significant, exceeds,
                            not bad, reason, tuple(notes))
