"""Every method of ``compare`` on an RR arm with four times the paper's errors (issue 4, "large errors").

The "real" arm is ``ElastoGeometricRR(scale=4)``: every deviation of the paper's arm (link lengths, base
offset, compliance, bending; docs/method.md section 9) times four, mean nominal error about 0.5 m on the
test set. Training: the 16x16 grid of the paper; test: 3000 uniform configurations (500 with ``--quick``).
Studies: noise-free and noise 1e-4 m on the training positions. Hyperparameters of the diffeo methods by
leave-one-out (``auto=True``), as ``diffeocal calibrate`` does by default. The table says whether each
nonlinear fit converged, what ``auto`` chose, and its ratio to the best method.

    python -m benchmarks.rr_large_errors                    # writes docs/results/rr_large_errors.{md,json}
    python -m benchmarks.rr_large_errors --quick --out /tmp/large
    python -m benchmarks.rr_large_errors --render docs/results/rr_large_errors.json   # the Markdown again
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, rerender, write_result
from diffeocal import PlanarChain
from diffeocal.compare import ALL_METHODS, compare_methods, format_table
from diffeocal.datasets import rr_paper


def markdown(res: dict) -> str:
    """Markdown table: test error statistics, convergence, fit time, ratio to the best mean."""
    ok = {n: r for n, r in res["methods"].items() if "error" not in r}
    best = min((r["test"]["mean"] for n, r in ok.items() if n != "nominal"), default=np.nan)
    rows = ["| method | mean | median | p95 | max | / best | converged | fit [s] |", "|" + "---|" * 8]
    for name, r in res["methods"].items():
        if "error" in r:
            rows.append(f"| {name} | failed: {r['error']} | | | | | | |")
            continue
        t = r["test"]
        chosen = r.get("auto", {}).get("method", name)
        if chosen != name:
            name = f"{name} = {chosen}"
        # Only the geodesic fits iterate to a tolerance; the others are closed form or least squares.
        conv = "**no**" if r.get("converged") is False else ("yes" if chosen.endswith("diffeo") else "-")
        if r.get("auto", {}).get("nonlinear", {}).get("converged") is False:
            conv = "**no**: its linearization kept"  # auto's nonlinear fit stalled; the model is the linear one
        rows.append(f"| {name} | {t['mean']:.2e} | {t['median']:.2e} | {t['p95']:.2e} | {t['max']:.2e} | "
                    f"{t['mean'] / best:.3g} | {conv} | {r['fit_seconds']:.1f} |")
    notes = [f"- {n}: {r['note']}" for n, r in res["methods"].items() if r.get("note")]
    if "auto" in ok:
        notes.append(f"- auto: {ok['auto']['auto']['reason']}")
    return "\n".join(rows + ([""] + notes if notes else []))


def render(report: dict) -> str:
    """The Markdown file: a header on the setup and the machine, one table per study."""
    scale = report["scale"]
    md = [f"RR arm with {scale:g}x the paper's errors (`ElastoGeometricRR(scale={scale:g})`), 16x16 training "
          f"grid, {'500' if report['quick'] else '3000'} random test configurations; diffeo hyperparameters by "
          f"leave-one-out; diffeo options `{json.dumps(report.get('diffeo_options', {'auto': True}))}`. "
          f"Errors in metres; `/ best` is the mean over the best method's mean; float64.\n"]
    if "machine" in report:  # a result written before the stamp: its own machine record
        info = report["machine"]
        md[0] = md[0].rstrip() + (f" Measured on {info['platform']} ({info['cpu_count']} CPUs), jax {info['jax']}; load "
                                  f"average {info['load_average']} at the start.\n")
    for name, res in report["studies"].items():
        md += [f"### {name}: {res['description']}\n", markdown(res), ""]
    md.append(f"Total {report['total_seconds']:.0f} s.")
    return "\n".join(md) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default docs/results)")
    ap.add_argument("--quick", action="store_true", help="500 test points")
    ap.add_argument("--scale", type=float, default=4.0, help="error scale of the real arm")
    ap.add_argument("--noise", default="0,1e-4", help="comma-separated training noise levels (m)")
    # The rigid frames need a spatial robot: a planar arm has none to fit.
    ap.add_argument("--methods", default=",".join(m for m in ALL_METHODS if not m.startswith("rigid")),
                    help="comma-separated subset of methods")
    ap.add_argument("--diffeo-options", type=json.loads, default={},
                    help='JSON merged into the diffeo options (default {"auto": true}), e.g. {"flow": "stationary"}')
    ap.add_argument("--render", type=Path, help="rewrite the Markdown from this saved JSON (no fitting)")
    args = ap.parse_args(argv)
    if not isinstance(args.diffeo_options, dict):
        ap.error("--diffeo-options must be a JSON object")
    if args.render:
        return rerender(args.render, args.out / "rr_large_errors.md", render)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]

    from rich.console import Console

    console = Console(width=max(132, Console().width))
    robot = PlanarChain((1.0, 0.5))
    dopts = {"auto": True, **args.diffeo_options}
    report = {"scale": args.scale, "quick": args.quick, "methods": methods, "diffeo_options": dopts,
              "studies": {}}
    t_all = time.perf_counter()
    for noise in (float(s) for s in args.noise.split(",")):
        b = rr_paper(n_test=500 if args.quick else 3000, noise=noise, scale=args.scale)
        name = "noise_free" if noise == 0 else f"noise_{noise:.0e}"
        desc = "noise-free" if noise == 0 else f"training noise {noise:g} m (error vs noise-free truth)"
        console.rule(f"{name}: {desc}")
        res = compare_methods(robot, b.x_train, b.y_train, b.x_test, b.y_test, methods=methods,
                              diffeo_options=dopts, progress=lambda m: console.print(f"  [dim]{m}[/dim]"))
        res["description"] = desc
        report["studies"][name] = res
        console.print(format_table(res, title=f"{name}: {desc}"))
        console.print(markdown(res))
    report["total_seconds"] = time.perf_counter() - t_all
    write_result("rr_large_errors", args.out, report, render(report), argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
