"""diffeocal: robot kinematic calibration by diffeomorphisms.

The calibrated kinematics is ``k1 = psi o k0 o chi`` where ``k0`` is the nominal model and
``chi``, ``psi`` are flows of reproducing-kernel vector fields (stationary by default, or geodesic as in
the paper) fitted by shooting.
"""

import jax

# float64 everywhere: the method interpolates to 1e-9 and inverts flows to 1e-12.
jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"

from diffeocal.calibrators import DiffeoCalibrator, load_model  # noqa: E402
from diffeocal.robots import PlanarChain, DHChain, load_robot  # noqa: E402

__all__ = ["DiffeoCalibrator", "load_model", "PlanarChain", "DHChain", "load_robot", "__version__"]
