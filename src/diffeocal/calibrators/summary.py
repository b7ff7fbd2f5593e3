"""What a fit chose and found, as one record for every method: ``est.summary()``.

Each estimator fills the parts it has (a geometric stage its frames, parameters and leave-one-out flags, a
kernel stage its selection and solver, a robust loss what it down-weighted); a two-stage method joins its
stages' parts; ``auto`` adds what it chose and why. :meth:`FitSummary.notes` says it in sentences, which the
command line prints as they are, so that the Python API and the command line report the same things.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from diffeocal.core.robust import TOO_FEW

# A training RMS below this fraction of the leave-one-out RMS: the fit interpolates (FitSummary.interpolation_note).
INTERPOLATES = 0.1
# An error this fraction of the robot's reach is no calibration residual (millimetres on a metre-sized arm: well
# under 1%) but a wrong input: columns, units, joint order, the order of a tree's tips.
IMPLAUSIBLE = 0.05


def misfit(error: float, robot, what: str) -> str | None:
    """A warning where ``error`` (m; ``what`` names it) is over ``IMPLAUSIBLE`` of ``robot``'s reach, else None."""
    reach = float(getattr(robot, "reach", 0.0) or 0.0)
    if not (reach > 0 and error > IMPLAUSIBLE * reach):
        return None
    from diffeocal.robots.markers import point_links

    tips = ("; the tips of --robot file.urdf#a,b in the order of the columns' points (p1 on the first)"
            if point_links(robot) else "")
    return (f"{what} is {error:.3g} m, {100 * error / reach:.0f}% of the robot's reach ({reach:.3g} m): far more "
            f"than a robot's calibration errors. Check that the columns, units and joint order are the robot's"
            f"{tips}")


@dataclass(frozen=True)
class Note:
    """One sentence of a report: ``level`` is ``"info"`` (what was done), ``"note"`` (worth knowing) or
    ``"warning"`` (worth acting on)."""

    level: str
    text: str


@dataclass(frozen=True)
class Frames:
    """The rigid frames a geometric stage identified: ``sensor_from_base (4, 4)``, the measured point on the
    last link ``tool (3,)`` (several markers: ``(P, 3)``; None where not identified) in ``tip`` (the link's name), and the measured frame's
    roll, pitch, yaw there (``rpy``, radians; ``rpy_field`` names the robot's field, ``tool_rpy`` or
    ``tip_rpy``)."""

    sensor_from_base: np.ndarray
    tool: np.ndarray | None = None
    tip: str = "the last link"
    rpy: np.ndarray | None = None
    rpy_field: str | None = None
    point_links: tuple[str, ...] | None = None  # markers on several links (a tree's tips): each one's link


@dataclass(frozen=True)
class Parameters:
    """Identified geometric parameters besides the frames: ``values`` and standard deviations ``std`` (inf:
    not estimable) by label, the ``non_estimable`` labels and the number of ``combinations`` they trade off in,
    and the generalized least-squares check (``gls_kept``, ``gls_ratio``: its leave-one-out error over the
    least-squares stage's), where one ran; ``joints``: each per-joint label's joint name (URDF robots)."""

    values: dict
    std: dict
    non_estimable: tuple[str, ...] = ()
    combinations: int = 0
    gls_kept: bool | None = None
    gls_ratio: float | None = None
    joints: dict = dataclasses.field(default_factory=dict)  # label -> the name of its joint, where joints have names

    def name(self, label: str) -> str:
        """``rpy[6].yaw (arm_7_joint)``: the label with its joint's name, where it has one."""
        return f"{label} ({self.joints[label]})" if label in self.joints else label


@dataclass(frozen=True)
class Kernels:
    """The kernel stage's hyperparameters: ``joint_width`` (per joint), ``task_width`` (m^2), ``gamma``,
    ``sigma`` (m), the leave-one-out RMS that chose them (None where given, not chosen), the noise estimate
    per coordinate, the phrases for values on a limit of the search (``core.hyper.describe_limits``: ``at_limits``
    the noteworthy ones, ``bounded`` the others)."""

    joint_width: tuple[float, ...]
    task_width: float
    gamma: float
    sigma: float
    loo_rms: float | None = None
    noise: float | None = None
    at_limits: tuple[str, ...] = ()
    bounded: tuple[str, ...] = ()


