"""How many memory mappings compiled XLA programs hold (``resources.relieve_mappings``): the simulated torso + 7-axis
arm of ``benchmarks/elastic.py``, 150 postures; the process's mappings (``/proc/self/maps``) after each fit, then
after ``jax.clear_caches()``. Linux stops a process at ``vm.max_map_count`` mappings (65530 by default).

    python -m benchmarks.studies.mappings [--out DIR]
"""

from __future__ import annotations

import argparse
import gc
import time
from pathlib import Path

import jax

from benchmarks._common import write_result
from benchmarks.elastic import SIM_METHODS, SimulatedHumanoid
from diffeocal.resources import mapping_use
from diffeocal.robots.simulated import sample_configurations

OUT = Path(__file__).resolve().parent / "results"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    if mapping_use() is None:
        print("no /proc here: the mapping count is read from Linux's /proc")
        return 1
    arm = SimulatedHumanoid()
    robot = arm.nominal
    q = sample_configurations(150, robot.lower, robot.upper, seed=1)
    y = arm(q)
    rows = [("start (the simulated arm compiled)", mapping_use()[0], 0.0)]
    for key in ("geometric", "geometric+elastic", "geometric+diffeo"):
        t0 = time.perf_counter()
        SIM_METHODS[key][1](robot).fit(q, y)
        rows.append((f"after {SIM_METHODS[key][0]}", mapping_use()[0], time.perf_counter() - t0))
    jax.clear_caches()
    gc.collect()
    rows.append(("after jax.clear_caches()", mapping_use()[0], 0.0))
    limit = mapping_use()[1]
    lines = [f"Mappings of this process (limit vm.max_map_count = {limit}), 150 postures of the simulated 9-joint arm:",
             "", "| step | mappings | fit [s] |", "|---|---|---|"]
    lines += [f"| {what} | {n} | {s:.1f} |" for what, n, s in rows]
    print("\n".join(lines))
    write_result("mappings", args.out, {"rows": [{"step": w, "mappings": n, "seconds": s} for w, n, s in rows],
                                        "limit": limit}, "\n".join(lines) + "\n", module="studies.mappings", argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
