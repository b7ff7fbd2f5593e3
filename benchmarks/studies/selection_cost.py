"""Two measurements behind ``auto``'s defaults on 256 random postures of the 4x-error planar arm
(``benchmarks/default_time.py``'s planar_256), on the parametric stage's model:

- the leave-one-out selection's objective evaluations with L-BFGS-B's line search capped at 20 (SciPy's default)
  and at ``core.hyper.MAX_LINE_SEARCH`` evaluations per iteration, and what each selects;
- the held-out error of the linearized model at the kernels ``auto`` selects there, beside that of the flows at
  the same kernels (``benchmarks/studies/newton_forcing.py``): why the flows must stay near their linearization.

    python -m benchmarks.studies.selection_cost [--out benchmarks/studies/results]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from benchmarks._common import write_result
from benchmarks.studies.newton_forcing import RANDOM256_KERNELS, problem

OUT = Path(__file__).resolve().parent / "results"


def selection_evaluations(k0, q, y, max_line_search: int) -> dict:
    import diffeocal.core.hyper as hyper

    values = []
    inner = hyper._loo_value_and_grad

    def counted(*a, **k):
        v, g = inner(*a, **k)
        values.append(float(v))
        return v, g

    saved = hyper.MAX_LINE_SEARCH
    hyper._loo_value_and_grad, hyper.MAX_LINE_SEARCH = counted, max_line_search
    try:
        s = hyper.select_hyperparameters(k0, q, y, limits=hyper.default_limits(tuple(k0.revolute), q, y))
    finally:
        hyper._loo_value_and_grad, hyper.MAX_LINE_SEARCH = inner, saved
    return {"max_line_search": max_line_search, "evaluations": len(values), "loo_rms": s.loo_rms,
            **s.hyperparameters}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    from diffeocal.calibrators.linear import DiffeoLinearCalibrator
    import diffeocal.core.hyper as hyper

    k0, _, q, y, _, qt, yt = problem("random256_parametric")
    rows = [selection_evaluations(k0, q, y, m) for m in (20, hyper.MAX_LINE_SEARCH)]
    for r in rows:
        print(r, flush=True)
    lin = DiffeoLinearCalibrator(k0, auto=False, **RANDOM256_KERNELS).fit(q, y)
    lin_err = float(np.mean(np.linalg.norm(lin.predict(qt) - yt, axis=1)))
    print("linearization held-out mean", lin_err)
    lines = ["| line-search evaluations per iteration | objective evaluations | leave-one-out rms [m] | joint widths "
             "| task width | gamma | sigma [m] |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['max_line_search']} | {r['evaluations']} | {r['loo_rms']:.5e} | "
              f"{', '.join(f'{b:.6g}' for b in r['joint_width'])} | {r['task_width']:.6g} | {r['gamma']:.6g} | "
              f"{r['sigma']:.6g} |" for r in rows]
    body = ("Leave-one-out selection on the parametric stage's model (two L-BFGS-B starts):\n\n" + "\n".join(lines)
            + f"\n\nThe linearized model at the kernels auto selects ({RANDOM256_KERNELS}): mean held-out error "
              f"{lin_err:.3e} m on 2000 random postures (the flows at the same kernels: "
              "[newton_forcing](newton_forcing.md)).\n")
    print(body)
    write_result("selection_cost", args.out, {"selection": rows, "linear_held_out_mean": lin_err}, body,
                 module="studies.selection_cost", argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
