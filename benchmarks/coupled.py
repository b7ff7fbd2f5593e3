"""A robot with coupled joints (issue 19): a palletizer-like arm whose parallelogram keeps the flange level.

Five moving joints (base yaw, shoulder, elbow, the wrist pitch that the parallelogram drives, flange yaw) and four
coordinates, the measurements' columns: the wrist pitch is ``-(q2 + q3)`` (``robots.coupled.CoupledChain``, as a
DH ``coupling`` row or a URDF ``<mimic>`` loads). The "real" robot (``robots.simulated.ElastoGeometricArm`` on
the five moving joints: DH errors, joint offsets, gear errors, gravity sag of 1 mm) is driven through a
parallelogram that is itself off: ``-(1.004 q2 + 0.997 q3) + 0.05 deg``. The coupling is data of the robot and
no stage identifies it, so that part of the error is one the model lacks (the kernel stage's to learn).
20 um tracker noise on N training postures in the robot's base frame, 2000 test postures uniform within the
limits; held-out position errors of ``nominal``, ``parametric``, ``parametric+gp``,
``parametric+diffeo-linear`` and the default ``auto``, and the same fits with the parallelogram exact.

    python -m benchmarks.coupled                    # writes docs/results/coupled.{md,json}
    python -m benchmarks.coupled --quick --out /tmp/coupled
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, write_result
from diffeocal.compare import compare_methods
from diffeocal.robots.coupled import CoupledChain
from diffeocal.robots.dh import DHChain
from diffeocal.robots.simulated import ElastoGeometricArm, measurement_noise, sample_configurations

METHODS = ("nominal", "parametric", "parametric+gp", "parametric+diffeo-linear", "auto")
# base yaw, shoulder, elbow, wrist pitch (driven), flange yaw; metres and radians
PALLETIZER = DHChain(a=(0.25, 1.1, 1.2, 0.25, 0.0), alpha=(np.pi / 2, 0.0, 0.0, -np.pi / 2, 0.0),
                     d=(0.75, 0.0, 0.0, 0.0, 0.3), theta=(0.0, np.pi / 2, -np.pi / 2, 0.0, 0.0),
                     revolute=(True,) * 5, tool=np.array([0.05, 0.0, 0.15]))
LOWER = (-np.pi, -0.6, -0.8, -np.pi)
UPPER = (np.pi, 0.8, 0.6, np.pi)
MASSES = (60.0, 40.0, 30.0, 10.0, 5.0)
COORDINATES = (0, 1, 2, 4)


def coupling(shoulder: float = -1.0, elbow: float = -1.0, offset_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(A (5, 4), b (5,))``: the coordinates drive joints 1, 2, 3, 5; joint 4 is ``shoulder q2 + elbow q3 + b``."""
    A = np.zeros((5, 4))
    A[[0, 1, 2, 4], [0, 1, 2, 3]] = 1.0
    A[3, 1:3] = shoulder, elbow
    b = np.zeros(5)
    b[3] = np.radians(offset_deg)
    return A, b


def nominal() -> CoupledChain:
    return CoupledChain(PALLETIZER, *coupling(), COORDINATES)


def study(n_train: int, n_test: int, methods=METHODS, seed: int = 0, exact: bool = False, progress=print) -> dict:
    """One comparison: the real arm driven through its parallelogram (exact: the nominal one)."""
    wide = np.pi  # the moving joints' own limits are wide: the coordinates' limits bound the motion
    real = ElastoGeometricArm(nominal=PALLETIZER, seed=seed, lower=(-wide,) * 5, upper=(wide,) * 5, masses=MASSES,
                              payload=20.0, sag=1e-3, sag_pose=(0.0, 0.0, 0.0, 0.0, 0.0))
    A, b = coupling() if exact else coupling(-1.004, -0.997, 0.05)
    drive = lambda q: q @ A.T + b  # noqa: E731
    q = sample_configurations(n_train, LOWER, UPPER, seed=np.random.default_rng([seed, 2]))
    q_test = sample_configurations(n_test, LOWER, UPPER, seed=np.random.default_rng([seed, 1]))
    y = measurement_noise(real(drive(q)), sigma=20e-6, seed=np.random.default_rng([seed, 3]))
    return compare_methods(nominal(), q, y, q_test, real(drive(q_test)), methods=methods,
                           diffeo_options={"auto": True}, progress=progress)


def markdown(report: dict) -> str:
    rows = [f"Palletizer-like arm, 4 coordinates driving 5 joints (the wrist pitch by the parallelogram), N = "
            f"{report['n_train']} training postures with 20 um noise, {report['n_test']} test postures; "
            "held-out position error in mm.", "",
            "| parallelogram | " + " | ".join(f"{m} mean" for m in report["methods"]) + " | auto chose |",
            "|" + "---|" * (len(report["methods"]) + 2)]
    for case, res in report["cases"].items():
        m = res["methods"]
        cells = [f"{1e3 * m[k]['test']['mean']:.4f}" if "test" in m[k] else "failed" for k in report["methods"]]
        chose = m.get("auto", {}).get("auto", {}).get("method", "")
        rows.append(f"| {case} | " + " | ".join(cells) + f" | {chose} |")
    return "\n".join(rows) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--n", type=int, default=150, help="training postures")
    ap.add_argument("--quick", action="store_true", help="30 postures, 200 test postures, three methods")
    args = ap.parse_args(argv)
    n, n_test = (30, 200) if args.quick else (args.n, 2000)
    methods = ("nominal", "parametric", "parametric+diffeo-linear") if args.quick else METHODS
    t0 = time.perf_counter()
    say = lambda msg: print(f"  {msg}", flush=True)  # noqa: E731
    cases = {}
    for case, exact in (("off by 0.4% and 0.05 deg (not modelled)", False), ("exact", True)):
        print(case, flush=True)
        cases[case] = study(n, n_test, methods, exact=exact, progress=say)
    report = {"n_train": n, "n_test": n_test, "methods": list(methods), "cases": cases,
              "total_seconds": time.perf_counter() - t0}
    text = markdown(report)
    print(text)
    write_result("coupled", args.out, report, text, argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
