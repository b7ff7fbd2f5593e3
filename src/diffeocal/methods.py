"""Every calibration method by name: its stages, the options it takes, and the estimator that fits it.

One table, plain data: the command line reads it before anything heavy loads (no JAX here), ``compare``
builds its estimators from it, and :func:`~diffeocal.calibrators.base.load_model` finds a model file's class
in it (:func:`diffeocal.calibrators.base.build` makes an estimator from an entry). A method is at most two stages: a geometric first stage (``parametric``: the robot's geometric
parameters; ``rigid``: only the sensor frame and the measured point) and a kernel stage on the model that
stage identified (``gp``: a Gaussian-process residual; ``diffeo-linear``: the linearized diffeomorphic
model; ``diffeo``: the flows ``k1 = psi o k0 o chi``). ``auto`` chooses its first stage from the data.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    """A calibration method: ``first`` stage (``"parametric"``, ``"rigid"`` or None), ``kernel`` stage
    (``"gp"``, ``"diffeo-linear"``, ``"diffeo"`` or None), the estimator class as ``"module:Class"``, and a
    phrase for help texts."""

    name: str
    first: str | None
    kernel: str | None
    estimator: str
    help: str
    compared_by_default: bool = True
    saved: bool = True  # fits save as this method (auto saves as the pipeline it chose; nominal fits nothing)

    @property
    def takes_params(self) -> bool:
        """Has a geometric stage whose parameters ``--params`` selects."""
        return self.first is not None

    @property
    def diffeo(self) -> bool:
        """Has a diffeomorphic kernel stage (kernel widths, gamma, sigma, robust loss)."""
        return self.kernel in ("diffeo", "diffeo-linear")

    @property
    def flow(self) -> bool:
        """Integrates a flow (integrator, steps, Newton iterations, kind of flow)."""
        return self.kernel == "diffeo"

    @property
    def poses(self) -> bool:
        """Can fit full poses (the GP residual fits positions only)."""
        return self.kernel != "gp"

    @property
    def spatial_only(self) -> bool:
        """The rigid frames exist for spatial robots with a transform only."""
        return self.first == "rigid"

    @property
    def with_frames(self) -> str | None:
        """The method with the rigid frames first, for one that starts from the nominal model in its own
        frame (``diffeo`` -> ``rigid+diffeo``, ``nominal`` -> ``rigid``); None for the others."""
        if self.first is not None:
            return None
        return "rigid" if self.kernel is None else f"rigid+{self.kernel}"

    def estimator_class(self) -> type:
        module, cls = self.estimator.split(":")
        return getattr(importlib.import_module(module), cls)


_C = "diffeocal.calibrators"
REGISTRY: dict[str, Method] = {m.name: m for m in (
    Method("nominal", None, None, f"{_C}.nominal:NominalModel", "the uncalibrated model", saved=False),
    Method("parametric", "parametric", None, f"{_C}.parametric:ParametricCalibrator",
           "geometric parameters by least squares"),
    Method("gp", None, "gp", f"{_C}.gp:GPResidualCalibrator", "a Gaussian-process residual on the nominal model"),
    Method("parametric+gp", "parametric", "gp", f"{_C}.hybrid:ParametricThenGP", "parametric, then a GP residual"),
    Method("diffeo-linear", None, "diffeo-linear", f"{_C}.linear:DiffeoLinearCalibrator",
           "the linearized diffeomorphic model (closed form)"),
    Method("parametric+diffeo-linear", "parametric", "diffeo-linear", f"{_C}.hybrid:ParametricThenDiffeoLinear",
           "parametric, then the linearized diffeomorphic model"),
    Method("diffeo", None, "diffeo", f"{_C}.diffeo:DiffeoCalibrator", "the diffeomorphic flows k1 = psi o k0 o chi"),
    Method("parametric+diffeo", "parametric", "diffeo", f"{_C}.hybrid:ParametricThenDiffeo",
           "parametric, then the diffeomorphic flows"),
    # auto fits one of the diffeo pipelines: the default comparison would fit it twice
    Method("auto", "parametric", "diffeo", f"{_C}.auto:AutoCalibrator",
           "diffeo or parametric+diffeo, chosen on the training data", compared_by_default=False, saved=False),
    Method("rigid", "rigid", None, f"{_C}.rigid:RigidFrames", "the sensor frame and the measured point only"),
    Method("rigid+gp", "rigid", "gp", f"{_C}.hybrid:RigidThenGP", "the rigid frames, then a GP residual"),
    Method("rigid+diffeo-linear", "rigid", "diffeo-linear", f"{_C}.hybrid:RigidThenDiffeoLinear",
           "the rigid frames, then the linearized diffeomorphic model"),
    Method("rigid+diffeo", "rigid", "diffeo", f"{_C}.hybrid:RigidThenDiffeo",
           "the rigid frames, then the diffeomorphic flows"),
)}

ALL = tuple(REGISTRY)
COMPARED_BY_DEFAULT = tuple(n for n, m in REGISTRY.items() if m.compared_by_default and m.first != "rigid")
WITH_PARAMS = tuple(n for n, m in REGISTRY.items() if m.takes_params)
WITH_DIFFEO = tuple(n for n, m in REGISTRY.items() if m.diffeo)
WITH_FLOW = tuple(n for n, m in REGISTRY.items() if m.flow)
RIGID = tuple(n for n, m in REGISTRY.items() if m.first == "rigid")
# Methods whose kernel stage is the linearized model alone: they can put its momenta on control points.
WITH_CONTROL_POINTS = tuple(n for n, m in REGISTRY.items() if m.kernel == "diffeo-linear")


def get(name: str) -> Method:
    """The method called ``name``; a ValueError naming the known ones otherwise."""
    try:
        return REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown method {name!r}: choose among {', '.join(ALL)}") from None


# --- the linear stage's control points (diffeocal.core.sparse, issue 21) -------------------------------------
# Above this many measurements the default ("auto") fits the linearized model on control points rather than
# densely: measured on the simulated 6-axis arm (benchmarks/scale.py, docs/results/scale.md).
DENSE_LIMIT = 2000
MAX_CONTROL_COORDS = 3000  # M m at most by default: a (M m)^2 normal matrix of 72 MB, six with the folds


def default_control_points(n: int, dim: int, m: int) -> int:
    """The default number of control points for ``n`` measurements of ``m`` coordinates on ``dim`` joints:
    ``ceil(20 dim + 9 sqrt(n))``, at most ``n`` and ``MAX_CONTROL_COORDS / m`` (memory stays bounded).

    Measured on the simulated 6-axis arm (``benchmarks/scale.py --counts``): the held-out RMS against the dense
    model's was 1.18x with 184 control points and 1.008x with 400 at N = 1000; 1.37x with 230, 1.18x with 400
    and 1.07x with 600 at N = 3000. This rule gives 405 and 613 there (``2 sqrt(n)``, the rule before, 184 and
    230). A rule from one arm: the count a field needs grows with its detail, which the data do not tell
    before the fit; ``--control-points M`` overrides it."""
    rule = int(math.ceil(20 * dim + 9.0 * math.sqrt(n)))
    return int(max(1, min(n, rule, MAX_CONTROL_COORDS // m)))


def control_point_count(control_points, n: int, dim: int, m: int) -> int | None:
    """The number of control points a linear fit of ``n`` measurements uses (None: the dense model):
    ``"dense"`` never, ``"auto"`` :func:`default_control_points` above :data:`DENSE_LIMIT` measurements, an
    integer that many (at most ``n``). The switch of ``diffeo-linear`` (``DiffeoLinearCalibrator``), and the
    one ``auto`` should consult for its linear stage."""
    check_control_points(control_points)
    if control_points == "dense" or (control_points == "auto" and n <= DENSE_LIMIT):
        return None
    if control_points == "auto":
        return default_control_points(n, dim, m)
    if control_points > n:
        raise ValueError(f"--control-points must be at most the number of measurements ({n}), got {control_points}")
    return int(control_points)


def for_size(method: str, n: int) -> tuple[str, str | None]:
    """``(method, note)`` for ``n`` measurements: above :data:`DENSE_LIMIT`, ``auto`` (whose flow and blocked
    comparison need the dense model: an ``(N m)^2`` Gram factored per fold) fits ``parametric+diffeo-linear``,
    whose linearized stage then takes control points, and ``note`` says so; any other method is kept."""
    if method != "auto" or n <= DENSE_LIMIT:
        return method, None
    return "parametric+diffeo-linear", (f"{n} measurements, more than {DENSE_LIMIT}: auto fits parametric+diffeo-"
                                        f"linear (the flow and auto's comparison need the dense model)")


def check_control_points(value) -> None:
    """``value`` is ``"auto"``, ``"dense"`` or a positive whole number (a ValueError naming the option otherwise)."""
    if isinstance(value, str) and value in ("auto", "dense"):
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        if not (hasattr(value, "dtype") and getattr(value, "ndim", 1) == 0 and float(value) == int(value) >= 1):
            raise ValueError(f"--control-points must be a positive whole number of control points (or, in "
                             f"Python, 'auto' or 'dense'), got {value!r}")


def has_frame_stage(method: str, params=None) -> bool:
    """The method's geometric stage identifies the sensor frame: it takes ``params`` and they include ``base``
    (or ``default``, which does; all do by default)."""
    return get(method).takes_params and (params is None or any(
        p.split(".")[0].split("[")[0] in ("base", "default") for p in params))


@dataclass(frozen=True)
class FrameChoice:
    """The method to fit for the measurements' frame, a ``note`` on a choice made from evidence, and a
    ``warning`` where the measurements look like another frame that the method leaves out."""

    method: str
    note: str | None = None
    warning: str | None = None


def with_frames(method: str, frame: str, evidence, params=None) -> FrameChoice:
    """The method to fit where the measurements may be in a sensor's frame: one that starts from the nominal
    model in its own frame (``nominal``, ``gp``, ``diffeo``, ``diffeo-linear``) gets the rigid frames first
    (``rigid+...``) with ``frame="sensor"``, or with ``"auto"`` where ``evidence()`` (a callable, e.g.
    ``calibrators.frames.other_frame_evidence``, called only where it decides something) names a reason;
    ``"base"`` fits the method as it is. Left to them, kernels absorb a metres-large offset at their widest and
    score no better than the rigid fit."""
    framed = get(method).with_frames
    if framed is None and has_frame_stage(method, params):
        return FrameChoice(method, note=None if frame != "base" else (
            f"frame base changes nothing for {method}: it identifies the measurements' frame itself (its base "
            f"parameters; base frame measurements give it the identity)"))
    if frame == "base":
        return FrameChoice(method)
    found = evidence() if frame == "auto" else "frame sensor"
    if found is None:
        return FrameChoice(method)
    if framed is not None:
        note = (f"the measurements look like they are in another frame ({found}): fitting {framed}, the rigid "
                f"frames first (frame base fits {method} as it is)") if frame == "auto" else None
        return FrameChoice(framed, note=note)
    if frame == "sensor":
        raise ValueError(f"frame sensor: the measurements' frame is identified by the base parameters, which "
                         f"params {','.join(params)} leaves out: add base")
    return FrameChoice(method, warning=f"the measurements look like they are in another frame ({found}); params "
                                       f"{','.join(params)} leaves that frame out: add base")
