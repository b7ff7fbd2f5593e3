"""Rigid frames of a measurement set-up: where the sensor is, and where the measured point sits.

A laser tracker or a motion-capture system measures in its own frame, and its reflector or marker sits
at an unknown offset ``t`` on the last link. With ``(R_i, p_i)`` the nominal pose of the last link
(tool point removed) at configuration ``q_i``, in the nominal model's (base) frame, a measurement is

    ``y_i = S (p_i + R_i t)``,   ``S = (R_S, b_S)`` the sensor-from-base rigid motion.

:func:`align_frames` finds ``S`` and ``t`` by alternating closed-form least-squares steps: for fixed
``t`` the best ``S`` is the orthogonal Procrustes (Kabsch) solution; for fixed ``R_S`` the problem is
linear in ``(b_S, t)``. Each block step lowers ``sum_i |y_i - S (p_i + R_i t)|^2``, and neither needs
a starting guess of ``S``, so a sensor at any orientation is found. The result starts the parametric
fit (``calibrators.parametric``), which refines ``S`` and ``t`` with everything else it identifies;
``calibrators.rigid.RigidFrames`` is that fit restricted to the 6 + 3 frame parameters.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from diffeocal.core.cbd import is_spatial
from diffeocal.core.so3 import np_rpy_from_matrix, np_rpy_matrix

FRAME_PARAMS = ("base", "tool")
BASE_LABELS = ("base.tx", "base.ty", "base.tz", "base.rx", "base.ry", "base.rz")
TOOL_LABELS = ("tool.x", "tool.y", "tool.z")
# The measured frame's orientation on the last link (full poses only): a DH chain's ``tool_rpy``, a URDF
# chain's ``tip_rpy`` (which turns the tool point with it).
TOOL_RPY_LABELS = ("tool.roll", "tool.pitch", "tool.yaw")
TIP_RPY_LABELS = ("tip.roll", "tip.pitch", "tip.yaw")


def rigid_params(robot, task: str = "position") -> list[str]:
    """The rigid frames' parameter groups of ``robot``: ``base, tool`` (sensor frame and measured point), and
    for full poses the measured frame's orientation (the group is named after the robot's field, DH
    ``tool_rpy`` or URDF ``tip_rpy``): without it a turned marker puts its turn into every orientation
    residual."""
    turn = [g for g in ("tool_rpy", "tip_rpy") if hasattr(robot, g)] if task == "pose" else []
    return list(FRAME_PARAMS) + turn

_poses = jax.jit(lambda robot, q: jax.vmap(robot.transform)(q))


def kabsch(u: np.ndarray, y: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(R, b)`` minimizing ``sum_i w_i |R u_i + b - y_i|^2`` over rotations ``R`` (``det R = +1``)."""
    u, y = np.asarray(u, dtype=float), np.asarray(y, dtype=float)
    w = np.ones(u.shape[0]) if w is None else np.asarray(w, dtype=float)
    cu, cy = w @ u / w.sum(), w @ y / w.sum()
    U, _, Vt = np.linalg.svd((w[:, None] * (u - cu)).T @ (y - cy))
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0  # a reflection is not a rigid motion
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, cy - R @ cu


def tool_labels(robot) -> tuple[str, ...]:
    """The labels of the measured point(s) on the last link: ``tool.x..z``, or ``p1.x .. pP.z`` for a robot
    measured at several markers (:mod:`diffeocal.robots.markers`)."""
    from diffeocal.robots.markers import point_labels

    return point_labels(robot) or TOOL_LABELS


_point_poses = jax.jit(lambda robot, q: jax.vmap(robot.point_frames)(q))


