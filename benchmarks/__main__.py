"""Regenerate the canonical results: ``python -m benchmarks run [--quick] [--out DIR] [NAMES...]``.

    python -m benchmarks list                          # the results and the command that makes each
    python -m benchmarks run                           # every result into docs/results (hours on 2 cores)
    python -m benchmarks run tiago spatial_pose        # some of them
    python -m benchmarks run --quick --out /tmp/q      # smoke runs (a --quick run never writes docs/results)

Each name is one result file pair ``<name>.json`` / ``<name>.md``; each run is the benchmark module's own
``main`` with the arguments listed, so ``python -m benchmarks.<module> ARGS`` gives the same file. The runner
prints which it runs and how long each took, and exits non-zero if any failed (the others still run).
"""

from __future__ import annotations

import argparse
import importlib
import time
import traceback
from pathlib import Path

from benchmarks._common import RESULTS
from diffeocal.resources import relieve_mappings

# result name -> (module, arguments of the full run, arguments of the --quick run)
RESULTS_MADE = {
    "demo_results": ("demo", [], ["--quick"]),
    "rr_compare": ("rr_compare", [], ["--quick", "--study", "noise_free", "--methods", "nominal,parametric,diffeo-linear"]),
    "rr_large_errors": ("rr_large_errors", [], ["--quick", "--noise", "1e-4", "--methods", "nominal,diffeo-linear"]),
    "rr_outliers": ("rr_outliers", [], ["--quick"]),
    "rr_outliers_s4_g8": ("rr_outliers", ["--scale", "4", "--grid", "8"], ["--quick", "--scale", "4", "--grid", "8"]),
    "spatial_6axis": ("spatial_6axis", [], ["--quick", "--methods", "nominal,parametric,parametric+diffeo-linear"]),
    "spatial_variants": ("spatial_variants", [], ["--quick"]),
    "spatial_pose": ("spatial_pose", [], ["--quick"]),
    "spatial_pose_turned": ("spatial_pose", ["--marker-turn", "30"], ["--quick", "--marker-turn", "30"]),
    "tiago": ("tiago", [], ["--quick"]),
    "elastic": ("elastic", [], ["--quick"]),
    "coupled": ("coupled", [], ["--quick"]),
    "memory": ("memory", [], ["--quick"]),
    "scale": ("scale", ["--sizes", "1000,3000,10000", "--timeout", "480"], ["--quick"]),
    "startup": ("startup", [], ["--quick"]),
    "compensate": ("compensate", [], ["--quick"]),
    "drift": ("drift", [], ["--quick"]),
    "fleet": ("fleet", [], ["--quick"]),
    "default_time": ("default_time", [], ["--quick"]),
    "uncertainty": ("uncertainty", ["--sizes", "50,100", "--methods", "auto,parametric+diffeo-linear,parametric"],
                    ["--quick"]),
    "planning": ("planning", ["--arms", "ur5e", "--sizes", "25,50,100", "--seeds", "0,1", "--method",
                              "parametric+diffeo-linear"], ["--quick"]),
    "planning_planar": ("planning", ["--arms", "planar", "--seeds", "0,1,2", "--method", "parametric+diffeo-linear",
                                     "--name", "planning_planar"], ["--quick", "--name", "planning_planar"]),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="the results and their commands")
    run = sub.add_parser("run", help="run benchmarks and write their results")
    run.add_argument("names", nargs="*", help=f"results to make (default: all): {', '.join(RESULTS_MADE)}")
    run.add_argument("--quick", action="store_true", help="each benchmark's smoke run (needs --out)")
    run.add_argument("--out", type=Path, default=None, help="output folder (default docs/results)")
    args = ap.parse_args(argv)
    if args.command == "list":
        for name, (module, full, quick) in RESULTS_MADE.items():
            print(f"{name:<22} python -m benchmarks.{module} {' '.join(full)}".rstrip())
        return 0
    unknown = [n for n in args.names if n not in RESULTS_MADE]
    if unknown:
        ap.error(f"unknown result(s) {', '.join(unknown)}: choose among {', '.join(RESULTS_MADE)}")
    out = args.out or RESULTS
    if args.quick and out.resolve() == RESULTS.resolve():
        ap.error("--quick runs do not overwrite docs/results: give --out DIR")
    names = args.names or list(RESULTS_MADE)
    print(f"running {len(names)} benchmark(s) into {out}: {', '.join(names)}", flush=True)
    times, failed = {}, []
    for name in names:
        module, full, quick = RESULTS_MADE[name]
        bench_args = [*(quick if args.quick else full), "--out", str(out)]
        print(f"== {name}: python -m benchmarks.{module} {' '.join(bench_args)}", flush=True)
        t0 = time.perf_counter()
        relieve_mappings()  # every benchmark in one process (resources.relieve_mappings)
        try:
            code = importlib.import_module(f"benchmarks.{module}").main(bench_args) or 0
        except SystemExit as e:  # argparse errors and refusals
            code = e.code if isinstance(e.code, int) else 1
        except Exception:  # one failing benchmark must not stop the others
            traceback.print_exc()
            code = 1
        times[name] = time.perf_counter() - t0
        if code:
            failed.append(name)
        print(f"== {name}: {'FAILED' if code else 'done'} in {times[name]:.0f} s", flush=True)
    print("\n".join(f"{n:<22}{t:8.0f} s{'  FAILED' if n in failed else ''}" for n, t in times.items()))
    print(f"total {sum(times.values()):.0f} s; {len(failed)} failed" + (f": {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
