"""``diffeocal fleet`` on a fleet of simulated 6-axis arms of one type (issue 21, item 3): eight arms, one
deliberately corrupt file, a 2-worker local Dask cluster.

Arm ``s`` is ``robots.simulated.ElastoGeometricArm(seed=s)`` (a UR5e with its own DH errors, joint offsets, gear
errors and gravity compliance: ``datasets.spatial_benchmark(N, seed=s)``), measured at ``N`` postures uniform
within the joint limits with 20 um noise, one file each. A ninth file is corrupt: the first rows of arm 0's file,
then a line cut short, as a copy interrupted halfway leaves it. :func:`diffeocal.fleet.calibrate_fleet` fits
``--method`` (default ``parametric+diffeo-linear`` with kernels by leave-one-out: the linearization of what
``auto`` fits on this arm, at a fraction of its time, as in ``benchmarks/drift.py``) on each file with 20% held out,
on a local cluster of ``--workers`` processes. Reported per arm: the fleet's own held-out error (the summary
table's) and, for the model it wrote, the error on the arm's 2000 noise-free test postures beside the nominal
model's; the corrupt file's error; wall time against the sum of the per-robot times (the parallelism obtained).

Writes ``fleet.json`` and ``fleet.md`` (stamped) to ``--out`` (default ``docs/results``).

    python -m benchmarks.fleet                           # 8 arms, N = 100 (a few minutes on 2 cores)
    python -m benchmarks.fleet --out /tmp/fleet --quick  # 3 arms, N = 40, parametric
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, write_result
from diffeocal.calibrators import load_model
from diffeocal.calibrators.nominal import NominalModel
from diffeocal.datasets import spatial_benchmark
from diffeocal.fleet import calibrate_fleet, fleet_files
from diffeocal.io.data import write_measurements
from diffeocal.robots import load_robot
from diffeocal.core.errors import summary


def make_fleet(folder: Path, seeds, n: int, n_test: int, noise: float) -> dict:
    """One measurement file per arm, ``arm<s>.csv``, and the corrupt ``arm<last+1>-truncated.csv``; returns the
    test sets ``{file name: (q, y)}``."""
    tests = {}
    for s in seeds:
        b = spatial_benchmark(n, n_test=n_test, seed=s, noise=noise)
        write_measurements(folder / f"arm{s}.csv", b.x_train, b.y_train)
        tests[f"arm{s}.csv"] = (b.x_test, b.y_test)
    lines = (folder / f"arm{seeds[0]}.csv").read_text().splitlines()
    cut = lines[-1][: len(lines[-1]) // 2]
    (folder / f"arm{max(seeds) + 1}-truncated.csv").write_text("\n".join(lines[: n // 2] + [cut]) + "\n")
    return tests


def run(seeds, n: int, method: str, workers: int, n_test: int = 2000, noise: float = 20e-6, holdout: float = 0.2,
        progress=print) -> dict:
    robot = load_robot("ur5e")
    nominal = NominalModel(robot)
    with tempfile.TemporaryDirectory(prefix="diffeocal-fleet-") as tmp:
        data, out = Path(tmp) / "data", Path(tmp) / "out"
        data.mkdir()
        tests = make_fleet(data, list(seeds), n, n_test, noise)
        t0 = time.perf_counter()
        res = calibrate_fleet(fleet_files(data), robot, out, method=method, holdout=holdout, n_workers=workers,
                              progress=lambda r, done, total: progress(
                                  f"[{done}/{total}] {Path(r.file).name}: {r.status} {r.error or ''} "
                                  f"({r.seconds:.1f} s)"))
        wall = time.perf_counter() - t0
        rows = []
        for r in res.robots:
            name = Path(r.file).name
            error = r.error and r.error.replace(f"{data}/", "")  # the temporary folder means nothing later
            row = {"file": name, "status": r.status, "error": error, "method": r.method, "n": r.n,
                   "n_train": r.n_train, "n_test": r.n_test, "seconds": r.seconds, "worker": r.worker,
                   "heldout": r.test, "nominal_heldout": r.nominal_test, "train_rms": r.train_rms}
            if r.ok and name in tests:
                q, y = tests[name]
                cal = load_model(r.model)  # the file the fleet wrote, as a user would load it
                row["test"] = summary(np.linalg.norm(cal.predict(q) - y, axis=1))
                row["nominal_test"] = summary(np.linalg.norm(nominal.predict(q) - y, axis=1))
            rows.append(row)
        summary_csv = res.csv.read_text().replace(f"{data}/", "").replace(f"{out}/", "")
    busy = sum(r["seconds"] for r in rows)
    return {"arms": list(seeds), "n": n, "method": method, "workers": res.workers, "scheduler": res.scheduler,
            "holdout": holdout, "noise": noise, "n_test": n_test, "wall_seconds": wall, "task_seconds": busy,
            "parallelism": busy / wall, "ok": len(res.ok), "failed": len(res.failed), "robots": rows,
            "summary_csv": summary_csv}


def render(rep: dict) -> str:
    mm = 1e3
    lines = [f"`diffeocal fleet` on {len(rep['arms'])} simulated 6-axis arms of one type (UR5e with per-arm "
             f"errors, seeds {rep['arms'][0]}..{rep['arms'][-1]}), N = {rep['n']} measurements each (20 um noise), "
             f"{rep['holdout']:.0%} held out per file, method {rep['method']}, on a {rep['scheduler']}; plus one "
             f"truncated file.", "",
             "| file | status | method | fleet held-out mean [mm] | p95 [mm] | test mean, 2000 postures [mm] | "
             "nominal test mean [mm] | time [s] |", "|---|---|---|---|---|---|---|---|"]
    for r in rep["robots"]:
        h, t, nt = r.get("heldout") or {}, r.get("test") or {}, r.get("nominal_test") or {}

        def f(d, k):
            return f"{mm * d[k]:.4f}" if d.get(k) is not None else "-"
        lines.append(f"| {r['file']} | {r['status']} | {r['method'] or '-'} | {f(h, 'mean')} | {f(h, 'p95')} | "
                     f"{f(t, 'mean')} | {f(nt, 'mean')} | {r['seconds']:.1f} |")
    lines += ["", f"{rep['ok']} calibrated, {rep['failed']} failed; wall {rep['wall_seconds']:.0f} s for "
              f"{rep['task_seconds']:.0f} s of tasks (parallelism {rep['parallelism']:.2f} on {rep['workers']} "
              f"workers; the first task on each worker includes importing JAX and compiling)."]
    for r in rep["robots"]:
        if r["status"] != "ok":
            lines.append(f"- {r['file']}: {r['error']}")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default docs/results)")
    ap.add_argument("--arms", type=int, default=8, help="arms (seeds 0..arms-1)")
    ap.add_argument("--n", type=int, default=100, help="measurements per arm")
    ap.add_argument("--method", default="parametric+diffeo-linear")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="3 arms, N = 40, parametric")
    a = ap.parse_args(argv)
    if a.quick:
        a.arms, a.n, a.method = 3, 40, "parametric"
    rep = run(range(a.arms), a.n, a.method, a.workers)
    body = render(rep)
    print(body)
    write_result("fleet", a.out, rep, body, argv=argv)
    return 0 if rep["failed"] == 1 and rep["ok"] == a.arms else 1


if __name__ == "__main__":
    raise SystemExit(main())