def link_poses(robot, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(R_i, p_i)`` of the last link without the tool point (``(M, 3, 3)``, ``(M, 3)``) and the tool ``t0``
    (``(3,)``). A robot measured at ``P`` markers gives the link of each marker (``(M, P, 3, 3)``, ``(M, P, 3)``:
    the last link's, or a tree's tips) and the markers ``t0: (P, 3)``."""
    q = jnp.asarray(q, dtype=jnp.float64)
    if hasattr(robot, "n_points"):
        T = np.asarray(_point_poses(robot, q))
        return T[..., :3, :3], T[..., :3, 3], np.asarray(robot.points, dtype=float)
    T = np.asarray(_poses(robot, q))
    R = T[:, :3, :3]
    t0 = np.asarray(robot.tool, dtype=float)
    if hasattr(robot, "tool_rpy"):  # a DH chain turns the measured frame after the tool point: undo the turn
        R = R @ np_rpy_matrix(robot.tool_rpy).T
    return R, T[:, :3, 3] - R @ t0, t0


def align_frames(robot, q, y, *, fit_base: bool = True, fit_tool: bool = True, max_iter: int = 200,
                 tol: float = 1e-13, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Sensor-from-base transform ``S: (4, 4)``, tool point ``t: (3,)`` and RMS residual (metres) of
    ``y_i = S (p_i + R_i t)`` (module docstring), from the nominal model's link poses.

    A robot measured at ``P`` markers (``y: (N, 3 P)``) gets one ``S`` and the markers ``t: (P, 3)``, from
    ``y_ij = S (p_i + R_i t_j)``; the RMS is then per marker. ``fit_base=False`` keeps ``S = I`` (measurements
    already in the base frame); ``fit_tool=False`` keeps the nominal tool point. Stops when the sum of squares no
    longer drops by a relative ``tol``. ``weights: (N,)`` weigh the squares (zero leaves a measurement out).
    """
    if not is_spatial(robot):
        raise NotImplementedError(f"rigid frames need a spatial model with transform(q); "
                                  f"{type(robot).__name__} has none")
    q, y = np.asarray(q, dtype=float), np.asarray(y, dtype=float)
    w = np.ones(q.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    R_i, p_i, t = link_poses(robot, q)
    single = t.ndim == 1
    t = t.reshape(-1, 3)
    k = t.shape[0]
    if single:  # one link pose per measured point: (N, k, 3, 3), (N, k, 3)
        R_i, p_i = R_i[:, None], p_i[:, None]
    Y = y[:, :3 * k].reshape(len(q), k, 3)
    if fit_base and np.count_nonzero(w) < 3:
        raise ValueError(f"a sensor frame needs at least 3 measurements, got {np.count_nonzero(w)}")
    sw = np.repeat(np.sqrt(w), 3 * k)
    wk = np.repeat(w, k)  # one weight per measured point
    R, b = np.eye(3), np.zeros(3)
    ssr = np.inf
    for _ in range(max_iter):
        if fit_base:
            u = p_i + np.einsum("ijab,jb->ija", R_i, t)
            R, b = kabsch(u.reshape(-1, 3), Y.reshape(-1, 3), wk)
        if fit_tool:
            # y_ij - R p_i = b + R R_i t_j: linear in (b, t_1..t_P) (in the t_j alone when the base is fixed).
            RR = R @ R_i  # (N, k, 3, 3)
            A = np.zeros((len(q), k, 3, 3 * k))
            for j in range(k):
                A[:, j, :, 3 * j:3 * j + 3] = RR[:, j]
            if fit_base:
                A = np.concatenate([np.broadcast_to(np.eye(3), (len(q), k, 3, 3)), A], axis=3)
            rhs = (Y - p_i @ R.T).reshape(-1)
            sol = np.linalg.lstsq(sw[:, None] * A.reshape(-1, A.shape[3]), sw * rhs, rcond=None)[0]
            b, t = (sol[:3], sol[3:].reshape(k, 3)) if fit_base else (b, sol.reshape(k, 3))
        res = Y - (p_i + np.einsum("ijab,jb->ija", R_i, t)) @ R.T - b
        new = float(w @ np.sum(res * res, axis=(1, 2)))
        done = not (fit_base and fit_tool) or ssr - new <= tol * max(new, 1e-300)
        ssr = new
        if done:
            break
    S = np.eye(4)
    S[:3, :3], S[:3, 3] = R, b
    return S, (t[0] if single else t), float(np.sqrt(ssr / (k * w.sum())))


def frame_rotation(robot, q, orientations, S: np.ndarray, weights=None) -> np.ndarray:
    """``D: (3, 3)`` minimizing ``sum_i w_i |R_S R_i D - Q_i|_F^2`` over rotations: the turn of the measured
    frame on the last link, from measured orientations ``Q_i: (N, 3, 3)``, the nominal ones ``R_i`` and the
    sensor frame ``S`` (the polar factor of ``sum_i w_i (R_S R_i)^T Q_i``)."""
    T = np.asarray(_poses(robot, jnp.asarray(q, dtype=jnp.float64)))
    w = np.ones(T.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    A = np.einsum("i,ikj,ikl->jl", w, S[:3, :3] @ T[:, :3, :3], np.asarray(orientations, dtype=float))
    U, _, Vt = np.linalg.svd(A)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt


def frame_initial_guess(robot, labels: Sequence[str], nominal: np.ndarray, q, y, weights=None,
                        orientations=None) -> np.ndarray:
    """Starting corrections ``dp`` (one per label) for a parametric fit whose labels hold the base
    motion ``base.tx..rz`` (composed on the left of the nominal base), the tool point ``tool.x..z`` and, with
    measured ``orientations: (N, 3, 3)``, the measured frame's roll-pitch-yaw (``tool.roll..yaw`` of a DH
    chain, ``tip.roll..yaw`` of a URDF chain; :func:`frame_rotation`): :func:`align_frames` values there
    (with ``weights``), zeros elsewhere. Robots without rigid frames get zeros."""
    labels = list(labels)
    dp = np.zeros(len(labels))
    fit_base = all(lab in labels for lab in BASE_LABELS)
    point_labels = tool_labels(robot)
    fit_tool = all(lab in labels for lab in point_labels)
    rpy_labels = next((g for g in (TOOL_RPY_LABELS, TIP_RPY_LABELS) if all(lab in labels for lab in g)), None)
    fit_rpy = orientations is not None and rpy_labels is not None
    if not (fit_base or fit_tool or fit_rpy) or not is_spatial(robot):
        return dp
    S, t, _ = (align_frames(robot, q, y, fit_base=fit_base, fit_tool=fit_tool, weights=weights)
               if fit_base or fit_tool else (np.eye(4), link_poses(robot, q[:1])[2], 0.0))
    if fit_base:
        v = np.concatenate([S[:3, 3], Rotation.from_matrix(S[:3, :3]).as_rotvec()])
        for lab, val in zip(BASE_LABELS, v):
            dp[labels.index(lab)] = val
    if fit_rpy:
        D = frame_rotation(robot, q, orientations, S, weights)
        field = "tool_rpy" if rpy_labels == TOOL_RPY_LABELS else "tip_rpy"
        rpy0 = np.asarray(getattr(robot, field), dtype=float)
        # URDF's measured frame turns rpy about the tip, then Trans(tool) in the turned frame: the same point
        # in the new frame is D^T t. Without tool among the labels the point turns with the frame; the
        # least-squares fit that follows moves it back through the other parameters.
        if field == "tip_rpy":
            t = D.T @ t
        rpy = np_rpy_from_matrix(np_rpy_matrix(rpy0) @ D)  # accurate at pitch +-90 deg
        for lab, val, v0 in zip(rpy_labels, rpy, rpy0):
            dp[labels.index(lab)] = val - v0
    if fit_tool:
        for lab, val in zip(point_labels, np.ravel(t)):
            i = labels.index(lab)
            dp[i] = val - nominal[i]
    return dp


def sensor_from_base(robot0, robot) -> np.ndarray:
    """``S = B B0^-1``: the rigid motion from the nominal model's frame (base ``B0``) to the frame of the
    identified model ``robot`` (base ``B``), where the measurements live."""
    B0, B = np.asarray(robot0.base, dtype=float), np.asarray(robot.base, dtype=float)
    if B0.shape != (4, 4) or B.shape != (4, 4):
        raise NotImplementedError(f"{type(robot0).__name__} has no 4x4 base frame")
    return B @ np.linalg.inv(B0)


def _polar(M: np.ndarray) -> np.ndarray:
    """The rotation nearest ``M: (3, 3)`` (Frobenius): ``U diag(1, 1, det) V^T``."""
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def orientation_residual_deg(robot, q, quat, sweeps: int = 30) -> np.ndarray:
    """``(N,)``: the angle (degrees) between each measured orientation ``quat: (N, 4)`` (unit, scalar first) and
    the nominal one once the two constant frames are fitted, ``R_y ~ A R_i B`` (``A`` the sensor's turn, ``B`` the
    measured frame's on the last link; ``R_i`` the nominal ``transform(q_i)``), by alternating the two
    orthogonal Procrustes steps (each lowers ``sum_i |R_y,i - A R_i B|^2``)."""
    Rm = Rotation.from_quat(np.asarray(quat, dtype=float), scalar_first=True).as_matrix()
    Ri = np.asarray(_poses(robot, jnp.asarray(q, dtype=jnp.float64)))[:, :3, :3]
    B = np.eye(3)
    for _ in range(sweeps):
        A = _polar(np.einsum("nab,ncb->ac", Rm, Ri @ B))
        B = _polar(np.einsum("nba,nbc->ac", A @ Ri, Rm))
    E = np.einsum("nba,nbc->nac", A @ Ri @ B, Rm)
    return np.degrees(Rotation.from_matrix(E).magnitude())


ORDER_GAIN = 5.0  # the columns read scalar-last fit the nominal orientations this many times better: swapped
ORDER_MIN_DEG = 10.0  # and as given they are this far off (median): a nominal model is not


def scalar_last_evidence(robot, q, quat) -> str | None:
    """Evidence that orientation columns read as ``qw, qx, qy, qz`` hold a scalar-last quaternion ``(x, y, z, w)``
    (ROS's and SciPy's order): the median :func:`orientation_residual_deg` as read is over
    :data:`ORDER_MIN_DEG` and :data:`ORDER_GAIN` times that of the columns read as ``x, y, z, w``. A permuted unit
    quaternion still has unit norm, so only the kinematics can tell. None otherwise, and for fewer than 4
    poses or a robot without ``transform``."""
    if not is_spatial(robot) or len(q) < 4:
        return None
    quat = np.asarray(quat, dtype=float)
    given = float(np.median(orientation_residual_deg(robot, q, quat)))
    swapped = float(np.median(orientation_residual_deg(robot, q, quat[:, [3, 0, 1, 2]])))
    if given > ORDER_MIN_DEG and given > ORDER_GAIN * swapped:
        return (f"the orientations read as (qw, qx, qy, qz) are {given:.3g} deg (median) from the nominal model's "
                f"after the best constant sensor and tool turns, and {swapped:.3g} deg read as (x, y, z, w): the "
                f"quaternions look scalar-last")
    return None


FRAME_GAIN = 10.0  # a rigid motion that lowers the nominal residual this many times: another frame


def other_frame_evidence(robot, q, y) -> str | None:
    """Evidence that measured positions ``y: (N, 3+)`` are in another frame than the nominal model's (a
    tracker's, a camera's), as a phrase, or None: the nominal residual is over 1% of the robot's reach, and a
    rigid motion with the measured points' offsets on the last link (what the rigid stage fits:
    :func:`align_frames`) leaves :data:`FRAME_GAIN` times less than the offsets alone. Without the offsets a marker a few
    centimetres from where the nominal model puts it hid a motion-capture frame half a metre away (TIAGo: 0.48 m
    nominal, 0.097 m after the rigid motion, 4.9 times). Spatial robots only (None for the others, and for
    fewer than 4 measurements)."""
    if not is_spatial(robot) or len(q) < 4:
        return None
    q = np.asarray(q, dtype=np.float64)
    nominal = np.array(jax.vmap(robot.fk)(q)).reshape(-1, 3)  # every marker
    y = np.asarray(y, dtype=np.float64)[:, :robot.dim].reshape(-1, 3)
    rms = float(np.sqrt(np.mean(np.sum((y - nominal) ** 2, axis=1))))
    S, _, rigid = align_frames(robot, q, y.reshape(len(q), -1))
    # Against the measured point's offset alone, not the nominal: an unknown tool offset in the base frame is
    # no other frame (the offset alone explains it, and the frame adds nothing).
    _, _, offset = align_frames(robot, q, y.reshape(len(q), -1), fit_base=False)
    if rms > 0.01 * robot.reach and offset > FRAME_GAIN * rigid:
        return (f"they are {rms:.3g} m (rms) from the nominal model, {offset:.3g} m with the measured point's offset "
                f"on the last link fitted, and a rigid motion "
                f"({np.degrees(Rotation.from_matrix(S[:3, :3]).magnitude()):.1f} deg, "
                f"{float(np.linalg.norm(S[:3, 3])):.3g} m) with it leaves {rigid:.3g} m")
    return None
