"""The command line's options: choices, help texts, and the parsing and checks of option values."""

from __future__ import annotations

import math

from enum import Enum
from typing import Optional

import typer

from diffeocal import methods


class Units(str, Enum):
    m = "m"
    mm = "mm"


class Flow(str, Enum):
    geodesic = "geodesic"
    stationary = "stationary"


FLOW_HELP = ("Kind of flow: stationary (the initial fields held fixed: the group exponential) or geodesic (the "
             "momenta evolve along the landmark geodesic, the paper's); same linearization.")


class Integrator(str, Enum):
    rk2 = "rk2"
    rk4 = "rk4"
    euler = "euler"


class Loss(str, Enum):
    squared = "squared"
    huber = "huber"
    cauchy = "cauchy"
    auto = "auto"


def _orientation_scale(value: Optional[float], pose: bool) -> float:
    """--orientation-scale: positive, and only for full-pose data (0.1 m/rad unless given)."""
    if value is None:
        return 0.1
    if not pose:
        raise ValueError("--orientation-scale weighs orientation errors; it needs full-pose data (columns "
                         "qw,qx,qy,qz)")
    if not value > 0:
        raise ValueError(f"--orientation-scale must be positive (metres per radian), got {value}")
    return value


def _widths(text: str) -> float | list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--joint-width {text!r}: expected a number or comma-separated numbers, one per joint")
    return vals[0] if len(vals) == 1 else vals


METHOD_HELP = (" | ".join(n for n in methods.ALL if n not in ("nominal", "auto"))
               + " (rigid+X: the sensor frame and marker offset, then X)")


ROBOT_HELP = ("Built-in name (planar-rr, planar:1.0,0.5, ur5e), URDF (arm.urdf or arm.urdf#tip_link; markers on "
              "several links of its tree: arm.urdf#left_tool,right_tool with one --columns point per link) or DH "
              "table file (.toml/.yaml/.json).")


DATA_HELP = ("CSV: q1..qn,x,y[,z] (positions) or q1..qn,x,y,z,qw,qx,qy,qz (full poses, unit quaternion scalar "
             "first); a URDF robot's joint names may stand for q1..qn; see --columns.")


PARAMS_HELP = ("Parameters of the parametric stage, comma-separated groups or labels: URDF base,tool,offsets,xyz,rpy,"
               "tip_rpy; DH a,alpha,d,theta,base,tool,tool_rpy; planar lengths,offsets,base (default: all, without "
               "tool_rpy/tip_rpy for positions; for rigid: base,tool, and tool_rpy/tip_rpy for poses). 'default' is "
               "that default; 'compliance' adds joint compliance under gravity (DH and URDF robots: one per joint "
               "from the link masses, or without masses their products with the mass moments), 'lateral' link "
               "bending under the gravity moment across each joint's axis (one per moving joint, needs masses), "
               "'anisotropic' that bending as a symmetric 2x2 across the axis (two more per joint), e.g. "
               "default,compliance,lateral.")


IGNORE_ORIENTATION_HELP = "Read positions only, even where the CSV has orientation columns qw,qx,qy,qz."


class Frame(str, Enum):
    sensor = "sensor"
    base = "base"


class Output(str, Enum):
    joints = "joints"
    cartesian = "cartesian"


class ExportFormat(str, Enum):
    urdf = "urdf"
    dh = "dh"


class DataFrame(str, Enum):
    auto = "auto"
    sensor = "sensor"
    base = "base"


DATA_FRAME_HELP = ("Frame of the measured positions: base (the robot's own), sensor (a tracker's or camera's, unknown: "
                   "methods that start from the nominal model fit the rigid frames first, as rigid+...), or auto "
                   "(sensor where a rigid motion explains most of the nominal model's error; the default).")


def _columns_option():
    from diffeocal.io.data import COLUMNS_HELP

    return typer.Option(None, "--columns", help=COLUMNS_HELP)


def _exclude_option():
    return typer.Option(None, "--exclude", help="File line numbers to leave out, comma-separated (the header is "
                        "line 1), as `diffeocal check` lists them.")


