"""The geometric part of a calibration, for robot software that knows URDF or DH tables only.

A model's parametric stage (``parametric``, ``rigid``, and the first stage of ``parametric+X`` and ``rigid+X``)
is a corrected nominal model ``k(q; p0 + dp)``: it goes into a URDF or a DH table exactly
(:mod:`diffeocal.robots.export`). A kernel stage after it (``psi``, ``chi``, a GP) does not: robot software
has nowhere to put it. :func:`exported_accuracy` says what that costs, the error of the exported geometric
model beside the full calibration's on the same measurements.

A model without a parametric stage (``nominal``, ``gp``, ``diffeo``, ``diffeo-linear``) is refused: its
geometry is the nominal robot's, and exporting that as "calibrated" would mislead.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diffeocal.calibrators.parametric import ParametricCalibrator, combination_basis
from diffeocal.core.errors import error_norms, summary
from diffeocal.robots.coupled import inner, innermost
from diffeocal.robots.dh import DHChain
from diffeocal.robots.export import SENSOR_LINK, TOOL_LINK, ExportError, dh_toml, markers_urdf_text, urdf_text
from diffeocal.robots.markers import n_points
from diffeocal.robots.tree import TreeChain
from diffeocal.robots.urdf import URDFChain

FORMATS = ("urdf", "dh")
# What a planar (or PoE) model offers instead of a robot file: its identified parameters are in its report.
PLANAR_HINT = ("; neither format holds it: its identified parameters are in the model file's report (in Python, "
               "diffeocal.load_model(path).params_)")


def parametric_stage(cal) -> ParametricCalibrator:
    """The fitted parametric stage of ``cal`` that export writes: the model itself, or a hybrid's first stage,
    by least squares (where the hybrid re-identified its geometry by GLS beneath a diffeo stage, the
    least-squares fit it kept for this: the geometry that is best on its own); refuses a model without one with
    an :class:`~diffeocal.robots.export.ExportError` that says what to calibrate instead."""
    cal._check_fitted()
    cal = getattr(cal, "chosen_", cal)  # an auto fit: the pipeline it chose
    if isinstance(cal, ParametricCalibrator):
        return cal
    stage = getattr(cal, "parametric_", None)
    if isinstance(stage, ParametricCalibrator):
        ls = getattr(stage, "least_squares_", None)
        return stage if ls is None else ls
    raise ExportError(f"this {cal.method} model has no parametric stage: its geometry is the nominal robot's, so "
                      f"there is no corrected URDF or DH table to export (the kernel part of a calibration cannot "
                      f"go into one). Calibrate with a method that identifies the geometry (parametric, "
                      f"parametric+diffeo, rigid+diffeo, ...) to export it")


@dataclass(frozen=True)
class Export:
    """``text`` to write; ``stage``: the parametric stage exported; ``kernel``: whether the model has a kernel
    stage the export leaves out."""

    text: str
    stage: ParametricCalibrator
    kernel: bool


def export_model(cal, fmt: str, *, source: str | Path | None = None, sensor_link: str = SENSOR_LINK,
                 tool_link: str = TOOL_LINK, header: str = "") -> Export:
    """The parametric stage of ``cal`` as ``fmt``: ``"urdf"`` (URDF or DH robots; ``source``: the robot's URDF
    file, edited in place of a bare chain) or ``"dh"`` (DH robots: the corrected table, TOML)."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown export format {fmt!r}; use one of {', '.join(FORMATS)}")
    stage = parametric_stage(cal)
    # An elastic stage's joint compliances have no place in a URDF or DH table: its geometry is exported, and
    # exported_accuracy measures that geometry alone.
    nominal, corrected = stage.robot, geometry_of(stage.robot_)
    kernel = stage is not getattr(cal, "chosen_", cal)
    if fmt == "dh":
        kind = innermost(nominal)
        if not isinstance(kind, DHChain):
            urdf = (" (use --format urdf)" if isinstance(kind, (URDFChain, TreeChain)) else PLANAR_HINT)
            raise ExportError(f"--format dh needs a model of a DH robot; this one is a {type(kind).__name__}{urdf}")
        if source is not None:
            raise ExportError("--robot (the URDF to correct) is for --format urdf")
        return Export(dh_toml(corrected, header=header), stage, kernel)
    if n_points(nominal) > 1:
        return Export(markers_urdf_text(nominal, corrected, source=source, sensor_link=sensor_link,
                                        tool_link=tool_link), stage, kernel)
    if not isinstance(inner(nominal), (URDFChain, DHChain)):
        raise ExportError(f"--format urdf needs a model of a URDF or DH robot; this one is a "
                          f"{type(inner(nominal)).__name__}{PLANAR_HINT}")
    return Export(urdf_text(nominal, corrected, source=source, sensor_link=sensor_link, tool_link=tool_link),
                  stage, kernel)


