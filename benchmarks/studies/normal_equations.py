"""What one chunk of the control-point fit's normal equations costs (``core.sparse``): a 6-axis arm (UR5e), 256
measurements against 1000 control points (a 768 x 3000 kernel block), the product ``G^T G`` by XLA, by NumPy and
by BLAS's symmetric rank-k update (``dsyrk``), and a whole chunk in the jitted scan (``accumulate``) against the host
loop (``normal_equations``). Each timing is the mean of ``--repeats`` calls after one warm-up call, all in this
process, with this process's BLAS threads (``OPENBLAS_NUM_THREADS``; the command line sets 1).

    python -m benchmarks.studies.normal_equations [--repeats 8] [--out DIR]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from benchmarks._common import write_result

OUT = Path(__file__).resolve().parent / "results"


def _mean_seconds(f, repeats: int) -> float:
    f()
    t = time.perf_counter()
    for _ in range(repeats):
        f()
    return (time.perf_counter() - t) / repeats


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=8)
    ap.add_argument("--control-points", type=int, default=1000)
    ap.add_argument("--chunk", type=int, default=256)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np
    from scipy.linalg.blas import dsyrk

    from diffeocal.core import sparse
    from diffeocal.core.cbd import Deformation
    from diffeocal.core.kernels import GaussianKernel, TorusKernel
    from diffeocal.core.linear import cross_gram
    from diffeocal.robots import load_robot

    robot, rng = load_robot("ur5e"), np.random.default_rng(0)
    d = Deformation(TorusKernel(jnp.full(6, 0.5), jnp.float64(1.0), tuple(robot.revolute)), GaussianKernel(1.0))
    M, B, C, R = args.control_points, args.chunk, 4, args.repeats
    c = jnp.asarray(rng.uniform(-3, 3, (M, 6)))
    xs, rs, ws = rng.uniform(-3, 3, (C, B, 6)), rng.normal(size=(C, B, 3)), np.ones((C, B))
    G = jax.jit(lambda xb: cross_gram(robot, d, xb, c))(jnp.asarray(xs[0])).block_until_ready()
    Gn = np.asarray(G)
    xla_product = jax.jit(lambda G: G.T @ G)
    A = np.zeros((Gn.shape[1], Gn.shape[1]), order="F")
    rows = {
        "kernel block (JAX)": _mean_seconds(
            lambda: sparse._weighted_block(robot, d, c, xs[0], rs[0], ws[0])[0].block_until_ready(), R),
        "G^T G, XLA": _mean_seconds(lambda: xla_product(G).block_until_ready(), R),
        "G^T G, NumPy": _mean_seconds(lambda: Gn.T @ Gn, R),
        "G^T G, dsyrk (upper triangle)": _mean_seconds(lambda: dsyrk(1.0, Gn.T, beta=1.0, c=A, trans=0, overwrite_c=1), R),
        "chunk, jitted scan (accumulate)": _mean_seconds(lambda: sparse.accumulate(
            robot, d, c, jnp.asarray(xs), jnp.asarray(rs), jnp.asarray(ws), jnp.zeros(C, dtype=int), 1)[0]
            .block_until_ready(), max(1, R // 4)) / C,
        "chunk, host loop (normal_equations)": _mean_seconds(
            lambda: sparse.normal_equations(robot, d, c, xs, rs, ws), max(1, R // 4)) / C,
    }
    for k, v in rows.items():
        print(f"{k:<40} {v:8.3f} s", flush=True)
    lines = [f"One chunk of {B} measurements of a UR5e against {M} control points (a {Gn.shape[0]} x {Gn.shape[1]} "
             f"kernel block); mean seconds per call.", "", "| step | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in rows.items()]
    write_result("normal_equations", args.out, {"seconds": rows, "control_points": M, "chunk": B}, "\n".join(lines),
                 module="studies.normal_equations", argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
