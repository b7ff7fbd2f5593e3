"""The paper's benchmark end to end (docs/method.md section 9): data, fit, table, figures, results.json."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Callable

import jax

import diffeocal._x64  # noqa: F401  (float64 before any array is made)
import numpy as np

from diffeocal import plots
from diffeocal.calibrators.diffeo import DiffeoCalibrator
from diffeocal.datasets import rr_paper
from diffeocal.io.atomic import atomic_write
from diffeocal.robots import PlanarChain
from diffeocal.robots.simulated import ElastoGeometricRR
from diffeocal.core.errors import error_norms, summary
from diffeocal.stats import machine, median_time


def run_demo(out: str | Path, *, progress: Callable[[int, float, float], None] | None = None,
             figures: bool = True, **options) -> dict:
    """Fit the diffeomorphic calibration on the 16x16 grid, test on 3000 random configurations,
    write figures and ``results.json`` into ``out`` and return the results dict. The paper's method:
    its kernels and geodesic flows (``options`` may say otherwise, e.g. ``flow="stationary"``)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bench = rr_paper()
    k0 = PlanarChain((1.0, 0.5))
    nominal = lambda q: np.asarray(jax.vmap(k0.fk)(q))  # noqa: E731
    t0 = time.perf_counter()
    cal = DiffeoCalibrator(k0, callback=progress, **{"flow": "geodesic", **options}).fit(bench.x_train, bench.y_train)
    fit_seconds = time.perf_counter() - t0
    pred_train, pred_test = cal.predict(bench.x_train), cal.predict(bench.x_test)
    err = {
        "nominal": {"train": error_norms(nominal(bench.x_train), bench.y_train),
                    "test": error_norms(nominal(bench.x_test), bench.y_test)},
        "diffeo": {"train": error_norms(pred_train, bench.y_train), "test": error_norms(pred_test, bench.y_test)},
    }
    q1 = bench.x_test[:1]
    batch = median_time(lambda: cal.predict(bench.x_test))
    single = median_time(lambda: cal.predict(q1), repeats=51)
    chi_test = cal.chi(bench.x_test)
    y_mid = nominal(chi_test)
    det_chi = np.linalg.det(cal.jacobian_chi(bench.x_test))
    det_psi = np.linalg.det(cal.jacobian_psi(y_mid))
    inv_chi = float(np.max(np.abs(cal.chi(chi_test, inverse=True) - bench.x_test)))
    psi_mid = cal.psi(y_mid)
    inv_psi = float(np.max(np.abs(cal.psi(psi_mid, inverse=True) - y_mid)))
    rep = cal.report_
    results = {
        "benchmark": "rr-paper",
        "machine": machine(),
        # wall-clock timings mean little on a busy machine: say how busy it was
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "methods": {
            "nominal": {k: summary(v) for k, v in err["nominal"].items()},
            "diffeo": {
                **{k: summary(v) for k, v in err["diffeo"].items()},
                "fit_seconds": fit_seconds, "iterations": rep.iterations,
                "query_batch_seconds": batch, "query_single_seconds": single,
            },
        },
        "diagnostics": {
            "converged": rep.converged, "solver_message": rep.message, "residual_norms": rep.residual_norms,
            "energy_joint": rep.energy_joint, "energy_task": rep.energy_task, "data_term": rep.data_term,
            "min_det_dchi": float(det_chi.min()), "min_det_dpsi": float(det_psi.min()),
            "inverse_error_chi": inv_chi, "inverse_error_psi": inv_psi,
            "n_train": int(bench.x_train.shape[0]), "n_test": int(bench.x_test.shape[0]),
        },
        "config": cal.get_config(),
    }
    with atomic_write(out / "results.json", "w") as f:
        f.write(json.dumps(results, indent=2))
    cal.save(out / "rr-paper.dcal")
    if figures:
        results["figures"] = [str(p) for p in write_figures(out, bench, k0, cal, err, rep.residual_norms)]
    return results


def write_figures(out: Path, bench, k0, cal, err, residual_norms) -> list[Path]:
    """The paper's figures 6-12 on a fine grid of the torus, plus the solver's convergence."""
    g = np.linspace(-np.pi, np.pi, 61)
    x1, x2 = np.meshgrid(g, g, indexing="ij")
    xg = np.stack([x1, x2], axis=-1).reshape(-1, 2)
    real = ElastoGeometricRR()(xg)
    y_nom = np.asarray(jax.vmap(k0.fk)(xg))
    y_cal = cal.predict(xg)
    e_nom, e_cal = error_norms(y_nom, real), error_norms(y_cal, real)
    G = x1.shape
    norm = plots.shared_norm(e_nom, e_cal)
    paths = [
        plots.kinematics_surfaces(x1, x2, real.reshape(*G, 2), e_nom.reshape(G),
                                  "Real kinematics, coloured by the nominal model's error", out / "fig06_surfaces_nominal.png", norm),
        plots.kinematics_surfaces(x1, x2, real.reshape(*G, 2), e_cal.reshape(G),
                                  "Real kinematics, coloured by the calibrated model's error", out / "fig07_surfaces_calibrated.png", norm),
    ]
    g2 = np.linspace(-np.pi, np.pi, 25)
    xw = np.stack(np.meshgrid(g2, g2, indexing="ij"), axis=-1).reshape(-1, 2)
    Gw = (g2.size, g2.size, 2)
    rw = ElastoGeometricRR()(xw).reshape(Gw)
    paths += [
        plots.workspace_grid(rw, np.asarray(jax.vmap(k0.fk)(xw)).reshape(Gw), "nominal",
                             "Workspace grid: real vs nominal", out / "fig08_grid_nominal.png"),
        plots.workspace_grid(rw, cal.predict(xw).reshape(Gw), "calibrated",
                             "Workspace grid: real vs calibrated", out / "fig09_grid_calibrated.png"),
    ]
    te_n, te_c = err["nominal"]["test"], err["diffeo"]["test"]
    norm_t = plots.shared_norm(te_n, te_c)
    paths += [
        plots.error_map(bench.y_test, te_n, "Nominal model error on the test set", out / "fig10_errors_nominal.png", norm_t),
        plots.error_map(bench.y_test, te_c, "Calibrated model error on the test set", out / "fig11_errors_calibrated.png", norm_t),
        plots.error_histograms({"nominal": te_n, "calibrated": te_c}, "Test error, 3000 random configurations",
                               out / "fig12_histograms.png"),
        plots.convergence(residual_norms, "Newton-Krylov convergence", out / "convergence.png"),
    ]
    return paths
