"""Commands that fit models or plan measurements: demo, calibrate, compare, check, plan."""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from diffeocal import methods
from diffeocal.cli._runtime import _friendly_errors, _Interrupt, console, err_console
from diffeocal.cli.common import (_check_memory, _check_model_out, _load, _load_robot, _make, _phases, _progress,
                                  _read, _require_pose_support, _robot_file, _save_model, _stats_table, _with_frames,
                                  _write_csv, _write_json, app)
from diffeocal.cli.options import (CONTROL_POINTS_HELP, DATA_FRAME_HELP, DATA_HELP, FLOW_HELP, IGNORE_ORIENTATION_HELP,
                                   METHOD_HELP, PARAMS_HELP, ROBOT_HELP, DataFrame, Flow, Integrator, Loss, Units,
                                   _check_method_options, _columns_option, _control_points, _diffeo_options,
                                   _exclude_option, _orientation_scale, _params, _vector)
from diffeocal.io.atomic import check_outputs


@app.command(short_help="The paper's planar RR benchmark on built-in data.")
@_friendly_errors
def demo(out: Path = typer.Option(Path("demo"), "--out", help="Folder for figures, results.json and the model."),
         figures: bool = typer.Option(True, help="Write the PNG figures."),
         integrator: Integrator = typer.Option(Integrator.rk2, help="Integrator of both flows."),
         steps: int = typer.Option(5, help="Integrator steps T over theta in [0, 1].")):
    """Reproduce the paper's benchmark: planar RR arm, 16x16 grid, 3000 random test configurations."""
    from diffeocal.demo import run_demo

    check_outputs({}, folders={"--out": out})
    console.print("[bold]diffeocal demo[/]: the paper's RR benchmark (docs/method.md section 9), fitting "
                  "256 grid measurements")
    t0 = time.perf_counter()
    res = run_demo(out, progress=_progress(t0), figures=figures, integrator=integrator.value, steps=steps)
    m = res["methods"]
    console.print(_stats_table("Held-out error, 3000 random configurations",
                               {"nominal": m["nominal"]["test"], "calibrated (diffeo)": m["diffeo"]["test"]}))
    console.print(_stats_table("Training error, 16x16 grid",
                               {"nominal": m["nominal"]["train"], "calibrated (diffeo)": m["diffeo"]["train"]}))
    d, dm = res["diagnostics"], m["diffeo"]
    t = Table(title="Fit and diffeomorphism diagnostics")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    for k, v in [
        ("solver", d["solver_message"]),
        ("fit time incl. compilation [s]", f"{dm['fit_seconds']:.2f}"),
        ("Newton steps", str(dm["iterations"])),
        ("query, 3000 configurations [s]", f"{dm['query_batch_seconds']:.4f}"),
        ("query, one configuration [ms]", f"{1e3 * dm['query_single_seconds']:.3f}"),
        ("min det Dchi (test set)", f"{d['min_det_dchi']:.4f}"),
        ("min det Dpsi (test set)", f"{d['min_det_dpsi']:.4f}"),
        ("max |chi^-1(chi(x)) - x| [rad]", f"{d['inverse_error_chi']:.2e}"),
        ("max |psi^-1(psi(y)) - y| [m]", f"{d['inverse_error_psi']:.2e}"),
        ("error reduction (mean test)", f"{m['nominal']['test']['mean'] / dm['test']['mean']:.3g}x"),
    ]:
        t.add_row(escape(k), escape(v))  # "[s]" would be read as console markup
    console.print(t)
    console.print(f"machine: {res['machine']}", highlight=False)
    console.print(f"wrote {out / 'results.json'}, {out / 'rr-paper.dcal'} and {len(res.get('figures', []))} figures",
                  highlight=False)


