"""Does ``auto`` pick the better first stage? Both candidates' linearized pipelines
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


def case(name: str, folder: Path):
    """``(k0, q, y, q_test, y_test)``: the cases of ``benchmarks/default_time.py`` and the paper's RR benchmark
    (16x16 grid), whole and trained on half the workspace (``x1`` in [-pi/2, pi/2], tested outside)."""
    from diffeocal.io.data import read_measurements
    from diffeocal.robots import load_robot

    if name.startswith("rr"):
        from diffeocal import PlanarChain
        from diffeocal.datasets import rr_paper

        b = rr_paper(n_test=2000)
        q, y, qt, yt = b.x_train, b.y_train, b.x_test, b.y_test
        if name == "rr4x_grid8_noise":
            b = rr_paper(n_grid=8, n_test=2000, noise=1e-4, scale=4.0)
            q, y, qt, yt = b.x_train, b.y_train, b.x_test, b.y_test
        if name == "rr_extrapolation":
            half, out = np.abs(q[:, 0]) <= np.pi / 2 + 1e-12, np.abs(qt[:, 0]) > np.pi / 2
            q, y, qt, yt = q[half], y[half], qt[out], yt[out]
        return PlanarChain((1.0, 0.5)), q, y, qt, yt
    robot, train, q_test, y_test = case_data(name, SIZES[name], 2000, folder)
    k0 = load_robot(robot)
    m = read_measurements(train, k0.n_joints, k0.dim)
    return k0, m.q, m.y, q_test, y_test


def run(name: str) -> dict:
    from diffeocal.calibrators.auto import AutoCalibrator

    with tempfile.TemporaryDirectory() as d:
        k0, q, y, q_test, y_test = case(name, Path(d))
    t0 = time.perf_counter()
    cal = AutoCalibrator(k0, nonlinear=False).fit(q, y)
    seconds = time.perf_counter() - t0
    held_out = {}
    for base, est in cal.candidates_.items():
        e = np.linalg.norm(np.asarray(est.predict(q_test))[:, :y_test.shape[1]] - y_test, axis=1)
        held_out[base] = {"mean": float(e.mean()), "p95": float(np.percentile(e, 95))}
    best = min(held_out, key=lambda b: held_out[b]["mean"])
    ch = cal.choice_
    row = {"case": name, "n": int(q.shape[0]), "seconds": seconds, "pick": ch["base"], "best": best,
           "coverage_ratio": ch.get("coverage_ratio"), "scored_by": ch.get("scored_by"),
           "cv": ch.get("cv_mean_error", {}), "loo": ch.get("loo_mean_error", {}), "held_out": held_out,
           "reason": ch["reason"]}
    print(f"{name}: pick {row['pick']}, best on held-out {best}; {held_out}; coverage {row['coverage_ratio']}; "
          f"cv {row['cv']}; loo {row['loo']}", flush=True)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="planar_256,planar_256_noise,arm7_500,rr_noise_free,rr_extrapolation,rr4x_grid8_noise")
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    rows = [run(c) for c in a.cases.split(",")]
    lines = ["Both first stages of `auto` (linearized pipelines, `nonlinear=False`): the mean held-out error on 2000 "
             "postures of the test region (the whole workspace; outside the training half for `rr_extrapolation`), "
             "against what `auto` sees on the training data: the coverage ratio of the joint limits "
             "(`auto.coverage_ratio`, leave-one-out decides at most 1.5, blocked cross-validation above), "
             "leave-one-out (LOO) and 4-fold blocked cross-validation (CV, computed only where it decides).",
             "", "| case | N | coverage | LOO: par / nom | CV: par / nom | pick | held-out: par / nom | "
             "better on held-out | fit [s] |", "|---|---|---|---|---|---|---|---|---|"]
    nan = float("nan")
    for r in rows:
        cv, ho, loo = r["cv"], r["held_out"], r["loo"]
        lines.append(f"| {r['case']} | {r['n']} | {r['coverage_ratio']:.2f} | {loo.get('parametric', nan):.2e} / "
                     f"{loo.get('nominal', nan):.2e} | {cv.get('parametric', nan):.2e} / {cv.get('nominal', nan):.2e} | "
                     f"{r['pick']} | {ho['parametric']['mean']:.2e} / {ho['nominal']['mean']:.2e} | {r['best']} | "
                     f"{r['seconds']:.0f} |")
    write_result("auto_choice", a.out, {"rows": rows}, "\n".join(lines), module="studies.auto_choice", argv=argv)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
