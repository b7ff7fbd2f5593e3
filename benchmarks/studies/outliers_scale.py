"""Gross errors above ``methods.DENSE_LIMIT``: the default (``parametric+diffeo-linear``, its linearized stage on
control points) on the simulated 6-axis arm (``datasets.spatial_benchmark``, 20 um noise, 1000 held-out
postures), on clean data and with a share of the training positions moved by a Gaussian error of several
millimetres (a laser tracker's beam break, a marker swap), with the control points' leave-one-out exclusion
(``loss="auto"``, the default), without it (``loss="squared"``: flagged, kept), and with Huber and Cauchy weights
(``loss="huber"``, ``"cauchy"``: reweighted on the same leave-one-out residuals).

    python -m benchmarks.studies.outliers_scale [--n 2500] [--share 0.01] [--size 5e-3] [--losses auto,squared,cauchy,huber] [--out DIR]

Prints and writes the held-out RMS, the measurements left out or flagged, how many of them were the corrupted
ones, and the fit time.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks._common import write_result

HERE = Path(__file__).resolve().parent / "results"


LOSSES = ("auto", "squared", "cauchy", "huber")


def run(n: int, share: float, size: float, seed: int = 0, progress=print, losses=LOSSES) -> dict:
    from diffeocal.calibrators import build
    from diffeocal.datasets import spatial_benchmark
    from diffeocal.robots import load_robot

    robot = load_robot("ur5e")
    b = spatial_benchmark(n, n_test=1000, seed=seed)
    rng = np.random.default_rng([seed, 17])
    bad = np.sort(rng.choice(n, int(round(share * n)), replace=False))
    y_bad = b.y_train.copy()
    y_bad[bad] += rng.normal(0.0, size, (bad.size, 3))
    rows = []
    for data, y, loss in (("clean", b.y_train, "auto"), *(("corrupted", y_bad, loss) for loss in losses)):
        progress(f"{data}, loss {loss}")
        t0 = time.perf_counter()
        est = build("parametric+diffeo-linear", robot, diffeo={"auto": True, "loss": loss}).fit(b.x_train, y)
        seconds = time.perf_counter() - t0
        err = np.linalg.norm(est.predict(b.x_test)[:, :3] - b.y_test, axis=1)
        stage = est.second_
        found = set(stage.outliers_)
        left = int(np.sum(np.asarray(stage.weights_) < 1e-20))
        rows.append({"data": data, "loss": loss, "held_out_rms": float(np.sqrt(np.mean(err**2))),
                     "flagged": len(found), "left_out": left, "corrupted_found": len(found & set(bad.tolist())),
                     "control_points": int(stage.x_.shape[0]) if stage.sparse_ else None, "fit_seconds": seconds})
    return {"n": n, "share": share, "size": size, "seed": seed, "corrupted": int(bad.size), "rows": rows}


def markdown(res: dict) -> str:
    out = [f"Simulated UR5e, N = {res['n']}, 20 um noise, {res['corrupted']} training positions "
           f"({100 * res['share']:g}%) moved by N(0, {1e3 * res['size']:g} mm) per axis; the default "
           "(parametric+diffeo-linear on control points), 1000 held-out postures.", "",
           "| data | loss | held-out RMS [um] | flagged | left out | corrupted among the flagged | fit [s] |",
           "|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        out.append(f"| {r['data']} | {r['loss']} | {1e6 * r['held_out_rms']:.1f} | {r['flagged']} | {r['left_out']} | "
                   f"{r['corrupted_found']} of {res['corrupted'] if r['data'] == 'corrupted' else 0} | "
                   f"{r['fit_seconds']:.0f} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=2500)
    ap.add_argument("--share", type=float, default=0.01)
    ap.add_argument("--size", type=float, default=5e-3, help="std of the gross error per axis, metres")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--losses", default=",".join(LOSSES), help="losses fitted on the corrupted data")
    ap.add_argument("--out", type=Path, default=HERE)
    args = ap.parse_args(argv)
    losses = [v.strip() for v in args.losses.split(",") if v.strip()]
    res = run(args.n, args.share, args.size, args.seed, progress=lambda m: print(m, flush=True), losses=losses)
    text = markdown(res)
    print(text)
    write_result("outliers_scale", args.out, res, text, module="studies.outliers_scale", argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