@app.command(short_help="Fit a calibrated model to measurements and save it.")
@_friendly_errors
def calibrate(
    robot: str = typer.Option(..., help=ROBOT_HELP),
    data: Path = typer.Option(..., help="Training " + DATA_HELP),
    out: Path = typer.Option(..., help="Model file to write (.dcal)."),
    method: str = typer.Option("auto", help="auto (diffeo or parametric+diffeo, chosen on the training data) | "
                               + METHOD_HELP),
    params: Optional[str] = typer.Option(None, help=PARAMS_HELP),
    gravity: Optional[str] = typer.Option(None, help="With --params ...,compliance (or auto, which then tries the "
                                          "elastic stage): gravity in the robot's base frame, gx,gy,gz in m/s^2 "
                                          "(default 0,0,-9.81; a tilted base tilts it)."),
    payload: Optional[str] = typer.Option(None, help="With --params ...,compliance (or auto, which then tries the "
                                          "elastic stage): the payload's mass (kg) and centre of mass in the flange "
                                          "frame (m), m,cx,cy,cz."),
    columns: Optional[str] = _columns_option(),
    degrees: bool = typer.Option(False, help="Joint angles in the CSV are in degrees."),
    units: Units = typer.Option(Units.m, help="Length unit of the CSV positions (prismatic joints are metres)."),
    ignore_orientation: bool = typer.Option(False, "--ignore-orientation", help=IGNORE_ORIENTATION_HELP),
    orientation_scale: Optional[float] = typer.Option(None, help="Full poses: metres per radian, the weight of "
                                                      "orientation errors against position errors (default: the "
                                                      "method's, 0.1 m/rad: 1 deg counts like 1.7 mm)."),
    exclude: Optional[str] = _exclude_option(),
    auto: Optional[bool] = typer.Option(None, "--auto/--no-auto", help="Choose kernel widths, gamma and sigma "
                                        "by leave-one-out (default, unless any of them is given)."),
    joint_width: Optional[str] = typer.Option(None, help="Joint kernel concentration b, one value or one per joint "
                                              "(paper: 1.0186)."),
    task_width: Optional[float] = typer.Option(None, help="Task kernel width a in exp(-|y-y'|^2/a), m^2 "
                                               "(paper: 1.027)."),
    gamma: Optional[float] = typer.Option(None, help="Weight of the joint-space kernel (paper: 8)."),
    sigma: Optional[float] = typer.Option(None, help="Data-term scale, metres: solves k1 + sigma^2 P = y (1e-5 "
                                          "without --auto)."),
    integrator: Optional[Integrator] = typer.Option(None, help="Integrator of both flows (default rk2)."),
    steps: Optional[int] = typer.Option(None, help="Integrator steps T (default 5)."),
    max_iter: Optional[int] = typer.Option(None, help="Newton step limit (default 20)."),
    flow: Optional[Flow] = typer.Option(None, help=FLOW_HELP + " Default: stationary."),
    loss: Optional[Loss] = typer.Option(None, help="Data term of the diffeomorphic fit: squared, huber, cauchy, or "
                                        "auto (squared unless leave-one-out flags outliers, then cauchy where "
                                        "it predicts the other measurements no worse; the default with --auto, "
                                        "squared otherwise)."),
    noise: Optional[float] = typer.Option(None, help="Known sensor noise per coordinate (m): the scale of the "
                                          "robust loss and of the outlier flags (default: estimated)."),
    frame: DataFrame = typer.Option(DataFrame.auto, help=DATA_FRAME_HELP),
    uncertainty_map: Optional[Path] = typer.Option(None, "--uncertainty-map", help="Also write a PNG of the "
                                                   "predicted position error (posterior std) over the workspace: "
                                                   "2000 postures uniform in the measured joint ranges widened by "
                                                   "a quarter of each range, the measurements marked."),
    control_points: Optional[int] = typer.Option(None, "--control-points", help=CONTROL_POINTS_HELP),
):
    """Fit a calibrated model (default: k1 = psi o k0 o chi) to measurements and save it."""
    check_outputs({"--out": out, "--uncertainty-map": uncertainty_map}, inputs=(data, _robot_file(robot)))
    _check_model_out(out)
    method = methods.get(method).name
    if method == "nominal":
        raise ValueError("method nominal fits nothing and saves no model; choose a calibration method (`diffeocal "
                         "evaluate` and `compare` report the nominal model's error beside a calibrated one)")
    _check_method_options(method, {"--auto/--no-auto": auto, "--joint-width": joint_width, "--task-width": task_width,
                                   "--gamma": gamma, "--sigma": sigma, "--loss": loss, "--noise": noise,
                                   "--integrator": integrator, "--steps": steps, "--max-iter": max_iter,
                                   "--flow": flow, "--control-points": control_points})
    if control_points is not None and control_points < 1:
        _control_points(control_points, 1)  # before the data is read: the message names the option
    k0 = _load_robot(robot, columns)
    sel = _params(params, method)
    meas = _read(data, k0, columns=columns, degrees=degrees, units=units.value, ignore_orientation=ignore_orientation,
                 min_rows=max(3, k0.n_joints + 1), check_duplicates=True, exclude=exclude)
    from diffeocal.calibrators.frames import other_frame_evidence

    n, coords = meas.q.shape[0], 6 if meas.pose else meas.y.shape[1]
    method, note = methods.for_size(method, n)
    if note:
        console.print(f"  {note}", highlight=False)
    method = _with_frames(method, frame.value, lambda: other_frame_evidence(k0, meas.q, meas.y), sel)
    control_points = _control_points(control_points, n)
    if method in methods.WITH_CONTROL_POINTS and control_points is None:
        # The library's "auto": dense up to DENSE_LIMIT, the default count above (docs/results/scale.md).
        control_points = methods.control_point_count("auto", n, k0.n_joints, coords)
        if control_points is not None:
            how = (f"{loss.value} weights on every measurement's leave-one-out residual"
                   if loss is not None and loss.value in ("huber", "cauchy") else
                   "squared loss with the measurements that leave-one-out flags left out")
            console.print(f"  {n} {'poses' if meas.pose else 'measurements'}, more than {methods.DENSE_LIMIT}: the "
                          f"linearized model on {control_points} control points, {how} (--control-points sets the "
                          "number)", highlight=False)
    _check_memory(method, meas, control_points)
    opts = _diffeo_options(joint_width, task_width, gamma, sigma, integrator, steps, max_iter, auto, flow)
    if control_points is not None:
        opts["control_points"] = control_points
    if noise is not None and not noise > 0:
        raise ValueError(f"--noise must be positive (metres), got {noise}")
    opts.update({k: v for k, v in (("loss", loss.value if loss else None), ("noise", noise)) if v is not None})
    if orientation_scale is not None and not orientation_scale > 0:
        raise ValueError(f"--orientation-scale must be positive (metres per radian), got {orientation_scale}")
    _require_pose_support(meas, method)
    if orientation_scale is not None and not meas.pose:
        raise ValueError("--orientation-scale weighs orientation errors; it needs full-pose data "
                         "(columns qw,qx,qy,qz)")
    task = {"task": "pose", **({"orientation_scale": orientation_scale} if orientation_scale is not None else {})}
    t0 = time.perf_counter()
    elastic = {k: v for k, v in (("gravity", _vector(gravity, "--gravity", 3, "gx,gy,gz in m/s^2")),
                                 ("payload", _vector(payload, "--payload", 4, "mass in kg, then cx,cy,cz in m")))
               if v is not None}
    # auto takes them without compliance in --params: they are its elastic candidate's (calibrators.auto).
    from diffeocal.calibrators.parametric import wants_elastic

    if elastic and method != "auto" and not wants_elastic(sel):
        raise ValueError("--gravity and --payload set the elastic stage: add compliance to --params "
                         "(e.g. --params default,compliance), or use --method auto, which tries it")
    cal = _make(method, k0, sel, {**opts, "callback": _progress(t0), "progress": _phases(t0)},
                task if meas.pose else None, parametric=elastic or None)
    what = "poses" if meas.pose else "measurements"
    console.print(f"calibrating {robot} ({k0.n_joints} joints) on {meas.q.shape[0]} {what} from {data} "
                  f"with method {method}", highlight=False)
    cal.fit(meas.q, meas.y)  # full poses: y is (N, 7) and every stage was built with task="pose"
    summary = cal.summary()
    notes = summary.notes(lambda idx: f"line(s) {', '.join(str(int(meas.lines[i])) for i in idx)} of "
                                f"{meas.path}", getattr(k0, "joint_names", None))
    for n in notes:
        if n.level == "info":
            console.print(f"  {n.text}", highlight=False)
    from diffeocal.robots.markers import n_points
    from diffeocal.core.errors import error_norms

    pred = cal.predict(meas.q)
    train = error_norms(pred[:, :cal.robot.dim], meas.y[:, :cal.robot.dim], n_points(cal.robot))
    rms = float(np.sqrt(np.mean(train**2)))
    console.print(f"training error: rms {rms:.3e} m, max {train.max():.3e} m; "
                  f"fit {time.perf_counter() - t0:.1f} s", highlight=False)
    if (n := summary.interpolation_note(rms)) is not None:
        console.print(f"  {n.text}", highlight=False)
    if (n := summary.misfit_note(rms, cal.robot)) is not None:
        notes.append(n)  # (printed with the other warnings, below)
    if meas.pose and pred.shape[1] == 7:
        from diffeocal.core.so3 import np_rotation_errors_deg

        ang = np_rotation_errors_deg(pred[:, 3:], meas.y[:, 3:])
        console.print(f"training orientation error: rms {np.sqrt(np.mean(ang**2)):.3e} deg, max {ang.max():.3e} deg",
                      highlight=False)
    for n in notes:
        if n.level != "info":
            colour = "yellow"
            err_console.print(f"[{colour}]{n.level}:[/] {escape(n.text)}", highlight=False, soft_wrap=True)
    _save_model(cal, out)
    console.print(f"wrote {out}", highlight=False)
    if uncertainty_map is not None:
        _write_uncertainty_map(cal, meas, uncertainty_map)


