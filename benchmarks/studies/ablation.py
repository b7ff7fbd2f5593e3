"""Ablation of the selection and acceptance guards (issue 18, item 1, first step).

Every guard between the data and the fitted model is switched off in turn, in this process only (class
attributes, module constants and module-level names monkeypatched; the library is not changed), and the
benchmarks' own cases are refitted: held-out mean error, fit time, what ``auto`` chose, whether the flow
converged, and the ratio to the baseline (all guards on) of the same run. A guard whose removal moves no
result by more than 10% is a candidate for deletion.

Before the ablations, the baseline fit of a case is traced (which guard fired, with what values). An ablation
whose guard did not fire in the baseline cannot change the fitted model (the code path it switches is not
taken), so it is not refitted: its row says "not triggered" (for ``nonlinear_check_off``, the leave-one-out
check that did not run cannot save time either; for ``cv_forced_*`` where the baseline chose that base, only the
cross-validation's time, traced, would be saved). ``--no-skip`` refits them all the same.

Cases (``--cases``, comma-separated; ``all``):

* ``rr_<study>/<method>``: the paper's RR arm, the studies of ``benchmarks/rr_compare.py`` (``noise_free``,
  ``noise_1e-04``, ``noise_1e-03``, ``extrapolation``) with its default options, method ``auto`` or
  ``parametric+diffeo`` (the latter with the paper's fixed kernels, as rr_compare fits it);
* ``rr4x_<noise>/auto``: the 4x-error arm of ``benchmarks/rr_large_errors.py`` (noise-free, 1e-4);
* ``ur5e_N200/auto``: ``benchmarks/spatial_6axis.py`` at N = 200 (100 with ``--quick``), no IK study;
* ``rr_outliers/auto``, ``rr_outliers_s4_g8/auto``: ``benchmarks/rr_outliers.py`` with 5% planted outliers
  (the paper arm's 16x16 grid; the 4x arm's 8x8 grid);
* ``tiago/rigid+diffeo``: ``benchmarks/tiago.py``'s cross-validation folds ``--tiago-folds`` of 8.

Each case writes ``<out>/ablation_parts/<case>.json`` after every fit (a killed run keeps what it measured);
every run then writes ``<out>/ablation.json`` and ``ablation.md`` from all the parts there
(``benchmarks._common.write_result``). ``--render`` only does the latter.

    python -m benchmarks.studies.ablation --cases rr_noise_free/auto            # one case, every ablation
    python -m benchmarks.studies.ablation --cases all --ablations gls_off,narrowing_off
    python -m benchmarks.studies.ablation --render
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks._common import write_result
from benchmarks.studies import STUDY_RESULTS

import diffeocal.calibrators.diffeo as _diffeo
import diffeocal.calibrators.hybrid as _hybrid
import diffeocal.core.fit as _fit
from diffeocal.calibrators.auto import AutoCalibrator
from diffeocal.calibrators.diffeo import DiffeoCalibrator

INF = float("inf")

# --- tracing: every guard's decision, logged by wrappers that call IMPL (which an ablation may replace) ----
EVENTS: list[tuple[str, dict]] = []
IMPL = {
    "at_width_floor": _diffeo.at_width_floor,
    "default_limits": _diffeo.default_limits,
    "fit_momenta": _diffeo.fit_momenta,
    "robust_fit_weights": _diffeo.robust_fit_weights,
    "generalized": _hybrid.generalized,
    "newton_krylov": _fit.newton_krylov,
    "_defect": DiffeoCalibrator._defect,
    "_fit_narrowing": DiffeoCalibrator._fit_narrowing,
    # removed from the library after this study (issue 18): absent in later commits
    "_check_nonlinear": getattr(AutoCalibrator, "_check_nonlinear", None),
    "_cross_validate": AutoCalibrator._cross_validate,
}
ORIGINAL = dict(IMPL)


def _log(kind: str, **info) -> None:
    EVENTS.append((kind, info))


def _t_at_width_floor(sel, limits, revolute):
    hit = IMPL["at_width_floor"](sel, limits, revolute)
    _log("floor", hit=bool(hit))
    return hit


def _t_fit_momenta(*args, **kw):
    P, rep = IMPL["fit_momenta"](*args, **kw)
    _log("solve", converged=bool(rep.converged), continuation="continuation in sigma" in rep.message,
         stalled="stalled" in rep.message, growth=float(rep.momentum_growth), seconds=float(rep.seconds_total),
         message=rep.message[:200])
    return P, rep


def _t_robust_fit_weights(est, q, y, *a, **kw):
    rw = IMPL["robust_fit_weights"](est, q, y, *a, **kw)
    if getattr(est, "auto", False) or getattr(est, "loss", "squared") != "squared":
        _log("robust", loss=rw.loss, outliers=[int(i) for i in rw.outliers])
    return rw


def _t_generalized(par, lin, q, y):
    out = IMPL["generalized"](par, lin, q, y)
    chk = dict(out.report_.get("generalized_check", {}))
    ratio = (chk["loo_generalized"] / chk["loo_least_squares"]) if "loo_generalized" in chk else None
    _log("gls", kept=out is not par, ratio=ratio, reason=chk.get("reason"))
    return out


def _t_defect(self, q, y, h):
    t0 = time.perf_counter()
    d = IMPL["_defect"](self, q, y, h)
    _log("defect", value=float(d), seconds=time.perf_counter() - t0)
    return d


def _t_fit_narrowing(self, q, y, sel, limits, weights):
    out = IMPL["_fit_narrowing"](self, q, y, sel, limits, weights)
    ladder = self.narrowing_
    _log("ladder", ladder=None if ladder is None else [
        {k: st.get(k) for k in ("factor", "converged", "momentum_growth", "adopted", "loo_rms", "loo_nonlinear",
                                "seconds", "message")} for st in ladder])
    return out


def _t_check_nonlinear(self, q, y, lin, nl):
    t0 = time.perf_counter()
    chk = IMPL["_check_nonlinear"](self, q, y, lin, nl)
    _log("check", ratio=chk.get("ratio"), skipped=chk.get("skipped"), seconds=time.perf_counter() - t0)
    return chk


def _t_cross_validate(self, q, y, cands, choice):
    t0 = time.perf_counter()
    base, why = IMPL["_cross_validate"](self, q, y, cands, choice)
    _log("cv", base=base, scores=choice.get("cv_mean_error"), seconds=time.perf_counter() - t0)
    return base, why


def _t_newton_krylov(*a, **kw):
    return IMPL["newton_krylov"](*a, **kw)


_diffeo.at_width_floor = _t_at_width_floor
_diffeo.default_limits = lambda *a, **kw: IMPL["default_limits"](*a, **kw)
_diffeo.fit_momenta = _t_fit_momenta
_diffeo.robust_fit_weights = _t_robust_fit_weights
_hybrid.generalized = _t_generalized
_fit.newton_krylov = _t_newton_krylov
DiffeoCalibrator._defect = _t_defect
DiffeoCalibrator._fit_narrowing = _t_fit_narrowing
if IMPL["_check_nonlinear"] is not None:
    AutoCalibrator._check_nonlinear = _t_check_nonlinear
AutoCalibrator._cross_validate = _t_cross_validate


def summarize(events) -> dict:
    """What fired during one fit (or one set of fold fits)."""
    by = lambda k: [e for kind, e in events if kind == k]  # noqa: E731
    ladders = [e["ladder"] for e in by("ladder")]
    return {
        "floor_calls": len(by("floor")), "floor_hits": sum(e["hit"] for e in by("floor")),
        "defects": [e["value"] for e in by("defect")], "defect_seconds": sum(e["seconds"] for e in by("defect")),
        "ladders": ladders,
        "solves": len(by("solve")), "continuations": sum(e["continuation"] for e in by("solve")),
        "stalls": sum(e["stalled"] for e in by("solve")),
        "solve_seconds": sum(e["seconds"] for e in by("solve")),
        "gls": by("gls"), "checks": by("check"), "cv": by("cv"), "robust": by("robust"),
    }


# --- the guards, and how each is switched off -----------------------------------------------------------------
def _wide_limits(revolute, q, y):
    """The search box of select_hyperparameters without limits: +-1e3 around the paper's start."""
    n = len(revolute)
    return {"joint_width": (np.full(n, 1.0186e-3), np.full(n, 1.0186e3)), "task_width": (1.027e-3, 1.027e3),
            "gamma": (8e-3, 8e3)}


