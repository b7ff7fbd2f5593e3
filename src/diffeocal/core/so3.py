"""Rotations and rigid motions: the one geometry module of diffeocal.

SO(3): vectors ``w: (..., 3)`` stand for ``[w] in so(3)`` with ``[w] x = w x x``; ``exp`` and ``log`` are
Rodrigues' formula and its inverse, with Taylor expansions where the closed forms lose digits or have no
derivative (``theta = 0``), so they can be differentiated anywhere a calibration needs; ``axis_angle`` is
the same formula for a unit axis and an angle (the joints of the models).

SE(3): homogeneous transforms, URDF's roll-pitch-yaw, screw exponentials for product-of-exponentials chains,
and the NumPy conversions between poses ``(x, y, z, qw, qx, qy, qz)`` (unit quaternion, scalar first) and
the task points ``(p, vec R)``. The JAX functions are traceable (models' parameters pass through them); the
NumPy ones (``np_*``) run on data and at model construction, with SciPy's ``Rotation`` where it does the job.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array
from scipy.spatial.transform import Rotation

# so(3) generators: skew(w) = sum_i w_i G_i. A contraction with constants keeps the traced graph small
# (compile time), where building the matrix from nine traced scalars would not.
_G = np.zeros((3, 3, 3))
_G[0, 2, 1], _G[0, 1, 2] = 1.0, -1.0
_G[1, 0, 2], _G[1, 2, 0] = 1.0, -1.0
_G[2, 1, 0], _G[2, 0, 1] = 1.0, -1.0
_I3 = np.eye(3)


def skew(w: Array) -> Array:
    """``[w]`` with ``[w] x = w x x``."""
    return jnp.tensordot(w, _G, axes=1)


def vee(W: Array) -> Array:
    """The vector of the skew part of ``W: (..., 3, 3)``: ``vee((W - W^T) / 2)``."""
    return 0.5 * jnp.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0],
                            W[..., 1, 0] - W[..., 0, 1]], axis=-1)


def _safe_theta2(w: Array) -> tuple[Array, Array]:
    t2 = jnp.sum(w * w, axis=-1)
    small = t2 < 1e-12
    return jnp.where(small, 1.0, t2), small


def exp(w: Array) -> Array:
    """``exp([w]) = I + sin(t)/t [w] + (1 - cos t)/t^2 [w]^2`` with ``t = |w|``: (..., 3, 3)."""
    t2s, small = _safe_theta2(w)
    t = jnp.sqrt(t2s)
    t2 = jnp.sum(w * w, axis=-1)
    a = jnp.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - jnp.cos(t)) / t2s)
    K = skew(w)
    return _I3 + a[..., None, None] * K + b[..., None, None] * (K @ K)


def log(R: Array) -> Array:
    """``w`` with ``exp([w]) = R`` and ``|w| <= pi``: ``w = t a``, ``t = atan2(sin t, (tr R - 1) / 2)``.

    Up to 90 degrees ``w = t / sin(t) vee(R)`` (``vee(R) = sin(t) a``), with its Taylor series at 0. Beyond,
    where ``sin t`` goes to 0 and ``vee(R)`` keeps no digits of the axis, the axis comes from the symmetric
    part, ``(R + R^T) / 2 - cos(t) I = (1 - cos t) a a^T`` (its largest column, signed along ``vee(R)``), and
    ``sin t = a . vee(R)``: accurate to rounding up to ``pi`` (at ``pi`` itself either of the two answers).
    """
    s = vee(R)
    c = 0.5 * (jnp.trace(R, axis1=-2, axis2=-1) - 1.0)
    s2s, small = _safe_theta2(s)
    sn = jnp.sqrt(s2s)
    t = jnp.arctan2(sn, c)
    s2 = jnp.sum(s * s, axis=-1)
    # t / sin t = 1 + t^2/6 + 7 t^4 / 360 and sin^2 t = |s|^2 near zero
    ratio = jnp.where(small & (c > 0), 1.0 + s2 / 6.0 + 7.0 * s2 * s2 / 360.0, t / sn)
    wide = c < 0.0
    B = 0.5 * (R + jnp.swapaxes(R, -1, -2)) - c[..., None, None] * _I3
    k = jnp.argmax(jnp.diagonal(B, axis1=-2, axis2=-1), axis=-1)
    col = jnp.take_along_axis(B, k[..., None, None], axis=-1)[..., 0]  # (1 - c) a_k a, |a_k|^2 >= 1/3
    col = jnp.where(jnp.sum(col * s, axis=-1, keepdims=True) < 0.0, -col, col)
    # Both branches are evaluated (and differentiated): the unused one must stay finite.
    axis = col / jnp.sqrt(jnp.where(wide, jnp.sum(col * col, axis=-1), 1.0))[..., None]
    t_wide = jnp.arctan2(jnp.sum(axis * s, axis=-1), c)
    return jnp.where(wide[..., None], t_wide[..., None] * axis, ratio[..., None] * s)


def dexp_inv(u: Array, w: Array) -> Array:
    """``dexp_u^-1(w) = w - 1/2 u x w + 1/12 u x (u x w)``, truncated after the terms that matter.

    Runge-Kutta-Munthe-Kaas needs ``dexp^-1`` only for ``u = O(h)`` (the increment within one step);
    the next term is ``O(|u|^4 |w|)``, below the local error of a 4th-order scheme.
    """
    uw = jnp.cross(u, w)
    return w - 0.5 * uw + jnp.cross(u, uw) / 12.0


def homogeneous(R: Array, p: Array) -> Array:
    """``[[R, p], [0, 1]]``."""
    return jnp.concatenate([jnp.concatenate([R, p[:, None]], axis=1), jnp.array([[0.0, 0.0, 0.0, 1.0]])], axis=0)


def axis_angle(u: Array, theta) -> Array:
    """Rodrigues: ``R = I + sin(theta) [u] + (1 - cos(theta)) [u]^2`` for a unit axis ``u``."""
    return _rodrigues(skew(u), theta)


def _rodrigues(K: Array, theta) -> Array:
    # K = [u] given, so that the coordinate axes pass their constant generators (no contraction to trace)
    return _I3 + jnp.sin(theta) * K + (1.0 - jnp.cos(theta)) * (K @ K)


def rpy_matrix(rpy: Array) -> Array:
    """URDF's fixed-axis roll-pitch-yaw: ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    return _rodrigues(_G[2], rpy[2]) @ _rodrigues(_G[1], rpy[1]) @ _rodrigues(_G[0], rpy[0])


