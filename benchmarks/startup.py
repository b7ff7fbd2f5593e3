"""Wall time of the command line's light commands in fresh processes: ``diffeocal --help``, and ``predict`` with a
saved model with and without the persistent compilation cache (second call: the cache filled by the first).

    python benchmarks/startup.py [--tiago ../shared/data/tiago] [--repeats 3]

With the TIAGo data (the real 8-joint arm) the model is ``parametric+diffeo --params base,tool`` fitted on its rows
and ``predict`` takes 100 postures within their range; without it, ``auto`` on 36 postures of the planar arm and
100 random postures. Prints the median of ``--repeats`` runs of each.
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

EXE = [sys.executable, "-c", "from diffeocal.cli import main; main()"]


def wall(args: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run(EXE + args, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    import os

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiago", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data" / "tiago")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    from diffeocal.stats import machine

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
    print(f"machine: {machine()}")
    print(f"{'command':<60}{'median wall [s]':>16}")
    for k, v in rows.items():
        print(f"{k:<60}{statistics.median(v):>16.2f}")


if __name__ == "__main__":
    main()
