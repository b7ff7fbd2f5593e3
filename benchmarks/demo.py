"""The paper's benchmark as ``diffeocal demo`` runs it (docs/method.md section 9): the paper's kernel widths and
geodesic flows, RK2 with T = 5, 256 grid measurements, 3000 random test configurations.

Runs ``diffeocal.demo.run_demo`` (the demo's figures and model go to a temporary folder, or to ``--figures``)
and writes ``demo_results.json`` (the demo's ``results.json``) and ``demo_results.md`` (stamped) to ``--out``.

    python -m benchmarks.demo                        # writes docs/results/demo_results.{json,md}
    python -m benchmarks.demo --quick --out /tmp/d   # without the figures
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from benchmarks._common import RESULTS, write_result


def markdown(res: dict) -> str:
    nom, cal, dg = res["methods"]["nominal"], res["methods"]["diffeo"], res["diagnostics"]
    rows = ["| | nominal | calibrated (diffeo) |", "|---|---|---|",
            f"| mean test error [m] | {nom['test']['mean']:.3e} | {cal['test']['mean']:.3e} |",
            f"| max test error [m] | {nom['test']['max']:.3e} | {cal['test']['max']:.3e} |",
            f"| mean training error [m] | {nom['train']['mean']:.3e} | {cal['train']['mean']:.3e} |",
            f"| fit, including JAX compilation [s] | | {cal['fit_seconds']:.1f} |",
            f"| Newton steps | | {cal['iterations']} |",
            f"| {dg['n_test']} configurations in one call [s] | | {cal['query_batch_seconds']:.3f} |",
            f"| one configuration [ms] | | {1e3 * cal['query_single_seconds']:.2f} |",
            f"| min det Dchi / min det Dpsi (test set) | | {dg['min_det_dchi']:.3f} / {dg['min_det_dpsi']:.3f} |",
            f"| max inverse error chi / psi | | {dg['inverse_error_chi']:.1e} / {dg['inverse_error_psi']:.1e} |"]
    return (f"The paper's RR benchmark, {dg['n_train']} training measurements, {dg['n_test']} test configurations; "
            f"solver: {dg['solver_message']}.\n\n" + "\n".join(rows))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default docs/results)")
    ap.add_argument("--figures", type=Path, help="folder for the demo's figures and model (default: a temporary one)")
    ap.add_argument("--quick", action="store_true", help="no figures")
    args = ap.parse_args(argv)
    from diffeocal.demo import run_demo

    with tempfile.TemporaryDirectory() as tmp:
        res = run_demo(args.figures or tmp, figures=not args.quick)
    res.pop("figures", None)
    write_result("demo_results", args.out, res, markdown(res), module="demo", argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