def geometry_of(robot):
    """The geometric chain of an identified model (an elastic chain's ``chain``, markers on it without it; the model
    itself otherwise)."""
    import dataclasses

    from diffeocal.robots.gravity import ElasticChain
    from diffeocal.robots.markers import MarkerChain

    if isinstance(robot, MarkerChain) and isinstance(robot.chain, ElasticChain):
        return dataclasses.replace(robot, chain=robot.chain.chain)
    return robot.chain if isinstance(robot, ElasticChain) else robot


def _exported_predict(stage, q) -> np.ndarray:
    """The exported model's predictions: the stage's, or its geometry's alone for an elastic stage."""
    geometry = geometry_of(stage.robot_)
    if geometry is stage.robot_:
        return np.asarray(stage.predict(q), dtype=float)
    import jax.numpy as jnp

    from diffeocal.calibrators.parametric import _points

    return np.asarray(stage._from_points(_points(stage.task_space, geometry, jnp.asarray(q))), dtype=float)


def exported_accuracy(cal, q, y) -> dict:
    """Position errors (metres; and orientation errors, degrees, for poses ``y: (M, 7)``) of the exported
    geometric model (the parametric stage) and of the full model on ``(q, y)``: ``{"exported": S, "full": S}``
    and, for poses, ``{"exported_deg": S, "full_deg": S}`` (``S``: mean, median, p95 and max)."""
    from diffeocal.core.so3 import np_rotation_errors_deg

    stage = parametric_stage(cal)
    q, y = np.asarray(q, dtype=float), np.asarray(y, dtype=float)
    m = cal.robot.dim
    out = {}
    for key, model in (("exported", stage), ("full", cal)):
        pred = _exported_predict(stage, q) if key == "exported" else np.asarray(model.predict(q), dtype=float)
        out[key] = summary(error_norms(pred[:, :m] - y[:, :m], 0.0, n_points(cal.robot)))
        if y.shape[1] == 7:
            out[key + "_deg"] = summary(np_rotation_errors_deg(pred[:, 3:], y[:, 3:]))
    return out


def stage_report(stage) -> dict:
    """A fitted stage's report: its own, or the model file's for a restored stage (``saved_report_``)."""
    return getattr(stage, "saved_report_", None) or stage.report_dict() or {}


def settled(stage) -> bool:
    """Whether the stage's fit took the undetermined combinations back to the nominal (models saved before
    the settling have no record of what stayed undetermined)."""
    return "undetermined" in (stage_report(stage).get("identifiability") or {})


def undetermined_part(stage) -> dict[str, float]:
    """``{label: value}``: the part of the stage's fitted corrections along the combinations of its parameters
    that the data did not determine and the fit could not take back to the nominal geometry (the report's
    ``identifiability.undetermined``, :meth:`ParametricCalibrator._settle`; raw units, rad or m), largest
    first. Their values are one choice among many that predict the same measurements: an exported frame that
    depends on them is not physical. Empty where every combination is determined or settled. A model saved
    before the settling has no such record: its part along the combinations is computed from its corrections."""
    ident = stage_report(stage).get("identifiability") or {}
    if "undetermined" in ident:
        return dict(ident["undetermined"])
    combos = ident.get("unidentifiable") or []
    labels = list(stage.selected)
    if not combos:
        return {}
    Q = combination_basis(combos, labels)
    d = np.array([stage.delta_[stage.parameterization.labels.index(lab)] for lab in labels])
    part = Q @ (Q.T @ d)
    order = np.argsort(-np.abs(part))
    return {labels[i]: float(part[i]) for i in order if abs(part[i]) > 1e-12}


