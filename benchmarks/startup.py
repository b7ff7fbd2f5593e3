"""Wall time of the command line's light commands in fresh processes: ``diffeocal --help``, and ``predict`` with a
saved model with and without the persistent compilation cache (second call: the cache filled by the first).

    python -m benchmarks.startup [--tiago ../shared/data/tiago] [--repeats 3]
    python -m benchmarks.startup --quick --out /tmp/startup    # one repeat

With the TIAGo data (the real 8-joint arm) the model is ``parametric+diffeo --params base,tool`` fitted on its rows
and ``predict`` takes 100 postures within their range; without it, ``auto`` on 36 postures of the planar arm and
100 random postures. Prints the median of ``--repeats`` runs of each and writes ``startup.json`` and ``startup.md``
(stamped) to ``--out`` (default ``docs/results``).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, TIAGO, write_result

EXE = [sys.executable, "-c", "from diffeocal.cli import main; main()"]


def wall(args: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run(EXE + args, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    import os

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiago", type=Path, default=TIAGO)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="one repeat")
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default docs/results)")
    a = ap.parse_args(argv)
    if a.quick:
        a.repeats = 1

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        env = {k: v for k, v in os.environ.items() if k != "DIFFEOCAL_NO_CACHE"} | {"DIFFEOCAL_CACHE_DIR": str(d / "c")}
        csv = a.tiago / "tiago_nov_30_64.csv"
        if csv.is_file():
            robot = f"{a.tiago / 'tiago_no_hand_mod.urdf'}#arm_7_link"
            fit = ["calibrate", "--robot", robot, "--data", str(csv), "--columns", "p=x1,y1,z1", "--exclude", "11",
                   "--method", "parametric+diffeo", "--params", "base,tool"]
            from diffeocal.io.data import read_measurements, write_measurements
            from diffeocal.robots import load_robot

            q = read_measurements(csv, 8, 3, positions="ignore", joint_names=load_robot(robot).joint_names).q
            rng = np.random.default_rng(0)  # 100 postures within the range the arm was measured in
            write_measurements(d / "q100.csv", rng.uniform(q.min(axis=0), q.max(axis=0), (100, q.shape[1])))
            joints, case = d / "q100.csv", "TIAGo, parametric+diffeo, 100 postures"
        else:
            from diffeocal.io.data import write_measurements
            from diffeocal.robots.simulated import ElastoGeometricRR

            q = np.random.default_rng(0).uniform(-np.pi, np.pi, (36, 2))
            write_measurements(d / "train.csv", q, ElastoGeometricRR()(q))
            fit = ["calibrate", "--robot", "planar-rr", "--data", str(d / "train.csv")]
            write_measurements(d / "q100.csv", np.random.default_rng(1).uniform(-np.pi, np.pi, (100, 2)))
            joints, case = d / "q100.csv", "planar arm, auto, 100 postures"
        subprocess.run(EXE + ["--no-cache"] + fit + ["--out", str(d / "m.dcal")], env=env, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        predict = ["predict", "--model", str(d / "m.dcal"), "--joints", str(joints), "--out", str(d / "y.csv")]
        rows = {"diffeocal --help": [wall(["--help"], env) for _ in range(a.repeats)]}
        wall(predict, env)  # fills the cache
        rows[f"predict ({case}), cache"] = [wall(predict, env) for _ in range(a.repeats)]
        rows[f"predict ({case}), --no-cache"] = [wall(["--no-cache"] + predict, env) for _ in range(a.repeats)]
    lines = [f"{'command':<60}{'median wall [s]':>16}"]
    lines += [f"{k:<60}{statistics.median(v):>16.2f}" for k, v in rows.items()]
    print("\n".join(lines))
    body = (f"Wall time of fresh `diffeocal` processes, median of {a.repeats} runs each.\n\n```\n"
            + "\n".join(lines) + "\n```")
    write_result("startup", a.out, {"repeats": a.repeats, "case": case, "seconds": rows}, body, argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
