"""Fit time, peak memory and held-out error of the linearized model, dense beside control points, as N grows
(issue 21): the simulated 6-axis arm (``datasets.spatial_benchmark``, 20 um noise, 2000 test postures), each fit
in a fresh process (peak resident memory from ``wait4``).

    python -m benchmarks.scale [--sizes 1000,3000,10000] [--large] [--dense-max 3000] [--timeout 900]
    python -m benchmarks.scale --quick --out /tmp/scale      # N = 500, both variants

``--large`` adds N = 3e4 and 1e5; ``--counts 400,1000`` adds fits with those control-point counts (the count
rule's study); ``--default`` adds, above ``methods.DENSE_LIMIT``, what ``calibrate`` fits by default there
(``parametric+diffeo-linear``, its linearized stage on the default count of control points, ``methods.for_size``). Both variants select their hyperparameters (``auto=True``) with the squared
data term (``loss="squared"``: the control-point fit has no robust loss, and the dense robust cascade would
time more than the model): dense = leave-one-out on 250 measurements then the (N m)^2 solve; control points =
the default count (``methods.default_control_points``) by k-means, leave-one-out start, 5-fold cross-validation
on at most 1000 measurements, chunked normal equations over all N. Dense is skipped above ``--dense-max``.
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

from benchmarks._common import RESULTS, write_result

N_TEST = 2000


def worker(n: int, variant: str, out: Path) -> None:
    """One fit in this process; its numbers as JSON to ``out``."""
    import numpy as np

    from diffeocal.calibrators import DiffeoLinearCalibrator
    from diffeocal.calibrators.linear import selection_count
    from diffeocal.datasets import spatial_benchmark
    from diffeocal.methods import default_control_points
    from diffeocal.resources import control_point_estimate, fit_memory_bytes
    from diffeocal.robots import load_robot

    bm = spatial_benchmark(n, N_TEST)
    k0 = load_robot("ur5e")
    count = ("dense" if variant == "dense" else int(variant.split(":")[1]) if ":" in variant
             else default_control_points(n, k0.n_joints, 3))
    est = (fit_memory_bytes("diffeo-linear", n, 3), None) if count == "dense" else control_point_estimate(
        n, 3, count, selection_count=selection_count(count, n, k0.n_joints, 3))
    t0 = time.perf_counter()
    if variant == "default":  # what calibrate fits by default for n measurements (methods.for_size)
        from diffeocal.calibrators import ParametricCalibrator, build
        from diffeocal.methods import for_size
        from diffeocal.resources import parametric_estimate

        # The two stages run one after the other: the larger peak, the sum of the times.
        par = parametric_estimate(n, 3, int(ParametricCalibrator(k0).mask.sum()))
        est = (max(est[0], par[0]), est[1] + par[1])
        cal = build(for_size("auto", n)[0], k0, diffeo={"auto": True, "control_points": count}).fit(bm.x_train,
                                                                                                  bm.y_train)
        linear = cal.second_
    else:
        cal = linear = DiffeoLinearCalibrator(k0, auto=True, loss="squared", control_points=count).fit(bm.x_train,
                                                                                                     bm.y_train)
    fit = time.perf_counter() - t0
    e = np.linalg.norm(cal.predict(bm.x_test) - bm.y_test, axis=1)
    out.write_text(json.dumps({"n": n, "variant": variant, "control_points": None if count == "dense" else
                               int(linear.x_.shape[0]), "fit_seconds": fit, "test_rms": float(np.sqrt(np.mean(e**2))),
                               "test_mean": float(e.mean()), "test_max": float(e.max()),
                               "estimate_bytes": est[0], "estimate_seconds": est[1],
                               "hyperparameters": linear.hyperparameters}))


def run(n: int, variant: str, timeout: float) -> dict:
    """One fit in a fresh process: its row, with the exit status and peak resident bytes (``wait4``)."""
    with tempfile.TemporaryDirectory() as d:
        out, err = Path(d) / "r.json", Path(d) / "stderr"
        with open(err, "wb") as fe:
            proc = subprocess.Popen([sys.executable, "-m", "benchmarks.scale", "--worker", str(n), variant, str(out)],
                                    stdout=subprocess.DEVNULL, stderr=fe)
        t0, timed_out = time.monotonic(), False
        while True:  # wait4 (not poll, which reaps the child and loses its rusage)
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() - t0 > timeout:
                proc.kill()
                timed_out = True
                _, status, usage = os.wait4(proc.pid, 0)
                break
            time.sleep(0.5)
        code = os.waitstatus_to_exitcode(status)
        tail = (err.read_text(errors="replace").strip().splitlines() or ["?"])[-1]
        row = json.loads(out.read_text()) if code == 0 and out.exists() else {
            "n": n, "variant": variant, "error": f"timed out after {timeout:.0f} s" if timed_out else tail}
        row.update(exit=code, peak_rss_bytes=usage.ru_maxrss * 1024, wall_seconds=time.monotonic() - t0)
        return row


def render(report: dict) -> str:
    lines = [f"{'N':>7} {'variant':<20} {'M':>5} {'fit s':>8} {'peak MB':>8} {'est. MB':>8} {'est. s':>7} "
             f"{'test rms um':>12} {'mean um':>9}"]
    for r in report["rows"]:
        if "error" in r:
            lines.append(f"{r['n']:>7} {r['variant']:<20} {'':>5} {r['error']}")
            continue
        est_s = "" if r["estimate_seconds"] is None else f"{r['estimate_seconds']:.0f}"
        lines.append(f"{r['n']:>7} {r['variant']:<20} {r['control_points'] or '':>5} {r['fit_seconds']:>8.1f} "
                     f"{r['peak_rss_bytes'] / 1e6:>8.0f} {r['estimate_bytes'] / 1e6:>8.0f} {est_s:>7} "
                     f"{1e6 * r['test_rms']:>12.1f} {1e6 * r['test_mean']:>9.1f}")
    return ("The linearized model on the simulated 6-axis arm (20 um noise, 2000 held-out postures), dense beside "
            "control points, each fit in a fresh process (`benchmarks/scale.py`; both with `auto=True, "
            "loss='squared'`). fit s: wall-clock fit time including the selection; peak MB: the process's peak "
            "resident memory; est.: `diffeocal.resources`' estimate printed before the fit.\n\n```\n"
            + "\n".join(lines) + "\n```")


def main(argv=None) -> int:
    args_in = sys.argv[1:] if argv is None else list(argv)
    if args_in[:1] == ["--worker"]:
        worker(int(args_in[1]), args_in[2], Path(args_in[3]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,3000,10000")
    ap.add_argument("--large", action="store_true", help="also N = 30000 and 100000")
    ap.add_argument("--dense-max", type=int, default=3000, help="largest N fitted densely")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per fit")
    ap.add_argument("--quick", action="store_true", help="N = 500 only")
    ap.add_argument("--counts", default="", help="also these control-point counts M at every N (comma-separated; "
                    "a study of the count rule)")
    ap.add_argument("--default", action="store_true", help="also calibrate's default above methods.DENSE_LIMIT "
                    "(parametric+diffeo-linear on control points)")
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default docs/results)")
    args = ap.parse_args(args_in)
    from diffeocal.methods import DENSE_LIMIT

    sizes = [500] if args.quick else [int(v) for v in args.sizes.split(",")] + ([30000, 100000] if args.large else [])
    rows = []
    for n in sizes:
        extra = tuple(f"control-points:{m}" for m in (int(v) for v in args.counts.split(",") if v) if m <= n)
        default = ("default",) if args.default and n > DENSE_LIMIT else ()
        for variant in (("dense",) if n <= args.dense_max else ()) + ("control-points",) + extra + default:
            rows.append(run(n, variant, args.timeout))
            print(json.dumps(rows[-1]), flush=True)
    report = {"rows": rows, "sizes": sizes, "noise_m": 20e-6, "n_test": N_TEST}
    write_result("scale", args.out, report, render(report), argv=args_in)
    print(render(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