def _no_continuation(*a, **kw):
    kw["continuation"] = 0
    return ORIGINAL["fit_momenta"](*a, **kw)


def _max_ladder_growth(s):
    return [st for lad in s["ladders"] if lad for st in lad]


def _fired(s, key, test, what):
    hits = [x for x in s[key] if test(x)]
    return (bool(hits), f"{len(hits)} of {len(s[key])} {what}")


ABLATIONS = {
    "search_box_off": dict(
        guard="core/hyper.py:293 default_limits (b >= 0.2, task width <= (3 extent)^2, gamma in [0.1, 100])",
        off="select_hyperparameters' own box, +-1e3 around the paper's start",
        impl={"default_limits": _wide_limits},
        active=lambda s: (s["floor_calls"] > 0, f"{s['floor_calls']} first selections")),
    "floor_never_relax": dict(
        guard="calibrators/diffeo.py:395 at_width_floor -> relaxed_limits (core/hyper.py:322 RELAXED_REVOLUTE_FLOOR 0.02)",
        off="at_width_floor always False: the floor 0.2 stands",
        impl={"at_width_floor": lambda *a: False},
        active=lambda s: (s["floor_hits"] > 0, f"{s['floor_hits']} of {s['floor_calls']} selections on the floor")),
    "floor_no_defect_check": dict(
        guard="calibrators/diffeo.py:367 max_defect 0.1 (geodesic linearization_defect, diffeo.py:414)",
        off="_defect returns 0 without shooting: relax whenever the leave-one-out error is lower",
        impl={"_defect": lambda self, q, y, h: 0.0},
        active=lambda s: (len(s["defects"]) > 0,
                          f"defect computed {len(s['defects'])}x, values {[round(v, 3) for v in s['defects']]}")),
    "narrowing_off": dict(
        guard="calibrators/diffeo.py:231 narrowing_rounds 2 (the ladder of _fit_narrowing)",
        off="narrowing_rounds = 0 (first fit kept if converged, else continuation)",
        attrs=[(DiffeoCalibrator, "narrowing_rounds", 0)],
        active=lambda s: (any(lad for lad in s["ladders"]),
                          f"{sum(1 for lad in s['ladders'] if lad)} of {len(s['ladders'])} flow fits not acceptable "
                          "at first")),
    "growth_guard_off": dict(
        guard="calibrators/diffeo.py:236 max_momentum_growth 10",
        off="max_momentum_growth = inf (converged is acceptable)",
        attrs=[(DiffeoCalibrator, "max_momentum_growth", INF)],
        active=lambda s: (any(st["converged"] and st["momentum_growth"] > DiffeoCalibrator.max_momentum_growth
                              for st in _max_ladder_growth(s)),
                          "converged fits rejected for growth: " + str(
                              [round(st["momentum_growth"], 1) for st in _max_ladder_growth(s)
                               if st["converged"] and st["momentum_growth"] > 10]))),
    "narrowed_loo_guard_off": dict(
        guard="calibrators/diffeo.py:232 max_narrowed_loo_ratio 4",
        off="max_narrowed_loo_ratio = inf (every rung tried)",
        attrs=[(DiffeoCalibrator, "max_narrowed_loo_ratio", INF)],
        active=lambda s: (any(st["converged"] is None for st in _max_ladder_growth(s)),
                          f"{sum(st['converged'] is None for st in _max_ladder_growth(s))} rungs not tried")),
    "continuation_off": dict(
        guard="core/fit.py:190 continuation in sigma (8 stages) after a stalled direct solve "
              "(diffeo.py:221 default 8, diffeo.py:308 the ladder's fallback)",
        off="fit_momenta(continuation=0) everywhere",
        impl={"fit_momenta": _no_continuation},
        active=lambda s: (s["continuations"] > 0, f"{s['continuations']} of {s['solves']} solves continued")),
    "stall_stop_off": dict(
        guard="core/newton.py:56 stall_window 4 (stop when max|F| falls < 2x in 4 steps)",
        off="stall_window = 10**6 (Newton runs to max_iter 20)",
        impl={"newton_krylov": functools.partial(ORIGINAL["newton_krylov"], stall_window=10**6)},
        active=lambda s: (s["stalls"] > 0, f"{s['stalls']} of {s['solves']} solves stopped as stalled")),
    "gls_keep_always": dict(
        guard="calibrators/hybrid.py:32 max_loo_ratio 1.5 (GLS stage kept only within 1.5x the LS stage's LOO)",
        off="max_loo_ratio = inf (GLS always kept)",
        attrs=[(_hybrid, "max_loo_ratio", INF)],
        active=lambda s: _fired(s, "gls", lambda g: not g["kept"] and g["ratio"] is not None, "GLS stages rejected")),
    "gls_off": dict(
        guard="calibrators/hybrid.py:35 generalized (GLS re-identification under the kernels)",
        off="generalized returns the least-squares stage",
        impl={"generalized": lambda par, lin, q, y: par},
        active=lambda s: (len(s["gls"]) > 0, f"{len(s['gls'])} GLS stages, kept {sum(g['kept'] for g in s['gls'])}")),
    "nonlinear_check_off": dict(
        guard="calibrators/auto.py:168 check_ratio 3 with check_departure 0.1 (auto.py:169)",
        off="check_ratio = inf (a converged flow is always kept, no LOO check)",
        attrs=[(AutoCalibrator, "check_ratio", INF)], auto_only=True,
        active=lambda s: (any(c["ratio"] is not None for c in s["checks"]),
                          "checks: " + str([(round(c["ratio"], 2) if c["ratio"] is not None else "skipped")
                                            for c in s["checks"]]))),
    "cv_forced_parametric": dict(
        guard="calibrators/auto.py:325 _cross_validate (4-fold blocked CV of the linearizations)",
        off="_cross_validate returns ('parametric', 'forced')", auto_only=True,
        impl={"_cross_validate": lambda self, q, y, cands, choice: ("parametric", "forced (ablation)")},
        active=lambda s: (any(c["base"] != "parametric" for c in s["cv"]),
                          "CV chose " + str([c["base"] for c in s["cv"]]))),
    "cv_forced_nominal": dict(
        guard="calibrators/auto.py:325 _cross_validate",
        off="_cross_validate returns ('nominal', 'forced')", auto_only=True,
        impl={"_cross_validate": lambda self, q, y, cands, choice: ("nominal", "forced (ablation)")},
        active=lambda s: (any(c["base"] != "nominal" for c in s["cv"]),
                          "CV chose " + str([c["base"] for c in s["cv"]]))),
    "loss_squared": dict(
        guard="calibrators/diffeo.py:120 loss 'auto' (outliers.py:161 squared unless it flags, then the Cauchy "
              "cascade)",
        off="loss = 'squared'", options={"loss": "squared"},
        active=lambda s: (any(r["loss"] != "squared" for r in s["robust"]),
                          "losses used " + str(sorted({r["loss"] for r in s["robust"]})))),
    "robust_rounds_off": dict(
        guard="calibrators/outliers.py:126 robust_fit_weights rounds 4 (soft rounds, confirmed exclusion, "
              "Cauchy and Huber paths)",
        off="rounds = 0: the loss's weights at the plain selection",
        impl={"robust_fit_weights": functools.partial(ORIGINAL["robust_fit_weights"], rounds=0)},
        active=lambda s: (any(r["loss"] != "squared" for r in s["robust"]),
                          "losses used " + str(sorted({r["loss"] for r in s["robust"]})))),
}

