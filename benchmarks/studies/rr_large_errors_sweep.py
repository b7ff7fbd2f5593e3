"""The nonlinear model against its own linearization on the 4x-error RR arm, noise-free (issue 4).

``rr_large_errors.py`` finds the converged nonlinear fit 2.5x worse there than the best linearized one.
This script asks whether other hyperparameters would close the gap: same parametric stage, kernels chosen
by leave-one-out of the linearized model, then one setting per row that changes sigma, a joint width,
gamma or the task width. For each: held-out mean error of the linearized model ``k0 + G P`` and of the
geodesic model, whether the latter converged, its Newton steps, its largest momentum, and the
linearization defect (``core.fit.linearization_defect``). The best of each column is the answer: how
close the geodesic model gets to the best linearization anywhere in this neighbourhood.

    python -m benchmarks.studies.rr_large_errors_sweep     # writes benchmarks/studies/results/rr_large_errors_sweep.*
    python -m benchmarks.studies.rr_large_errors_sweep --generalized --rows 1,3,4,5

The results in ``benchmarks/studies/results`` were measured with the geodesic flow, the default until 22657d1;
a rerun now fits the stationary default.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from benchmarks._common import write_result
from benchmarks.studies import STUDY_RESULTS
from diffeocal import PlanarChain
from diffeocal.calibrators import DiffeoCalibrator, DiffeoLinearCalibrator, ParametricCalibrator
from diffeocal.calibrators.hybrid import ParametricThenDiffeoLinear
from diffeocal.core.fit import linearization_defect
from diffeocal.datasets import rr_paper

# Changes from the selection, one row each. The selection itself (joint 2 at concentration 0.31) stalls at the
# default tolerance, so every kernel row narrows joint 2 to a concentration at which Newton converges, then
# varies one thing. ``SOLVER`` keys are options of the fit (Newton, integrator), not hyperparameters.
SOLVER = ("tol", "max_iter", "integrator", "steps")
# Wider kernels for joint 1 stall as well, slowly (minutes each), so they are left out.
SETTINGS = [
    {"tol": 1e-9},  # the selection itself, with a Newton tolerance it can meet (it stalls near 3e-10 at 2e-11)
    {"sigma": 1e-3},
    {"sigma": 1e-4},
    {"joint_width": [None, 0.5]},
    {"joint_width": [None, 0.8]},
    {"joint_width": [None, 0.8], "gamma": 8.0},
    {"joint_width": [None, 0.8], "gamma": 1.0},
    {"joint_width": [None, 0.8], "gamma": 0.2},
    {"joint_width": [None, 0.8], "task_width": 4.0},
    # The flow's discretization (default rk2, 5 steps) at the best converged row's kernels.
    {"joint_width": [None, 0.5], "integrator": "rk4", "steps": 5},
    {"joint_width": [None, 0.5], "integrator": "rk4", "steps": 20},
]


def apply(h: dict, change: dict) -> dict:
    """``h`` with ``change`` applied; ``None`` in a joint-width list keeps that joint's selected value."""
    out = dict(h)
    for k, v in change.items():
        if k in SOLVER:
            continue
        out[k] = [hv if cv is None else float(cv) for hv, cv in zip(h[k], v)] if isinstance(v, list) else float(v)
    return out


def label(change: dict) -> str:
    parts = []
    for k, v in change.items():
        shown = ("[" + ", ".join("sel" if c is None else f"{c:g}" for c in v) + "]" if isinstance(v, list)
                 else v if isinstance(v, str) else f"{v:g}")
        parts.append(f"{k} {shown}")
    return ", ".join(parts)


