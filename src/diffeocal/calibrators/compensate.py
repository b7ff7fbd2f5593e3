"""Compensation: correct a robot program so that the real robot goes where the program means.

A calibrated model ``k1`` predicts where the real robot goes (in the measurements' frame); the robot's
controller moves by its nominal model ``k0`` (in the robot's base frame). ``S`` is the identified
sensor-from-base motion (identity for a model without a sensor stage). Two kinds of program:

* **Cartesian targets** ``y`` (positions, or poses for a model calibrated on poses): joint targets
  ``q' = k1^-1(y)``, the calibrated inverse kinematics of :func:`diffeocal.calibrators.ik.solve_targets`,
  within the joint limits. Where the program gives a posture beside each target (joint columns), each target
  is solved from its own posture, so the solution keeps that posture's branch (elbow, wrist, shoulder).
* **A joint program** ``q`` taught or planned on the nominal model, which means the nominal pose ``k0(q)`` in
  the robot's base frame: ``q' = k1^-1(S k0(q))``, damped least squares on ``k1`` started at ``q``. Where the
  measurements were taken in the robot's base frame itself, the model's ``S`` (identified by the base
  parameters) is a correction of the robot's base, not a sensor's pose, and the program means ``k0(q)`` in the
  measurements' frame: ``q' = k1^-1(k0(q))`` (``frame="sensor"``; :func:`program_frame` tells the two apart
  by the size of ``S``). The correction ``q' - q`` is about
  the model error over the arm's reach (milliradians), so the start lies in the basin of the solution on the
  same branch, and for a redundant task (a 6-axis arm and positions) damped least squares from ``q`` moves
  by the minimum-norm correction.

Along a path (consecutive rows), the solutions are kept continuous: where the correction ``d_i = q'_i - q_i``
(joint programs) or the solution ``q'_i`` (Cartesian targets solved without postures) changes by more than
``max_jump`` (radians or metres, per joint) from the row before, the row is solved again from the previous
row's solution (``q_i + d_{i-1}``, or ``q'_{i-1}``), in order, and the new solution is kept where it reaches
the target with a smaller jump. What remains is reported: ``jump`` per row, and for joint programs the rows
whose correction itself exceeds ``max_jump`` (``flipped``: the solution left the input's branch).

Near a singularity the correction is ill-conditioned (a small task error needs a large joint change):
``conditioning`` is ``s_min / s_max`` of the calibrated model's Jacobian at the solution (for a joint program
the smaller of that and its value at the input posture; in the task space's tangent coordinates, orientation
rows in metres through the model's ``orientation_scale``), and rows below ``singular_tol`` are flagged.

For controllers that take Cartesian targets only and run their own nominal model, :func:`filtered_targets`
gives ``k0(q')`` (the "target filtering" of commercial tools): the controller's nominal IK of that target is
``q'`` (on the branch it picks), so the real arm reaches the calibrated target.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from diffeocal.calibrators.ik import DEG_PER_METRE, joint_limits, solve_targets
from diffeocal.core.so3 import np_apply_frame, np_rotation_errors_deg, np_transform_to_pose

MAX_JUMP = 0.1  # rad (5.7 deg) or m per joint: far above a calibration's corrections (milliradians)
SINGULAR_TOL = 1e-2  # s_min / s_max of the calibrated Jacobian below which a row is flagged as near-singular


@dataclass(frozen=True)
class Compensation:
    """Compensated joint targets ``q: (M, n)`` for the targets ``targets`` (the model's frame, positions
    ``(M, m)`` or poses ``(M, 7)``).

    ``error`` (metres) and ``angle`` (degrees; zeros for positions): residual ``|k1(q) - target|``;
    ``inside``: within the joint limits; ``reached``: within the tolerances and the limits; ``conditioning``:
    ``s_min / s_max`` of the Jacobian of ``k1`` at ``q`` (joint programs: the smaller of it at ``q`` and
    ``q_in``); ``singular``: below ``singular_tol``; ``jump``: the
    largest joint change from the row before (of the correction for a joint program, of the solution for
    targets; 0 for the first row); ``correction``: ``q - q_in`` for a joint program (None for targets);
    ``flipped``: rows whose correction exceeds ``max_jump`` (joint programs; all False for targets)."""

    q: np.ndarray
    targets: np.ndarray
    error: np.ndarray
    angle: np.ndarray
    inside: np.ndarray
    reached: np.ndarray
    conditioning: np.ndarray
    singular: np.ndarray
    jump: np.ndarray
    correction: np.ndarray | None
    flipped: np.ndarray
    max_jump: float


_transforms = jax.jit(lambda robot, q: jax.vmap(robot.transform)(q))
_points = jax.jit(lambda robot, q: jax.vmap(robot.fk)(q))


def _is_spatial(robot) -> bool:
    return hasattr(robot, "transform") and robot.dim == 3


FRAME_SHIFT = 0.01  # of the robot's reach: an identified S that moves the base further is a sensor's frame
FRAME_TURN_DEG = 1.0  # and one that turns it further


def program_frame(cal) -> tuple[str, str]:
    """``(frame, reason)``: the frame a joint program's nominal poses ``k0(q)`` are meant in. ``"base"`` (the
    robot's base frame, ``S k0(q)`` in the measurements' frame) where the model's sensor-from-base motion ``S``
    moves the base by more than :data:`FRAME_SHIFT` of the reach or turns it by more than
    :data:`FRAME_TURN_DEG` (a tracker's or a camera's frame); ``"sensor"`` otherwise: the measurements were
    taken in the robot's base frame, and a small ``S`` is a correction of the base that the compensation
    applies (``k0(q)`` itself, in the measurements' frame). A model without a sensor stage has ``S = I``."""
    if not cal.has_sensor_frame:
        return "sensor", "the model has no sensor frame: the measurements' frame is the robot's base frame"
    S = np.asarray(cal.sensor_from_base_, dtype=float)
    shift = float(np.linalg.norm(S[:3, 3]))
    turn = float(np.degrees(np.arccos(np.clip((np.trace(S[:3, :3]) - 1) / 2, -1.0, 1.0))))
    what = f"the identified sensor frame is {1e3 * shift:.3g} mm and {turn:.3g} deg from the robot's base"
    if shift > FRAME_SHIFT * cal.robot.reach or turn > FRAME_TURN_DEG:
        return "base", what + ": a sensor's frame, so the program's poses are put in it"
    return "sensor", what + ": a correction of the base, so the program's poses are taken as measured there"


# m: an identified measured point further than this from the nominal tool point is another point. The last
# joints' errors trade into the tool point (a last link's d along the flange axis is indistinguishable from it:
# 2.8 mm of identified shift from 1 mm DH errors on a UR5e), so the bound sits above millimetres; markers and
# tools sit centimetres out.
TOOL_SHIFT = 0.01


def tool_shift(cal) -> float | None:
    """How far (m) the measured point the model was calibrated on (its parametric stage's identified ``tool``)
    is from the nominal model's tool point, in the last link; None where the model identified no tool point. A
    joint program's nominal poses ``k0(q)`` are those of the nominal tool point, which ``compensate_joints``
    puts the measured point on: a marker 50 mm out on a flange whose nominal model has no tool corrects a
    program by 13 degrees (a new user's UR5e), not by the robot's error."""
    summary = cal.summary()
    f = summary.frames
    if f is None or f.tool is None or np.ndim(f.tool) != 1:
        return None
    nominal = np.asarray(getattr(cal.robot, "tool", np.zeros(3)), dtype=float)
    return float(np.linalg.norm(np.asarray(f.tool, dtype=float) - nominal))


def nominal_targets(cal, q, frame: str = "base") -> np.ndarray:
    """What a joint program means, in the model's (measurements') frame: ``S k0(q)`` (``frame="base"``: the
    program's poses in the robot's base frame) or ``k0(q)`` (``"sensor"``: in the measurements' frame);
    positions ``(M, m)`` or, for a model calibrated on poses, poses ``(M, 7)`` (x, y, z, qw, qx, qy, qz)."""
    if frame not in ("base", "sensor"):
        raise ValueError(f"frame must be 'base' or 'sensor', got {frame!r}")
    q = cal._check_q(q)
    y = filtered_targets(cal, q, pose=cal.task == "pose")
    return np_apply_frame(cal.sensor_from_base_, y) if cal.has_sensor_frame and frame == "base" else y


def filtered_targets(cal, q, *, pose: bool | None = None) -> np.ndarray:
    """``k0(q)`` of the nominal model ``cal.robot``, in the robot's base frame: poses ``(M, 7)`` for a spatial
    arm (``pose=None``: always, as a controller needs the orientation to take the branch of ``q``), positions
    ``(M, m)`` for a planar arm or with ``pose=False``."""
    robot = cal.robot
    q = jnp.asarray(cal._check_q(q))
    if pose is None:
        pose = _is_spatial(robot)
    if pose:
        if not _is_spatial(robot):
            raise ValueError(f"poses need a spatial robot with transform(q); {type(robot).__name__} has none")
        return np_transform_to_pose(np.asarray(_transforms(robot, q)))
    return np.array(_points(robot, q), dtype=float)  # a copy: JAX's buffer is read-only, callers scale it


def conditioning(cal, q) -> np.ndarray:
    """``s_min / s_max`` ``(M,)`` of the calibrated model's Jacobian at ``q`` (task-space tangent coordinates:
    orientation rows times ``orientation_scale``, metres like the position rows)."""
    J = np.array(cal.jacobian(q), dtype=float)
    if cal.task == "pose":
        J[:, 3:] *= cal.orientation_scale
    s = np.linalg.svd(J, compute_uv=False)
    return s[:, -1] / np.maximum(s[:, 0], 1e-300)


def _residuals(cal, q, y):
    pred = np.asarray(cal.predict(q), dtype=float)
    m = cal.robot.dim
    err = np.linalg.norm(pred[:, :m] - y[:, :m], axis=1)
    ang = np_rotation_errors_deg(pred[:, 3:], y[:, 3:]) if y.shape[1] == 7 else np.zeros(len(q))
    return err, ang


def _solve_from(cal, y, q0, lo, hi):
    """Damped least squares on ``k1`` from ``q0`` within the limits, with its residuals."""
    q = np.array(cal.ik(y, q0=np.clip(q0, lo, hi), lower=lo, upper=hi)[0], dtype=float)
    return (q, *_residuals(cal, q, y))


def _jumps(v: np.ndarray) -> np.ndarray:
    """``max_j |v_i - v_{i-1}|`` per row (0 for the first)."""
    out = np.zeros(len(v))
    if len(v) > 1:
        out[1:] = np.max(np.abs(np.diff(v, axis=0)), axis=1)
    return out


def _continuity(cal, y, q, err, ang, lo, hi, base, max_jump, ok, *, corrections: bool):
    """One pass in path order: where row ``i`` of ``v = q - base`` jumps by more than ``max_jump`` from row
    ``i - 1`` (or, with ``corrections``, ``|v_i|`` itself does), row ``i`` is solved again from
    ``base_i + v_{i-1}``, and the new solution kept where ``ok(error, angle)`` holds for it and its jump is
    smaller. One row at a time, so that a repaired row starts the next (a compiled model compiles once more,
    for a batch of one row)."""
    q, err, ang = q.copy(), err.copy(), ang.copy()
    for i in range(1, len(q)):
        v_prev, v_i = q[i - 1] - base[i - 1], q[i] - base[i]
        jump = np.max(np.abs(v_i - v_prev))
        if jump <= max_jump and not (corrections and np.max(np.abs(v_i)) > max_jump):
            continue
        qn, en, an = _solve_from(cal, y[i:i + 1], base[i:i + 1] + v_prev, lo, hi)
        if ok(en[0], an[0]) and np.max(np.abs(qn[0] - base[i] - v_prev)) < jump:
            q[i], err[i], ang[i] = qn[0], en[0], an[0]
    return q, err, ang


def _finish(cal, q, y, err, ang, lo, hi, tol, angle_tol, singular_tol, jump, correction, flipped, max_jump):
    inside = np.all((q >= lo - 1e-9) & (q <= hi + 1e-9), axis=1)
    c = conditioning(cal, q)
    if correction is not None:  # a joint program: its own posture counts too (the correction starts there)
        c = np.minimum(c, conditioning(cal, q - correction))
    return Compensation(q, y, err, ang, inside, (err <= tol) & (ang <= angle_tol) & inside, c, c < singular_tol,
                        jump, correction, flipped, float(max_jump))


def _check(max_jump, tol, angle_tol, singular_tol):
    if not (max_jump > 0 and tol > 0 and angle_tol > 0 and singular_tol >= 0):
        raise ValueError(f"max_jump, tol and angle_tol must be positive and singular_tol non-negative, got "
                         f"{max_jump}, {tol}, {angle_tol} and {singular_tol}")


def compensate_joints(cal, q, *, frame: str = "auto", tol: float = 1e-6, angle_tol: float = 1e-4,
                      max_jump: float = MAX_JUMP, singular_tol: float = SINGULAR_TOL) -> Compensation:
    """Corrected joint program ``q' = k1^-1(S k0(q))`` for a program ``q: (M, n)`` taught on the nominal model
    (rows in path order): damped least squares on ``k1`` from each ``q_i``, within the joint limits, then the
    continuity pass of the module docstring. ``frame``: ``"base"``, ``"sensor"`` (``q' = k1^-1(k0(q))``) or
    ``"auto"`` (:func:`program_frame`). ``Compensation.targets`` holds what was solved for."""
    _check(max_jump, tol, angle_tol, singular_tol)
    q_in = cal._check_q(q)
    y = nominal_targets(cal, q_in, program_frame(cal)[0] if frame == "auto" else frame)
    lo, hi = joint_limits(cal.robot)
    qs, err, ang = _solve_from(cal, y, q_in, lo, hi)
    reach = lambda e, a: e <= tol and a <= angle_tol  # noqa: E731
    qs, err, ang = _continuity(cal, y, qs, err, ang, lo, hi, q_in, max_jump, reach, corrections=True)
    d = qs - q_in
    flipped = np.max(np.abs(d), axis=1) > max_jump
    return _finish(cal, qs, y, err, ang, lo, hi, tol, angle_tol, singular_tol, _jumps(d), d, flipped, max_jump)


def compensate_targets(cal, y, *, postures=None, path: bool = False, elbow: int | None = None, tol: float = 1e-6,
                       angle_tol: float = 1e-4, max_jump: float = MAX_JUMP, singular_tol: float = SINGULAR_TOL,
                       seed: int = 0, progress=None) -> Compensation:
    """Joint targets ``q' = k1^-1(y)`` for Cartesian targets ``y`` (the model's frame; positions ``(M, m)`` or
    poses ``(M, 7)``), within the joint limits.

    ``postures: (M, n)``: a posture per target (its branch): each target is solved from it, and the targets it
    does not reach are solved as without postures (``jump`` then says where the branch changed). Without:
    :func:`~diffeocal.calibrators.ik.solve_targets` (the nominal model's solution, restarts), and with
    ``path=True`` the continuity pass of the module docstring on the solutions (consecutive targets on one
    branch). ``progress(message)`` hears the IK's passes."""
    _check(max_jump, tol, angle_tol, singular_tol)
    y = cal._check_y(y)
    lo, hi = joint_limits(cal.robot)
    reach = lambda e, a: e <= tol and a <= angle_tol  # noqa: E731
    if postures is not None:
        start = cal._check_q(postures)
        if start.shape[0] != y.shape[0]:
            raise ValueError(f"{y.shape[0]} targets but {start.shape[0]} postures")
        q, err, ang = _solve_from(cal, y, start, lo, hi)
        miss = (err > tol) | (ang > angle_tol)
        if miss.any():
            sol = solve_targets(cal, y, elbow=elbow, tol=tol, angle_tol=angle_tol, seed=seed, progress=progress)
            better = miss & (sol.error + sol.angle / DEG_PER_METRE < err + ang / DEG_PER_METRE)
            q[better], err[better], ang[better] = sol.q[better], sol.error[better], sol.angle[better]
    else:
        sol = solve_targets(cal, y, elbow=elbow, tol=tol, angle_tol=angle_tol, seed=seed, progress=progress)
        q, err, ang = sol.q.copy(), sol.error.copy(), sol.angle.copy()
        if path:
            q, err, ang = _continuity(cal, y, q, err, ang, lo, hi, np.zeros_like(q), max_jump, reach,
                                      corrections=False)
    return _finish(cal, q, y, err, ang, lo, hi, tol, angle_tol, singular_tol, _jumps(q), None,
                   np.zeros(len(q), dtype=bool), max_jump)
