"""Every method on the paper's RR benchmark (docs/method.md section 9), in one run.

Studies (same test points and metric for every method; nothing is tuned on the test set):

* ``noise_free``: 16x16 training grid, 3000 random test configurations;
* ``noise_1e-04``, ``noise_1e-03``: isotropic Gaussian noise on the training positions, error against
  the noise-free truth; diffeo (alone and after parametric) uses ``sigma`` = the noise level;
* ``extrapolation``: train on the grid points with ``x1`` in [-pi/2, pi/2], test on the random
  configurations with ``x1`` outside;
* ``learning_curve``: square training grids of N = 16, 36, 64, 144, 256 points.

Methods: every method of ``compare`` and ``auto`` (the default of ``diffeocal calibrate``: diffeo or
parametric+diffeo, chosen by blocked cross-validation on the training data); ``--study`` runs a subset.

Writes ``rr_compare.json`` and ``rr_compare.md`` (stamped, ``benchmarks._common.write_result``) to ``--out``
(default ``docs/results``), the PNGs to ``docs/figures`` (or beside the results for another ``--out``).

    python -m benchmarks.rr_compare                                   # full run (about 30 min on 2 cores)
    python -m benchmarks.rr_compare --out /tmp/rr --quick             # small smoke run
    python -m benchmarks.rr_compare --diffeo-options '{"steps": 10}'
    python -m benchmarks.rr_compare --out /tmp/rr --study extrapolation --methods gp,auto
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, figures_dir, machine_info, write_result
from diffeocal import PlanarChain
from diffeocal.compare import (ALL_METHODS, compare_methods, format_markdown, format_table, plot_compare,
                               plot_learning_curve)
from diffeocal.datasets import rr_paper


STUDIES = ("noise_free", "noise_1e-04", "noise_1e-03", "extrapolation", "learning_curve")


def studies(quick: bool):
    """``(name, description, q_train, y_train, q_test, y_test, diffeo_options)`` for each study."""
    n_test = 500 if quick else 3000
    clean = rr_paper(n_test=n_test)
    yield ("noise_free", "noise-free, 16x16 grid", clean.x_train, clean.y_train, clean.x_test, clean.y_test, {})
    for noise in (1e-4, 1e-3):
        b = rr_paper(n_test=n_test, noise=noise)
        yield (f"noise_{noise:.0e}", f"training noise {noise:g} m (error vs noise-free truth)", b.x_train, b.y_train,
               b.x_test, b.y_test, {"sigma": noise})
    half = np.abs(clean.x_train[:, 0]) <= np.pi / 2 + 1e-12
    out = np.abs(clean.x_test[:, 0]) > np.pi / 2
    yield ("extrapolation", f"train x1 in [-pi/2, pi/2] ({half.sum()} grid points), test x1 outside "
           f"({out.sum()} points)", clean.x_train[half], clean.y_train[half], clean.x_test[out], clean.y_test[out], {})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default docs/results)")
    ap.add_argument("--quick", action="store_true", help="500 test points and a 3-point learning curve")
    ap.add_argument("--methods", default=",".join(ALL_METHODS), help="comma-separated subset of methods "
                    "(default: all, and auto, the default of diffeocal calibrate)")
    ap.add_argument("--study", default=",".join(STUDIES), help=f"comma-separated subset of {', '.join(STUDIES)}")
    ap.add_argument("--diffeo-options", type=json.loads, default={},
                    help='JSON options for diffeo and parametric+diffeo in every study, over the defaults '
                         '(e.g. \'{"steps": 10}\'); sigma = noise level in the noise studies unless given here')
    args = ap.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    chosen = [s.strip() for s in args.study.split(",") if s.strip()]
    if set(chosen) - set(STUDIES):
        ap.error(f"unknown study {', '.join(sorted(set(chosen) - set(STUDIES)))}: choose among {', '.join(STUDIES)}")
    figures = figures_dir(args.out)
    figures.mkdir(parents=True, exist_ok=True)

    from rich.console import Console

    console = Console(width=max(132, Console().width))
    robot = PlanarChain((1.0, 0.5))
    info = machine_info()
    console.print(f"machine: {info['description']}, jax {info['jax']} on {', '.join(info['jax_devices'])}")
    report = {"quick": args.quick, "methods": methods, "studies": {}}
    md = [f"Load average at the start {info['load_average']}; float64.\n"]
    t_all = time.perf_counter()

    def progress(msg):
        console.print(f"  [dim]{msg}[/dim]")

    for name, desc, qtr, ytr, qte, yte, dopts in studies(args.quick):
        if name not in chosen:
            continue
        console.rule(f"{name}: {desc}")
        dopts = {**dopts, **args.diffeo_options}
        res = compare_methods(robot, qtr, ytr, qte, yte, methods=methods, diffeo_options=dopts, progress=progress)
        res["description"] = desc
        res["diffeo_options"] = dopts
        report["studies"][name] = res
        console.print(format_table(res, title=f"{name}: {desc}"))
        plot_compare(res, figures / f"rr_compare_{name}.png", title=f"RR benchmark, {desc}")
        md += [f"### {name}: {desc}\n", format_markdown(res), ""]

    grids = (4, 8, 16) if args.quick else (4, 6, 8, 12, 16)
    if "learning_curve" not in chosen:
        grids = ()
    curve = {}
    if grids:
        console.rule("learning curve")
    for k in grids:
        b = rr_paper(n_grid=k, n_test=500 if args.quick else 3000)
        res = compare_methods(robot, b.x_train, b.y_train, b.x_test, b.y_test, methods=methods,
                              diffeo_options=args.diffeo_options, progress=progress)
        curve[k * k] = res
        console.print(format_table(res, title=f"learning curve, N = {k * k}"))
    if curve:
        report["studies"]["learning_curve"] = {str(N): r for N, r in curve.items()}
        plot_learning_curve(curve, figures / "rr_learning_curve.png", title="RR benchmark: mean test error vs N")
        md += ["### learning curve: mean test error (m)\n",
               "| N | " + " | ".join(methods) + " |", "|" + "---|" * (len(methods) + 1)]
    for N, r in curve.items():
        cells = [f"{r['methods'][m]['test']['mean']:.2e}" if "error" not in r["methods"][m] else "failed"
                 for m in methods]
        md.append(f"| {N} | " + " | ".join(cells) + " |")

    report["total_seconds"] = time.perf_counter() - t_all
    md.append(f"\nTotal {report['total_seconds']:.0f} s.")
    write_result("rr_compare", args.out, report, "\n".join(md), argv=argv)
    console.print(f"total {report['total_seconds']:.0f} s; PNGs in {figures}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
