"""Nominal robot models as data. Each model is a pytree with ``fk(q: (n,)) -> (m,)``,
``n_joints``, ``dim``, ``revolute`` and ``to_spec()``; batch with ``jax.vmap``."""

from diffeocal.robots.dh import DHChain
from diffeocal.robots.planar import PlanarChain
from diffeocal.robots.spec import RobotSpecError, from_spec, load_robot

__all__ = ["DHChain", "PlanarChain", "RobotSpecError", "from_spec", "load_robot"]