def xyz_rpy_matrix(xyz: Array, rpy: Array) -> Array:
    """URDF ``<origin xyz rpy>`` as a 4x4: ``Trans(xyz) Rot(rpy)``."""
    return homogeneous(rpy_matrix(rpy), jnp.asarray(xyz))


def exp_revolute_rp(screw: Array, q) -> tuple[Array, Array]:
    """``exp([S] q) = (R, p)`` for a screw ``S = (w, v)`` with ``w != 0``, in closed form.

    With ``n = |w|``, ``u = w / n``, ``theta = n q``: ``R = Rodrigues(u, theta)`` and
    ``p = (I theta + (1 - cos theta) [u] + (theta - sin theta) [u]^2) v / n``. This is the exact matrix
    exponential for any ``|w| > 0``, so a calibration that perturbs ``w`` changes the axis direction and a
    joint gain ``n``; a unit ``w`` gives the usual joint with angle ``q``.
    """
    w, v = screw[:3], screw[3:]
    n = jnp.sqrt(w @ w)
    u, theta = w / n, n * q
    K = skew(u)
    K2 = K @ K
    s, c = jnp.sin(theta), jnp.cos(theta)
    vn = v / n
    p = theta * vn + (1.0 - c) * (K @ vn) + (theta - s) * (K2 @ vn)
    return _rodrigues(K, theta), p


# --- NumPy, for building models ---------------------------------------------------------------------

def np_rpy_matrix(rpy) -> np.ndarray:
    """NumPy ``Rz(yaw) Ry(pitch) Rx(roll)``: (3, 3) (rotations about the fixed axes x, y, z in turn)."""
    return Rotation.from_euler("xyz", np.asarray(rpy, dtype=float).reshape(3)).as_matrix()


def np_xyz_rpy_matrix(xyz, rpy) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np_rpy_matrix(rpy)
    T[:3, 3] = np.asarray(xyz, dtype=float)
    return T


