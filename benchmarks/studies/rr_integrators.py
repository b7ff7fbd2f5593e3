"""Accuracy, inverse consistency and cost against the integrator and its step count T.

Runs the paper's RR benchmark (docs/method.md section 9) once per (integrator, T) and prints a table:
mean/max held-out error, max |chi^-1(chi(x)) - x|, max |psi^-1(psi(y)) - y|, fit time (including
compilation) and batch query time for the 3000 test configurations. Writes ``rr_integrators.json`` and
``.md`` (stamped) and a PNG to ``--out`` (default ``benchmarks/studies/results``).

    python -m benchmarks.studies.rr_integrators
    python -m benchmarks.studies.rr_integrators --quick --out /tmp/integrators   # rk2 and rk4 at T = 5

``results/rr_integrators.json`` was measured with the geodesic flow (the default before 22657d1, and the demo's);
a rerun now fits the stationary default.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

import diffeocal
from benchmarks._common import write_result
from benchmarks.studies import STUDY_RESULTS
from diffeocal.datasets import rr_paper
from diffeocal.core.errors import error_norms
from diffeocal.stats import median_time


def run(cases):
    bench = rr_paper()
    k0 = diffeocal.PlanarChain((1.0, 0.5))
    rows = []
    for integ, T in cases:
        t0 = time.perf_counter()
        cal = diffeocal.DiffeoCalibrator(k0, integrator=integ, steps=T).fit(bench.x_train, bench.y_train)
        fit_s = time.perf_counter() - t0
        err = error_norms(cal.predict(bench.x_test), bench.y_test)
        chi = cal.chi(bench.x_test)
        y_mid = np.asarray(jax.vmap(k0.fk)(chi))
        rows.append({
            "integrator": integ, "steps": T, "test_mean": float(err.mean()), "test_max": float(err.max()),
            "inverse_chi": float(np.max(np.abs(cal.chi(chi, inverse=True) - bench.x_test))),
            "inverse_psi": float(np.max(np.abs(cal.psi(cal.psi(y_mid), inverse=True) - y_mid))),
            "fit_seconds": fit_s, "newton_steps": cal.report_.iterations, "converged": cal.report_.converged,
            "query_batch_seconds": median_time(lambda: cal.predict(bench.x_test)),
        })
        r = rows[-1]
        print(f"{integ:>5} T={T:<3d} test mean {r['test_mean']:.2e} max {r['test_max']:.2e}  "
              f"inverse chi {r['inverse_chi']:.1e} psi {r['inverse_psi']:.1e}  fit {fit_s:5.1f} s  "
              f"query {r['query_batch_seconds']:.4f} s", flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=STUDY_RESULTS)
    ap.add_argument("--quick", action="store_true", help="two cases only")
    a = ap.parse_args(argv)
    cases = [("rk2", 5), ("rk4", 5)] if a.quick else [
        ("euler", 10), ("rk2", 2), ("rk2", 5), ("rk2", 10), ("rk2", 20), ("rk4", 2), ("rk4", 5), ("rk4", 10), ("rk4", 20)]
    rows = run(cases)
    table = ["| integrator | T | test mean [m] | test max [m] | inverse chi | inverse psi | fit [s] | query [s] |",
             "|---|---|---|---|---|---|---|---|"]
    table += [f"| {r['integrator']} | {r['steps']} | {r['test_mean']:.2e} | {r['test_max']:.2e} | "
              f"{r['inverse_chi']:.1e} | {r['inverse_psi']:.1e} | {r['fit_seconds']:.1f} | "
              f"{r['query_batch_seconds']:.4f} |" for r in rows]
    write_result("rr_integrators", a.out, {"rows": rows}, "\n".join(table), module="studies.rr_integrators", argv=argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for integ in sorted({r["integrator"] for r in rows}):
        rr = [r for r in rows if r["integrator"] == integ]
        T = [r["steps"] for r in rr]
        ax[0].loglog(T, [r["inverse_chi"] for r in rr], "o-", label=f"{integ}: chi")
        ax[0].loglog(T, [r["inverse_psi"] for r in rr], "s--", label=f"{integ}: psi")
        ax[1].loglog(T, [r["test_mean"] for r in rr], "o-", label=integ)
    ax[0].set(xlabel="steps T", ylabel="max inverse error", title="Inverse consistency")
    ax[1].set(xlabel="steps T", ylabel="mean test error [m]", title="Held-out error")
    for x in ax:
        x.legend()
        x.grid(True, which="both", alpha=0.3)
    fig.savefig(a.out / "rr_integrators.png", dpi=110, bbox_inches="tight")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
