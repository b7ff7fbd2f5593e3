"""A real robot: the TIAGo arm motion-capture set (``../shared/data/tiago``, Apache-2.0, see its README).

35 static postures of 8 joints (prismatic ``torso_lift_joint``, ``arm_1 .. arm_7``), marker 1 (``x1, y1,
z1``, metres) in the mocap frame, which is not documented; nominal model: the URDF chain
``base_footprint -> arm_7_link``. Every method therefore starts from the rigid frames (sensor-from-base
motion and marker offset on ``arm_7_link``, 6 + 3 parameters, ``calibrators.frames``).

1. Data check (``calibrators.outliers.check_measurements``) on all 35 rows: leave-one-out residuals of the
   rigid fit and repeated postures whose positions disagree. The README's bad row 9 (a stale joint
   reading) must come out of it by itself; the study then drops the README's row 9.
2. 8-fold cross-validation with fixed folds (posture ``i`` of the 34 in fold ``i mod 8``): rigid frames
   only; + joint offsets; + link corrections (``parametric``: offsets and every joint origin's xyz and rpy);
   rigid + GP residual; rigid + diffeo-linear and rigid + diffeo (kernel widths, gamma, sigma by
   leave-one-out on each training fold). Error: ``|prediction - measurement|`` on the held-out postures.
3. The same folds with markers 1-3 fitted together (``robots.markers``: one sensor frame, three marker offsets on
   ``arm_7_link``; marker 4 repeats marker 3): the held-out error of marker 1 again, so that the rows compare
   with those of step 2, and the RMS over the three markers.

Writes ``tiago.json`` and ``tiago.md`` (stamped) to ``--out`` (default ``docs/results``) and ``tiago.png`` to
``docs/figures`` (beside the results for another ``--out``).

    python -m benchmarks.tiago                               # full run (about 8 min on 2 cores)
    python -m benchmarks.tiago --out /tmp/tiago --quick      # without rigid + diffeo (the slow one)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, TIAGO, figures_dir, write_result
from diffeocal.calibrators import (ParametricCalibrator, ParametricThenDiffeo, ParametricThenDiffeoLinear,
                                   ParametricThenGP, RigidFrames)
from diffeocal.calibrators.frames import FRAME_PARAMS, align_frames
from diffeocal.calibrators.outliers import check_measurements
from diffeocal.compare import plot_compare
from diffeocal.resources import relieve_mappings
from diffeocal.robots import load_urdf
from diffeocal.robots.markers import n_points, with_points
from diffeocal.core.errors import error_norms, summary

DATA = TIAGO
BAD_ROW = 9  # the README's stale joint reading (0-based data row)
STATS = ("mean", "median", "p95", "max")

METHODS = {
    "rigid": lambda r: RigidFrames(r),
    "rigid+offsets": lambda r: ParametricCalibrator(r, [*FRAME_PARAMS, "offsets"]),
    "parametric": lambda r: ParametricCalibrator(r),
    "rigid+gp": lambda r: ParametricThenGP(r, FRAME_PARAMS),
    "rigid+diffeo-linear": lambda r: ParametricThenDiffeoLinear(r, FRAME_PARAMS, auto=True),
    "rigid+diffeo": lambda r: ParametricThenDiffeo(r, FRAME_PARAMS, auto=True),
}
LABELS = {"rigid": "rigid frames only", "rigid+offsets": "+ joint offsets", "parametric": "+ link corrections",
          "rigid+gp": "rigid + GP residual", "rigid+diffeo-linear": "rigid + diffeo-linear (auto)",
          "rigid+diffeo": "rigid + diffeo (auto)"}


MARKER_METHODS = ("rigid", "parametric", "rigid+diffeo-linear")  # the rows refitted on three markers
N_MARKERS = 3  # distinct markers in the file (the README: marker 4 repeats marker 3)


def load(data_dir: Path = DATA, n_markers: int = 1):
    """``(robot, q: (35, 8), y: (35, 3 n_markers))``: the URDF chain (measured at ``n_markers`` points,
    :func:`diffeocal.robots.markers.with_points`) and markers ``1..n_markers``, rows in file order."""
    robot = load_urdf(data_dir / "tiago_no_hand_mod.urdf", tip="arm_7_link", base_link="base_footprint")
    table = np.genfromtxt(data_dir / "tiago_nov_30_64.csv", delimiter=",", names=True)
    cols = [f"{c}{j}" for j in range(1, n_markers + 1) for c in "xyz"]
    missing = [c for c in (*robot.joint_names, *cols) if c not in table.dtype.names]
    if missing:
        raise ValueError(f"{data_dir}: the CSV lacks columns {', '.join(missing)}")
    q = np.stack([table[j] for j in robot.joint_names], axis=1)
    y = np.stack([table[c] for c in cols], axis=1)
    return with_points(robot, n_markers), q, y


def cross_validate(make, robot, q, y, folds: np.ndarray) -> dict:
    """Held-out errors (metres) of ``make(robot)`` over the folds (of marker 1, the first three columns; with
    several markers also their RMS, ``all_markers``), and the mean fit time."""
    errors, every, seconds = np.zeros(len(q)), np.zeros(len(q)), []
    for k in np.unique(folds):
        test = folds == k
        relieve_mappings()  # fold after fold in one process (resources.relieve_mappings)
        t0 = time.perf_counter()
        est = make(robot).fit(q[~test], y[~test])
        seconds.append(time.perf_counter() - t0)
        pred = est.predict(q[test])
        errors[test] = np.linalg.norm(pred[:, :3] - y[test, :3], axis=1)
        every[test] = error_norms(pred, y[test], n_points(robot))
    out = {"test": summary(errors), "fold_means": [float(errors[folds == k].mean()) for k in np.unique(folds)],
           "errors": errors.tolist(), "fit_seconds": float(np.mean(seconds))}
    if n_points(robot) > 1:
        out["all_markers"] = summary(every)
    return out


def run(methods=tuple(METHODS), n_folds: int = 8, data_dir: Path = DATA, progress=print,
        marker_methods=MARKER_METHODS) -> dict:
    robot, q_all, y_all = load(data_dir)
    check = check_measurements(robot, q_all, y_all)
    progress(f"data check: suspect rows {check['suspects']} (leave-one-out threshold "
             f"{1e3 * check['threshold']:.1f} mm; disagreeing repeats {[p['rows'] for p in check['repeats']]})")
    keep = np.setdiff1d(np.arange(len(q_all)), [BAD_ROW])
    q, y = q_all[keep], y_all[keep]
    S, t, _ = align_frames(robot, q, y)  # the rigid least-squares solution, in closed form
    progress(f"rigid frames on all {len(q)} postures: base origin in the mocap frame {np.round(S[:3, 3], 4)} m, "
             f"marker in arm_7_link {np.round(t, 4)} m, tilt {np.degrees(np.arccos((np.trace(S[:3, :3]) - 1) / 2)):.2f}"
             " deg")
    folds = np.arange(len(q)) % n_folds
    results = {}
    for name in methods:
        progress(f"{name}: {n_folds}-fold cross-validation")
        try:
            results[name] = cross_validate(METHODS[name], robot, q, y, folds)
        except Exception as e:  # one failing method must not hide the others' results
            results[name] = {"error": f"{type(e).__name__}: {e}"}
            progress(f"{name}: failed ({results[name]['error']})")
            continue
        progress(f"{name}: mean held-out error {1e3 * results[name]['test']['mean']:.2f} mm")
    robot3, _, y3_all = load(data_dir, N_MARKERS)
    for name in marker_methods:
        key = f"{N_MARKERS} markers: {name}"
        progress(f"{key}: {n_folds}-fold cross-validation")
        try:
            results[key] = cross_validate(METHODS[name], robot3, q, y3_all[keep], folds)
        except Exception as e:
            results[key] = {"error": f"{type(e).__name__}: {e}"}
            progress(f"{key}: failed ({results[key]['error']})")
            continue
        progress(f"{key}: mean held-out error of marker 1 {1e3 * results[key]['test']['mean']:.2f} mm")
    return {"benchmark": "tiago-mocap", "marker": 1, "n_postures": int(len(q)), "n_folds": n_folds,
            "dropped_rows": [BAD_ROW],
            "folds": f"posture i (0-based, after dropping row {BAD_ROW}) in fold i mod {n_folds}",
            "data_check": {k: check[k] for k in ("suspects", "outliers", "repeats", "threshold", "scale", "loo_error")},
            "flagged_bad_row": BAD_ROW in check["suspects"],
            "rigid_frames": {"sensor_from_base": S.tolist(), "marker_in_arm_7_link": t.tolist()},
            "methods": results}


def markdown(result: dict) -> str:
    check = result["data_check"]
    out = [f"TIAGo marker 1, {result['n_postures']} postures, {result['n_folds']}-fold cross-validation "
           f"({result['folds']}). Data check flags rows {check['suspects']} "
           f"(README's bad row {result['dropped_rows'][0]}: "
           f"{'flagged' if result['flagged_bad_row'] else 'NOT flagged'}).", "",
           "| method | mean [mm] | median [mm] | p95 [mm] | max [mm] | fit [s] |", "|---|---|---|---|---|---|"]
    for name, r in result["methods"].items():
        base = name.split(": ", 1)[-1]
        label = LABELS.get(name) or f"{name.split(': ')[0]}: {LABELS.get(base, base)}"
        if "error" in r:
            out.append(f"| {label} | failed: {r['error']} | | | | |")
            continue
        out.append(f"| {label} | " + " | ".join(f"{1e3 * r['test'][s]:.2f}" for s in STATS)
                   + f" | {r['fit_seconds']:.1f} |")
    several = {n: r for n, r in result["methods"].items() if "all_markers" in r}
    if several:
        out += ["", f"Rows \"{N_MARKERS} markers\" fit markers 1-{N_MARKERS} together (one sensor frame); their "
                "columns above are marker 1's held-out error. Their RMS over the markers:", "",
                "| method | mean [mm] | median [mm] | p95 [mm] | max [mm] |", "|---|---|---|---|---|"]
        for name, r in several.items():
            out.append(f"| {name} | " + " | ".join(f"{1e3 * r['all_markers'][s]:.2f}" for s in STATS) + " |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=RESULTS, help="output directory (default docs/results)")
    ap.add_argument("--quick", action="store_true", help="leave out rigid + diffeo (the slowest method)")
    ap.add_argument("--methods", default=None, help=f"comma-separated, among {', '.join(METHODS)}")
    ap.add_argument("--folds", type=int, default=8)
    ap.add_argument("--marker-methods", default=",".join(MARKER_METHODS),
                    help=f"methods refitted on {N_MARKERS} markers, comma-separated ('' for none)")
    ap.add_argument("--data", type=Path, default=DATA, help="directory of the TIAGo files")
    args = ap.parse_args(argv)
    if args.methods:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        unknown = [m for m in methods if m not in METHODS]
        if unknown:
            ap.error(f"unknown method(s) {', '.join(unknown)}: choose among {', '.join(METHODS)}")
    else:
        methods = [m for m in METHODS if not (args.quick and m == "rigid+diffeo")]
    marker_methods = [m.strip() for m in args.marker_methods.split(",") if m.strip()]
    unknown = [m for m in marker_methods if m not in METHODS]
    if unknown:
        ap.error(f"unknown method(s) {', '.join(unknown)} in --marker-methods: choose among {', '.join(METHODS)}")
    result = run(methods, args.folds, args.data, marker_methods=marker_methods)
    print(markdown(result))
    write_result("tiago", args.out, result, markdown(result), argv=argv)
    ok = {n: r for n, r in result["methods"].items() if "error" not in r}
    if ok:
        figures = figures_dir(args.out)
        figures.mkdir(parents=True, exist_ok=True)
        plot_compare({"methods": {LABELS.get(n, n): r for n, r in ok.items()}, "n_train": "CV", "n_test": "CV"},
                     figures / "tiago.png",
                     title=f"TIAGo marker 1: {args.folds}-fold cross-validated error, {result['n_postures']} postures")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