def np_rpy_from_matrix(R) -> np.ndarray:
    """``(roll, pitch, yaw)`` with ``Rz(yaw) Ry(pitch) Rx(roll) = R``, accurate to rounding at any pitch.

    The usual ``atan2`` formulas lose digits near pitch = +-pi/2, where roll and yaw become coupled. Here
    yaw comes from the first column (any value is valid when that column is vertical), then
    ``A = Rz(-yaw) R = Ry(pitch) Rx(roll)`` gives pitch and roll from entries that stay well scaled.
    """
    R = np.asarray(R, dtype=float)[:3, :3]
    yaw = np.arctan2(R[1, 0], R[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    A = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
    pitch = np.arctan2(-A[2, 0], A[0, 0])
    roll = np.arctan2(-A[1, 2], A[1, 1])
    return np.array([roll, pitch, yaw])


def np_adjoint_screw(T, w, v) -> np.ndarray:
    """The screw ``(w, v)`` given in frame ``T`` expressed in the frame ``T`` is given in: ``Ad_T (w, v)``."""
    R, p = np.asarray(T)[:3, :3], np.asarray(T)[:3, 3]
    w2 = R @ np.asarray(w, dtype=float)
    v2 = np.cross(p, w2) + R @ np.asarray(v, dtype=float)
    return np.concatenate([w2, v2])


def np_pose_to_point(y) -> np.ndarray:
    """Poses ``(M, 7) = (x, y, z, qw, qx, qy, qz)`` (unit quaternion, scalar first) as the task points
    ``(M, 12) = (p, vec R)`` the full-pose calibration works with."""
    y = np.asarray(y, dtype=float)
    R = Rotation.from_quat(y[:, 3:7], scalar_first=True).as_matrix()
    return np.concatenate([y[:, :3], R.reshape(-1, 9)], axis=1)


def np_point_to_pose(z) -> np.ndarray:
    """Task points ``(M, 12) = (p, vec R)`` as poses ``(M, 7) = (x, y, z, qw, qx, qy, qz)``, ``qw >= 0``."""
    z = np.asarray(z, dtype=float)
    quat = Rotation.from_matrix(z[:, 3:].reshape(-1, 3, 3)).as_quat(canonical=True, scalar_first=True)
    return np.concatenate([z[:, :3], quat], axis=1)


def np_transform_to_pose(T) -> np.ndarray:
    """Homogeneous transforms ``(M, 4, 4)`` as poses ``(M, 7) = (x, y, z, qw, qx, qy, qz)``."""
    T = np.asarray(T, dtype=float)
    return np_point_to_pose(np.concatenate([T[:, :3, 3], T[:, :3, :3].reshape(-1, 9)], axis=1))


def np_pose_errors(pred, truth) -> tuple[np.ndarray, np.ndarray]:
    """Position errors ``|p - p'|`` (metres) and orientation errors (radians, the angle of
    ``R^T R'``) between poses ``(M, 7)``."""
    pred, truth = np.asarray(pred, dtype=float), np.asarray(truth, dtype=float)
    return np.linalg.norm(pred[:, :3] - truth[:, :3], axis=1), _angles(pred[:, 3:7], truth[:, 3:7])


def _angles(q_pred, q_true) -> np.ndarray:
    """Angles (radians) between unit quaternions ``(M, 4)`` (scalar first) row by row; ``q`` and ``-q`` are one
    rotation. SciPy's ``magnitude`` is ``2 atan2(|v|, |w|)``: accurate for small angles (unlike ``arccos``)."""
    a = Rotation.from_quat(np.asarray(q_true, dtype=float), scalar_first=True)
    b = Rotation.from_quat(np.asarray(q_pred, dtype=float), scalar_first=True)
    return (a.inv() * b).magnitude()


def np_rotation_errors_deg(q_pred, q_true) -> np.ndarray:
    """Angles (degrees) between unit quaternions ``(M, 4)`` (scalar first) row by row (:func:`_angles`)."""
    return np.degrees(_angles(q_pred, q_true))


def np_apply_frame(S, y) -> np.ndarray:
    """Positions ``(M, 3)``, several points per row ``(M, 3 P)`` or poses ``(M, 7)`` (quaternions scalar first)
    moved by the rigid motion ``S`` ``(4, 4)``: ``S y`` (``p -> R p + t``, orientation ``R_y -> R R_y``)."""
    S, y = np.asarray(S, dtype=float), np.asarray(y, dtype=float)
    out = np.array(y)
    points = 1 if y.shape[1] == 7 else y.shape[1] // 3
    for k in range(0, 3 * points, 3):
        out[:, k:k + 3] = y[:, k:k + 3] @ S[:3, :3].T + S[:3, 3]
    if y.shape[1] == 7:
        R = Rotation.from_matrix(S[:3, :3]) * Rotation.from_quat(y[:, 3:], scalar_first=True)
        out[:, 3:] = R.as_quat(scalar_first=True)
    return out
