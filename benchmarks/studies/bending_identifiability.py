"""Why the elastic benchmark's compliances do not come back once the arm bends (``benchmarks/elastic.py``): the
same simulated torso + 7-axis arm with *isotropic* bending (the stage's own model) and no noise, 500 postures, fitted
with joint compliance alone and with the lateral group. Relative errors of the joint compliances, and the lateral
compliances beside the simulated ones. A residual error here is structural (axes that meet), not noise.

    python -m benchmarks.studies.bending_identifiability [--out DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import benchmarks.elastic as be
from benchmarks._common import write_result
from diffeocal.calibrators import ParametricCalibrator
from diffeocal.robots.simulated import sample_configurations

OUT = Path(__file__).resolve().parent / "results"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    be.ANISOTROPY = (1.0, 1.0)  # isotropic bending: the lateral group's own model
    arm = be.SimulatedHumanoid()
    robot = arm.nominal
    q = sample_configurations(500, robot.lower, robot.upper, seed=1)
    y = arm(q)
    names = robot.joint_names
    report, lines = {}, []
    for key, params in (("compliance", be.ELASTIC), ("compliance+lateral", be.LATERAL)):
        est = ParametricCalibrator(robot, params).fit(q, y)
        rms = float(np.sqrt(np.mean(np.sum((est.predict(q) - y) ** 2, axis=1))))
        comp = np.array([est.params_[f"compliance[{i}]"] for i in range(len(names))])
        rel = np.abs(comp - arm.compliance) / arm.compliance
        lat = [est.params_.get(f"lateral[{i}]") for i in range(len(names))]
        report[key] = {"rms": rms, "relative_error": rel.tolist(), "lateral": lat}
        lines += ["", f"**{key}** (training RMS {1e6 * rms:.1f} um, noise-free):", "",
                  "| joint | compliance, relative error | lateral, simulated | lateral, identified |", "|---|---|---|---|"]
        lines += [f"| {n} | {100 * e:.1f}% | {arm.lateral[i, 0]:.2e} | {'-' if b is None else f'{b:.2e}'} |"
                  for i, (n, e, b) in enumerate(zip(names, rel, lat))]
    print("\n".join(lines))
    write_result("bending_identifiability", args.out, report, "\n".join(lines).lstrip() + "\n",
                 module="studies.bending_identifiability", argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
