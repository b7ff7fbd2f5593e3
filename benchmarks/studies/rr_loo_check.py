"""Does leave-one-out tell when the geodesic model is worse than its linearization? (issue 4)

``auto`` kept a converged nonlinear model unless its leave-one-out error (to first order about its
solution, ``core.fit.nonlinear_loo_residuals``) exceeded ``CHECK_RATIO`` times its linearization's; the
check went in issue 18 (``benchmarks/studies/ablation.py``: it misjudged the extrapolation study and
helped no case), and this study keeps its threshold as it was. This script measures, on RR arms with 1x, 2x and 4x the paper's errors, noise-free and at
noise 1e-4, on 8x8 and 16x16 grids, both ratios: leave-one-out (RMS over the training points) and held-out
(mean over 1000 random test configurations), for the parametric stage followed by the linearized model with
leave-one-out kernels and the nonlinear model at the same kernels. A row's verdict says whether
``CHECK_RATIO`` picks the model with the lower held-out error (or one within 1.2x of it); rows where the
nonlinear fit did not converge get none (``auto`` checks converged fits only).

    python -m benchmarks.studies.rr_loo_check     # writes benchmarks/studies/results/rr_loo_check.{md,json}
    python -m benchmarks.studies.rr_loo_check --render benchmarks/studies/results/rr_loo_check.json  # no fitting

The results in ``benchmarks/studies/results`` were measured with the geodesic flow, the default until 22657d1;
a rerun now fits the stationary default.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from benchmarks._common import rerender, write_result
from benchmarks.studies import STUDY_RESULTS
from diffeocal import PlanarChain
from diffeocal.calibrators import DiffeoCalibrator, DiffeoLinearCalibrator, ParametricCalibrator
from diffeocal.core.cbd import nominal
from diffeocal.core.fit import nonlinear_loo_residuals
from diffeocal.core.hyper import loo_residuals
from diffeocal.core.linear import induced_gram
from diffeocal.datasets import rr_paper
# (grid, error scale, noise, change of the selected kernels). Noise-free on the 16x16 grid, the 4x arm's
# selection stalled the geodesic at 62b48a7 (git show 62b48a7:docs/results/rr_large_errors.md), so that row
# narrows joint 2 as rr_large_errors_sweep.py does.
CASES = [(g, s, n, None) for g in (8, 16) for s in (1.0, 2.0, 4.0) for n in (0.0, 1e-4)
         if (g, s, n) != (16, 4.0, 0.0)] + [(16, 4.0, 0.0, {"joint_width": 0.8})]

CHECK_RATIO = 3.0  # AutoCalibrator.check_ratio until issue 18 removed the check


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=STUDY_RESULTS)
    ap.add_argument("--render", type=Path, help="rewrite the Markdown from this saved JSON (no fitting)")
    args = ap.parse_args(argv)
    if args.render:
        return rerender(args.render, args.out / "rr_loo_check.md", render)
    robot = PlanarChain((1.0, 0.5))
    limit = CHECK_RATIO
    rows, t_all = [], time.perf_counter()
    for grid, scale, noise, change in CASES:
        b = rr_paper(n_grid=grid, n_test=1000, noise=noise, scale=scale)
        par = ParametricCalibrator(robot).fit(b.x_train, b.y_train)
        lin0 = DiffeoLinearCalibrator(par.robot_, auto=True, loss="squared").fit(b.x_train, b.y_train)
        h = {k: lin0.hyperparameters[k] for k in ("joint_width", "task_width", "gamma", "sigma")}
        if change:  # joint 2's concentration only
            h["joint_width"] = [float(h["joint_width"][0]), change["joint_width"]]
        lin = DiffeoLinearCalibrator(par.robot_, **h, loss="squared").fit(b.x_train, b.y_train)
        nl = DiffeoCalibrator(par.robot_, **h, loss="squared").fit(b.x_train, b.y_train)
        test = lambda m: float(np.linalg.norm(m.predict(b.x_test) - b.y_test, axis=1).mean())  # noqa: E731
        q, y = jnp.asarray(b.x_train), jnp.asarray(b.y_train)
        e_nl = nonlinear_loo_residuals(par.robot_, nl.deformation, q, y, nl.model_.P, h["sigma"])
        r = y - nominal(par.robot_, q)[0]
        e_lin = np.asarray(loo_residuals(induced_gram(par.robot_, nl.deformation, q), r, h["sigma"] ** 2))
        e_nl, e_lin = np.sum(e_nl**2, axis=1), np.sum(e_lin**2, axis=1)
        t_lin, t_nl = test(lin), test(nl)
        t_ratio = t_nl / t_lin
        l_ratio = float(np.sqrt(e_nl.mean() / e_lin.mean()))
        keep = l_ratio <= limit
        right = (t_ratio <= 1.2) if keep else (t_ratio >= 1 / 1.2)
        rows.append({"grid": grid, "scale": scale, "noise": noise, "change": change, "hyperparameters": h,
                     "converged": bool(nl.report_.converged), "test_linear": t_lin, "test_nonlinear": t_nl,
                     "test_ratio": t_ratio, "loo_ratio": l_ratio, "kept": keep, "right": bool(right)})
        print(rows[-1], flush=True)
    report = {"check_ratio": limit, "rows": rows, "total_seconds": time.perf_counter() - t_all}
    print(render(report))
    write_result("rr_loo_check", args.out, report, render(report), module="studies.rr_loo_check", argv=argv)
    return 0


def render(report: dict) -> str:
    """The Markdown table of a run; verdicts for converged nonlinear fits only."""
    rows, limit = report["rows"], report["check_ratio"]
    judged = [r for r in rows if r["converged"]]
    md = [f"RR arms with `scale` times the paper's errors; parametric stage, leave-one-out kernels of the linearized "
          f"model, the nonlinear model at the same kernels; 1000 test configurations. `check_ratio` = {limit:g}: the "
          f"nonlinear model is kept where its leave-one-out ratio is at most that. "
          + (f"Machine: {report['machine']['platform']}, {report['machine']['cpu_count']} CPUs; " if "machine" in report
             else "") + f"{report['total_seconds']:.0f} s.", "",
          "| grid | scale | noise [m] | nonlinear converged | held-out linearized [m] | held-out nonlinear [m] | "
          "held-out ratio | leave-one-out ratio | kept | verdict |", "|" + "---|" * 10]
    for r in rows:
        g = f"{r['grid']}x{r['grid']}" + (" (joint 2 at b = 0.8)" if r["change"] else "")
        kept = ("nonlinear" if r["kept"] else "linearization") if r["converged"] else "-"
        verdict = ("right" if r["right"] else "**wrong**") if r["converged"] else "not converged: not checked"
        md.append(f"| {g} | {r['scale']:g} | {r['noise']:g} | {'yes' if r['converged'] else 'no'} | "
                  f"{r['test_linear']:.3e} | {r['test_nonlinear']:.3e} | {r['test_ratio']:.2f} | "
                  f"{r['loo_ratio']:.2f} | "
                  f"{kept} | {verdict} |")
    md += ["", f"Right in {sum(r['right'] for r in judged)} of {len(judged)} converged cases."]
    return "\n".join(md) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