# Listed in the report but not ablated (reason in the Markdown).
NOT_ABLATED = [
    ("calibrators/diffeo.py:329", "loo_max_unknowns 1200", "cap on N m for the ladder's nonlinear LOO: a cost cap; "
     "N m <= 600 in every case here, so it never binds"),
    ("calibrators/auto.py:170-171", "check_points 500, check_max_unknowns 1200", "cost caps of the nonlinear check"),
    ("calibrators/auto.py:333", "2x equations per training split", "CV falls back to parametric on tiny data"),
    ("calibrators/outliers.py:41", "MIN_ROWS_TO_FLAG 8", "no flags from fewer than 8 residuals"),
    ("core/hyper.py:127,206", "loo_floor 1e-8", "floor of the LOO objective (noise-free grid aliasing)"),
    ("core/hyper.py:112", "1e-13 tr(G)/N jitter", "conditioning of G + s^2 I"),
    ("core/hyper.py:127,216", "second_start", "second L-BFGS start (the wide-kernel basin of 6-axis arms)"),
    ("core/hyper.py:166", "per_joint if N >= 5 n", "per-joint widths only with 5 points per joint"),
    ("core/newton.py:55", "max_backtracks 12, blow-up test 1e3 |u|", "line search of Newton-Krylov"),
]


