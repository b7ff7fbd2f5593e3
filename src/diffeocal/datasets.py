"""Built-in example data, generated (nothing is downloaded)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffeocal.robots.simulated import ElastoGeometricRR


@dataclass(frozen=True)
class Benchmark:
    name: str
    x_train: np.ndarray
    y_train: np.ndarray
    x_test: np.ndarray
    y_test: np.ndarray


def rr_paper(n_grid: int = 16, n_test: int = 3000, seed: int = 0, noise: float = 0.0,
             scale: float = 1.0) -> Benchmark:
    """The paper's benchmark (method.md section 9): a ``n_grid x n_grid`` grid of ``[-pi, pi)^2``
    for training, ``n_test`` uniform configurations (seeded) for testing. ``noise`` adds isotropic
    Gaussian noise (metres) to the training positions only; test positions stay exact.
    """
    real = ElastoGeometricRR(scale=scale)
    g = np.linspace(-np.pi, np.pi, n_grid, endpoint=False)
    x_train = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    rng = np.random.default_rng(seed)
    x_test = rng.uniform(-np.pi, np.pi, size=(n_test, 2))
    y_train = real(x_train)
    if noise:
        y_train = y_train + noise * rng.standard_normal(y_train.shape)
    return Benchmark("rr-paper", x_train, y_train, x_test, real(x_test))
