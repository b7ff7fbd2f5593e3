"""The Newton-Krylov solver of the flows (``core.newton``): GMRES to a fixed relative tolerance (1e-6) against
Eisenstat and Walker's forcing term, each with and without the rounding-floor stop, on three fits of the planar
arm at fixed kernels (no selection), in one process:

- ``paper_grid``: the paper's benchmark as ``diffeocal demo`` fits it (16x16 grid, the paper's kernels, geodesic flows).
- ``random256_parametric``: 256 random postures of the 4x-error arm (``benchmarks/default_time.py``'s planar_256),
  on the parametric stage's model, at the kernels ``auto`` selects there.
- ``random256_nominal``: the same postures and kernels on the nominal model (a large, far from linear correction).

Reports Newton steps, GMRES matrix-vector products, seconds (compilation included in the first configuration of
each case only: they share compiled functions), the final residual, and the mean held-out error (2000 random
postures; the paper's 3000 test postures for the grid).

    python -m benchmarks.studies.newton_forcing [--cases ...] [--out benchmarks/studies/results]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks._common import write_result

OUT = Path(__file__).resolve().parent / "results"
CONFIGS = {  # name -> newton_krylov options
    "fixed 1e-6, no floor stop": {"eta_max": 0.0, "floor_tol": None},
    "fixed 1e-6, floor stop": {"eta_max": 0.0},
    "forcing term, floor stop (default)": {},
}
# The kernels auto selects on the 256 random postures (benchmarks/default_time.py, planar_256).
RANDOM256_KERNELS = {"joint_width": [0.9099, 0.2979], "task_width": 2.638, "gamma": 100.0, "sigma": 3.45e-6}


def problem(name: str):
    """``(robot, deformation, q, y, sigma, q_test, y_test)`` of a case."""
    from diffeocal import datasets
    from diffeocal.calibrators.diffeo import DiffeoCalibrator
    from diffeocal.calibrators.parametric import ParametricCalibrator
    from diffeocal.robots import PlanarChain, load_robot
    from diffeocal.robots.simulated import ElastoGeometricRR

    if name == "paper_grid":
        b = datasets.rr_paper()
        k0 = PlanarChain((1.0, 0.5))
        cal = DiffeoCalibrator(k0, flow="geodesic")  # as the demo fits it
        return k0, cal._deformation(cal.hyperparameters), b.x_train, b.y_train, cal.hyperparameters["sigma"], \
            b.x_test, b.y_test
    rng = np.random.default_rng([18, 256])
    real = ElastoGeometricRR(scale=4)
    q = rng.uniform(-np.pi, np.pi, size=(256, 2))
    qt = rng.uniform(-np.pi, np.pi, size=(2000, 2))
    y = real(q)
    k0 = load_robot("planar-rr")
    if name == "random256_parametric":
        k0 = ParametricCalibrator(k0).fit(q, y).robot_
    cal = DiffeoCalibrator(k0, auto=False, **RANDOM256_KERNELS)
    return k0, cal._deformation(cal.hyperparameters), q, y, RANDOM256_KERNELS["sigma"], qt, real(qt)


def run(name: str) -> list[dict]:
    import jax.numpy as jnp

    import diffeocal.core.fit as fit
    import diffeocal.core.newton as newton
    from diffeocal.core.cbd import predict_at

    k0, d, q, y, sigma, qt, yt = problem(name)
    rows = []
    for label, options in CONFIGS.items():
        reports = []

        def solver(*a, options=options, reports=reports, **k):
            u, rep = newton.newton_krylov(*a, **{**k, **options})
            reports.append(rep)
            return u, rep

        fit.newton_krylov = solver
        try:
            t = time.perf_counter()
            P, rep = fit.fit_momenta(k0, d, jnp.asarray(q), jnp.asarray(y), sigma, continuation=0)
            seconds = time.perf_counter() - t
        finally:
            fit.newton_krylov = newton.newton_krylov
        pred = np.asarray(predict_at(k0, d, jnp.asarray(q), P, jnp.asarray(qt)))
        nk = reports[-1]
        row = {"case": name, "solver": label, "converged": bool(rep.converged), "message": rep.message,
               "newton_steps": int(nk.iterations), "matvecs": int(sum(nk.krylov_iterations)),
               "matvecs_per_step": [int(v) for v in nk.krylov_iterations], "seconds": seconds,
               "final_max_residual": float(nk.residual_norms[-1]),
               "held_out_mean": float(np.mean(np.linalg.norm(pred - np.asarray(yt), axis=1)))}
        print(row, flush=True)
        rows.append(row)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="paper_grid,random256_parametric,random256_nominal")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    rows = [r for c in args.cases.split(",") for r in run(c)]
    lines = ["| case | solver | converged | Newton steps | GMRES products | seconds | final max residual [m] "
             "| held-out mean [m] |", "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['case']} | {r['solver']} | {'yes' if r['converged'] else 'no'} | {r['newton_steps']} | "
              f"{r['matvecs']} | {r['seconds']:.1f} | {r['final_max_residual']:.2e} | {r['held_out_mean']:.3e} |"
              for r in rows]
    body = ("Seconds of the first configuration of each case include compiling the residual and its JVP "
            "(about 5-15 s); the others reuse them.\n\n" + "\n".join(lines) + "\n")
    print(body)
    write_result("newton_forcing", args.out, {"rows": rows}, body, module="studies.newton_forcing",
                 argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
