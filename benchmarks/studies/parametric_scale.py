"""Time and peak memory of the parametric stage alone as N grows (issue 21): the simulated 6-axis arm
(``datasets.spatial_benchmark``, 20 um noise), each fit in a fresh process, beside ``resources.parametric_estimate``.

    python -m benchmarks.studies.parametric_scale [--sizes 10000,30000,100000] [--out DIR]

The parametric stage is the first of the default above ``methods.DENSE_LIMIT`` (``parametric+diffeo-linear``); its
cost is the identification Jacobian (``N m x p``), evaluated at each Levenberg-Marquardt step.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks._common import write_result


def worker(n: int, out: Path) -> None:
    from diffeocal.calibrators import ParametricCalibrator
    from diffeocal.datasets import spatial_benchmark
    from diffeocal.robots import load_robot

    bm = spatial_benchmark(n, 10)
    t0 = time.perf_counter()
    par = ParametricCalibrator(load_robot("ur5e")).fit(bm.x_train, bm.y_train)
    out.write_text(json.dumps({"n": n, "seconds": time.perf_counter() - t0, "nfev": par.report_["nfev"],
                               "rounds": par.report_["rounds"], "n_params": len(par.selected),
                               "rank": par.report_["identifiability"]["rank"]}))


def run(n: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "r.json"
        proc = subprocess.Popen([sys.executable, "-m", "benchmarks.studies.parametric_scale", "--worker", str(n),
                                 str(out)], stdout=subprocess.DEVNULL)
        _, status, usage = os.wait4(proc.pid, 0)
        if status != 0:
            return {"n": n, "error": f"exit status {status}"}
        row = json.loads(out.read_text())
        row["peak_mb"] = usage.ru_maxrss / 1024
        return row


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10000,30000,100000")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    ap.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(int(args.worker[0]), Path(args.worker[1]))
        return
    from diffeocal.resources import parametric_estimate

    rows = []
    lines = [f"{'N':>7} {'params':>6} {'rank':>4} {'nfev':>4} {'fit s':>7} {'est. s':>7} {'peak MB':>8} {'est. MB':>8}"]
    for n in (int(v) for v in args.sizes.split(",")):
        r = run(n)
        rows.append(r)
        if "error" in r:
            lines.append(f"{n:>7} {r['error']}")
        else:
            need, secs = parametric_estimate(n, 3, r["n_params"])
            lines.append(f"{n:>7} {r['n_params']:>6} {r['rank']:>4} {r['nfev']:>4} {r['seconds']:>7.1f} {secs:>7.0f} "
                         f"{r['peak_mb']:>8.0f} {need / 2**20:>8.0f}")
        print(lines[-1], flush=True)
    body = ("The parametric stage alone (UR5e DH table, default selection, 20 um noise), one fresh process per size; "
            "est.: `resources.parametric_estimate`.\n\n```\n" + "\n".join(lines) + "\n```")
    write_result("parametric_scale", args.out, {"rows": rows}, body, module="studies.parametric_scale", argv=argv)


if __name__ == "__main__":
    main()
