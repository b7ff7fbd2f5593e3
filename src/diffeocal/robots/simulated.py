"""Simulated "real" arms, known to the calibration only through samples (benchmarks, examples).

They live apart from the nominal models on purpose: nothing in the fit may call them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffeocal.robots.equality import value_equality


@value_equality
@dataclass(frozen=True)
class ElastoGeometricRR:
    """The paper's "real" RR arm (docs/method.md section 9): link-length errors, a base offset, joint
    compliance under gravity (along -y) and gravity bending of both links.

    ``scale`` multiplies every deviation from the nominal ``(1, 0.5)`` arm (``scale = 4`` gives an
    arm with four times the paper's errors).
    """

    L1: float = 1.11
    L2: float = 0.49
    base: tuple[float, float] = (0.02, -0.015)
    m1: float = 1.0
    m2: float = 0.6
    c1: float = 0.03
    c2: float = 0.05
    e1: float = 0.02
    e2: float = 0.01
    scale: float = 1.0

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Tip positions ``(M, 2)`` for commanded angles ``x: (M, 2)``."""
        s = self.scale
        L1, L2 = 1.0 + s * (self.L1 - 1.0), 0.5 + s * (self.L2 - 0.5)
        b = s * np.asarray(self.base)
        c1, c2, e1, e2 = s * self.c1, s * self.c2, s * self.e1, s * self.e2
        x1, x2 = x[:, 0], x[:, 1]
        tau1 = np.cos(x1) * (self.m1 * L1 / 2 + self.m2 * L1) + (self.m2 * L2 / 2) * np.cos(x1 + x2)
        tau2 = (self.m2 * L2 / 2) * np.cos(x1 + x2)
        q1, q2 = x1 - c1 * tau1, x2 - c2 * tau2
        th1 = q1
        d1 = -e1 * np.cos(th1)
        elbow = b + L1 * _t(th1) + d1[:, None] * _n(th1)
        th2 = q1 + 1.5 * d1 / L1 + q2
        d2 = -e2 * np.cos(th2)
        return elbow + L2 * _t(th2) + d2[:, None] * _n(th2)


def _t(th):
    return np.stack([np.cos(th), np.sin(th)], axis=1)


def _n(th):
    return np.stack([-np.sin(th), np.cos(th)], axis=1)


# --- a spatial arm ----------------------------------------------------------------------------------

from dataclasses import field, replace  # noqa: E402

from scipy.spatial.transform import Rotation  # noqa: E402

from diffeocal.core.so3 import np_rpy_matrix  # noqa: E402
from diffeocal.robots.catalog import UR5E_LOWER, UR5E_MASSES, UR5E_UPPER, ur5e  # noqa: E402
from diffeocal.robots.dh import DHChain  # noqa: E402


def _np_dh(a, alpha, d, th, modified):
    """Batched DH link transforms ``(M, 4, 4)`` for one row; ``th: (M,)`` includes the joint angle."""
    M = th.shape[0]
    ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(alpha), np.sin(alpha)
    A = np.zeros((M, 4, 4))
    A[:, 3, 3] = 1.0
    if modified:  # Rx(alpha) Tx(a) Rz(th) Tz(d)
        A[:, 0] = np.stack([ct, -st, np.zeros(M), np.full(M, a)], axis=1)
        A[:, 1] = np.stack([ca * st, ca * ct, np.full(M, -sa), np.full(M, -sa * d)], axis=1)
        A[:, 2] = np.stack([sa * st, sa * ct, np.full(M, ca), np.full(M, ca * d)], axis=1)
    else:  # Rz(th) Tz(d) Tx(a) Rx(alpha)
        A[:, 0] = np.stack([ct, -st * ca, st * sa, a * ct], axis=1)
        A[:, 1] = np.stack([st, ct * ca, -ct * sa, a * st], axis=1)
        A[:, 2] = np.stack([np.zeros(M), np.full(M, sa), np.full(M, ca), np.full(M, d)], axis=1)
    return A


@value_equality
@dataclass(frozen=True)
class ElastoGeometricArm:
    """A simulated "real" serial arm (default: the UR5e) with the error sources of a real industrial arm.

    For commanded angles ``q`` the arm reaches ``T = FK_true(q + o + g(q) + C tau(q'))`` where

    * ``FK_true`` is the nominal DH table plus errors ``|da|, |dd|`` in ``length_error`` (metres) and
      ``|dalpha|, |dtheta|`` in ``angle_error_deg`` (degrees), magnitudes uniform in the range, random sign;
    * ``o``: joint (encoder zero) offsets, ``|o_i|`` uniform in ``offset_deg``;
    * ``g_i(q) = A_i sin(q_i + phi_i) + B_i sin(2 q_i + psi_i)``: gear transmission errors once and twice
      per revolution, ``A_i`` uniform in ``gear_deg``, ``B_i`` in half that range;
    * ``tau(q')``: gravity torques on the joints at ``q' = q + o + g(q)`` from lumped masses (link ``k``'s
      mass halfway between the axes of joints ``k`` and ``k + 1``, the payload at the tool point):
      ``tau_j = z_j . sum_{k >= j} (c_k - p_j) x m_k g``; ``C = diag(s w)`` the joint compliances, with
      relative weights ``w`` and the scale ``s`` set so that the tool point sags by ``sag`` metres at
      ``sag_pose`` (default ``q = 0``, the UR5e stretched out horizontally). One fixed-point step: the
      deflection's effect on the torques is second order.

    ``scale`` multiplies every deviation. All errors are drawn once from ``seed``; the draws do not depend on
    the ranges, so ``dataclasses.replace(arm, sag=0.0)`` switches one source off and keeps the others.
    """

    nominal: DHChain = field(default_factory=ur5e)
    seed: int = 0
    lower: tuple[float, ...] = UR5E_LOWER
    upper: tuple[float, ...] = UR5E_UPPER
    length_error: tuple[float, float] = (1e-4, 1e-3)
    angle_error_deg: tuple[float, float] = (0.01, 0.1)
    offset_deg: tuple[float, float] = (0.01, 0.1)
    gear_deg: tuple[float, float] = (0.005, 0.02)
    masses: tuple[float, ...] | None = None
    payload: float = 1.0
    sag: float = 0.5e-3
    sag_pose: tuple[float, ...] | None = None
    compliance_weights: tuple[float, ...] | None = None
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    scale: float = 1.0

    def __post_init__(self):
        n = self.nominal.n_joints
        if not all(self.nominal.revolute):
            raise ValueError("ElastoGeometricArm models revolute joints only")
        if len(self.lower) != n or len(self.upper) != n:
            raise ValueError(f"ElastoGeometricArm: joint limits must have {n} entries, got {len(self.lower)} "
                             f"and {len(self.upper)}")
        masses = (UR5E_MASSES if n == 6 else (1.0,) * n) if self.masses is None else self.masses
        # Relative compliances ~ 1 / rated torque (UR: 150 Nm shoulder and elbow drives, 28 Nm wrist drives).
        weights = ((1.0, 1.0, 1.0, 5.0, 5.0, 5.0) if n == 6 else (1.0,) * n) \
            if self.compliance_weights is None else self.compliance_weights
        if len(masses) != n or len(weights) != n:
            raise ValueError(f"ElastoGeometricArm: masses and compliance_weights need {n} entries")
        rng = np.random.default_rng(self.seed)
        u, sign = rng.uniform(size=(4, n)), rng.choice([-1.0, 1.0], size=(4, n))
        u_off, sign_off = rng.uniform(size=n), rng.choice([-1.0, 1.0], size=n)
        u_gear, phase = rng.uniform(size=(2, n)), rng.uniform(0.0, 2 * np.pi, size=(2, n))
        s, deg = self.scale, np.pi / 180

        def mag(rng_, uu):
            return s * (rng_[0] + (rng_[1] - rng_[0]) * uu)

        e = {
            "a": sign[0] * mag(self.length_error, u[0]),
            "alpha": sign[1] * mag(self.angle_error_deg, u[1]) * deg,
            "d": sign[2] * mag(self.length_error, u[2]),
            "theta": sign[3] * mag(self.angle_error_deg, u[3]) * deg,
            "offset": sign_off * mag(self.offset_deg, u_off) * deg,
            "gear1": mag(self.gear_deg, u_gear[0]) * deg,
            "gear2": 0.5 * mag(self.gear_deg, u_gear[1]) * deg,
            "phase1": phase[0],
            "phase2": phase[1],
        }
        object.__setattr__(self, "_masses", np.asarray(masses, dtype=float))
        object.__setattr__(self, "errors", e)
        object.__setattr__(self, "compliance", np.zeros(n))
        w = np.asarray(weights, dtype=float)
        q_ref = np.zeros((1, n)) if self.sag_pose is None else np.asarray(self.sag_pose, dtype=float).reshape(1, n)
        q_geo = self._geometric_angles(q_ref)
        dq = w * self._gravity_torques(q_geo)[0]
        # Central differences: the sag is linear in the compliance scale to second order.
        h = 1e-6 / max(np.abs(dq).max(), 1e-300)
        dp = self._points(q_geo + h * dq) - self._points(q_geo - h * dq)
        unit_sag = np.linalg.norm(dp) / (2 * h)
        object.__setattr__(self, "compliance", w * (s * self.sag / unit_sag if unit_sag > 0 else 0.0))

    @property
    def n_joints(self) -> int:
        return self.nominal.n_joints

    @property
    def true_chain(self) -> DHChain:
        """The arm's geometry with the DH errors and joint offsets, without compliance and gear errors."""
        e, c = self.errors, self.nominal
        return DHChain(a=np.asarray(c.a) + e["a"], alpha=np.asarray(c.alpha) + e["alpha"],
                       d=np.asarray(c.d) + e["d"], theta=np.asarray(c.theta) + e["theta"] + e["offset"],
                       revolute=c.revolute, modified=c.modified, base=c.base, tool=c.tool,
                       tool_rpy=c.tool_rpy)

    def without(self, *sources: str) -> "ElastoGeometricArm":
        """The same arm with error sources switched off: ``"geometry"``, ``"offsets"``, ``"gear"``,
        ``"compliance"``."""
        changes = {"geometry": {"length_error": (0.0, 0.0), "angle_error_deg": (0.0, 0.0)},
                   "offsets": {"offset_deg": (0.0, 0.0)}, "gear": {"gear_deg": (0.0, 0.0)},
                   "compliance": {"sag": 0.0}}
        kw = {}
        for src in sources:
            if src not in changes:
                raise ValueError(f"unknown error source {src!r} (expected one of {', '.join(changes)})")
            kw.update(changes[src])
        return replace(self, **kw)

    def _geometric_angles(self, q):
        e = self.errors
        return q + e["offset"] + e["gear1"] * np.sin(q + e["phase1"]) + e["gear2"] * np.sin(2 * q + e["phase2"])

    def _frames(self, qj):
        """Frames ``T_0 = base, ..., T_n`` ``(M, n + 1, 4, 4)`` of the true geometry at joint angles ``qj``."""
        c, e = self.nominal, self.errors
        a, al = np.asarray(c.a) + e["a"], np.asarray(c.alpha) + e["alpha"]
        d, th = np.asarray(c.d) + e["d"], np.asarray(c.theta) + e["theta"]
        T = np.broadcast_to(np.asarray(c.base, dtype=float), (qj.shape[0], 4, 4))
        frames = [T]
        for i in range(c.n_joints):
            T = T @ _np_dh(a[i], al[i], d[i], th[i] + qj[:, i], c.modified)
            frames.append(T)
        return np.stack(frames, axis=1)

    def _points(self, qj):
        F = self._frames(qj)
        return F[:, -1, :3, :3] @ np.asarray(self.nominal.tool, dtype=float) + F[:, -1, :3, 3]

    def _gravity_torques(self, qj):
        """``tau_j = z_j . sum_{k >= j} (c_k - p_j) x m_k g`` ``(M, n)`` at joint angles ``qj``."""
        F = self._frames(qj)
        n = self.n_joints
        # Joint j turns about z of frame j-1 (standard DH) or of frame j (modified), through its origin.
        ax = F[:, 1:] if self.nominal.modified else F[:, :-1]
        z, p = ax[..., :3, 2], ax[..., :3, 3]
        tip = F[:, -1, :3, :3] @ np.asarray(self.nominal.tool, dtype=float) + F[:, -1, :3, 3]
        ends = np.concatenate([p, tip[:, None]], axis=1)
        com = 0.5 * (ends[:, :-1] + ends[:, 1:])  # link k between the axes of joints k and k+1
        g = np.asarray(self.gravity, dtype=float)
        pts = np.concatenate([com, tip[:, None]], axis=1)
        forces = np.concatenate([self._masses, [self.payload]])[:, None] * g  # (n+1, 3)
        tau = np.zeros((qj.shape[0], n))
        for j in range(n):
            r = pts[:, j:] - p[:, j:j + 1]
            tau[:, j] = np.einsum("mi,mi->m", z[:, j], np.cross(r, forces[j:]).sum(axis=1))
        return tau

    def joint_angles(self, q) -> np.ndarray:
        """The angles ``(M, n)`` the joints actually take for commanded ``q: (M, n)``."""
        q_geo = self._geometric_angles(np.asarray(q, dtype=float))
        return q_geo + self.compliance * self._gravity_torques(q_geo)

    def __call__(self, q, poses: bool = False) -> np.ndarray:
        """Measured-point positions ``(M, 3)`` (or tool-frame poses ``(M, 4, 4)``) for commanded ``q: (M, n)``."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if q.shape[1] != self.n_joints:
            raise ValueError(f"expected joint angles of shape (M, {self.n_joints}), got {q.shape}")
        T = self._frames(self.joint_angles(q))[:, -1].copy()
        T[:, :3, 3] += T[:, :3, :3] @ np.asarray(self.nominal.tool, dtype=float)
        T[:, :3, :3] = T[:, :3, :3] @ np_rpy_matrix(self.nominal.tool_rpy)
        return T if poses else T[:, :3, 3]

    def sample(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` configurations uniform within the joint limits (seeded)."""
        return sample_configurations(n, self.lower, self.upper, seed=seed)


def sample_configurations(n: int, lower, upper, seed: int | np.random.Generator = 0) -> np.ndarray:
    """``(n, dof)`` joint vectors uniform in ``[lower, upper]``; an infinite limit (continuous joint) is
    replaced by ``+-pi``."""
    lo = np.asarray(lower, dtype=float)
    hi = np.asarray(upper, dtype=float)
    lo, hi = np.where(np.isfinite(lo), lo, -np.pi), np.where(np.isfinite(hi), hi, np.pi)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    return rng.uniform(lo, hi, size=(n, lo.shape[0]))


def measurement_noise(y, sigma: float = 20e-6, seed: int | np.random.Generator = 0,
                      sigma_rot: float = 0.0) -> np.ndarray:
    """``y`` plus isotropic Gaussian noise of ``sigma`` metres per axis (a laser tracker: about 20 um).

    ``y`` is positions ``(M, 3)`` or poses ``(M, 4, 4)``; for poses the rotation is also perturbed by
    ``exp([w])`` with ``w ~ N(0, sigma_rot^2 I)`` (radians).
    """
    y = np.asarray(y, dtype=float)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if y.ndim == 3 and y.shape[1:] == (4, 4):
        out = y.copy()
        out[:, :3, 3] += sigma * rng.standard_normal((y.shape[0], 3))
        if sigma_rot:
            w = sigma_rot * rng.standard_normal((y.shape[0], 3))
            out[:, :3, :3] = Rotation.from_rotvec(w).as_matrix() @ y[:, :3, :3]
        return out
    return y + sigma * rng.standard_normal(y.shape)
