"""Simulated "real" arms, known to the calibration only through samples (benchmarks, examples).

They live apart from the nominal models on purpose: nothing in the fit may call them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ElastoGeometricRR:
    """The paper's "real" RR arm (method.md section 9): link-length errors, a base offset, joint
    compliance under gravity (along -y) and gravity bending of both links.

    ``scale`` multiplies every deviation from the nominal ``(1, 0.5)`` arm (``scale = 4`` gives an
    arm with four times the paper's errors).
    """

    L1: float = 1.11
    L2: float = 0.49
    base: tuple[float, float] = (0.02, -0.015)
    m1: float = 1.0
    m2: float = 0.6
    c1: float = 0.03
    c2: float = 0.05
    e1: float = 0.02
    e2: float = 0.01
    scale: float = 1.0

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Tip positions ``(M, 2)`` for commanded angles ``x: (M, 2)``."""
        s = self.scale
        L1, L2 = 1.0 + s * (self.L1 - 1.0), 0.5 + s * (self.L2 - 0.5)
        b = s * np.asarray(self.base)
        c1, c2, e1, e2 = s * self.c1, s * self.c2, s * self.e1, s * self.e2
        x1, x2 = x[:, 0], x[:, 1]
        tau1 = np.cos(x1) * (self.m1 * L1 / 2 + self.m2 * L1) + (self.m2 * L2 / 2) * np.cos(x1 + x2)
        tau2 = (self.m2 * L2 / 2) * np.cos(x1 + x2)
        q1, q2 = x1 - c1 * tau1, x2 - c2 * tau2
        th1 = q1
        d1 = -e1 * np.cos(th1)
        elbow = b + L1 * _t(th1) + d1[:, None] * _n(th1)
        th2 = q1 + 1.5 * d1 / L1 + q2
        d2 = -e2 * np.cos(th2)
        return elbow + L2 * _t(th2) + d2[:, None] * _n(th2)


def _t(th):
    return np.stack([np.cos(th), np.sin(th)], axis=1)


def _n(th):
    return np.stack([-np.sin(th), np.cos(th)], axis=1)
