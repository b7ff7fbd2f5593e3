"""What one linearized fit (``diffeo-linear`` at fixed kernels) costs in compilation on a 7-axis arm, 500 postures
(``benchmarks/default_time.py``'s arm7_500 data, the kernels ``auto`` selects there): the number of XLA
compilations, the seconds they take, and the wall time of a first fit (compiling) and a second one (compiled), each
in a fresh process. ``--against DIR`` measures another source tree beside this one (e.g. a ``git worktree`` of an
older commit), in alternating order, so that both see the same load.

    python -m benchmarks.studies.linear_fit_compile [--against /tmp/old] [--repeats 2] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks._common import write_result

OUT = Path(__file__).resolve().parent / "results"
SRC = Path(__file__).resolve().parents[2] / "src"
KERNELS = {"joint_width": [0.18, 0.32, 0.32, 0.1, 0.02, 0.058, 0.02], "task_width": 18.7, "gamma": 0.1,
           "sigma": 0.0398}

CHILD = r"""
import io, json, logging, re, sys, time
import numpy as np, jax
jax.config.update("jax_log_compiles", True)
log = io.StringIO(); logging.getLogger("jax").addHandler(logging.StreamHandler(log))
from diffeocal.robots import load_robot
from diffeocal.calibrators.linear import DiffeoLinearCalibrator
robot, data, kernels = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
k0 = load_robot(robot)
rows = np.loadtxt(data, delimiter=",", skiprows=1)
q, y = rows[:, :k0.n_joints], rows[:, k0.n_joints:k0.n_joints + 3]
t = time.perf_counter(); lin = DiffeoLinearCalibrator(k0, **kernels).fit(q, y); first = time.perf_counter() - t
t = time.perf_counter(); DiffeoLinearCalibrator(k0, **kernels).fit(q, y); second = time.perf_counter() - t
secs = [float(s) for s in re.findall(r"Finished XLA compilation of \S+ in ([\d.e-]+) sec", log.getvalue())]
print(json.dumps({"first_s": first, "second_s": second, "compilations": len(secs), "compile_s": sum(secs),
                  "train_rms": lin.train_rms_}))
"""


def _commit(src: Path) -> str:
    p = subprocess.run(["git", "-C", str(src), "rev-parse", "--short=10", "HEAD"], capture_output=True, text=True)
    return p.stdout.strip() or "unknown"


def measure(src: Path, robot: str, data: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(src)}
    p = subprocess.run([sys.executable, "-c", CHILD, robot, str(data), json.dumps(KERNELS)], env=env,
                       capture_output=True, text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", type=Path, help="another source tree (its src/ folder or the tree itself)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    from benchmarks.default_time import case_data

    trees = {"this tree": SRC}
    if args.against is not None:
        trees["against"] = args.against / "src" if (args.against / "src").is_dir() else args.against
    rows = []
    with tempfile.TemporaryDirectory() as d:
        robot, data, _, _ = case_data("arm7_500", 500, 10, Path(d))
        for k in range(args.repeats):
            for name, src in (trees.items() if k % 2 == 0 else reversed(list(trees.items()))):
                r = {"tree": name, "commit": _commit(src), "repeat": k, **measure(src, robot, data)}
                print(r, flush=True)
                rows.append(r)
    lines = ["| tree (commit) | repeat | compilations | compiling [s] | first fit [s] | second fit [s] | training rms [m] |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['tree']} ({r['commit']}) | {r['repeat']} | {r['compilations']} | {r['compile_s']:.1f} | {r['first_s']:.1f} | "
              f"{r['second_s']:.1f} | {r['train_rms']:.6e} |" for r in rows]
    write_result("linear_fit_compile", args.out, {"rows": rows}, "\n".join(lines), module="studies.linear_fit_compile",
                 argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