def present(name: str) -> bool:
    """Whether the guard an ablation switches off is still in the library (three went after this study)."""
    a = ABLATIONS[name]
    if name == "nonlinear_check_off":
        return IMPL["_check_nonlinear"] is not None
    return all(hasattr(obj, attr) for obj, attr, _ in a.get("attrs", []))


@contextlib.contextmanager
def ablated(names: list[str]):
    """Apply the ablations ``names`` (a combination: all at once) in this process; undo on exit."""
    saved_impl, saved_attrs = dict(IMPL), []
    try:
        for name in names:
            a = ABLATIONS[name]
            IMPL.update(a.get("impl", {}))
            for obj, attr, value in a.get("attrs", []):
                saved_attrs.append((obj, attr, getattr(obj, attr)))
                setattr(obj, attr, value)
        yield
    finally:
        IMPL.clear()
        IMPL.update(saved_impl)
        for obj, attr, value in reversed(saved_attrs):
            setattr(obj, attr, value)


# --- the cases -----------------------------------------------------------------------------------------------
RR_STUDIES = ("noise_free", "noise_1e-04", "noise_1e-03", "extrapolation")
CASES = ([f"rr_{s}/{m}" for s in RR_STUDIES for m in ("auto", "parametric+diffeo")]
         + ["rr4x_noise_free/auto", "rr4x_noise_1e-04/auto", "ur5e_N200/auto", "rr_outliers/auto",
            "rr_outliers_s4_g8/auto", "tiago/rigid+diffeo"])