def _write_uncertainty_map(cal, meas, path: Path) -> None:
    """``calibrate --uncertainty-map``: the predicted position std at 2000 seeded postures, uniform in the
    measured joint ranges widened by a quarter of each range on both sides (revolute joints within one turn),
    so that the figure shows the measured region and its edge."""
    from diffeocal.core.uncertainty import EXTRAPOLATION_FACTOR
    from diffeocal.plots import uncertainty_map

    lo, hi = meas.q.min(axis=0), meas.q.max(axis=0)
    pad = 0.25 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    rev = np.asarray(cal.robot.revolute, dtype=bool)
    mid = 0.5 * (lo + hi)
    half = np.where(rev, np.minimum(0.5 * (hi - lo), np.pi), 0.5 * (hi - lo))
    q = np.random.default_rng(0).uniform(mid - half, mid + half, size=(2000, len(lo)))
    from diffeocal.robots.markers import n_points

    y = cal.predict(q)[:, :cal.robot.dim]
    per_point = np.sqrt(n_points(cal.robot))  # several points: the RMS over them, as the errors are
    far = EXTRAPOLATION_FACTOR * cal._reference_std() / per_point
    std = cal.position_std(q) / per_point
    _Interrupt.check()
    uncertainty_map(y, std, meas.y[:, :cal.robot.dim], f"{cal.method}: predicted position std (red: "
                    f"{EXTRAPOLATION_FACTOR:g}x its 95th percentile inside the measured region)", path, far=far)
    share = float(np.mean(std > far))
    console.print(f"wrote {path} (predicted position std: median {np.median(std):.3g} m, max {std.max():.3g} m; "
                  f"{100 * share:.0f}% of the postures shown above {far:.3g} m, far outside the measured region)",
                  highlight=False)


