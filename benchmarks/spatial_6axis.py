"""Every method on the simulated 6-axis arm (``datasets.spatial_benchmark``: a UR5e with DH errors, joint
offsets, gear errors and gravity compliance; laser-tracker noise of 20 um on the training positions).

For each training size N (default 50, 100, 200, 500; nested sets, one 2000-point test set):

* held-out position error (mean, median, p95, max, in mm) and fit time of every method, all fitted on
  the same data (``compare.compare_methods``); the diffeomorphic methods choose their own kernel widths,
  gamma and sigma (``auto=True``: closed-form leave-one-out of the linearized model);
* the user's number, calibrated inverse kinematics: targets ``y*`` are positions the real arm reaches
  (``real(q_t)``, ``q_t`` uniform within the joint limits, so inside its workspace). The nominal numerical
  IK (damped least squares on ``k0``, started at ``q_t + 0.1 rad``) gives ``q_0``; each method then solves
  ``k1(q) = y*`` by damped least squares from ``q_0`` (``Calibrator.ik``). Reported: ``|real(q) - y*|``,
  before (``q_0``) and after calibration.

Writes ``spatial_6axis.json`` and ``spatial_6axis.md`` (stamped) to ``--out`` (default ``docs/results``) and
``spatial_6axis_learning_curve.png`` to ``docs/figures`` (beside the results for another ``--out``).

    python -m benchmarks.spatial_6axis                                  # full run (about 15 min, 2 cores)
    python -m benchmarks.spatial_6axis --out /tmp/spatial --quick       # small smoke run
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, figures_dir, write_result
from diffeocal.calibrators.ik import nominal_ik
from diffeocal.compare import METHOD_NAMES, compare_methods, format_table, plot_learning_curve
from diffeocal.datasets import spatial_benchmark
from diffeocal.robots import load_robot
from diffeocal.robots.simulated import ElastoGeometricArm, sample_configurations
from diffeocal.core.errors import summary

SIZES = (50, 100, 200, 500)
STATS = ("mean", "median", "p95", "max")


def ik_targets(real: ElastoGeometricArm, robot, n: int, seed: int):
    """Targets ``real(q_t)`` inside the real workspace and the nominal IK solutions ``q_0`` for them."""
    q_t = sample_configurations(n, real.lower, real.upper, seed=np.random.default_rng([seed, 4]))
    y_star = real(q_t)
    nom = nominal_ik(robot, y_star, q0=q_t + 0.1)
    if not nom.converged.all():
        raise RuntimeError(f"nominal IK failed on {int((~nom.converged).sum())} of {n} targets")
    return y_star, nom.q


def ik_study(est, real, y_star, q_nom) -> dict:
    """``|real(q) - y*|`` (metres) for ``q`` from ``est.ik`` started at the nominal solution."""
    t0 = time.perf_counter()
    q, ok = est.ik(y_star, q0=q_nom)
    return {"reached": summary(np.linalg.norm(real(q) - y_star, axis=1)), "converged": float(np.mean(ok)),
            "seconds": time.perf_counter() - t0}


def run(sizes=SIZES, n_test: int = 2000, n_ik: int = 500, seed: int = 0, methods=METHOD_NAMES,
        progress=print, diffeo_options: dict | None = None) -> dict:
    """The whole study as a JSON-ready dict; ``curve[N]`` is a ``compare_methods`` result plus ``"ik"``."""
    robot = load_robot("ur5e")
    real = ElastoGeometricArm(seed=seed)
    y_star, q_nom = ik_targets(real, robot, n_ik, seed)
    before = summary(np.linalg.norm(real(q_nom) - y_star, axis=1))
    curve, dopts = {}, {"auto": True, **(diffeo_options or {})}
    for N in sizes:
        b = spatial_benchmark(N, n_test=n_test, seed=seed)
        res, models = compare_methods(robot, b.x_train, b.y_train, b.x_test, b.y_test, methods=methods,
                                      diffeo_options=dopts, return_models=True,
                                      progress=lambda m, N=N: progress(f"N={N} {m}"))
        for name, est in models.items():
            try:
                res["methods"][name]["ik"] = ik_study(est, real, y_star, q_nom)
            except Exception as e:  # a method without a usable IK must not hide the others
                res["methods"][name]["ik"] = {"error": f"{type(e).__name__}: {e}"}
        curve[N] = res
    return {"benchmark": "ur5e-sim", "seed": seed, "n_test": n_test, "n_ik": n_ik, "noise": 20e-6,
            "ik_before": before, "diffeo_options": dopts, "curve": {str(N): r for N, r in curve.items()}}


def markdown(result: dict) -> str:
    """One table per N: held-out error (mm), fit time (s), and calibrated-IK reach error (mm)."""
    out = [f"Simulated UR5e, 20 um noise, {result['n_test']} test configurations, {result['n_ik']} IK targets "
           f"(nominal IK reaches the real arm's targets within mean {1e3 * result['ik_before']['mean']:.3f} mm, "
           f"p95 {1e3 * result['ik_before']['p95']:.3f} mm).", ""]
    for N, res in result["curve"].items():
        out += [f"**N = {N}**", "",
                "| method | mean [mm] | median [mm] | p95 [mm] | max [mm] | fit [s] | IK mean [mm] | IK p95 [mm] |",
                "|---|---|---|---|---|---|---|---|"]
        for name, r in res["methods"].items():
            if "error" in r:
                out.append(f"| {name} | failed: {r['error']} | | | | {r['fit_seconds']:.1f} | | |")
                continue
            ik = r.get("ik", {})
            ik_txt = (f"{1e3 * ik['reached']['mean']:.4f} | {1e3 * ik['reached']['p95']:.4f}" if "reached" in ik
                      else f"{ik.get('error', '')} |")
            note = " (not converged)" if r.get("converged") is False else ""
            out.append(f"| {name}{note} | " + " | ".join(f"{1e3 * r['test'][s]:.4f}" for s in STATS)
                       + f" | {r['fit_seconds']:.1f} | {ik_txt} |")
        out.append("")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=RESULTS, help="output directory (default docs/results)")
    ap.add_argument("--quick", action="store_true", help="small smoke run: N = 50, 100; 300 test points, 50 IK targets")
    ap.add_argument("--sizes", type=lambda s: tuple(int(v) for v in s.split(",")), default=None,
                    help="training sizes, comma-separated (default 50,100,200,500)")
    ap.add_argument("--n-test", type=int, default=None, help="test configurations (default 2000)")
    ap.add_argument("--n-ik", type=int, default=None, help="IK targets (default 500)")
    ap.add_argument("--methods", default=",".join(METHOD_NAMES), help="comma-separated methods")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--diffeo-options", type=json.loads, default={},
                    help='JSON merged into the diffeo options (default {"auto": true}), e.g. {"flow": "stationary"}')
    args = ap.parse_args(argv)
    if not isinstance(args.diffeo_options, dict):
        ap.error("--diffeo-options must be a JSON object")
    sizes = args.sizes or ((50, 100) if args.quick else SIZES)
    n_test = args.n_test or (300 if args.quick else 2000)
    n_ik = args.n_ik or (50 if args.quick else 500)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]

    from rich.console import Console

    console = Console(width=max(132, Console().width))
    result = run(sizes, n_test, n_ik, args.seed, methods, progress=console.print, diffeo_options=args.diffeo_options)
    curve = {int(N): r for N, r in result["curve"].items()}
    figures = figures_dir(args.out)
    figures.mkdir(parents=True, exist_ok=True)
    plot_learning_curve(curve, figures / "spatial_6axis_learning_curve.png",
                        title="simulated UR5e, 20 um noise: held-out error vs training size")
    for N, r in curve.items():
        console.print(format_table(r, title=f"N = {N}: held-out position error (m)"))
    console.print(markdown(result), markup=False)
    write_result("spatial_6axis", args.out, result, markdown(result), argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
