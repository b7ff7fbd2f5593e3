"""Does ``auto``'s blocked cross-validation pick the better first stage? Both candidates' linearized pipelines
(``AutoCalibrator(nonlinear=False)``) scored on held-out postures of the whole workspace, beside the
cross-validation's scores and its pick, on the cases of ``benchmarks/default_time.py``.

    python -m benchmarks.studies.auto_choice [--cases planar_256,arm7_500] [--out benchmarks/studies/results]

Writes ``auto_choice.json`` / ``.md`` (stamped) to ``--out``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import write_result
from benchmarks.default_time import case_data

OUT = Path(__file__).resolve().parent / "results"
SIZES = {"planar_256": 256, "planar_256_noise": 256, "arm7_500": 500}


def run(name: str) -> dict:
    from diffeocal.calibrators.auto import AutoCalibrator
    from diffeocal.io.data import read_measurements
    from diffeocal.robots import load_robot

    with tempfile.TemporaryDirectory() as d:
        robot, train, q_test, y_test = case_data(name, SIZES[name], 2000, Path(d))
        k0 = load_robot(robot)
        m = read_measurements(train, k0.n_joints, k0.dim)
        t0 = time.perf_counter()
        cal = AutoCalibrator(k0, nonlinear=False).fit(m.q, m.y)
        seconds = time.perf_counter() - t0
    held_out = {}
    for base, est in cal.candidates_.items():
        e = np.linalg.norm(np.asarray(est.predict(q_test))[:, :y_test.shape[1]] - y_test, axis=1)
        held_out[base] = {"mean": float(e.mean()), "p95": float(np.percentile(e, 95))}
    best = min(held_out, key=lambda b: held_out[b]["mean"])
    row = {"case": name, "n": SIZES[name], "seconds": seconds, "pick": cal.choice_["base"], "best": best,
           "cv": cal.choice_.get("cv_mean_error", {}), "held_out": held_out, "reason": cal.choice_["reason"]}
    print(f"{name}: pick {row['pick']}, best on held-out {best}; {held_out}; cv {row['cv']}", flush=True)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="planar_256,arm7_500")
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    rows = [run(c) for c in a.cases.split(",")]
    lines = ["Both first stages of `auto` (linearized pipelines, `nonlinear=False`), mean held-out error on 2000 "
             "postures of the whole workspace, against the 4-fold blocked cross-validation that picks one.", "",
             "| case | N | CV: parametric | CV: nominal | CV pick | held-out: parametric | held-out: nominal | "
             "better on held-out | fit [s] |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cv, ho = r["cv"], r["held_out"]
        lines.append(f"| {r['case']} | {r['n']} | {cv.get('parametric', float('nan')):.3e} | "
                     f"{cv.get('nominal', float('nan')):.3e} | {r['pick']} | {ho['parametric']['mean']:.3e} | "
                     f"{ho['nominal']['mean']:.3e} | {r['best']} | {r['seconds']:.0f} |")
    write_result("auto_choice", a.out, {"rows": rows}, "\n".join(lines), module="studies.auto_choice", argv=argv)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
