"""Measurement planning (issue 22 item 1): held-out error of a calibration on planned postures against random
ones and against a D-optimal plan for the parametric stage alone (the classic approach).

For each arm (the simulated 6-axis arm, ``datasets.spatial_benchmark``'s UR5e with 20 um noise, within its
joint limits; and the paper's planar arm with 1e-4 m noise), each training size N and each seed, the
calibration method (default ``auto``) is fitted on N postures chosen from the same pool of candidates
(uniform within the joint limits) in three ways:

* ``planned``: ``diffeocal.plan`` (its default criterion: greedy reduction of the integrated posterior variance
  of the universal-kriging model over the candidates);
* ``max-entropy``: ``diffeocal.plan(criterion="entropy")`` (greedy maximum entropy of the same posterior: each step
  the candidate of the largest posterior variance);
* ``sequential``: measured in two rounds, as a cell can be: the first ``ceil(N / 2)`` postures of ``planned``,
  calibrated, then the other ``floor(N / 2)`` planned with that model's kernels and geometry, conditioned on the
  postures measured (``plan(..., existing=..., model=...)``; ``diffeocal plan --existing --model``), and the
  calibration redone on all N;
* ``random``: N candidates drawn at random (the seed's draw);
* ``d-optimal``: greedy D-optimality of the parametric stage's identification Jacobian alone
  (``log det`` of the information matrix, columns scaled to unit RMS over the candidates).

Reported: the mean held-out position error on the benchmark's test postures (mean and spread over seeds) and
the planning time. Writes ``planning.json`` and ``planning.md`` (stamped) to ``--out`` and ``planning.png``
(error against N) to ``docs/figures`` (beside the results for another ``--out``).

    python -m benchmarks.planning                          # both arms, N = 15, 25, 50, 100, 3 seeds
    python -m benchmarks.planning --out /tmp/plan --quick  # planar arm, N = 15, 25, 2 seeds, diffeo-linear stage
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, figures_dir, write_result
from diffeocal.calibrators import build
from diffeocal.core.taskspace import task_space
from diffeocal.planning import _parameter_jacobian, plan
from diffeocal.robots import load_robot
from diffeocal.robots.catalog import UR5E_LOWER, UR5E_UPPER
from diffeocal.robots.simulated import ElastoGeometricArm, ElastoGeometricRR, measurement_noise

SIZES = (15, 25, 50, 100)


def d_optimal(robot, pool: np.ndarray, n: int) -> np.ndarray:
    """Greedy D-optimal rows of ``pool`` for the parametric stage's default parameters: each step the
    candidate maximizing ``log det(M + h_c^T h_c)``, ``M`` the information of the rows taken (with a small ridge
    so that the first steps are defined)."""
    H = _parameter_jacobian(robot, pool, task_space("position"), None)  # (Nc, m, p)
    H = H / np.maximum(np.sqrt(np.mean(H**2, axis=(0, 1))), 1e-300)
    p = H.shape[2]
    M = 1e-6 * np.eye(p)
    taken, order = np.zeros(len(pool), dtype=bool), []
    for _ in range(n):
        Minv = np.linalg.inv(M)
        # det(M + h^T h) = det(M) det(I + h M^-1 h^T)
        gain = np.linalg.slogdet(np.eye(H.shape[1])[None] + np.einsum("iap,pq,ibq->iab", H, Minv, H))[1]
        gain[taken] = -np.inf
        c = int(np.argmax(gain))
        taken[c] = True
        order.append(c)
        M = M + H[c].T @ H[c]
    return np.asarray(order)


def arm(name: str, seed: int):
    """``(nominal, real, lower, upper, noise, test postures, exact test positions)`` of one arm."""
    rng = np.random.default_rng([seed, 11])
    if name == "ur5e":
        real, robot = ElastoGeometricArm(seed=0), load_robot("ur5e")
        lo, hi, noise = np.asarray(UR5E_LOWER), np.asarray(UR5E_UPPER), 20e-6
    else:
        real, robot = ElastoGeometricRR(), load_robot("planar-rr")
        lo, hi, noise = -np.pi * np.ones(2), np.pi * np.ones(2), 1e-4
    qt = rng.uniform(lo, hi, size=(1000, robot.n_joints))
    return robot, real, lo, hi, noise, qt, real(qt)


def run(arms=("ur5e", "planar"), sizes=SIZES, seeds=(0, 1, 2), method="auto", n_pool=20000, progress=print) -> dict:
    out = {}
    for name in arms:
        res = {str(N): {"planned": [], "sequential": [], "max-entropy": [], "random": [], "d-optimal": []}
               for N in sizes}
        times, entropy_times, second_times = [], [], []
        for seed in seeds:
            robot, real, lo, hi, noise, qt, yt = arm(name, seed)
            pool = np.random.default_rng([seed, 12]).uniform(lo, hi, size=(n_pool, robot.n_joints))
            t0 = time.perf_counter()
            planned = plan(robot, max(sizes), candidates=pool).index
            times.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            entropy = plan(robot, max(sizes), candidates=pool, criterion="entropy").index
            entropy_times.append(time.perf_counter() - t0)
            dopt = d_optimal(robot, pool, max(sizes))
            rand = np.random.default_rng([seed, 13]).permutation(n_pool)[:max(sizes)]

            def measure(q, key):
                return measurement_noise(real(q), sigma=noise, seed=np.random.default_rng([seed, N, key]))

            def fit(q, y):
                return build(method, robot, diffeo={"auto": True}).fit(q, y)

            def error(est):
                return float(np.mean(np.linalg.norm(est.predict(qt)[:, :robot.dim] - yt, axis=1)))

            for N in sizes:
                for kind, idx in (("planned", planned), ("max-entropy", entropy), ("random", rand),
                                  ("d-optimal", dopt)):
                    progress(f"{name} seed {seed} N={N} {kind}")
                    res[str(N)][kind].append(error(fit(pool[idx[:N]], measure(pool[idx[:N]], 14))))
                progress(f"{name} seed {seed} N={N} sequential")
                q1 = pool[planned[:(N + 1) // 2]]
                y1 = measure(q1, 14)
                first = fit(q1, y1)
                t0 = time.perf_counter()
                second = plan(robot, N // 2, candidates=pool, existing=q1, model=first).index
                second_times.append(time.perf_counter() - t0)
                q2 = pool[second]
                res[str(N)]["sequential"].append(error(fit(np.vstack([q1, q2]), np.vstack([y1, measure(q2, 15)]))))
        out[name] = {"errors": res, "plan_seconds": times, "entropy_seconds": entropy_times,
                     "second_round_seconds": second_times, "pool": n_pool}
    return {"method": method, "seeds": list(seeds), "sizes": list(sizes), "arms": out}


def markdown(result: dict) -> str:
    intro = (f"Mean held-out position error of `{result['method']}` fitted on N postures from a pool of uniform "
             f"candidates: planned (`diffeocal.plan`, integrated variance), planned in two rounds (half, "
             f"calibrate, the other half planned with that model), its maximum-entropy criterion, random, "
             f"and greedy D-optimal for the parametric stage; "
             f"mean +- std over seeds {result['seeds']}.")
    lines = [intro, ""]
    for name, r in result["arms"].items():
        seconds = ", ".join(f"{s:.1f}" for s in r["plan_seconds"])
        entropy = ", ".join(f"{s:.1f}" for s in r.get("entropy_seconds", []))
        lines += [f"**{name}** (planning {max(result['sizes'])} postures from {r['pool']} candidates: {seconds} s; "
                  f"maximum entropy {entropy} s)", "",
                  "| N | planned [mm] | two rounds [mm] | max-entropy [mm] | random [mm] | D-optimal [mm] |",
                  "|---|---|---|---|---|---|"]
        for N, e in r["errors"].items():
            kinds = ("planned", "sequential", "max-entropy", "random", "d-optimal")
            cell = [f"{1e3 * np.mean(e[k]):.4f} +- {1e3 * np.std(e[k]):.4f}" if e.get(k) else "-" for k in kinds]
            lines.append(f"| {N} | " + " | ".join(cell) + " |")
        lines.append("")
    return "\n".join(lines)


def plot(result: dict, path: Path) -> Path:
    """Held-out error against N, planned, random and D-optimal (mean over seeds, bars: their spread), one panel
    per arm."""
    import matplotlib.pyplot as plt

    from diffeocal.plots import save_figure

    arms = result["arms"]
    fig, axes = plt.subplots(1, len(arms), figsize=(5.5 * len(arms), 4.2), squeeze=False)
    for ax, (name, r) in zip(axes[0], arms.items()):
        sizes = [int(N) for N in r["errors"]]
        for kind, style in (("planned", "o-"), ("sequential", "D-"), ("max-entropy", "v-."), ("random", "s--"),
                            ("d-optimal", "^:")):
            if not all(r["errors"][str(N)].get(kind) for N in sizes):
                continue
            v = np.array([r["errors"][str(N)][kind] for N in sizes]) * 1e3
            ax.errorbar(sizes, v.mean(axis=1), yerr=v.std(axis=1), fmt=style, capsize=3,
                        label="two rounds" if kind == "sequential" else kind)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("measured postures N")
        ax.set_ylabel("mean held-out error [mm]")
        ax.set_title(f"{name}: {result['method']}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    out = save_figure(fig, path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=RESULTS, help="output directory (default docs/results)")
    ap.add_argument("--quick", action="store_true", help="smoke run: planar arm, N = 15, 25, seeds 0, 1, "
                    "parametric+diffeo-linear, 2000 candidates")
    ap.add_argument("--arms", default=None, help="comma-separated: ur5e, planar (default both)")
    ap.add_argument("--sizes", type=lambda s: tuple(int(v) for v in s.split(",")), default=None)
    ap.add_argument("--seeds", type=lambda s: tuple(int(v) for v in s.split(",")), default=None)
    ap.add_argument("--method", default=None, help="calibration method (default auto)")
    ap.add_argument("--pool", type=int, default=None, help="candidates (default 20000)")
    ap.add_argument("--name", default="planning", help="result name: NAME.json, NAME.md, NAME.png (default planning)")
    args = ap.parse_args(argv)
    q = args.quick
    arms = tuple(args.arms.split(",")) if args.arms else (("planar",) if q else ("ur5e", "planar"))
    result = run(arms, args.sizes or ((15, 25) if q else SIZES), args.seeds or ((0, 1) if q else (0, 1, 2)),
                 args.method or ("parametric+diffeo-linear" if q else "auto"), args.pool or (2000 if q else 20000),
                 progress=lambda m: print(m, flush=True))
    text = markdown(result)
    print(text)
    write_result(args.name, args.out, result, text, module="planning", argv=argv)
    figures = figures_dir(args.out)
    print(f"wrote {plot(result, figures / f'{args.name}.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