def case_data(case: str, quick: bool) -> dict:
    """``{"robot", "q", "y", "q_test", "y_test", "options", "method", "description"}`` or, for TIAGo,
    ``{"tiago": (robot, q, y, folds, which)}``."""
    from diffeocal import PlanarChain

    name, method = case.split("/")
    n_test = 500 if quick else 3000
    rr = PlanarChain((1.0, 0.5))
    if name.startswith("rr_") and name[3:] in RR_STUDIES:
        from benchmarks.rr_compare import studies

        for s, desc, qtr, ytr, qte, yte, dopts in studies(quick):
            if s == name[3:]:
                return dict(robot=rr, q=qtr, y=ytr, q_test=qte, y_test=yte, options=dopts, method=method,
                            description=f"RR paper arm, {desc}, {qte.shape[0]} test points")
    if name.startswith("rr4x_"):
        from diffeocal.datasets import rr_paper

        noise = 0.0 if name.endswith("noise_free") else 1e-4
        b = rr_paper(n_test=n_test, noise=noise, scale=4.0)
        return dict(robot=rr, q=b.x_train, y=b.y_train, q_test=b.x_test, y_test=b.y_test, options={"auto": True},
                    method=method, description=f"RR arm with 4x the paper's errors, 16x16 grid, "
                                               f"noise {noise:g}, {n_test} test points")
    if name == "ur5e_N200":
        from diffeocal.datasets import spatial_benchmark
        from diffeocal.robots import load_robot

        N = 100 if quick else 200
        b = spatial_benchmark(N, n_test=300 if quick else 2000, seed=0)
        return dict(robot=load_robot("ur5e"), q=b.x_train, y=b.y_train, q_test=b.x_test, y_test=b.y_test,
                    options={"auto": True}, method=method,
                    description=f"simulated UR5e (spatial_6axis.py), N = {N}, 20 um noise, {b.x_test.shape[0]} test")
    if name.startswith("rr_outliers"):
        from benchmarks.rr_outliers import NOISE, plant
        from diffeocal.datasets import rr_paper

        scale, grid = (4.0, 8) if name.endswith("s4_g8") else (1.0, 16)
        b = rr_paper(n_grid=grid, n_test=n_test, noise=NOISE, scale=scale, seed=0)
        y_out, planted = plant(b.y_train, seed=2026)
        return dict(robot=rr, q=b.x_train, y=y_out, q_test=b.x_test, y_test=b.y_test,
                    options={"auto": True, "loss": "auto"}, method=method, planted=planted,
                    description=f"RR arm {scale:g}x errors, {grid}x{grid} grid, noise {NOISE:g}, {len(planted)} planted "
                                f"outliers (5%, 100x the noise), {n_test} test points")
    if name == "tiago":
        from benchmarks.tiago import BAD_ROW, load

        robot, q_all, y_all = load()
        keep = np.setdiff1d(np.arange(len(q_all)), [BAD_ROW])
        return dict(tiago=(robot, q_all[keep], y_all[keep]), method=method, options={"auto": True},
                    description=f"TIAGo marker 1, {len(keep)} postures, folds i mod 8")
    raise ValueError(f"unknown case {case!r}: choose among {', '.join(CASES)}")


def _flow_stage(est):
    """The DiffeoCalibrator that fitted flows (or None where the model is a linearization only)."""
    stage = getattr(est, "chosen_", est)
    stage = getattr(stage, "second_", stage)
    return stage if type(stage).__name__ == "DiffeoCalibrator" else None


def fit_case(data: dict, options: dict, tiago_folds) -> dict:
    """One fit (or the TIAGo folds) with the current patches; the outcome and the trace summary."""
    from diffeocal.compare import compare_methods

    EVENTS.clear()
    opts = {**data["options"], **options}
    if "tiago" in data:
        from diffeocal.calibrators import ParametricThenDiffeo
        from diffeocal.calibrators.frames import FRAME_PARAMS

        robot, q, y = data["tiago"]
        folds = np.arange(len(q)) % 8
        errors, seconds, conv = [], [], []
        for k in tiago_folds:
            test = folds == k
            t0 = time.perf_counter()
            est = ParametricThenDiffeo(robot, FRAME_PARAMS, **opts).fit(q[~test], y[~test])
            seconds.append(time.perf_counter() - t0)
            errors.append(np.linalg.norm(est.predict(q[test]) - y[test], axis=1))
            conv.append(bool(est.second_.report_.converged))
        e = np.concatenate(errors)
        return {"test_mean": float(e.mean()), "test_median": float(np.median(e)), "test_max": float(e.max()),
                "fit_seconds": float(np.sum(seconds)), "converged": all(conv), "chosen": data["method"],
                "folds": list(tiago_folds), "trace": summarize(EVENTS)}
    res, models = compare_methods(data["robot"], data["q"], data["y"], data["q_test"], data["y_test"],
                                  methods=[data["method"]], diffeo_options=opts, return_models=True)
    entry = res["methods"][data["method"]]
    out = {"trace": summarize(EVENTS)}
    if "error" in entry:
        return {**out, "error": entry["error"], "fit_seconds": entry["fit_seconds"]}
    est = models[data["method"]]
    out.update(test_mean=entry["test"]["mean"], test_median=entry["test"]["median"], test_p95=entry["test"]["p95"],
               fit_seconds=entry["fit_seconds"])
    choice = getattr(est, "choice_", None)
    if choice is not None:
        nl = choice.get("nonlinear", {})
        out.update(chosen=choice["method"], base=choice["base"], converged=nl.get("converged"),
                   flow_kept=nl.get("kept", False) if nl.get("converged") else False,
                   reason=choice.get("reason", "")[:400])
    else:
        rep = getattr(getattr(est, "second_", est), "report_", None)
        out.update(chosen=data["method"], converged=None if rep is None else bool(rep.converged))
    if "planted" in data:
        stage = getattr(getattr(est, "chosen_", est), "second_", getattr(est, "chosen_", est))
        flagged = set(getattr(stage, "outliers_", []) or [])
        out["flags"] = {"planted_found": len(flagged & set(data["planted"])), "planted": len(data["planted"]),
                        "others": len(flagged - set(data["planted"]))}
    fs = _flow_stage(est)
    if fs is not None:
        out["hyperparameters"] = {k: (np.round(np.asarray(v, dtype=float), 4).tolist()) for k, v in
                                  fs.hyperparameters.items()}
    return out


