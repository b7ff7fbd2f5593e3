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
    """The paper's benchmark (docs/method.md section 9): a ``n_grid x n_grid`` grid of ``[-pi, pi)^2``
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


def spatial_benchmark(n_train: int, n_test: int = 2000, seed: int = 0, noise: float = 20e-6) -> Benchmark:
    """The simulated 6-axis benchmark: ``robots.simulated.ElastoGeometricArm(seed=seed)`` (a UR5e with DH
    errors, joint offsets, gravity compliance and gear errors; nominal model ``load_robot("ur5e")``),
    configurations uniform within its joint limits. ``noise`` (metres, isotropic, a laser tracker's
    20 um by default) is added to the training positions only. Training and test sets come from
    separate streams, so for one ``seed`` every ``n_train`` shares the same test set and the training
    sets are nested (the first 50 of 100 are the 50).
    """
    from diffeocal.robots.simulated import ElastoGeometricArm, measurement_noise, sample_configurations

    real = ElastoGeometricArm(seed=seed)
    x_test = sample_configurations(n_test, real.lower, real.upper, seed=np.random.default_rng([seed, 1]))
    x_train = sample_configurations(n_train, real.lower, real.upper, seed=np.random.default_rng([seed, 2]))
    y_train = real(x_train)
    if noise:
        y_train = measurement_noise(y_train, sigma=noise, seed=np.random.default_rng([seed, 3]))
    return Benchmark("ur5e-sim", x_train, y_train, x_test, real(x_test))
