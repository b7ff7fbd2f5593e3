"""The leave-one-out objective's gradient: written out (``core.hyper.loo_mean_square``, a custom VJP) against the
one traced through the Cholesky factor and the triangular inverse, on the selection's problem size (250
postures) of the cases of ``benchmarks/default_time.py``, in one process, interleaved.

    python -m benchmarks.studies.loo_gradient [--repeats 5] [--out benchmarks/studies/results]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import write_result
from benchmarks.default_time import case_data

OUT = Path(__file__).resolve().parent / "results"


def run(name: str, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp

    from diffeocal.core import hyper
    from diffeocal.core.cbd import Deformation
    from diffeocal.core.kernels import GaussianKernel, TorusKernel
    from diffeocal.io.data import read_measurements
    from diffeocal.robots import load_robot

    with tempfile.TemporaryDirectory() as d:
        robot, train, _, _ = case_data(name, 500 if name.startswith("arm") else 256, 10, Path(d))
        k0 = load_robot(robot)
        m = read_measurements(train, k0.n_joints, k0.dim)
    n = hyper.MAX_SELECTION_POINTS
    x, y = jnp.asarray(m.q[:n]), jnp.asarray(m.y[:n])
    y0, JJ = hyper._gram_parts(k0, x)
    r, w = y - y0, jnp.ones(x.shape[0])
    nj = k0.n_joints
    group, rev = tuple(range(nj)), tuple(k0.revolute)
    theta = jnp.log(jnp.array([1.0] * nj + [1.0, 8.0, 1e-4]))

    def traced(theta):
        b, a, g, s = hyper._unpack(theta, 0.0, group, False)
        G = hyper._gram(Deformation(TorusKernel(b, g, rev), GaussianKernel(a)), x, y0, JJ)
        s2 = s**2 + 1e-13 * jnp.trace(G) / G.shape[0]
        e = hyper.loo_residuals(G, r, s2)
        return jnp.log(jnp.sum(w * jnp.sum(e * e, axis=1)) / jnp.sum(w))

    def written(theta):
        return hyper._loo_objective(theta, 0.0, x, y0, JJ, r, w, 0.0, group, rev, hyper.EUCLIDEAN, False)

    fns = {"traced": jax.jit(jax.value_and_grad(traced)), "written": jax.jit(jax.value_and_grad(written))}
    first = {}
    for k, f in fns.items():
        t = time.perf_counter()
        jax.block_until_ready(f(theta))
        first[k] = time.perf_counter() - t
    times = {k: [] for k in fns}
    out = {}
    for i in range(repeats):
        th = theta * (1 + 0.01 * i)
        for k, f in fns.items():
            t = time.perf_counter()
            out[k] = jax.block_until_ready(f(th))
            times[k].append(time.perf_counter() - t)
    med = {k: float(np.median(v)) for k, v in times.items()}
    dg = float(jnp.max(jnp.abs(out["traced"][1] - out["written"][1])) / jnp.max(jnp.abs(out["traced"][1])))
    row = {"case": name, "unknowns": int(x.shape[0] * y.shape[1]), "first_s": first, "median_s": med,
           "ratio": med["traced"] / med["written"], "relative_gradient_difference": dg}
    print(row, flush=True)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="planar_256,arm7_500")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    rows = [run(c, a.repeats) for c in a.cases.split(",")]
    lines = ["Value and gradient of the leave-one-out objective at the selection's size, traced through the Cholesky "
             "factor against written out (`core.hyper.loo_mean_square`): median seconds per evaluation after the "
             "first (which compiles), in one process.", "",
             "| case | unknowns N m | traced [s] | written out [s] | speed-up | first call traced / written [s] | "
             "gradient difference (relative) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['unknowns']} | {r['median_s']['traced']:.3f} | {r['median_s']['written']:.3f} "
                     f"| {r['ratio']:.2f}x | {r['first_s']['traced']:.1f} / {r['first_s']['written']:.1f} | "
                     f"{r['relative_gradient_difference']:.1e} |")
    write_result("loo_gradient", a.out, {"rows": rows}, "\n".join(lines), module="studies.loo_gradient", argv=argv)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
