"""The nonlinear model against its own linearization on the 4x-error RR arm, noise-free (issue 4).

``rr_large_errors.py`` finds that the nonlinear fit does not converge there at the hyperparameters chosen
by leave-one-out (sigma near interpolation). This script asks whether it would be as good as its
linearization if it did: same parametric stage, same kernels (chosen by leave-one-out of the linearized
model), and larger sigmas, at which Newton-Krylov does converge. For each sigma: held-out mean error of
the linearized model ``k0 + G P`` and of the geodesic model, whether the latter converged, its Newton
steps, its largest momentum, and the linearization defect (``core.fit.linearization_defect``).

    python benchmarks/rr_large_errors_sigma.py          # writes docs/results/rr_large_errors_sigma.{md,json}
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rr_compare import machine  # noqa: E402

from diffeocal import PlanarChain  # noqa: E402
from diffeocal.calibrators import DiffeoCalibrator, DiffeoLinearCalibrator, ParametricCalibrator  # noqa: E402
from diffeocal.core.fit import linearization_defect  # noqa: E402
from diffeocal.datasets import rr_paper  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results")
    ap.add_argument("--sigmas", default="1e-3,1e-4", help="comma-separated sigmas (m) besides the selected one")
    args = ap.parse_args(argv)
    b = rr_paper(n_test=3000, scale=4.0)
    robot = PlanarChain((1.0, 0.5))
    par = ParametricCalibrator(robot).fit(b.x_train, b.y_train)
    lin = DiffeoLinearCalibrator(par.robot_, auto=True, loss="squared").fit(b.x_train, b.y_train)
    h = {k: (list(map(float, v)) if isinstance(v, (list, tuple)) else float(v)) for k, v in lin.hyperparameters.items()}
    err = lambda est: float(np.linalg.norm(est.predict(b.x_test) - b.y_test, axis=1).mean())  # noqa: E731
    x, y = jnp.asarray(b.x_train), jnp.asarray(b.y_train)
    rows = []
    for s in [float(v) for v in args.sigmas.split(",")]:
        hs = {**h, "sigma": s}
        lin_s = DiffeoLinearCalibrator(par.robot_, **hs, loss="squared").fit(b.x_train, b.y_train)
        t0 = time.perf_counter()
        nl = DiffeoCalibrator(par.robot_, **hs, loss="squared").fit(b.x_train, b.y_train)
        rep = nl.report_
        rows.append({"sigma": s, "linear": err(lin_s), "nonlinear": err(nl), "converged": bool(rep.converged),
                     "newton_steps": int(rep.iterations), "max_momentum": float(rep.max_momentum),
                     "defect": linearization_defect(par.robot_, nl.deformation, x, y, s),
                     "fit_seconds": time.perf_counter() - t0, "message": rep.message})
        print(rows[-1], flush=True)
    report = {"machine": machine(), "hyperparameters": h, "selected_linear": err(lin), "rows": rows}
    md = [f"4x-error RR arm (`ElastoGeometricRR(scale=4)`), 16x16 noise-free training grid, 3000 test "
          f"configurations; parametric stage, then kernels chosen by leave-one-out of the linearized model "
          f"(joint widths {np.round(h['joint_width'], 4).tolist()}, task width {h['task_width']:.4g}, gamma "
          f"{h['gamma']:.4g}, selected sigma {h['sigma']:.2e}: linearized held-out mean {err(lin):.3e} m). "
          f"Machine: {report['machine']['platform']}, {report['machine']['cpu_count']} CPUs.", "",
          "| sigma [m] | linearized mean [m] | nonlinear mean [m] | nonlinear / linearized | converged | Newton steps "
          "| max abs P | defect | fit [s] |", "|" + "---|" * 9]
    for r in rows:
        md.append(f"| {r['sigma']:.0e} | {r['linear']:.3e} | {r['nonlinear']:.3e} | {r['nonlinear'] / r['linear']:.2f} "
                  f"| {'yes' if r['converged'] else 'no'} | {r['newton_steps']} | {r['max_momentum']:.3g} | "
                  f"{r['defect']:.3f} | {r['fit_seconds']:.1f} |")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "rr_large_errors_sigma.json").write_text(json.dumps(report, indent=1))
    (args.out / "rr_large_errors_sigma.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