BASELINES = ("baseline", "baseline_cold", "baseline_warm")


def _part_path(out: Path, case: str) -> Path:
    return out / "ablation_parts" / (re.sub(r"[^A-Za-z0-9_.-]+", "_", case) + ".json")


def run_case(case: str, ablations: list[str], args) -> None:
    data = case_data(case, args.quick)
    path = _part_path(args.out, case)
    path.parent.mkdir(parents=True, exist_ok=True)
    part = {"case": case, "description": data["description"], "quick": args.quick,
            "command": " ".join(["python -m benchmarks.studies.ablation", *sys.argv[1:]]),
            "load_start": list(os.getloadavg()), "rows": {}}
    if path.exists() and args.resume:
        part = json.loads(path.read_text())
    t_case = time.perf_counter()

    def save():
        part["seconds"] = part.get("seconds_before", 0.0) + time.perf_counter() - t_case
        part["load_end"] = list(os.getloadavg())
        path.write_text(json.dumps(part, indent=1, default=float) + "\n")

    folds = [int(v) for v in args.tiago_folds.split(",")]
    if "baseline" not in part["rows"]:
        # The first fit of a process compiles what every later fit of the case reuses: it is recorded
        # (baseline_cold: what a user's first fit costs) and the baseline proper is the second, warm one.
        print(f"[{case}] baseline (cold: compiles)", flush=True)
        part["rows"]["baseline_cold"] = fit_case(data, {}, folds)
        save()
        print(f"[{case}] baseline_cold: {_brief(part['rows']['baseline_cold'])}", flush=True)
        print(f"[{case}] baseline (warm)", flush=True)
        part["rows"]["baseline"] = fit_case(data, {}, folds)
        part["warm_baseline"] = True
        save()
    base = part["rows"]["baseline"]
    print(f"[{case}] baseline: {_brief(base)}", flush=True)
    for combo in ablations:
        if combo in part["rows"]:
            continue
        names = combo.split("+")
        row = {"ablation": combo}
        if any(ABLATIONS[n].get("auto_only") for n in names) and data["method"] != "auto":
            row["skipped"] = "not applicable (not auto)"
        else:
            checks = [ABLATIONS[n]["active"](base["trace"]) if "trace" in base else (True, "") for n in names]
            row["fired_in_baseline"] = "; ".join(why for _, why in checks)
            if not any(on for on, _ in checks) and not args.no_skip:
                row["skipped"] = "not triggered in the baseline (the fitted model is the baseline's)"
        if "skipped" not in row:
            print(f"[{case}] {combo} ({row.get('fired_in_baseline', '')})", flush=True)
            t0 = time.perf_counter()
            try:
                with ablated(names):
                    row.update(fit_case(data, {k: v for n in names for k, v in ABLATIONS[n].get("options", {}).items()},
                                        folds))
            except Exception as e:  # record and go on: one failing ablation must not hide the others
                row.update(error=f"{type(e).__name__}: {e}", fit_seconds=time.perf_counter() - t0)
            print(f"[{case}] {combo}: {_brief(row, base)}", flush=True)
        part["rows"][combo] = row
        save()
    refitted = any("skipped" not in r for k, r in part["rows"].items() if k not in BASELINES)
    if refitted and not args.no_warm and not part.get("warm_baseline") and "baseline_warm" not in part["rows"]:
        # The first baseline paid the compilation that every later fit of the case reuses: time ratios are
        # taken against this repeat (its error must equal the first's: the fits are deterministic).
        print(f"[{case}] baseline again (warm)", flush=True)
        part["rows"]["baseline_warm"] = fit_case(data, {}, folds)
        print(f"[{case}] baseline_warm: {_brief(part['rows']['baseline_warm'], base)}", flush=True)
    part["seconds_before"] = part.get("seconds", 0.0)
    save()


def _brief(r: dict, base: dict | None = None) -> str:
    if "error" in r:
        return f"failed: {r['error']}"
    txt = (f"mean {r['test_mean']:.3e}, fit {r['fit_seconds']:.1f} s, chose {r.get('chosen')}, "
           f"converged {r.get('converged')}")
    if base and "test_mean" in base:
        txt += f", ratio {r['test_mean'] / base['test_mean']:.3f}"
    return txt


