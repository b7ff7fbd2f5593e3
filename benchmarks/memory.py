"""Peak memory of ``diffeocal calibrate`` against the estimate that it checks before a fit
(:mod:`diffeocal.resources`): the planar arm at a few sizes, each fit in a fresh process.

    python -m benchmarks.memory [--sizes 500,1000,2000] [--methods diffeo-linear,diffeo,gp]
    python -m benchmarks.memory --quick --out /tmp/mem     # N = 500, diffeo-linear only

Prints one row per (method, N): measured peak resident memory, the estimate, and their ratio (an estimate
below the measurement by much would let a fit through that the machine cannot hold); writes ``memory.json``
and ``memory.md`` (stamped) to ``--out`` (default ``docs/results``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, write_result

# The command line of this interpreter and these sources (not whatever ``diffeocal`` is first on the PATH).
EXE = [sys.executable, "-c", "from diffeocal.cli import main; main()"]


def peak_rss(cmd: list[str]) -> tuple[int, int]:
    """(exit status, peak resident bytes) of one child process (Linux: ru_maxrss in KiB)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    return os.waitstatus_to_exitcode(status), usage.ru_maxrss * 1024


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="500,1000,2000")
    ap.add_argument("--methods", default="diffeo-linear,diffeo,gp")
    ap.add_argument("--quick", action="store_true", help="N = 500 and diffeo-linear only")
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default docs/results)")
    args = ap.parse_args(argv)
    if args.quick:
        args.sizes, args.methods = "500", "diffeo-linear"
    from diffeocal.io.data import write_measurements
    from diffeocal.resources import fit_memory_bytes
    from diffeocal.robots.simulated import ElastoGeometricRR

    rng = np.random.default_rng(0)
    header = f"{'method':<16}{'N':>7}{'measured MB':>14}{'estimate MB':>14}{'estimate/measured':>20}"
    print(header)
    lines, rows = [header], []
    with tempfile.TemporaryDirectory() as d:
        for n in (int(v) for v in args.sizes.split(",")):
            q = rng.uniform(-np.pi, np.pi, (n, 2))
            data = Path(d) / f"train{n}.csv"
            write_measurements(data, q, ElastoGeometricRR()(q) + rng.normal(0, 1e-4, (n, 2)))
            for method in args.methods.split(","):
                code, rss = peak_rss(EXE + ["calibrate", "--robot", "planar-rr", "--data", str(data), "--out",
                                            str(Path(d) / "m.dcal"), "--method", method])
                est = fit_memory_bytes(method, n, 2)
                note = "" if code == 0 else f"  (exit {code})"
                lines.append(f"{method:<16}{n:>7}{rss / 1e6:>14.0f}{est / 1e6:>14.0f}{est / rss:>20.2f}{note}")
                print(lines[-1], flush=True)
                rows.append({"method": method, "n": n, "exit": code, "peak_rss_bytes": rss, "estimate_bytes": est})
    body = ("Peak resident memory of `diffeocal calibrate` on the planar arm (a fresh process per fit) against the "
            "estimate it checks before a fit (`diffeocal.resources.fit_memory_bytes`).\n\n```\n"
            + "\n".join(lines) + "\n```")
    write_result("memory", args.out, {"rows": rows}, body, argv=argv)
    return 0

if __name__ == "__main__":
    raise SystemExit(main())