# The tool length at which the flange-turn check (flange_turn) states what a turn costs: a reporting convention
# (a gripper or spindle is about this long), not fitted to anything.
TOOL_LENGTH = 0.1


def limit_samples(robot, samples: int = 256, seed: int = 0) -> np.ndarray | None:
    """``(samples, n)`` postures uniform within ``robot``'s joint limits (seeded); None where a prismatic joint
    has no limits (no range to draw postures in)."""
    from diffeocal.robots.limits import sampling_range

    limits = getattr(robot, "limits", None) or [(-np.inf, np.inf)] * robot.n_joints
    lo, hi = sampling_range(*(np.array([float(v[k]) for v in limits]) for k in (0, 1)), robot.revolute)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        return None
    return np.random.default_rng(seed).uniform(lo, hi, size=(int(samples), robot.n_joints))


def undetermined_base(stage, q: np.ndarray | None = None) -> str | None:
    """The warning that the exported file's base-link kinematics (the chain without its sensor frame) carry the
    nominal model's split of the sensor frame against the first joints, which the measurements did not
    determine (:meth:`ParametricCalibrator.undetermined_warning` at ``q``, default postures within the joint
    limits); None where nothing depends on it."""
    q = limit_samples(stage.robot) if q is None else q
    if q is None or not stage.has_sensor_frame:
        return None
    return stage.undetermined_warning(q, what="positions of the exported chain from its base link", std=False,
                                      advice="The exported sensor frame holds the same split, so predictions in it "
                                             "stand; software that computes from the base link alone (MoveIt, a DH "
                                             "controller) inherits the nominal first joints' error")


def flange_turn(stage, q: np.ndarray | None = None, samples: int = 256) -> dict | None:
    """How far the exported flange is turned from the nominal model's, relative to the robot's base, for a
    positions-only stage of a spatial robot (else None, and where ``q`` is not given and a joint has no limits):
    ``{"mean_deg", "max_deg", "tool_m"}`` over the
    postures ``q`` (default ``samples`` uniform within the joint limits, seed 0), ``tool_m`` the mean
    displacement of a point :data:`TOOL_LENGTH` out on the flange. Positions of a point near the flange fix its
    turn only through the wrist's lever arms, so a fit may turn it to absorb other errors (a 6-axis arm with
    elastic errors: 0.6 deg at ``alpha[4]``, a 150 mm tool 2.4 mm off where the nominal flange was 0.8 mm)."""
    import jax
    from scipy.spatial.transform import Rotation

    nominal, corrected = stage.robot, geometry_of(stage.robot_)
    if n_points(nominal) > 1:
        return None  # markers: their positions fix the links' turns (and a tree has no one flange)
    if stage.task != "position" or not (hasattr(nominal, "transform") and hasattr(corrected, "transform")):
        return None
    q = limit_samples(nominal, samples) if q is None else q
    if q is None:
        return None

    def in_base(robot):  # the flange's rotation relative to the chain's own base (the sensor frame left out)
        B = np.asarray(inner(robot).base, dtype=float)
        T = np.asarray(jax.vmap(robot.transform)(np.asarray(q, dtype=float)))
        return Rotation.from_matrix(np.einsum("ba,ibc->iac", B[:3, :3], T[:, :3, :3]))

    deg = np.degrees((in_base(nominal).inv() * in_base(corrected)).magnitude())
    return {"mean_deg": float(np.mean(deg)), "max_deg": float(np.max(deg)),
            "tool_m": float(TOOL_LENGTH * np.mean(2 * np.sin(np.radians(deg) / 2)))}


def training_rms(cal) -> dict:
    """The training RMS position errors (metres) the model file keeps: ``{"exported": ..., "full": ...}``
    (None where a stage's report has none). The parametric stage's is its own fit's; the full model's is its
    last stage's."""
    def rms(stage):
        # A restored diffeo stage keeps the file's report as saved_report_ (its report_ is None).
        rep = stage_report(stage)
        value = rep.get("train_rms") if isinstance(rep, dict) else None
        return None if value is None else float(value)

    stage = parametric_stage(cal)
    return {"exported": rms(stage), "full": rms(getattr(cal, "second_", cal))}
