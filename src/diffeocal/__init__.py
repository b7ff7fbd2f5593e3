"""diffeocal: robot kinematic calibration by diffeomorphisms.

The calibrated kinematics is ``k1 = psi o k0 o chi`` where ``k0`` is the nominal model and
``chi``, ``psi`` are flows of reproducing-kernel vector fields (stationary by default, or geodesic as in
the paper) fitted by shooting.

Importing the package enables JAX's float64 (``jax_enable_x64``: at once where JAX is loaded already, else
through ``JAX_ENABLE_X64=1`` in the environment unless that is set, for when it loads; every subpackage that
computes also sets it, :mod:`diffeocal._x64`) and does nothing else. The estimators and robot models load on
first use, so that ``diffeocal --help`` is quick and the command line can catch Ctrl-C before JAX loads.
"""

import importlib
import os
import sys

if "jax" in sys.modules:
    sys.modules["jax"].config.update("jax_enable_x64", True)
else:
    os.environ.setdefault("JAX_ENABLE_X64", "1")

from diffeocal._version import __version__

_LAZY = {"DiffeoCalibrator": "diffeocal.calibrators", "DiffeoLinearCalibrator": "diffeocal.calibrators",
         "ParametricCalibrator": "diffeocal.calibrators", "build": "diffeocal.calibrators",
         "load_model": "diffeocal.calibrators", "PlanarChain": "diffeocal.robots", "DHChain": "diffeocal.robots",
         "load_robot": "diffeocal.robots", "plan": "diffeocal.planning"}

__all__ = ["DiffeoCalibrator", "DiffeoLinearCalibrator", "ParametricCalibrator", "build", "load_model", "PlanarChain",
           "DHChain", "load_robot", "plan", "__version__"]


def __getattr__(name: str):
    """PEP 562: the public names and the subpackages, imported when first asked for."""
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    try:
        return importlib.import_module(f"{__name__}.{name}")
    except ModuleNotFoundError as e:
        if e.name != f"{__name__}.{name}":
            raise
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