@dataclass(frozen=True)
class Outliers:
    """Measurements (indices) whose leave-one-out residual of the geometric stage is improbable under its noise
    (above ``threshold`` metres); ``behind_kernel``: a kernel stage follows, which may model what they show."""

    indices: tuple[int, ...]
    threshold: float
    behind_kernel: bool = False


@dataclass(frozen=True)
class FitSummary:
    """One fit, stage by stage. ``method``: the pipeline fitted (``auto``: the one it chose, with ``choice``
    saying why); ``task``: ``"position"`` or ``"pose"``; ``solver``: ``(converged or None, message)`` of the
    last iterative solver; ``robust``: ``(loss, indices)``, the kernel stage's data term and the measurements
    its leave-one-out flagged: down-weighted by a robust loss, kept by the squared one (``"squared"``; ``"left
    out"`` or ``"flagged"`` for a control-point fit's squared loss, with and without their exclusion;
    ``"unjudged"`` for a robust loss that left every measurement at full weight, ``unjudged`` saying why: too few
    measurements without a noise level, or most of them off the given one)."""

    method: str
    task: str = "position"
    choice: str | None = None
    frames: Frames | None = None
    parameters: Parameters | None = None
    kernels: Kernels | None = None
    solver: tuple[bool | None, str] | None = None
    outliers: Outliers | None = None
    robust: tuple[str, tuple[int, ...]] | None = None
    fit_seconds: float | None = None
    unjudged: str | None = None

    def join(self, second: "FitSummary", method: str) -> "FitSummary":
        """This (a geometric stage) followed by ``second`` (a kernel stage fitted on its model)."""
        outliers = self.outliers and dataclasses.replace(self.outliers, behind_kernel=True)
        k = second.kernels
        if k is not None and k.at_limits:
            # Behind a geometry that explains what it can, a kernel stage on its limits (the widest task kernel,
            # sigma smoothing the correction away) is what clean data give, not a sign of a missing frame.
            k = dataclasses.replace(k, at_limits=(), bounded=k.bounded + k.at_limits)
        return dataclasses.replace(second, method=method, frames=self.frames, parameters=self.parameters,
                                   outliers=outliers, kernels=k)

    def notes(self, rows: Callable[[Sequence[int]], str] = lambda idx: "rows " + ", ".join(map(str, idx)),
              joint_names: Sequence[str] | None = None, max_parameters: int = 12) -> list[Note]:
        """The fit in sentences, in the order a reader wants them. ``rows(indices)`` names measurements (the
        command line: file lines); ``joint_names`` name the joints of per-joint values."""
        out: list[Note] = []
        if self.choice:
            out.append(Note("info", f"auto: fitted {self.method}; {self.choice}"))
        k = self.kernels
        if k is not None:
            if k.loo_rms is not None:
                jw = ", ".join(f"{v:.4g}" for v in k.joint_width)
                noise = f"; noise estimate {k.noise:.3e} m per coordinate" if k.noise is not None else ""
                out.append(Note("info", f"chosen: joint widths [{jw}], task width {k.task_width:.4g} m^2, gamma "
                                        f"{k.gamma:.4g}, sigma {k.sigma:.3g} m; leave-one-out rms {k.loo_rms:.3e} m"
                                        f"{noise}"))
            if k.bounded:
                out.append(Note("info", f"on a limit of the search: {'; '.join(k.bounded)}"))
            if k.at_limits:
                out.append(Note("note", f"on a limit of the search: {'; '.join(k.at_limits)}. Values on a limit "
                                        f"mean that the kernels or their limits do not suit these data (the limits "
                                        f"are in the model file's report)"))
        if self.solver is not None:
            converged, message = self.solver
            if message:
                out.append(Note("info" if converged is not False else "note", message))
            if converged is False:
                out.append(Note("warning", "the solver did not converge; the saved model is its best iterate"))
        out += self._frame_notes() + self._parameter_notes(max_parameters)
        if self.outliers is not None and self.outliers.indices:
            o = self.outliers
            flagged, modelled = o.indices, ()
            if o.behind_kernel and self.robust is not None and self.robust[0] != "unjudged":
                # The kernel stage judged every measurement on the corrected model: rows only the geometry finds
                # large are error it models (on clean data of a 6-axis arm with gear errors, 28 of 1000 were).
                judged = set(self.robust[1])
                flagged = tuple(i for i in o.indices if i in judged)
                modelled = tuple(i for i in o.indices if i not in judged)
            why = ("bad measurements, or error that the geometry does not model and the kernel stage does"
                   if o.behind_kernel else "bad measurements, or error that the model lacks")
            if flagged:
                out.append(Note("warning", f"{len(flagged)} measurement(s) with a large leave-one-out residual of "
                                           f"the parametric stage (above {1e3 * o.threshold:.3g} mm; {why}): "
                                           f"{rows(flagged)}; see `diffeocal check`"))
            if modelled:
                out.append(Note("info", f"{len(modelled)} measurement(s) with a large leave-one-out residual of the "
                                        f"parametric stage (above {1e3 * o.threshold:.3g} mm) that the kernel stage "
                                        f"models and does not flag: error the geometry lacks"))
        if self.robust is not None and self.robust[0] == "unjudged":
            out.append(Note("note", f"{self.unjudged or TOO_FEW}; every measurement kept its full weight"))
        if self.robust is not None and self.robust[1]:
            loss, idx = self.robust
            if loss == "left out":  # control points: the squared loss without the flagged measurements
                out.append(Note("note", f"left out {len(idx)} measurement(s) whose leave-one-out residuals flag "
                                        f"them as outliers: {rows(idx)}"))
            elif loss in ("flagged", "squared"):
                out.append(Note("warning", f"{len(idx)} measurement(s) with leave-one-out residuals that flag them "
                                           f"as outliers, kept in the fit (squared loss; --loss auto down-weights "
                                           f"or leaves them out): {rows(idx)}"))
            else:
                out.append(Note("note", f"the {loss} loss down-weighted {len(idx)} measurement(s) that look like "
                                        f"outliers: {rows(idx)}"))
        return out

    def interpolation_note(self, train_rms: float) -> Note | None:
        """Where the training RMS is below a tenth of the kernel stage's leave-one-out RMS, the fit passes
        (nearly) through the measurements, noise and all: its training error then says nothing of its
        accuracy, which the leave-one-out error estimates (on the real TIAGo set the linearized flow on the
        rigid frames fits 34 postures to 8.5e-12 m, against 3.3 mm left out)."""
        k = self.kernels
        # (positions only: a pose fit's leave-one-out error weighs the orientation in too)
        if self.task != "position" or k is None or k.loo_rms is None or not train_rms < INTERPOLATES * k.loo_rms:
            return None
        return Note("info", f"the model passes through the measurements (training rms {train_rms:.2e} m, "
                            f"leave-one-out rms {k.loo_rms:.2e} m): its training error is no measure of accuracy; "
                            f"the leave-one-out error is, or `diffeocal evaluate` on measurements left out of the "
                            f"fit")

    def misfit_note(self, train_rms: float, robot) -> Note | None:
        """A warning where the fit is far off the measurements for ``robot`` (:func:`misfit`): the training RMS,
        or the kernel stage's leave-one-out RMS where it passes through them."""
        k = self.kernels
        loo = k.loo_rms if k is not None and k.loo_rms is not None and self.task == "position" else None
        error, what = ((loo, "the leave-one-out error (rms)") if loo is not None and loo > train_rms else
                       (train_rms, "the training error (rms)"))
        text = misfit(error, robot, what)
        return None if text is None else Note("warning", text)

    def _frame_notes(self) -> list[Note]:
        f = self.frames
        if f is None:
            return []
        from scipy.spatial.transform import Rotation

        S = np.asarray(f.sensor_from_base, dtype=float)
        rv = Rotation.from_matrix(S[:3, :3]).as_rotvec()
        angle = float(np.linalg.norm(rv))
        axis = rv / angle if angle > 0 else np.array([0.0, 0.0, 1.0])
        out = [Note("info", f"sensor frame: robot base origin at ({', '.join(f'{v:.5f}' for v in S[:3, 3])}) m, "
                            f"rotated {np.degrees(angle):.3f} deg about ({', '.join(f'{v:.3f}' for v in axis)}) "
                            f"(sensor-from-base rotation)")]
        if f.tool is not None and np.ndim(f.tool) == 2 and f.point_links:
            pts = "; ".join(f"p{j} on {link} ({', '.join(f'{v:.5f}' for v in t)})"
                            for j, (t, link) in enumerate(zip(f.tool, f.point_links), 1))
            out.append(Note("info", f"measured points (markers), each in its link's frame: {pts} m"))
        elif f.tool is not None and np.ndim(f.tool) == 2:
            pts = "; ".join(f"p{j} ({', '.join(f'{v:.5f}' for v in t)})" for j, t in enumerate(f.tool, 1))
            # (on a URDF chain the markers sit at the tip link's origin in the last moving link's axes: the
            # fixed turn between them is left out, as the single point's identified tip_rpy would replace it)
            where = f.tip if f.tip == "the last link" else f"{f.tip} (its origin, the last moving link's axes)"
            out.append(Note("info", f"measured points (markers) in {where}: {pts} m"))
        elif f.tool is not None:
            tip = f.tip + (" (with its identified tip_rpy)" if f.rpy_field == "tip_rpy" else "")
            out.append(Note("info", f"measured point (marker) in {tip}: "
                                    f"({', '.join(f'{v:.5f}' for v in f.tool)}) m"))
        if f.rpy is not None:
            rpy = ", ".join(f"{np.degrees(v):.4f}" for v in f.rpy)
            out.append(Note("info", f"measured frame on the last link ({f.rpy_field}): roll, pitch, yaw ({rpy}) deg"))
        return out

    def _parameter_notes(self, limit: int) -> list[Note]:
        p = self.parameters
        if p is None:
            return []
        out = []
        if p.gls_ratio is not None:
            out.append(Note("info", ("re-identified by generalized least squares under the diffeo stage's kernels"
                                     if p.gls_kept else "kept the least-squares geometry: generalized least "
                                     "squares") + f" (leave-one-out error {p.gls_ratio:.3g}x the least-squares "
                                     f"stage's)"))
        # A parameter that trades off against others has a value (one of many that fit alike), not an
        # identification: listed once, among those (on 5 planar postures three were in both lists).
        traded = set(p.non_estimable)
        values = {k: v for k, v in p.values.items() if k not in traded}
        if len(values) > limit:
            out.append(Note("info", f"identified {len(values)} parameters besides the frames (values and "
                                    f"deviations in the model file's report)"))
        elif values:
            shown = ", ".join(f"{p.name(k)} {v:.6g}" + (f" +- {p.std[k]:.2g}" if np.isfinite(p.std.get(k, np.inf))
                                                         else "") for k, v in values.items())
            out.append(Note("info", f"identified: {shown}"))
        if p.non_estimable:
            named = [p.name(k) for k in p.non_estimable]
            names = named if len(named) <= 4 else [*named[:4], "..."]
            out.append(Note("info", f"not separately identifiable from these measurements (they trade off against "
                                    f"each other in {p.combinations} combination(s), named in the model file's "
                                    f"report; their values are one of many that fit alike): "
                                    f"{len(p.non_estimable)} parameter(s): {', '.join(names)}"))
        return out