def selection(b, generalized: bool = False):
    """The parametric stage on ``b``'s training data, the linearized model on it with leave-one-out
    hyperparameters, and those hyperparameters as plain floats (lists for joint widths). ``generalized``:
    the stage as ``parametric+diffeo-linear`` fits it, re-identified by generalized least squares under the
    selected kernels (``calibrators.hybrid.generalized``), with the same hyperparameters."""
    if generalized:
        est = ParametricThenDiffeoLinear(PlanarChain((1.0, 0.5)), auto=True, loss="squared").fit(b.x_train, b.y_train)
        par, lin = est.parametric_, est.second_
    else:
        par = ParametricCalibrator(PlanarChain((1.0, 0.5))).fit(b.x_train, b.y_train)
        lin = DiffeoLinearCalibrator(par.robot_, auto=True, loss="squared").fit(b.x_train, b.y_train)
    h = {k: (list(map(float, v)) if isinstance(v, (list, tuple)) else float(v)) for k, v in lin.hyperparameters.items()}
    return par, lin, h


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=STUDY_RESULTS)
    ap.add_argument("--rows", help="comma-separated indices into SETTINGS (default: all)")
    ap.add_argument("--generalized", action="store_true",
                    help="the parametric stage by generalized least squares under the selected kernels "
                         "(as parametric+diffeo fits it); writes rr_large_errors_sweep_generalized.*")
    args = ap.parse_args(argv)
    settings = SETTINGS if not args.rows else [SETTINGS[int(i)] for i in args.rows.split(",")]
    b = rr_paper(n_test=3000, scale=4.0)
    par, lin, h = selection(b, args.generalized)
    err = lambda est: float(np.linalg.norm(est.predict(b.x_test) - b.y_test, axis=1).mean())  # noqa: E731
    x, y = jnp.asarray(b.x_train), jnp.asarray(b.y_train)
    rows = []
    t_all = time.perf_counter()
    for change in settings:
        hs = apply(h, change)
        lin_s = DiffeoLinearCalibrator(par.robot_, **hs, loss="squared").fit(b.x_train, b.y_train)
        t0 = time.perf_counter()
        solver = {k: v for k, v in change.items() if k in SOLVER}
        nl = DiffeoCalibrator(par.robot_, **hs, **solver, loss="squared").fit(b.x_train, b.y_train)
        rep = nl.report_
        rows.append({"change": change, "hyperparameters": hs, "linear": err(lin_s), "nonlinear": err(nl),
                     "converged": bool(rep.converged), "newton_steps": int(rep.iterations),
                     "max_momentum": float(rep.max_momentum),
                     "defect": linearization_defect(par.robot_, nl.deformation, x, y, hs["sigma"]),
                     "fit_seconds": time.perf_counter() - t0, "message": rep.message})
        print(rows[-1], flush=True)
    ols_base = ParametricCalibrator(PlanarChain((1.0, 0.5))).fit(b.x_train, b.y_train).robot_.base
    report = {"generalized": args.generalized, "base": np.asarray(par.robot_.base).tolist(),
              "least_squares_base": np.asarray(ols_base).tolist(),
              "hyperparameters": h, "selected_linear": err(lin), "rows": rows,
              "total_seconds": time.perf_counter() - t_all}
    best_lin = min([err(lin)] + [r["linear"] for r in rows])
    conv = [r["nonlinear"] for r in rows if r["converged"]]
    stage = (" (re-identified by generalized least squares under the selected kernels: base "
             f"{np.round(np.asarray(par.robot_.base[:2]), 4).tolist()} m, by least squares "
             f"{np.round(np.asarray(ols_base[:2]), 4).tolist()} m)") if args.generalized else ""
    md = [f"4x-error RR arm (`ElastoGeometricRR(scale=4)`), 16x16 noise-free training grid, 3000 test "
          f"configurations; parametric stage{stage}, then kernels chosen by leave-one-out of the linearized model "
          f"(joint widths {np.round(h['joint_width'], 4).tolist()}, task width {h['task_width']:.4g}, gamma "
          f"{h['gamma']:.4g}, sigma {h['sigma']:.2e}: linearized held-out mean {err(lin):.3e} m; the geodesic "
          f"model stalled there at 62b48a7). Each row changes the selection as shown; "
          f"{report['total_seconds']:.0f} s.",
          "", "| change from the selection | linearized mean [m] | nonlinear mean [m] | nonlinear / linearized | "
          "nonlinear / best linearized | converged | Newton steps | max abs P | defect | fit [s] |", "|" + "---|" * 10]
    for r in rows:
        md.append(f"| {label(r['change'])} | {r['linear']:.3e} | {r['nonlinear']:.3e} | "
                  f"{r['nonlinear'] / r['linear']:.2f} | {r['nonlinear'] / best_lin:.2f} | "
                  f"{'yes' if r['converged'] else 'no'} | {r['newton_steps']} | {r['max_momentum']:.3g} | "
                  f"{r['defect']:.3f} | {r['fit_seconds']:.1f} |")
    if conv:
        md += ["", f"Best linearized: {best_lin:.3e} m; best converged nonlinear: {min(conv):.3e} m "
                   f"({min(conv) / best_lin:.2f}x)."]
    name = "rr_large_errors_sweep" + ("_generalized" if args.generalized else "")
    print("\n".join(md))
    write_result(name, args.out, report, "\n".join(md), module="studies.rr_large_errors_sweep", argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