@app.command(short_help="Score every method on the same data (or --folds).")
@_friendly_errors
def compare(
    robot: str = typer.Option(..., help="Robot, as for calibrate."),
    data: Path = typer.Option(..., help="Training CSV: q1..qn, x,y[,z]."),
    test: Optional[Path] = typer.Option(None, help="Test CSV, same columns; never used for fitting (or --folds)."),
    folds: Optional[int] = typer.Option(None, help="Instead of --test: K-fold cross-validation on --data (each "
                                        "method fitted K times, each fold predicted by the fit on the others; "
                                        "folds drawn at random, seeded)."),
    out: Path = typer.Option(Path("compare"), help="Folder for compare.json and compare.png."),
    methods_: str = typer.Option("", "--methods", help="Comma-separated subset of: nominal, auto, "
                                 + METHOD_HELP.replace(" |", ",") + " (default: "
                                 + ", ".join(methods.COMPARED_BY_DEFAULT) + ")."),
    params: Optional[str] = typer.Option(None, help="Parameters of the parametric methods' first stage (the rigid "
                                         "ones fit the rigid frames); " + PARAMS_HELP),
    columns: Optional[str] = _columns_option(),
    degrees: bool = typer.Option(False, help="Joint angles in the CSVs are in degrees."),
    units: Units = typer.Option(Units.m, help="Length unit of the CSV positions."),
    ignore_orientation: bool = typer.Option(False, "--ignore-orientation", help=IGNORE_ORIENTATION_HELP),
    orientation_scale: Optional[float] = typer.Option(None, help="Full poses: metres per radian, the weight of "
                                                      "orientation errors against position errors in every fit "
                                                      "(default 0.1)."),
    flow: Optional[Flow] = typer.Option(None, help=FLOW_HELP + " Default: stationary."),
    frame: DataFrame = typer.Option(DataFrame.auto, help=DATA_FRAME_HELP),
    workers: Optional[int] = typer.Option(None, help="Fit the methods in parallel on a local Dask cluster of this "
                                          "many worker processes (one method per task). Default: one after the "
                                          "other in this process."),
    scheduler: Optional[str] = typer.Option(None, help="Fit the methods in parallel on the Dask cluster of the "
                                            "scheduler at this address (tcp://host:8786)."),
):
    """Fit every method on the same training data and score all on the same test data (position errors,
    and orientation errors in degrees for full poses), or cross-validate them on one file (--folds)."""
    from diffeocal.compare import compare_methods, cross_validate_methods, format_table, plot_compare
    from diffeocal.stats import machine

    if (test is None) == (folds is None):
        raise ValueError("give --test (a test file) or --folds K (cross-validation on --data)")
    if test is not None and data.exists() and test.exists() and data.resolve() == test.resolve():
        err_console.print(f"[yellow]warning:[/] --test {test} is the training file: the errors below are training "
                          f"errors, not held-out ones (--folds K cross-validates on one file)", highlight=False,
                          soft_wrap=True)
    if folds is not None and folds < 2:
        raise ValueError(f"--folds must be at least 2, got {folds}")
    check_outputs({"--out (compare.json)": out / "compare.json", "--out (compare.png)": out / "compare.png"},
                   inputs=(data, test, _robot_file(robot)), folders={"--out": out})
    names = [m.strip() for m in methods_.split(",") if m.strip()] or list(methods.COMPARED_BY_DEFAULT)
    for name in names:
        methods.get(name)
    if flow is not None and not set(names) & set(methods.WITH_FLOW):
        raise ValueError(f"--flow is not used by the methods compared ({', '.join(names)}); it applies to "
                         f"{', '.join(methods.WITH_FLOW)}")
    sel = None
    if params is not None:
        staged = [n for n in names if methods.get(n).first == "parametric"]
        if not staged:
            raise ValueError(f"--params sets the parametric stage, but none of the methods compared has one; use "
                             f"some of {', '.join(methods.WITH_PARAMS)}")
        sel = _params(params, staged[0])
    k0 = _load_robot(robot, columns)
    kw = dict(columns=columns, degrees=degrees, units=units.value, ignore_orientation=ignore_orientation)
    tr = _read(data, k0, min_rows=max(3, k0.n_joints + 1), check_duplicates=True, **kw)
    te = None if test is None else _read(test, k0, quiet=True, **kw)
    if te is not None and tr.pose != te.pose:
        raise ValueError(f"{data} and {test} must both hold poses or both positions (or pass --ignore-orientation)")
    if folds is not None and folds > tr.q.shape[0] // 2:
        raise ValueError(f"--folds {folds}: {tr.q.shape[0]} measurements in {data} leave fewer than two per fold")
    flat = [n for n in names if n != "nominal" and not methods.get(n).poses] if tr.pose else []
    if flat and methods_.strip():
        cols = ",".join(tr.columns[c] for c in ("qw", "qx", "qy", "qz"))
        raise ValueError(f"{data} has orientation columns {cols}, but {', '.join(flat)} fit(s) positions only: "
                         f"leave {'it' if len(flat) == 1 else 'them'} out of --methods, or pass "
                         f"--ignore-orientation to compare on the positions alone")
    if flat:  # the default list on full poses
        console.print(f"  {', '.join(flat)} fit(s) positions only: left out on full poses", highlight=False)
        names = [n for n in names if n not in flat]
    orientation_scale = _orientation_scale(orientation_scale, tr.pose)
    from diffeocal.calibrators.frames import other_frame_evidence

    evidence = functools.cache(lambda: other_frame_evidence(k0, tr.q, tr.y))
    framed = list(dict.fromkeys(_with_frames(n, frame.value, evidence, sel, say=False) for n in names))
    if framed != names:
        moved = [n for n in names if n not in framed]
        console.print(f"  the measurements look like they are in a sensor's frame "
                      f"({evidence() or '--frame sensor'}): {', '.join(moved)} fitted with the rigid "
                      f"frames first (--frame base compares them as they are)", highlight=False)
        names = framed
    for name in names:
        _check_memory(name, tr)
    opts = dict(parametric_options={"params": sel} if sel else None,
                diffeo_options={"auto": True, "flow": (flow or Flow.stationary).value},
                progress=lambda msg: console.print(f"  {msg}", highlight=False),
                task="pose" if tr.pose else "position", orientation_scale=orientation_scale,
                scheduler=scheduler, n_workers=workers)
    if te is None:
        res = cross_validate_methods(k0, tr.q, tr.y, names, folds, **opts)
        title = f"held-out position error (m), {folds}-fold cross-validation of {tr.q.shape[0]} measurements"
    else:
        res, title = compare_methods(k0, tr.q, tr.y, te.q, te.y, names, **opts), None
    res["machine"] = machine()
    _Interrupt.check()
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / "compare.json", res)
    plot_compare(res, out / "compare.png", title=title and f"{folds}-fold cross-validation, {tr.q.shape[0]} measurements")
    console.print(format_table(res, title))
    where = f" (fits on {res['scheduler']})" if "scheduler" in res else ""
    console.print(f"machine: {res['machine']}{where}\nwrote {out / 'compare.json'} and {out / 'compare.png'}",
                  highlight=False)


