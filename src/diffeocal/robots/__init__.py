"""Nominal robot models as data. Each model is a pytree with ``fk(q: (n,)) -> (m,)``,
``n_joints``, ``dim``, ``revolute`` and ``to_spec()``; batch with ``jax.vmap``. Spatial models
(``DHChain``, ``URDFChain``, ``PoEChain``) also have ``transform(q) -> (4, 4)``; a ``CoupledChain`` wraps a DH
or URDF chain whose coupled (mimic) joints follow the independent coordinates ``q``; a ``TreeChain`` holds several
tips of one URDF tree, measured through markers (``load_tree``)."""

import diffeocal._x64  # noqa: F401  (float64 before any array is made)

from diffeocal.robots.catalog import ur5e, write_ur5e_urdf
from diffeocal.robots.coupled import CoupledChain
from diffeocal.robots.dh import DHChain
from diffeocal.robots.planar import PlanarChain
from diffeocal.robots.poe import PoEChain, poe_from_dh, poe_from_urdf, to_poe
from diffeocal.robots.spec import RobotSpecError, from_spec, load_robot
from diffeocal.robots.tree import TreeChain, load_tree
from diffeocal.robots.urdf import URDFChain, URDFChainError, load_urdf, write_urdf

__all__ = ["CoupledChain", "DHChain", "PlanarChain", "PoEChain", "RobotSpecError", "TreeChain", "URDFChain", "URDFChainError", "from_spec",
           "load_robot", "load_tree", "load_urdf", "poe_from_dh", "poe_from_urdf", "to_poe", "ur5e", "write_ur5e_urdf",
           "write_urdf"]
