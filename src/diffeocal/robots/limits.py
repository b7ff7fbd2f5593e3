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


def sampling_range(lo, hi, revolute) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` to draw postures in: the limits, a revolute joint's unbounded side at ``+-pi``, and a revolute
    range wider than a turn cut to one turn about its middle. A revolute joint's kinematics repeats every turn,
    so a wider window draws the same poses at angles a joints file reads as degrees (a URDF with limits of
    +-170, degrees written as radians, had ``plan`` propose -132.4 rad)."""
    rev = np.asarray(revolute, dtype=bool)
    lo = np.where(rev & ~np.isfinite(lo), -np.pi, np.asarray(lo, dtype=float))
    hi = np.where(rev & ~np.isfinite(hi), np.pi, np.asarray(hi, dtype=float))
    wide = rev & (hi - lo > 2 * np.pi)
    with np.errstate(invalid="ignore"):  # an unbounded prismatic joint's -inf + inf: not wide, its mid unused
        mid = 0.5 * (lo + hi)
    return np.where(wide, mid - np.pi, lo), np.where(wide, mid + np.pi, hi)