@app.command(short_help="List suspicious measurements before calibrating.")
@_friendly_errors
def check(
    robot: str = typer.Option(..., help=ROBOT_HELP),
    data: Path = typer.Option(..., help=DATA_HELP + " Positions, or full poses where the CSV has qw,qx,qy,qz."),
    params: Optional[str] = typer.Option(None, help="Parameters of the least-squares fit the check uses (default: "
                                         "base,tool, the rigid frames, for spatial robots, with the measured "
                                         "frame's orientation for poses; the parametric default for planar ones). "
                                         + PARAMS_HELP.split(", comma-separated ")[1]),
    columns: Optional[str] = _columns_option(),
    degrees: bool = typer.Option(False, help="Joint angles in the CSV are in degrees."),
    units: Units = typer.Option(Units.m, help="Length unit of the CSV positions."),
    alpha: float = typer.Option(1e-3, help="False-alarm probability for the whole file (Bonferroni over the rows)."),
    exclude: Optional[str] = _exclude_option(),
    repeat_tol: float = typer.Option(1e-3, help="Postures closer than this in every joint (rad or m) are repeats."),
    ignore_orientation: bool = typer.Option(False, "--ignore-orientation", help=IGNORE_ORIENTATION_HELP),
    orientation_scale: Optional[float] = typer.Option(None, help="Full poses: metres per radian, the weight of "
                                                      "orientation residuals against position residuals (default "
                                                      "0.1). The threshold assumes one noise scale for all six: set it "
                                                      "near the sensor's position noise over its orientation noise."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the findings as JSON."),
):
    """List suspicious measurements (row numbers) before calibrating.

    Flags leave-one-out residuals of a rigid (or parametric) least-squares fit that Gaussian noise does not
    explain, and repeated postures whose measurements disagree (a stale joint reading, a swapped marker).
    With full poses, position and orientation residuals are judged together."""
    from diffeocal.calibrators.frames import rigid_params
    from diffeocal.calibrators.outliers import check_measurements
    from diffeocal.calibrators.parametric import parameterization
    from diffeocal.core.cbd import is_spatial
    check_outputs({"--json": json_out}, inputs=(data, _robot_file(robot)))
    if not (0 < alpha < 1):
        raise ValueError(f"--alpha must be in (0, 1), got {alpha}")
    if not repeat_tol >= 0:
        raise ValueError(f"--repeat-tol must be at least 0 (rad or m), got {repeat_tol}")
    k0 = _load_robot(robot, columns)
    meas = _read(data, k0, columns=columns, degrees=degrees, units=units.value, ignore_orientation=ignore_orientation,
                 min_rows=max(3, k0.n_joints + 1), exclude=exclude)
    pose = bool(meas.pose)
    orientation_scale = _orientation_scale(orientation_scale, pose)
    if params is not None:
        sel = [p.strip() for p in params.split(",") if p.strip()]
    elif is_spatial(k0):
        sel = rigid_params(k0, "pose" if pose else "position")
    else:
        sel = list(parameterization(k0).default)
    n = meas.q.shape[0]
    what = "poses" if pose else "measurements"
    console.print(f"checking {n} {what} of {data} on {robot} ({k0.n_joints} joints): least-squares fit of "
                  f"{', '.join(sel)}", highlight=False)
    rep = check_measurements(k0, meas.q, meas.y, params=sel, alpha=alpha, q_tol=repeat_tol,
                             task="pose" if pose else "position", orientation_scale=orientation_scale)
    loo = [np.inf if v is None else float(v) for v in rep["loo_error"]]
    thr = rep["threshold"]
    mm = lambda v: "inf" if v is None or not np.isfinite(v) else f"{1e3 * v:.2f}"  # noqa: E731
    deg = lambda v: "inf" if v is None or not np.isfinite(v) else f"{np.degrees(v):.3f}"  # noqa: E731
    if thr is not None:
        unit = f"mm (poses: position and {orientation_scale:g} m/rad times orientation)" if pose else "mm"
        console.print(f"  leave-one-out threshold {1e3 * thr:.2f} {unit} (robust noise scale {1e3 * rep['scale']:.2f} "
                      f"mm per coordinate, alpha {alpha:g}); median leave-one-out error "
                      f"{mm(float(np.median(loo)))} mm", highlight=False)
        from diffeocal.calibrators.summary import misfit

        if (text := misfit(float(np.median(loo)), k0, "the median leave-one-out error")) is not None:
            err_console.print(f"[yellow]warning:[/] {escape(text)}", highlight=False, soft_wrap=True)
        if params is None and is_spatial(k0):
            console.print(f"  (the rigid frames leave the robot's own errors in that scale, so an error under "
                          f"{1e3 * thr:.2f} mm passes unseen; --params default fits the geometry too and sees "
                          f"smaller ones)", highlight=False)
    reasons: dict[int, list[str]] = {i: [] for i in rep["suspects"]}
    for i in rep["outliers"]:
        parts = f" ({mm(rep['loo_position'][i])} mm, {deg(rep['loo_orientation'][i])} deg)" if pose else ""
        reasons.setdefault(i, []).append(f"leave-one-out residual {mm(loo[i])} mm{parts} > {mm(thr)} mm")
    from diffeocal.cli.options import _lines
    from diffeocal.io.data import exclude_flag, repeated_configurations

    same = repeated_configurations(meas.q, k0.revolute)
    if same:
        later = [int(meas.lines[i]) for g in same for i in g[1:]]
        console.print(f"  {sum(map(len, same))} measurements repeat {len(same)} joint configuration(s): "
                      f"{'; '.join('lines ' + ', '.join(str(int(meas.lines[i])) for i in g) for g in same)} "
                      f"(calibrate refuses them: average them, or {exclude_flag(later, _lines(exclude))}; those "
                      f"whose measurements disagree are listed below)", highlight=False)
    for pair in rep["repeats"]:
        a, b = pair["rows"]
        apart = (f"{1e3 * pair['dp']:.1f} mm and {np.degrees(pair['angle']):.2f} deg apart" if pose
                 else f"{1e3 * pair['dy']:.1f} mm apart")
        for i, j in ((a, b), (b, a)):
            if i in reasons:
                reasons[i].append(f"same posture as line {int(meas.lines[j])} (max |dq| {pair['dq']:.1e}) "
                                  f"but {apart}")
    found = [{"line": int(meas.lines[i]), "row": int(meas.rows[i]), "index": int(i),
              "loo_error": loo[i] if np.isfinite(loo[i]) else None,
              **({"loo_position": rep["loo_position"][i], "loo_orientation": rep["loo_orientation"][i]}
                 if pose else {}),
              "reasons": reasons[i]} for i in sorted(reasons)]
    if found:
        t = Table(title=f"{len(found)} suspicious measurement(s) of {n}")
        cols = [("line", "right"), ("row", "right"), (escape("LOO error [mm]"), "right")]
        if pose:
            cols += [(escape("position [mm]"), "right"), (escape("orientation [deg]"), "right")]
        for c, j in cols + [("why", "left")]:
            t.add_column(c, justify=j)
        for f in found:
            extra = [mm(f["loo_position"]), deg(f["loo_orientation"])] if pose else []
            t.add_row(str(f["line"]), str(f["row"]), mm(loo[f["index"]]), *extra, "; ".join(f["reasons"]))
        console.print(t)
        console.print("  line: the file's line number (the header is line 1); row: 0-based data row. Check these "
                      "measurements, then fix them or leave them out (calibrate --exclude "
                      f"{','.join(str(f['line']) for f in found)}).", highlight=False)
    else:
        console.print(f"[green]no suspicious measurement[/] among {n}", highlight=False)
    if json_out:
        _write_json(json_out, {
            "data": str(data), "robot": robot, "n": n, "params": sel, "alpha": alpha, "unit": "m",
            "task": "pose" if pose else "position", "orientation_scale": orientation_scale if pose else None,
            "threshold": thr, "scale": rep["scale"], "suspects": found,
            "repeats": [{"lines": [int(meas.lines[k]) for k in p["rows"]],
                         "rows": [int(meas.rows[k]) for k in p["rows"]],
                         **{k: p[k] for k in ("dq", "dy", "dp", "angle") if k in p}} for p in rep["repeats"]],
            "loo_error": rep["loo_error"], "lines": [int(v) for v in meas.lines],
            **({"loo_position": rep["loo_position"], "loo_orientation": rep["loo_orientation"]} if pose else {})})


def _parse_limits(text: str, n: int, revolute, degrees: bool = False) -> list[tuple[float, float]]:
    """``--limits lo:hi,lo:hi,...`` (one pair per joint, radians or metres) as pairs; with ``degrees`` the
    revolute joints' are given in degrees and returned in radians. A revolute bound beyond two turns in radians is
    an error that names --degrees (60:90 planned postures near 75 rad, without a word)."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if len(parts) != n:
        raise ValueError(f"--limits needs lo:hi for each of the {n} joints, got {len(parts)}: {text!r}")
    out = []
    for i, p in enumerate(parts):
        try:
            lo, hi = (float(v) for v in p.split(":"))
        except ValueError:
            raise ValueError(f"--limits: joint {i + 1} must be lo:hi (two numbers), got {p!r}") from None
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ValueError(f"--limits: joint {i + 1} needs finite lo < hi, got {p!r}")
        if revolute[i] and degrees:
            lo, hi = np.deg2rad(lo), np.deg2rad(hi)
        elif revolute[i] and max(abs(lo), abs(hi)) > 4 * np.pi:
            raise ValueError(f"--limits: joint {i + 1} is revolute and {p!r} reaches "
                             f"{max(abs(lo), abs(hi)) / (2 * np.pi):.3g} turns in radians: if these are degrees, "
                             f"add --degrees")
        out.append((lo, hi))
    return out


@app.command(short_help="Plan the postures to measure, best first.")
@_friendly_errors
def plan(robot: str = typer.Option(..., help=ROBOT_HELP),
         n: int = typer.Option(..., "--n", help="Postures to plan."),
         out: Path = typer.Option(..., help="CSV to write: q1..qn (or the joint columns of --candidates), in the "
                                  "order to measure them; every prefix is itself a plan."),
         candidates: Optional[Path] = typer.Option(None, help="CSV of feasible postures (collision-free, in the "
                                                   "tracker's sight) to choose from; nothing else is proposed."),
         samples: int = typer.Option(20000, help="Without --candidates: postures drawn uniformly within the joint "
                                     "limits."),
         limits: Optional[str] = typer.Option(None, help="Joint limits lo:hi,... (radians or metres, degrees with "
                                              "--degrees; default: the URDF's, else one turn for revolute joints)."),
         existing: Optional[Path] = typer.Option(None, help="CSV of postures measured already (q1..qn)."),
         model: Optional[Path] = typer.Option(None, help="A prior model (.dcal) whose kernels to plan with (default: "
                                              "kernels at the robot's scale)."),
         poses: bool = typer.Option(False, "--poses", help="Plan for full-pose measurements (spatial robots)."),
         columns: Optional[str] = _columns_option(),
         degrees: bool = typer.Option(False, help="Joint angles of the CSVs (in and out) in degrees."),
         seed: int = typer.Option(0, help="Seed of the sampled candidates."),
         criterion: str = typer.Option("variance", help="variance: greedy reduction of the posterior variance "
                                       "integrated over the candidates (the default); entropy: greedy maximum "
                                       "entropy (faster, favours outstretched postures).")):
    """Plan the postures to measure: greedy reduction of the calibrated model's integrated posterior variance
    (the kernel stage with the parametric stage's parameters, docs/method.md section 15)."""
    from diffeocal.io.data import joint_columns
    from diffeocal.planning import plan as make_plan
    check_outputs({"--out": out}, inputs=(candidates, existing, model, _robot_file(robot)))
    if candidates is not None and limits is not None:
        raise ValueError("--limits bounds the sampled candidates; with --candidates give feasible postures only")
    k0 = _load_robot(robot, columns)
    cal = _load(model) if model is not None else None
    names = list(joint_columns(k0.n_joints))
    C = None
    if candidates is not None:
        cm = _read(candidates, k0, columns=columns, degrees=degrees, positions="ignore", reach=None)
        C = cm.q
        names = [cm.columns.get(c, c) for c in names]
    E = None
    if existing is not None:
        E = _read(existing, k0, columns=columns, degrees=degrees, positions="ignore", reach=None).q
    t0 = time.perf_counter()
    res = make_plan(k0, n, candidates=C, samples=samples,
                    limits=_parse_limits(limits, k0.n_joints, k0.revolute, degrees) if limits else None,
                    existing=E, model=cal,
                    task="pose" if poses else "position", seed=seed, criterion=criterion, progress=_phases(t0))
    q = res.q.copy()
    if degrees:
        rev = np.asarray(k0.revolute, dtype=bool)
        q[:, rev] = np.rad2deg(q[:, rev])
    _write_csv(out, {c: q[:, i] for i, c in enumerate(names)})
    what = "the parametric stage's parameters and the kernel stage" if res.parametric else "the kernel stage"
    console.print(f"planned {n} postures for {what} in {res.seconds:.1f} s; mean posterior variance over the "
                  f"candidates {res.variance[-1]:.3g} of the kernel stage's prior"
                  f"{' (more postures would identify every parameter)' if res.variance[-1] > 1 else ''}; wrote {out}",
                  highlight=False)
    if model is None and n >= 50:
        # (benchmarks/planning.py: two rounds lower the held-out error from N = 50 on, not at 25)
        console.print(f"  these postures are planned with kernels at the robot's scale; where the cell allows, "
                      f"measure the first {(n + 1) // 2}, calibrate, and plan the rest with --existing (those "
                      f"measured) and --model (that calibration): its kernels plan better", highlight=False)
