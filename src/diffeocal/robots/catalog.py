"""Built-in spatial arms from public DH tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from diffeocal.robots.dh import DHChain
from diffeocal.robots.urdf import write_urdf

# Universal Robots' published standard-DH table for the UR5e (metres, radians).
UR5E_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
UR5E_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
UR5E_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)
# Joint limits: +-2 pi, the elbow +-pi (it would hit the upper arm beyond).
UR5E_LOWER = (-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi)
UR5E_UPPER = (2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi)
# Link masses (kg) from the same public table, used by the simulated arm's gravity model.
UR5E_MASSES = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)


def ur5e(tool=None) -> DHChain:
    """The UR5e as a standard ``DHChain``; ``tool: (3,)`` the measured point in the flange frame."""
    return DHChain(a=UR5E_A, alpha=UR5E_ALPHA, d=UR5E_D, theta=np.zeros(6), revolute=(True,) * 6, tool=tool)


def write_ur5e_urdf(path, tool=None) -> Path:
    """The UR5e written as a URDF file (with its joint limits), links ``base_link ... flange``."""
    return write_urdf(ur5e(tool), path, lower=UR5E_LOWER, upper=UR5E_UPPER, name="ur5e")


# The Puma 560's standard-DH table, joint limits and link masses as published in Corke & Armstrong-Helouvry,
# "A search for consensus among model parameters reported for the PUMA 560 robot" (ICRA 1994), with the
# shoulder 0.672 m above the mounting surface.
PUMA560_D = (0.672, 0.0, 0.15005, 0.4318, 0.0, 0.0)
PUMA560_A = (0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0)
PUMA560_ALPHA = (np.pi / 2, 0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, 0.0)
PUMA560_LOWER = tuple(np.deg2rad((-160.0, -45.0, -225.0, -110.0, -100.0, -266.0)))
PUMA560_UPPER = tuple(np.deg2rad((160.0, 225.0, 45.0, 170.0, 100.0, 266.0)))
PUMA560_MASSES = (0.0, 17.4, 4.8, 0.82, 0.34, 0.09)


def puma560(tool=None) -> DHChain:
    """The Puma 560 as a standard ``DHChain``; ``tool: (3,)`` the measured point in the flange frame."""
    return DHChain(a=PUMA560_A, alpha=PUMA560_ALPHA, d=PUMA560_D, theta=np.zeros(6), revolute=(True,) * 6, tool=tool)


SPATIAL = {"ur5e": ur5e, "puma560": puma560}
LIMITS = {"ur5e": (UR5E_LOWER, UR5E_UPPER), "puma560": (PUMA560_LOWER, PUMA560_UPPER)}
