"""Calibration of the predicted uncertainty on the simulated 6-axis arm (``datasets.spatial_benchmark``: a UR5e
with DH errors, joint offsets, gear errors and gravity compliance; 20 um laser-tracker noise on the training
positions).

For each training size N and method: the held-out position error against the predicted posterior std
(``Calibrator.predict_std``, docs/method.md section 15) on the benchmark's test postures, as the fraction of
the error coordinates within 1 and 2 predicted stds (Gaussian: 68.3% and 95.4%; issue 22's target for 2 sigma:
90-98%):

* ``exact``: against the exact test positions, the model's std alone (is the model as accurate as it says?);
* ``measured``: against the test positions with the same 20 um noise drawn on them, the std with the model's
  noise estimate (what ``diffeocal evaluate`` reports on real data);
* for the kernel stages also with the maximum-likelihood amplitude instead of the leave-one-out one (the
  choice ``core.uncertainty`` makes), and the share of test postures that the extrapolation rule would flag
  (they come from the measured distribution: it should be near zero).

Writes ``uncertainty.json`` and ``uncertainty.md`` (stamped) to ``--out`` (default ``docs/results``).

    python -m benchmarks.uncertainty                          # N = 50, 100, 200; 2000 test postures
    python -m benchmarks.uncertainty --out /tmp/unc --quick   # N = 50, 300 test postures, one method
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, write_result
from diffeocal.calibrators import build
from diffeocal.compare import uncertainty_coverage
from diffeocal.core.uncertainty import EXTRAPOLATION_FACTOR, coverage
from diffeocal.datasets import spatial_benchmark
from diffeocal.robots import load_robot
from diffeocal.robots.simulated import measurement_noise

SIZES = (50, 100, 200)
METHODS = ("auto", "parametric+diffeo-linear", "parametric", "parametric+gp")
NOISE = 20e-6


def _kernel_stage(est):
    """The estimator's kernel stage with an induced-kernel amplitude (``uncertainty_``), or None."""
    for stage in (getattr(est, "chosen_", None), est):
        stage = getattr(stage, "second_", stage)
        if stage is not None and isinstance(getattr(stage, "uncertainty_", None), dict) and "amplitude" in (
                stage.uncertainty_):
            return stage
    return None


def score(est, x_test, y_test, y_measured) -> dict:
    """Coverage of the exact and the measured test positions, and the rest of the module docstring's numbers."""
    t0 = time.perf_counter()
    pred, std = est.predict(x_test, return_std=True)
    seconds = time.perf_counter() - t0
    err = pred[:, :3] - y_test
    out = {"mean_error": float(np.mean(np.linalg.norm(err, axis=1))),
           "mean_std": float(np.mean(np.linalg.norm(std[:, :3], axis=1))), "std_seconds": seconds,
           "exact": uncertainty_coverage(est, x_test, y_test, noise=False)["position"],
           "measured": uncertainty_coverage(est, x_test, y_measured, noise=True)["position"],
           "noise_estimate": float(np.sqrt(np.mean(est._noise_variance()))),
           "flagged": float(np.mean(est.extrapolation_ratio(x_test) > EXTRAPOLATION_FACTOR))}
    stage = _kernel_stage(est)
    if stage is not None:
        u = stage.uncertainty_
        f = np.sqrt(u["amplitude_ml"] / u["amplitude"])
        out["ml_exact"] = {str(k): coverage(err, f * std[:, :3], k) for k in (1, 2)}
        out["amplitude_ratio_ml_over_loo"] = float(f**2)
    return out


def run(sizes=SIZES, n_test: int = 2000, seed: int = 0, methods=METHODS, progress=print,
        control_points="auto") -> dict:
    robot = load_robot("ur5e")
    curve = {}
    for N in sizes:
        b = spatial_benchmark(N, n_test=n_test, seed=seed)
        y_meas = measurement_noise(b.y_test, sigma=NOISE, seed=np.random.default_rng([seed, 5]))
        res = {}
        for name in methods:
            progress(f"N={N} {name}")
            t0 = time.perf_counter()
            est = build(name, robot, diffeo={"auto": True, "control_points": control_points}).fit(b.x_train,
                                                                                                  b.y_train)
            fit = time.perf_counter() - t0
            res[name] = {"fit_seconds": fit, "model": getattr(est, "chosen_", est).method,
                         **score(est, b.x_test, b.y_test, y_meas)}
        curve[str(N)] = res
    return {"benchmark": "ur5e-sim", "seed": seed, "n_test": n_test, "noise": NOISE, "control_points": control_points,
            "extrapolation_factor": EXTRAPOLATION_FACTOR, "curve": curve}


def markdown(result: dict) -> str:
    intro = (f"Simulated UR5e, {1e6 * result['noise']:g} um noise on the training positions, {result['n_test']} "
             f"test postures, control points {result.get('control_points', 'auto')}. Coverage: the fraction of the held-out error coordinates within 1 and 2 predicted stds "
             "(Gaussian: 68.3% and 95.4%); exact: against the exact positions, the model's std; measured: against "
             "positions with the same noise, the std with the model's noise estimate; ML: the exact coverage with "
             "the maximum-likelihood amplitude; flagged: test postures over the extrapolation threshold.")
    head = ("| N | method (model) | mean error [mm] | mean std [mm] | exact 1 / 2 sigma | measured 1 / 2 sigma | "
            "ML 1 / 2 sigma | noise est. [um] | flagged | fit [s] |")
    out = [intro, "", head, "|---|---|---|---|---|---|---|---|---|---|"]

    def pct(c):
        return f"{100 * c['1']:.1f}% / {100 * c['2']:.1f}%"

    for N, res in result["curve"].items():
        for name, r in res.items():
            ml = pct(r["ml_exact"]) if "ml_exact" in r else ""
            out.append(f"| {N} | {name} ({r['model']}) | {1e3 * r['mean_error']:.4f} | {1e3 * r['mean_std']:.4f} | "
                       f"{pct(r['exact'])} | {pct(r['measured'])} | {ml} | {1e6 * r['noise_estimate']:.1f} | "
                       f"{100 * r['flagged']:.1f}% | {r['fit_seconds']:.1f} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=RESULTS, help="output directory (default docs/results)")
    ap.add_argument("--quick", action="store_true", help="smoke run: N = 50, 300 test postures, "
                    "parametric+diffeo-linear only")
    ap.add_argument("--sizes", type=lambda s: tuple(int(v) for v in s.split(",")), default=None,
                    help="training sizes, comma-separated (default 50,100,200)")
    ap.add_argument("--n-test", type=int, default=None, help="test postures (default 2000)")
    ap.add_argument("--methods", default=None, help=f"comma-separated methods (default {','.join(METHODS)})")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--control-points", default="auto",
                    help="the linearized stage's control points: auto (dense up to 2000 measurements), dense, or M")
    args = ap.parse_args(argv)
    cp = args.control_points if args.control_points in ("auto", "dense") else int(args.control_points)
    sizes = args.sizes or ((50,) if args.quick else SIZES)
    n_test = args.n_test or (300 if args.quick else 2000)
    methods = ([m.strip() for m in args.methods.split(",") if m.strip()] if args.methods else
               (["parametric+diffeo-linear"] if args.quick else list(METHODS)))
    result = run(sizes, n_test, args.seed, methods, progress=lambda m: print(m, flush=True), control_points=cp)
    text = markdown(result)
    print(text)
    write_result("uncertainty", args.out, result, text, argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
