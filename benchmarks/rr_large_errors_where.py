"""Where the geodesic model loses to its linearization on the 4x-error RR arm, noise-free (issue 4).

``rr_large_errors_sweep.py`` finds the best converged nonlinear model 2.15x worse than the best
linearization (1.95x worse than its own linearization, at the same hyperparameters). This script fits both
at that row's hyperparameters (the leave-one-out selection after the
parametric stage, joint 2 narrowed to concentration 0.5, at which Newton-Krylov converges) and splits the
held-out error by the elbow angle ``|q2|`` (0: stretched arm, pi: folded) and by the distance of a test
configuration to its nearest training node. A gap spread evenly points at the interpolation between
nodes; one in a band of postures points at what the flow does there.

    python benchmarks/rr_large_errors_where.py      # writes docs/results/rr_large_errors_where.{md,json}
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rr_compare import machine  # noqa: E402
from rr_large_errors_sweep import selection  # noqa: E402

from diffeocal.calibrators import DiffeoCalibrator, DiffeoLinearCalibrator  # noqa: E402
from diffeocal.datasets import rr_paper  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
Q2_BANDS = [(0.0, 0.2), (0.2, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 2.6), (2.6, 2.94), (2.94, np.pi + 1e-9)]
NODE_BANDS = [(0.0, 0.05), (0.05, 0.1), (0.1, 0.15), (0.15, 0.3)]


def bands(values: np.ndarray, edges, e_lin: np.ndarray, e_nl: np.ndarray) -> list[dict]:
    out = []
    for lo, hi in edges:
        k = (values >= lo) & (values < hi)
        out.append({"low": lo, "high": hi, "n": int(k.sum()), "linear": float(e_lin[k].mean()),
                    "nonlinear": float(e_nl[k].mean())})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    b = rr_paper(n_test=3000, scale=4.0)
    par, _, h = selection(b)
    h["joint_width"] = [h["joint_width"][0], 0.5]
    lin = DiffeoLinearCalibrator(par.robot_, **h, loss="squared").fit(b.x_train, b.y_train)
    nl = DiffeoCalibrator(par.robot_, **h, loss="squared").fit(b.x_train, b.y_train)
    e_lin, e_nl = (np.linalg.norm(est.predict(b.x_test) - b.y_test, axis=1) for est in (lin, nl))
    q2 = np.abs(np.angle(np.exp(1j * b.x_test[:, 1])))
    wrapped = np.angle(np.exp(1j * (b.x_test[:, None, :] - b.x_train[None])))
    node = np.min(np.linalg.norm(wrapped, axis=2), axis=1)
    report = {"machine": machine(), "hyperparameters": h, "converged": bool(nl.report_.converged),
              "linear": float(e_lin.mean()), "nonlinear": float(e_nl.mean()),
              "by_q2": bands(q2, Q2_BANDS, e_lin, e_nl), "by_node_distance": bands(node, NODE_BANDS, e_lin, e_nl),
              "total_seconds": time.perf_counter() - t0}
    md = [f"4x-error RR arm, 16x16 noise-free grid, 3000 test configurations; parametric stage, then the "
          f"linearized and the geodesic model at the same hyperparameters (joint widths "
          f"{np.round(h['joint_width'], 4).tolist()}, task width {h['task_width']:.4g}, gamma {h['gamma']:.4g}, "
          f"sigma {h['sigma']:.2e}; geodesic converged: {report['converged']}). Mean held-out error [m]: "
          f"linearized {report['linear']:.3e}, geodesic {report['nonlinear']:.3e} "
          f"({report['nonlinear'] / report['linear']:.2f}x). Machine: {report['machine']['platform']}, "
          f"{report['machine']['cpu_count']} CPUs; {report['total_seconds']:.0f} s.", ""]
    for title, rows in (("elbow angle abs(q2) [rad] (0 stretched, pi folded)", report["by_q2"]),
                        ("distance to the nearest training node [rad]", report["by_node_distance"])):
        md += [f"| {title} | test points | linearized | geodesic | geodesic / linearized |", "|---|---|---|---|---|"]
        md += [f"| [{r['low']:.2f}, {min(r['high'], np.pi):.2f}) | {r['n']} | {r['linear']:.2e} | "
               f"{r['nonlinear']:.2e} | {r['nonlinear'] / r['linear']:.2f} |" for r in rows]
        md.append("")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "rr_large_errors_where.json").write_text(json.dumps(report, indent=1))
    (args.out / "rr_large_errors_where.md").write_text("\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