# --- the report ----------------------------------------------------------------------------------------------
def _ratio(row, base):
    if "test_mean" not in row or "test_mean" not in base:
        return None
    return row["test_mean"] / base["test_mean"]


def render(parts: list[dict]) -> tuple[dict, str]:
    md = ["Ablation of the selection and acceptance guards (issue 18, item 1). Each row switches one guard off "
          "(in the study process only) and refits the case; `ratio` is the held-out mean error over the "
          "baseline's (all guards on) in the same run, `time` the fit time over the baseline's (its warm repeat "
          "`baseline_warm` where there is one: the first fit of a process pays the compilation). Rows marked "
          "*not triggered* were not refitted: the guard did not fire in the baseline fit (traced), so the "
          "model cannot change. Fit times are wall clock on a shared 2-core machine (see the load figures): "
          "time ratios are indicative only. Rows of combinations (names joined by `+`) were fitted in later processes "
          "(`--resume`), so their fit times include the compilation again.", ""]
    md += ["## Guards", "", "| ablation | guard (file:line, constant) | switched off as |", "|---|---|---|"]
    md += [f"| `{n}` | {a['guard']} | {a['off']} |" for n, a in ABLATIONS.items()]
    md += ["", "Listed, not ablated: " + "; ".join(f"{w} {c} ({why})" for w, c, why in NOT_ABLATED) + ".", ""]
    summary: dict[str, dict] = {}
    total = 0.0
    for part in parts:
        rows, base = part["rows"], part["rows"].get("baseline")
        total += part.get("seconds", 0.0)
        md += [f"## {part['case']}", "", f"{part['description']}. Case run {part.get('seconds', 0):.0f} s, load "
               f"average {part.get('load_start')} at the start, {part.get('load_end')} at the end"
               + (" (--quick)" if part.get("quick") else "") + "."
               + ("" if part.get("warm_baseline") or "baseline_warm" in rows else
                  " **Time ratios here are against the first (cold) fit of the process, which includes the "
                  "compilation that later fits reuse: they overstate the saving.**"), ""]
        if base is None:
            md += ["(no baseline)", ""]
            continue
        md += ["| ablation | mean [m] | ratio | fit [s] | time | chose | converged | fired in baseline / note |",
               "|---|---|---|---|---|---|---|---|"]
        for name, r in sorted(rows.items(), key=lambda kv: (kv[0] not in BASELINES, BASELINES.index(kv[0])
                                                            if kv[0] in BASELINES else 0)):
            if "skipped" in r:
                md.append(f"| {name} | | | | | | | {r['skipped']}" + (f"; {r['fired_in_baseline']}"
                                                                     if r.get("fired_in_baseline") else "") + " |")
                summary.setdefault(name, {"measured": {}, "inactive": []})["inactive"].append(part["case"])
                continue
            if "error" in r:
                md.append(f"| {name} | failed: {r['error'][:150]} | | {r.get('fit_seconds', float('nan')):.1f} | | | | |")
                summary.setdefault(name, {"measured": {}, "inactive": []})["measured"][part["case"]] = INF
                continue
            ratio = _ratio(r, base)
            tr = r["fit_seconds"] / rows.get("baseline_warm", base)["fit_seconds"]
            conv = {True: "yes", False: "**no**", None: "-"}[r.get("converged")]
            if r.get("converged") and r.get("flow_kept") is False and "base" in r:
                conv = "yes (linearization kept)"
            note = r.get("fired_in_baseline", "") if name != "baseline" else _baseline_note(r)
            if name == "baseline_warm":
                note = "the baseline again, compiled: the time ratios' reference"
            if name == "baseline_cold":
                note = "the baseline's first fit in the process (compilation included); same model"
            if "flags" in r:
                f = r["flags"]
                note += f"; flags {f['planted_found']}/{f['planted']} + {f['others']}"
            md.append(f"| {name} | {r['test_mean']:.3e} | {ratio:.3f} | {r['fit_seconds']:.1f} | {tr:.2f} | "
                      f"{r.get('chosen', '')} | {conv} | {note} |")
            if name not in BASELINES:
                summary.setdefault(name, {"measured": {}, "inactive": []})["measured"][part["case"]] = ratio
        md.append("")
        if "reason" in base:
            md += [f"Baseline auto: {base['reason']}", ""]
    md += ["## Summary", "", "Largest |ratio - 1| of the held-out mean error over the cases where the ablation was "
           "refitted; *not triggered*: the cases where the guard did not fire (model unchanged by construction).", "",
           "| ablation | max abs(ratio - 1) | at | ratios (case: ratio) | not triggered in | verdict |",
           "|---|---|---|---|---|---|"]
    verdicts = {}
    for name in [*ABLATIONS, *sorted(k for k in summary if k not in ABLATIONS)]:
        s = summary.get(name)
        if not s:
            continue
        meas = s["measured"]
        if meas:
            worst = max(meas, key=lambda c: abs(meas[c] - 1) if math.isfinite(meas[c]) else INF)
            dev = abs(meas[worst] - 1)
            worse = [c for c, v in meas.items() if v > 1.10]
            better = [c for c, v in meas.items() if v < 0.90]
            if not worse and not better:
                verdict = "removable (<=10% everywhere measured)"
            else:
                verdict = "; ".join(([f"needed by {', '.join(worse)}"] if worse else [])
                                    + ([f"removal better by >10% on {', '.join(better)}"] if better else []))
        else:
            worst, dev, verdict = "-", 0.0, "never triggered: removable as far as measured"
        verdicts[name] = {"max_deviation": dev, "at": worst, "ratios": meas, "inactive": s["inactive"],
                          "verdict": verdict}
        cells = ", ".join(f"{c}: {v:.3g}" for c, v in meas.items())
        md.append(f"| `{name}` | {dev:.3g} | {worst} | {cells} | {', '.join(s['inactive']) or '-'} | {verdict} |")
    md += ["", f"Sum of the case run times {total:.0f} s (wall clock, shared machine)."]
    return {"cases": {p["case"]: p for p in parts}, "summary": verdicts, "total_case_seconds": total,
            "guards": {n: {"guard": a["guard"], "off": a["off"]} for n, a in ABLATIONS.items()},
            "not_ablated": NOT_ABLATED}, "\n".join(md)


