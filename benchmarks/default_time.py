"""How long the default ``diffeocal calibrate`` takes, as a new user runs it: a fresh process, an empty
compilation cache, the command line's own defaults (``--method auto``), and its held-out error.

    python -m benchmarks.default_time                      # the cases of issue 18's timing targets
    python -m benchmarks.default_time --quick --out /tmp/t # small sizes, a smoke run

Cases (each training set seeded; held-out error on 2000 postures of the same simulated arm, noise-free):

- ``planar_256``: the RR arm with four times the paper's errors (``ElastoGeometricRR(scale=4)``), 256 postures
  uniform in ``[-pi, pi)^2`` (random, not the paper's grid), noise-free. Target: at most 60 s.
- ``planar_256_noise``: the same with 20 um of measurement noise.
- ``arm7_500``: a 7-axis arm (the KUKA LBR iiwa 14's standard DH table, written to a robot file) with the error
  sources of ``robots.simulated.ElastoGeometricArm`` (DH errors, joint offsets, gear errors, gravity compliance
  sagging 0.5 mm stretched out), 500 postures within its joint limits, 20 um noise. Target: at most 120 s.

The wall time is that of the whole ``calibrate`` process (start-up, reading, selection, fit, writing the model);
the phases it printed are kept in the JSON (``stdout``). Writes ``default_time.json`` / ``.md`` to ``--out``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, write_result

EXE = [sys.executable, "-c", "from diffeocal.cli import main; main()"]
TARGETS = {"planar_256": 60.0, "planar_256_noise": 60.0, "arm7_500": 120.0}

# KUKA LBR iiwa 14 R820, standard DH (metres, degrees) and its joint limits.
IIWA_DH = [(0.0, -90.0, 0.36), (0.0, 90.0, 0.0), (0.0, 90.0, 0.42), (0.0, -90.0, 0.0),
           (0.0, -90.0, 0.4), (0.0, 90.0, 0.0), (0.0, 0.0, 0.126)]
IIWA_LIMIT_DEG = (170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0)


def iiwa_toml(tool=(0.0, 0.0, 0.1)) -> str:
    rows = "".join(f"[[joints]]\na = {a}\nalpha = {al}\nd = {d}\ntheta = 0.0\n" for a, al, d in IIWA_DH)
    return f'convention = "standard"\nangle_unit = "deg"\ntool = {list(tool)}\n{rows}'


def case_data(name: str, n: int, n_test: int, folder: Path):
    """``(robot argument, train csv, test q, test y)`` for one case."""
    from diffeocal.io.data import write_measurements
    from diffeocal.robots.simulated import (ElastoGeometricArm, ElastoGeometricRR, measurement_noise,
                                            sample_configurations)

    rng = np.random.default_rng([18, n])
    if name.startswith("planar"):
        real = ElastoGeometricRR(scale=4)
        q, q_test = (rng.uniform(-np.pi, np.pi, size=(m, 2)) for m in (n, n_test))
        robot = "planar-rr"
    else:
        from diffeocal.robots import load_robot

        path = folder / "iiwa.toml"
        path.write_text(iiwa_toml())
        k0 = load_robot(str(path))
        hi = np.deg2rad(IIWA_LIMIT_DEG)
        # Stretched out horizontally (joint 2 at 90 deg) for the sag's reference pose.
        real = ElastoGeometricArm(nominal=k0, seed=7, lower=tuple(-hi), upper=tuple(hi),
                                  sag_pose=(0.0, np.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0))
        q, q_test = (sample_configurations(m, real.lower, real.upper, seed=rng) for m in (n, n_test))
        robot = str(path)
    y = real(q)
    if name.endswith("noise") or name.startswith("arm7"):
        y = measurement_noise(y, sigma=20e-6, seed=rng)
    write_measurements(folder / "train.csv", q, y)
    return robot, folder / "train.csv", q_test, real(q_test)


def run_case(name: str, n: int, n_test: int) -> dict:
    from diffeocal.calibrators import load_model
    from diffeocal.io.modelfile import read_model

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        robot, train, q_test, y_test = case_data(name, n, n_test, d)
        env = {k: v for k, v in os.environ.items() if k != "DIFFEOCAL_NO_CACHE"} | {"DIFFEOCAL_CACHE_DIR": str(d / "c")}
        args = ["calibrate", "--robot", robot, "--data", str(train), "--out", str(d / "m.dcal")]
        print(f"{name}: diffeocal {' '.join(args[:2])} ... on {n} postures", flush=True)
        t0 = time.perf_counter()
        p = subprocess.run(EXE + args, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            return {"case": name, "n": n, "failed": (p.stderr or p.stdout).strip().splitlines()[-1:], "wall_s": wall}
        cal = load_model(d / "m.dcal")
        err = np.linalg.norm(np.asarray(cal.predict(q_test))[:, :y_test.shape[1]] - y_test, axis=1)
        method = cal.method  # the pipeline auto chose (its model file is that pipeline's)
        choice = (read_model(d / "m.dcal")[0].get("report") or {}).get("auto", {}).get("reason", "")
        row = {"case": name, "n": n, "wall_s": wall, "method": method, "mean": float(err.mean()),
               "p95": float(np.percentile(err, 95)), "max": float(err.max()),
               "target_s": TARGETS.get(name), "choice": choice, "stdout": p.stdout.splitlines(), "stderr": p.stderr.splitlines()}
        print(f"  {wall:.1f} s, {method}, held-out mean {err.mean():.3e} m; {choice}", flush=True)
        return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(TARGETS), help="comma-separated case names")
    ap.add_argument("--quick", action="store_true", help="small sizes (64 and 100 postures)")
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default docs/results)")
    a = ap.parse_args(argv)
    sizes = {"planar_256": 256, "planar_256_noise": 256, "arm7_500": 500}
    if a.quick:
        sizes = {"planar_256": 64, "planar_256_noise": 64, "arm7_500": 100}
    rows = [run_case(c, sizes[c], 2000) for c in a.cases.split(",")]
    lines = ["Wall time of the default `diffeocal calibrate` in a fresh process with an empty compilation cache "
             "(what a new user waits), and the held-out error of the model it wrote (2000 noise-free postures).",
             "", "| case | postures | method chosen | wall [s] | target [s] | held-out mean [m] | p95 [m] |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        if "failed" in r:
            lines.append(f"| {r['case']} | {r['n']} | failed: {' '.join(r['failed'])} | {r['wall_s']:.1f} | | | |")
            continue
        tgt = "-" if r["target_s"] is None or a.quick else f"{r['target_s']:.0f}"
        lines.append(f"| {r['case']} | {r['n']} | {r['method']} | {r['wall_s']:.1f} | {tgt} | {r['mean']:.3e} "
                     f"| {r['p95']:.3e} |")
    lines += ["", *(f"- {r['case']}: {r['choice']}" for r in rows if r.get("choice"))]
    write_result("default_time", a.out, {"rows": rows}, "\n".join(lines), argv=argv)
    print("\n".join(lines))
    return 0 if all("failed" not in r for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
