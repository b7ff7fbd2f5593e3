"""The paper's RR benchmark with planted outliers: squared against robust data terms.

Training data: the 16x16 grid with noise 1e-4 m (the ``noise_1e-04`` study of rr_compare.py), clean,
and with 5% of the measurements (13 of 256, chosen at random, seeded) moved by 100x the noise (1 cm,
random directions). Test: 3000 random configurations, exact positions. Every diffeo variant selects
its hyperparameters (``auto``); the GP fits its own by marginal likelihood. For each method and loss:
mean held-out error clean and with outliers, their ratio (target: at most 1.5), the measurements
flagged as outliers (planted ones found, others), and the fit time.

    python -m benchmarks.rr_outliers                        # writes docs/results/rr_outliers.{md,json}
    python -m benchmarks.rr_outliers --quick --out /tmp/o    # 10x10 grid, 500 test points
    python -m benchmarks.rr_outliers --scale 4 --grid 8      # another arm and density: rr_outliers_s4_g8.{md,json}
    python -m benchmarks.rr_outliers --grid 8 --seed 1       # other noise and outliers: rr_outliers_g8_seed1.{md,json}

The canonical results are the first (``rr_outliers``) and the sparse grid of the 4x arm (``rr_outliers_s4_g8``),
both run by ``python -m benchmarks run``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, machine_info, write_result
from diffeocal import PlanarChain
from diffeocal.compare import compare_methods
from diffeocal.datasets import rr_paper

NOISE = 1e-4
FRACTION = 0.05
FACTOR = 100.0

# (label, method, loss): loss None for the GP (its likelihood is Gaussian, no robust option)
VARIANTS = [
    ("gp", "gp", None),
    ("diffeo-linear", "diffeo-linear", "squared"),
    ("diffeo-linear", "diffeo-linear", "huber"),
    ("diffeo-linear", "diffeo-linear", "cauchy"),
    ("diffeo-linear", "diffeo-linear", "auto"),
    ("parametric+diffeo", "parametric+diffeo", "squared"),
    ("parametric+diffeo", "parametric+diffeo", "cauchy"),
    ("parametric+diffeo", "parametric+diffeo", "auto"),
    ("auto", "auto", "auto"),  # the default pipeline (calibrate's default method)
]


def plant(y: np.ndarray, seed: int = 2026) -> tuple[np.ndarray, list[int]]:
    """``y`` with ``round(FRACTION N)`` rows moved by ``FACTOR * NOISE`` in random directions."""
    rng = np.random.default_rng(seed)
    n = y.shape[0]
    idx = np.sort(rng.choice(n, int(round(FRACTION * n)), replace=False))
    d = rng.normal(size=(idx.size, y.shape[1]))
    out = y.copy()
    out[idx] += FACTOR * NOISE * d / np.linalg.norm(d, axis=1, keepdims=True)
    return out, [int(i) for i in idx]


def _robust_part(est):
    stage = getattr(est, "chosen_", est)  # AutoCalibrator: the pipeline it chose
    stage = getattr(stage, "second_", stage)
    rw = getattr(stage, "robust_", None)
    return None if rw is None else {"loss_used": rw.loss, "outliers": list(rw.outliers), "scale": rw.scale}


def run_one(robot, method, loss, qtr, ytr, qte, yte):
    opts = {"auto": True} if loss is None else {"auto": True, "loss": loss}
    res, models = compare_methods(robot, qtr, ytr, qte, yte, methods=[method], diffeo_options=opts,
                                  return_models=True)
    entry = res["methods"][method]
    if method in models:
        entry["robust"] = _robust_part(models[method])
    return entry


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default docs/results)")
    ap.add_argument("--quick", action="store_true", help="10x10 grid, 500 test points")
    ap.add_argument("--scale", type=float, default=1.0, help="error scale of the real arm (4: rr_large_errors.py's)")
    ap.add_argument("--grid", type=int, help="training grid per joint (default 16; 10 with --quick)")
    ap.add_argument("--seed", type=int, default=0, help="draw of the noise, test set and outliers (default 0)")
    args = ap.parse_args(argv)
    robot = PlanarChain((1.0, 0.5))
    grid = args.grid or (10 if args.quick else 16)
    bench = rr_paper(n_grid=grid, n_test=500 if args.quick else 3000, noise=NOISE, scale=args.scale, seed=args.seed)
    y_out, planted = plant(bench.y_train, seed=2026 + args.seed)
    info = machine_info()
    print(f"machine: {info['description']}, load {info['load_average']}", flush=True)
    print(f"{bench.x_train.shape[0]} training points, {len(planted)} planted outliers: {planted}", flush=True)
    t_all = time.perf_counter()
    rows = []
    for label, method, loss in VARIANTS:
        row = {"label": label, "method": method, "loss": loss}
        for name, y in (("clean", bench.y_train), ("outliers", y_out)):
            row[name] = run_one(robot, method, loss, bench.x_train, y, bench.x_test, bench.y_test)
            e = row[name]
            msg = (f"failed: {e['error']}" if "error" in e
                   else f"mean {e['test']['mean']:.3e}, fit {e['fit_seconds']:.1f} s")
            print(f"  {label} [{loss}] {name}: {msg}", flush=True)
        rows.append(row)
    total = time.perf_counter() - t_all

    def cell(e, key="mean"):
        return "failed" if "error" in e else f"{e['test'][key]:.2e}" + (" (nc)" if e.get("converged") is False else "")

    def flags(e):
        r = e.get("robust")
        if not r:
            return "-"
        found = len(set(r["outliers"]) & set(planted))
        return f"{found}/{len(planted)} + {len(set(r['outliers']) - set(planted))}"

    md = [f"Load average at the start {info['load_average']}; float64; total {total:.0f} s.",
          "",
          f"RR {'paper benchmark' if args.scale == 1 else f'arm with {args.scale:g}x the paper errors'}, "
          f"{bench.x_train.shape[0]}-point grid, noise {NOISE:g} m (draw {args.seed}); outliers: {len(planted)} "
          f"measurements ({FRACTION:.0%}) moved by {FACTOR:g}x the noise. Mean held-out error (m) on "
          f"{bench.x_test.shape[0]} random configurations; every diffeo variant with `auto=True`. "
          "Flags: measurements flagged as outliers (clean: all of them are false alarms; outliers: planted ones "
          "found / planted + others). (nc): the solver reported no convergence. Fit times: wall clock, "
          "compilation included, on a shared machine.",
          "",
          "| method | loss | loss used (clean / outliers) | clean | outliers | ratio | flags clean | flags outliers "
          "| fit [s] clean | fit [s] outliers |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        c, o = row["clean"], row["outliers"]
        ratio = "-" if "error" in c or "error" in o else f"{o['test']['mean'] / c['test']['mean']:.2f}"
        used = " / ".join((e.get("robust") or {}).get("loss_used", "-") for e in (c, o))
        md.append(f"| {row['label']} | {row['loss'] or '-'} | {used} | {cell(c)} | {cell(o)} | {ratio} | "
                  f"{len(c['robust']['outliers']) if c.get('robust') else '-'} | {flags(o)} | "
                  f"{c.get('fit_seconds', float('nan')):.1f} | {o.get('fit_seconds', float('nan')):.1f} |")
    table = "\n".join(md)
    print(table)
    # The options name the file; --quick does not (the stamp's command line says it), so point --out elsewhere.
    tag = (f"_s{args.scale:g}" if args.scale != 1 else "") + (f"_g{grid}" if args.grid else "") + (
        f"_seed{args.seed}" if args.seed else "")
    report = {"quick": args.quick, "scale": args.scale, "grid": grid, "seed": args.seed,
              "noise": NOISE, "fraction": FRACTION, "factor": FACTOR,
              "planted": planted, "n_train": int(bench.x_train.shape[0]), "n_test": int(bench.x_test.shape[0]),
              "total_seconds": total, "rows": rows}
    write_result(f"rr_outliers{tag}", args.out, report, table, module="rr_outliers", argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