def _baseline_note(r: dict) -> str:
    t = r.get("trace", {})
    bits = [f"floor {t.get('floor_hits', 0)}/{t.get('floor_calls', 0)}"]
    if t.get("defects"):
        bits.append("defects " + ",".join(f"{v:.2g}" for v in t["defects"]))
    lad = [lad for lad in t.get("ladders", []) if lad]
    if lad:
        bits.append(f"ladder in {len(lad)} fits")
    if t.get("continuations"):
        bits.append(f"continuation {t['continuations']}/{t['solves']}")
    if t.get("gls"):
        bits.append("GLS kept " + ",".join(str(g["kept"]) for g in t["gls"]))
    for c in t.get("checks", []):
        bits.append(f"check ratio {c['ratio']:.2f}" if c["ratio"] is not None else "check skipped")
    for c in t.get("cv", []):
        bits.append(f"CV {c['base']} ({c['seconds']:.1f} s)")
    if t.get("robust"):
        bits.append("loss " + ",".join(sorted({x["loss"] for x in t["robust"]})))
    return "; ".join(bits)


def write_report(out: Path, argv, name: str = "ablation") -> None:
    parts = [json.loads(p.read_text()) for p in sorted((out / "ablation_parts").glob("*.json"))]
    order = {c: i for i, c in enumerate(CASES)}
    parts.sort(key=lambda p: order.get(p["case"], len(order)))
    report, body = render(parts)
    write_result(name, out, report, body, module="studies.ablation", argv=argv)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="all", help=f"comma-separated among {', '.join(CASES)}, or all")
    ap.add_argument("--ablations", default="all", help="comma-separated among " + ", ".join(ABLATIONS)
                    + "; join with + to switch several off at once; all: each one alone (of the guards still in "
                    "the library); none: the baselines only")
    ap.add_argument("--name", default="ablation", help="name of the result files (NAME.json, NAME.md)")
    ap.add_argument("--quick", action="store_true", help="500 test points, UR5e N = 100, TIAGo folds 0,1")
    ap.add_argument("--out", type=Path, default=STUDY_RESULTS)
    ap.add_argument("--tiago-folds", default=None, help="comma-separated folds of 8 (default all; 0,1 with --quick)")
    ap.add_argument("--no-skip", action="store_true", help="refit ablations whose guard did not fire too")
    ap.add_argument("--no-warm", action="store_true", help="no warm repeat of the baseline for the time ratios")
    ap.add_argument("--resume", action="store_true", help="keep the rows of an existing part file")
    ap.add_argument("--render", action="store_true", help="only rewrite ablation.json/md from the parts")
    args = ap.parse_args(argv)
    args.tiago_folds = args.tiago_folds or ("0,1" if args.quick else ",".join(map(str, range(8))))
    if not args.render:
        cases = CASES if args.cases == "all" else [c.strip() for c in args.cases.split(",") if c.strip()]
        ablations = ([n for n in ABLATIONS if present(n)] if args.ablations == "all" else []
                     if args.ablations == "none" else [a.strip() for a in args.ablations.split(",")])
        bad = [c for c in cases if c not in CASES] + [n for a in ablations for n in a.split("+") if n not in ABLATIONS]
        if bad:
            ap.error(f"unknown case or ablation: {', '.join(bad)}")
        gone = [n for a in ablations for n in a.split("+") if not present(n)]
        if gone:
            ap.error(f"no longer in the library (removed after the ablation): {', '.join(gone)}")
        for case in cases:
            run_case(case, ablations, args)
    write_report(args.out, argv, args.name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
