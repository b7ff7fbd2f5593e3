"""Does the default hold away from the 6-axis benchmark? Other error draws, larger errors, a heavier sag,
and another arm (issue 5: "the defaults must hold on other arms and error mixes than the benchmark's").

Each variant is a simulated "real" arm (``robots.simulated.ElastoGeometricArm``: DH errors, joint offsets,
gear errors, gravity compliance) with 20 um tracker noise on N = 200 training positions, 2000 test
configurations uniform within the joint limits. Methods: ``parametric`` (all DH, base and tool
parameters), ``parametric+gp`` (the best baseline of ``spatial_6axis.py``) and the default ``auto``
(hyperparameters, loss and first stage chosen from the training data). The table gives the mean held-out
error in mm, auto's ratio to the better baseline, what auto chose and its fit time.

    python -m benchmarks.spatial_variants                   # writes docs/results/spatial_variants.{md,json}
    python -m benchmarks.spatial_variants --quick --out /tmp/variants
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, write_result
from diffeocal.compare import compare_methods
from diffeocal.robots import load_robot
from diffeocal.robots.catalog import PUMA560_LOWER, PUMA560_MASSES, PUMA560_UPPER, puma560
from diffeocal.robots.simulated import ElastoGeometricArm, measurement_noise, sample_configurations

METHODS = ("parametric", "parametric+gp", "auto")
PUMA = dict(nominal=puma560(), lower=PUMA560_LOWER, upper=PUMA560_UPPER, masses=PUMA560_MASSES,
            sag_pose=(0.0, 0.0, -np.pi / 2, 0.0, 0.0, 0.0))  # the Puma stretched out horizontally
VARIANTS = {
    "ur5e, benchmark errors (seed 0)": ("ur5e", dict(seed=0)),
    "ur5e, other error draw (seed 1)": ("ur5e", dict(seed=1)),
    "ur5e, other error draw (seed 2)": ("ur5e", dict(seed=2)),
    "ur5e, 3x every error": ("ur5e", dict(seed=0, scale=3.0)),
    "ur5e, 2 mm gravity sag, 5 kg payload": ("ur5e", dict(seed=0, sag=2e-3, payload=5.0)),
    "puma560, benchmark error ranges": ("puma560", dict(seed=0, **PUMA)),
}


def study(robot_name: str, arm: dict, n_train: int, n_test: int, seed: int = 0) -> dict:
    real = ElastoGeometricArm(**arm)
    lower, upper = real.lower, real.upper
    q = sample_configurations(n_train, lower, upper, seed=np.random.default_rng([seed, 2]))
    q_test = sample_configurations(n_test, lower, upper, seed=np.random.default_rng([seed, 1]))
    y = measurement_noise(real(q), sigma=20e-6, seed=np.random.default_rng([seed, 3]))
    res = compare_methods(load_robot(robot_name), q, y, q_test, real(q_test), methods=("nominal", *METHODS),
                          diffeo_options={"auto": True})
    return res


def markdown(report: dict) -> str:
    rows = [f"N = {report['n_train']} training positions with 20 um noise, {report['n_test']} test configurations; "
            f"mean held-out error in mm; total {report['total_seconds']:.0f} s.", "",
            "| arm and errors | nominal | parametric | parametric+gp | auto | auto / best baseline | auto chose | "
            "auto fit [s] |", "|" + "---|" * 8]
    for name, res in report["variants"].items():
        m = res["methods"]
        mm = {k: 1e3 * m[k]["test"]["mean"] for k in ("nominal", *METHODS) if "test" in m[k]}
        best = min(mm.get("parametric", np.inf), mm.get("parametric+gp", np.inf))
        auto = m["auto"]
        chose = auto.get("auto", {}).get("method", "failed" if "error" in auto else "?")
        rows.append(f"| {name} | {mm.get('nominal', np.nan):.3f} | {mm.get('parametric', np.nan):.4f} | "
                    f"{mm.get('parametric+gp', np.nan):.4f} | {mm.get('auto', np.nan):.4f} | "
                    f"{mm.get('auto', np.nan) / best:.2f} | {chose} | {auto['fit_seconds']:.1f} |")
    return "\n".join(rows) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default docs/results)")
    ap.add_argument("--quick", action="store_true", help="N = 60, 300 test points, two variants")
    args = ap.parse_args(argv)
    n_train, n_test = (60, 300) if args.quick else (200, 2000)
    variants = dict(list(VARIANTS.items())[4:6]) if args.quick else VARIANTS
    report = {"n_train": n_train, "n_test": n_test, "variants": {}}
    t0 = time.perf_counter()
    for name, (robot_name, arm) in variants.items():
        print(f"{name} ...", flush=True)
        report["variants"][name] = study(robot_name, arm, n_train, n_test)
    report["total_seconds"] = time.perf_counter() - t0
    md = markdown(report)
    print(md)
    write_result("spatial_variants", args.out, report, md, argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
