"""Accuracy, inverse consistency and cost against the integrator and its step count T.

Runs the paper's RR benchmark (method.md section 9) once per (integrator, T) and prints a table:
mean/max held-out error, max |chi^-1(chi(x)) - x|, max |psi^-1(psi(y)) - y|, fit time (including
compilation) and batch query time for the 3000 test configurations. Writes JSON and a PNG.

    python benchmarks/rr_integrators.py --out out/integrators
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

import diffeocal
from diffeocal.datasets import rr_paper
from diffeocal.stats import error_norms, machine, median_time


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


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/integrators"))
    ap.add_argument("--quick", action="store_true", help="two cases only")
    a = ap.parse_args()
    cases = [("rk2", 5), ("rk4", 5)] if a.quick else [
        ("euler", 10), ("rk2", 2), ("rk2", 5), ("rk2", 10), ("rk2", 20), ("rk4", 2), ("rk4", 5), ("rk4", 10), ("rk4", 20)]
    rows = run(cases)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "integrators.json").write_text(json.dumps({"machine": machine(), "rows": rows}, indent=2))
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
    fig.savefig(a.out / "integrators.png", dpi=110, bbox_inches="tight")
    print(f"machine: {machine()}\nwrote {a.out}/integrators.json and integrators.png")


if __name__ == "__main__":
    main()
