"""Joint limits as arrays: the ``lower`` and ``upper`` bounds of a robot that keeps its ``limits`` as one
``(lo, hi)`` pair per joint (URDF chains, coupled chains)."""

from __future__ import annotations

import numpy as np


class JointBounds:
    """``lower: (n,)`` and ``upper: (n,)`` from ``self.limits`` (radians or metres, ``inf`` where unbounded)."""

    limits: tuple[tuple[float, float], ...]

    @property
    def lower(self) -> np.ndarray:
        return np.array([lo for lo, _ in self.limits], dtype=float)

    @property
    def upper(self) -> np.ndarray:
        return np.array([hi for _, hi in self.limits], dtype=float)