def _lines(text: Optional[str]) -> tuple[int, ...]:
    if not text:
        return ()
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"--exclude {text!r}: expected comma-separated file line numbers, e.g. 11,24") from None


def _vector(text: Optional[str], option: str, n: int, what: str) -> list[float] | None:
    """``--gravity 0,0,-9.81`` or ``--payload 2,0,0,0.05``: ``n`` comma-separated finite numbers."""
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{option} {text!r}: expected {n} comma-separated numbers ({what})")
    return values


def _params(text: Optional[str], method: str) -> list[str] | None:
    if text is None:
        return None
    params = [p.strip() for p in text.split(",") if p.strip()]
    if not params:
        raise ValueError(f"--params {text!r}: expected comma-separated parameter groups or labels")
    if not methods.get(method).takes_params:
        raise ValueError(f"--params sets the parametric stage, but method {method!r} has none; use one of "
                         f"{', '.join(methods.WITH_PARAMS)}")
    return params


# Which methods use each option: one given to a method that ignores it is an error, not silently dropped.
KERNEL_OPTIONS = ("--joint-width", "--task-width", "--gamma", "--sigma")


METHOD_OPTIONS = {**{o: methods.WITH_DIFFEO for o in ("--auto/--no-auto", *KERNEL_OPTIONS, "--loss", "--noise")},
                  **{o: methods.WITH_FLOW for o in ("--integrator", "--steps", "--max-iter", "--flow")},
                  # with control points the hybrids keep their least-squares geometry (calibrators.hybrid)
                  "--control-points": methods.WITH_CONTROL_POINTS}


CONTROL_POINTS_HELP = ("diffeo-linear and its hybrids: fit the momenta on this many control points (k-means among the measurements; "
                       "memory O(M^2), time O(N M^2)) instead of one per measurement, for data sets too large for the "
                       "dense model (--std and --loss as for the dense model; huber and cauchy weights cost a pass "
                       "over the data per round). Default: one per measurement up to 2000 "
                       "measurements, above that ceil(20 d + 9 sqrt(N)) for d joints (at most 3000 coordinates).")


def _control_points(value: Optional[int], n: int) -> int | None:
    """--control-points: a whole number from 1 to the number of measurements ``n``."""
    if value is None:
        return None
    if value < 1:
        raise ValueError(f"--control-points must be a positive number of control points, got {value}")
    if value > n:
        raise ValueError(f"--control-points must be at most the number of measurements ({n}), got {value}")
    return value


def _check_method_options(method: str, given: dict[str, object]) -> None:
    """Refuse options (given, i.e. not None) that ``method`` does not use, and kernel values beside --auto."""
    for opt, value in given.items():
        if value is not None and method not in METHOD_OPTIONS[opt]:
            raise ValueError(f"{opt.split('/')[0]} is not used by method {method}; it applies to "
                             f"{', '.join(METHOD_OPTIONS[opt])}")
    fixed = [o for o in KERNEL_OPTIONS if given.get(o) is not None]
    if given.get("--auto/--no-auto") and fixed:
        raise ValueError(f"--auto chooses kernel widths, gamma and sigma from the data, so it cannot keep the given "
                         f"{', '.join(fixed)}; drop --auto to fit with your values (the others at their defaults), "
                         f"or drop {', '.join(fixed)}")


def _diffeo_options(joint_width, task_width, gamma, sigma, integrator, steps, max_iter, auto, flow) -> dict:
    """The given options of the diffeomorphic stage (the estimators' defaults stand for the rest). Explicit
    kernel parameters switch the automatic choice off."""
    explicit = {k: v for k, v in (("joint_width", _widths(joint_width) if joint_width else None),
                                  ("task_width", task_width), ("gamma", gamma), ("sigma", sigma)) if v is not None}
    opts = {k: v for k, v in (("integrator", integrator.value if integrator else None), ("steps", steps),
                              ("max_iter", max_iter), ("flow", flow.value if flow else None)) if v is not None}
    opts.update(explicit)
    opts["auto"] = (not explicit) if auto is None else auto
    return opts
