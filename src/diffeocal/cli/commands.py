"""The commands: each parses its options, calls the library, and renders what it returns."""

from __future__ import annotations

import functools
import json
import os
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from diffeocal import methods
from diffeocal.cli._runtime import _friendly_errors, _Interrupt, _Options, console, err_console
from diffeocal.cli.options import (DATA_FRAME_HELP, DATA_HELP, FLOW_HELP, IGNORE_ORIENTATION_HELP, METHOD_HELP,
                                   PARAMS_HELP, ROBOT_HELP, DataFrame, ExportFormat, Flow, Frame, Integrator, Loss,
                                   Output, Units,
                                   _check_method_options, _columns_option, _diffeo_options, _exclude_option, _lines,
                                   _orientation_scale, _params, _vector)
from diffeocal.cli.options import CONTROL_POINTS_HELP, _control_points
from diffeocal.io.atomic import check_outputs


app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Robot kinematic calibration by diffeomorphisms: k1 = psi o k0 o chi.")


def _robot_file(robot: str) -> Path | None:
    """The file behind a ``--robot`` value (``arm.urdf#tip`` names arm.urdf), or None for a built-in name."""
    path = Path(robot.split("#", 1)[0])
    return path if path.exists() else None


def _load_robot(robot: str, columns: Optional[str]):
    """The ``--robot`` model, measured at the points that ``--columns`` names (``p1=..;p2=..``: several markers on
    the last link, :mod:`diffeocal.robots.markers`)."""
    from diffeocal.io.data import mapped_points
    from diffeocal.robots import load_robot
    from diffeocal.robots.markers import with_points

    return with_points(load_robot(robot), mapped_points(columns))


def _one_point(cal, command: str) -> None:
    """Refuse ``command`` (joint targets, robot files) for a model of several measured points per posture."""
    from diffeocal.robots.markers import n_points

    k = n_points(cal.robot)
    if k > 1:
        raise ValueError(f"{command} needs a model of one measured point; this {cal.method} model predicts {k} "
                         f"points per posture (markers on the last link), which no single joint target or robot file "
                         f"holds. Calibrate on one point (--columns ...;p=X,Y,Z) for {command}")


def _check_memory(method: str, meas, control_points=None) -> None:
    """Refuse, before anything is built, a fit whose dense kernel matrices exceed the machine's memory, and
    say what it will need when that is a good part of it. A diffeo-linear fit on control points (``--control-points``)
    is refused here too; its estimate is the fit's first progress line."""
    from diffeocal.resources import check_fit_memory, kernel_stage

    coords = 6 if meas.pose else meas.y.shape[1]
    if method in methods.WITH_CONTROL_POINTS:
        count = methods.control_point_count("dense" if control_points is None else control_points,
                                            meas.q.shape[0], meas.q.shape[1], coords)
        if count is not None:
            from diffeocal.calibrators.linear import selection_count
            from diffeocal.resources import check_control_point_memory

            n = meas.q.shape[0]
            check_control_point_memory(n, coords, count, selection_count=selection_count(count, n, meas.q.shape[1], coords))
            return
    need = check_fit_memory(method, meas.q.shape[0], coords)
    if kernel_stage(method) and need > 2e9:
        console.print(f"  memory estimate for {method}: about {need / 1e9:.1f} GB", highlight=False)


def _write_json(path: Path, obj) -> None:
    from diffeocal.io.atomic import atomic_write

    _Interrupt.check()
    with atomic_write(path, "w") as f:
        f.write(json.dumps(obj, indent=2))


def _write_csv(path: Path, columns: dict) -> None:
    from diffeocal.io.data import write_csv

    _Interrupt.check()
    write_csv(path, columns)


def _save_model(cal, path: Path) -> None:
    _Interrupt.check()
    cal.save(path)


def _progress(t0: float):
    """The Newton steps of a flow fit, one line each."""
    def report(it: int, resid: float, step: float):
        _Interrupt.check()
        what = "linearized solution" if it == 0 else f"Newton step {it} (step length {step:g})"
        console.print(f"  {what:<38} max residual {resid:9.3e} m   [{time.perf_counter() - t0:6.1f} s]",
                      highlight=False)
    return report


def _phases(t0: float):
    """The phases of a fit (a leave-one-out selection, a candidate, a check) as they start, one line each."""
    def report(message: str):
        _Interrupt.check()
        console.print(f"  {message} ...   [{time.perf_counter() - t0:6.1f} s]", highlight=False)
    return report


def _stats_table(title: str, rows: dict[str, dict], unit_scale: float = 1.0, unit: str = "m") -> Table:
    t = Table(title=title)
    t.add_column("model")
    for c in ("mean", "median", "p95", "max"):
        t.add_column(escape(f"{c} [{unit}]"), justify="right")  # "[m]" would be read as console markup
    for name, s in rows.items():
        t.add_row(name, *(f"{s[c] / unit_scale:.3e}" for c in ("mean", "median", "p95", "max")))
    return t


@app.callback()
def _main_options(cache: bool = typer.Option(True, "--cache/--no-cache", help="Keep compiled programs between runs "
                                             "in ~/.cache/diffeocal/jax (or $DIFFEOCAL_CACHE_DIR; "
                                             "DIFFEOCAL_NO_CACHE=1 also turns it off).")):
    """Robot kinematic calibration by diffeomorphisms: k1 = psi o k0 o chi."""
    _Options.cache = cache


@app.command()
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
        t.add_row(k, v)
    console.print(t)
    console.print(f"machine: {res['machine']}", highlight=False)
    console.print(f"wrote {out / 'results.json'}, {out / 'rr-paper.dcal'} and {len(res.get('figures', []))} figures",
                  highlight=False)


def _read(path: Path, robot, *, columns, degrees=False, units="m", ignore_orientation=False, quiet=False,
          exclude=None, **kw):
    """Read a measurement CSV for ``robot`` and say which columns came from where when they were renamed."""
    from diffeocal.io.data import read_measurements

    kw.setdefault("reach", robot.reach)
    meas = read_measurements(path, robot.n_joints, robot.dim, revolute=robot.revolute, degrees=degrees, units=units,
                             columns=columns, joint_names=getattr(robot, "joint_names", None),
                             orientation="ignore" if ignore_orientation else "auto", exclude_lines=_lines(exclude),
                             **kw)
    renamed = [(c, h) for c, h in meas.columns.items() if c != h]
    if renamed and not quiet:
        joints = [(c, h) for c, h in renamed if c.startswith("q") and c[1:].isdigit()]
        other = [(c, h) for c, h in renamed if (c, h) not in joints]
        parts = []
        if joints:
            parts.append(f"{','.join(c for c, _ in joints)} <- {','.join(h for _, h in joints)}")
        if other:
            parts.append(f"{','.join(c for c, _ in other)} <- {','.join(h for _, h in other)}")
        console.print(f"  {path.name}: columns " + "; ".join(parts)
                      + (f"; ignoring {','.join(meas.ignored)}" if meas.ignored else ""), highlight=False)
    if exclude and not quiet:
        console.print(f"  {path.name}: left out line(s) {exclude}", highlight=False)
    return meas


def _make(method: str, robot, params, diffeo_options: dict, task_options: dict | None = None,
          parametric: dict | None = None):
    """The estimator, from the one registry (:func:`diffeocal.calibrators.build`). ``task_options``
    (``task="pose"``, ``orientation_scale``) go to every stage of a full-pose fit; ``parametric`` to the geometric
    stage (the elastic stage's gravity and payload)."""
    from diffeocal.calibrators import build

    return build(method, robot, params=params, diffeo=diffeo_options, task=task_options, parametric=parametric)


def _require_pose_support(meas, method: str):
    if meas.y is not None and meas.pose and not methods.get(method).poses:
        cols = ",".join(meas.columns[c] for c in ("qw", "qx", "qy", "qz"))
        raise ValueError(f"full-pose calibration needs a method that supports orientations: {meas.path} has "
                         f"orientation columns {cols}, but method {method!r} fits positions only. Pass "
                         f"--ignore-orientation to calibrate on the positions alone")


def _sensor_frame(cal, frame: str, option: str = "--frame"):
    """``S`` (4x4) when ``frame`` is base and the model has a sensor stage; None for the sensor frame."""
    if frame == "sensor":
        return None
    if not cal.has_sensor_frame:
        raise ValueError(f"{option} base needs a model with a rigid sensor-to-base stage (method rigid, or parametric "
                         f"and its hybrids with the base parameters); this {cal.method} model predicts in the frame "
                         f"of its training data only")
    return np.asarray(cal.sensor_from_base_, dtype=float)


def _with_frames(method: str, frame: str, evidence, params, say: bool = True) -> str:
    """:func:`diffeocal.methods.with_frames`, its note and warning printed (``say``)."""
    choice = methods.with_frames(method, frame, evidence, params)
    if say and choice.note:
        console.print(f"  {choice.note}", highlight=False)
    if say and choice.warning:
        err_console.print(f"[yellow]warning:[/] {choice.warning}", highlight=False, soft_wrap=True)
    return choice.method


@app.command()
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
                                        "auto (squared unless leave-one-out flags outliers, then cauchy; the "
                                        "default with --auto, squared otherwise)."),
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
    method = methods.get(method).name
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
            console.print(f"  {n} {'poses' if meas.pose else 'measurements'}, more than {methods.DENSE_LIMIT}: the "
                          f"linearized model on {control_points} control points, squared loss with the "
                          f"measurements that leave-one-out flags left out (--control-points sets the number)",
                          highlight=False)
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
    notes = cal.summary().notes(lambda idx: f"line(s) {', '.join(str(int(meas.lines[i])) for i in idx)} of "
                                f"{meas.path}", getattr(k0, "joint_names", None))
    for n in notes:
        if n.level == "info":
            console.print(f"  {n.text}", highlight=False)
    from diffeocal.robots.markers import n_points
    from diffeocal.stats import error_norms

    pred = cal.predict(meas.q)
    train = error_norms(pred[:, :cal.robot.dim], meas.y[:, :cal.robot.dim], n_points(cal.robot))
    console.print(f"training error: rms {np.sqrt(np.mean(train**2)):.3e} m, max {train.max():.3e} m; "
                  f"fit {time.perf_counter() - t0:.1f} s", highlight=False)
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


@app.command()
@_friendly_errors
def compare(
    robot: str = typer.Option(..., help="Robot, as for calibrate."),
    data: Path = typer.Option(..., help="Training CSV: q1..qn, x,y[,z]."),
    test: Path = typer.Option(..., help="Test CSV, same columns; never used for fitting."),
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
):
    """Fit every method on the same training data and score all on the same test data (position errors,
    and orientation errors in degrees for full poses)."""
    from diffeocal.compare import compare_methods, format_table, plot_compare
    from diffeocal.stats import machine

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
    te = _read(test, k0, quiet=True, **kw)
    if tr.pose != te.pose:
        raise ValueError(f"{data} and {test} must both hold poses or both positions (or pass --ignore-orientation)")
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
    res = compare_methods(k0, tr.q, tr.y, te.q, te.y, names, parametric_options={"params": sel} if sel else None,
                          diffeo_options={"auto": True, "flow": (flow or Flow.stationary).value},
                          progress=lambda msg: console.print(f"  {msg}", highlight=False),
                          task="pose" if tr.pose else "position", orientation_scale=orientation_scale)
    res["machine"] = machine()
    _Interrupt.check()
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / "compare.json", res)
    plot_compare(res, out / "compare.png")
    console.print(format_table(res))
    console.print(f"machine: {res['machine']}\nwrote {out / 'compare.json'} and {out / 'compare.png'}",
                  highlight=False)


@app.command()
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
    reasons: dict[int, list[str]] = {i: [] for i in rep["suspects"]}
    for i in rep["outliers"]:
        parts = f" ({mm(rep['loo_position'][i])} mm, {deg(rep['loo_orientation'][i])} deg)" if pose else ""
        reasons.setdefault(i, []).append(f"leave-one-out residual {mm(loo[i])} mm{parts} > {mm(thr)} mm")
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


def _load(model: Path):
    from diffeocal.calibrators import load_model

    return load_model(model)


def _std_columns(cal, q, frame: str, scale: float) -> dict:
    """``predict --std``'s columns: the model's posterior std per axis (length unit ``1 / scale`` m), their RMS
    length, and for poses the rotation's per axis in degrees (docs/method.md section 15)."""
    from diffeocal.io.data import measurement_columns

    s = cal.predict_std_in(q, frame)
    d = cal.robot.dim
    names = "xyz"[:d] if d <= 3 else measurement_columns(d)  # several points: std_x1 .. std_zP
    cols = {f"std_{c}": s[:, i] * scale for i, c in enumerate(names)}
    # the RMS length (over the points, for several: as the errors are)
    cols["std_pos"] = np.sqrt(np.sum(s[:, :d] ** 2, axis=1) / max(1, d // 3 if d > 3 else 1)) * scale
    if cal.task == "pose":  # not width 6: two markers are 6 columns too
        cols.update({f"std_r{c}": np.degrees(s[:, 3 + i]) for i, c in enumerate("xyz")})
    return cols


def _warn_extrapolation(cal, meas) -> None:
    """Warn about postures whose predicted position std is more than ``EXTRAPOLATION_FACTOR`` times the
    model's inside the measured region (the 95th percentile of its measurements' leave-one-out stds)."""
    from diffeocal.core.uncertainty import EXTRAPOLATION_FACTOR

    from diffeocal.robots.markers import n_points

    ratio = cal.extrapolation_ratio(meas.q)
    far = np.flatnonzero(ratio > EXTRAPOLATION_FACTOR)
    if far.size:
        shown = ", ".join(str(int(meas.lines[i])) for i in far[:10]) + (f" and {far.size - 10} more" if far.size > 10
                                                                        else "")
        err_console.print(f"[yellow]warning:[/] {far.size} of {len(ratio)} posture(s) are far outside the measured "
                          f"region (predicted position std up to {ratio[far].max():.3g}x, more than "
                          f"{EXTRAPOLATION_FACTOR:g}x the model's inside it, "
                          f"{cal._reference_std() / np.sqrt(n_points(cal.robot)):.3g} m at its 95th percentile): line(s) "
                          f"{shown}; the calibration is not to be trusted there", highlight=False, soft_wrap=True)


def _parse_limits(text: str, n: int) -> list[tuple[float, float]]:
    """``--limits lo:hi,lo:hi,...`` (one pair per joint, radians or metres) as pairs."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if len(parts) != n:
        raise ValueError(f"--limits needs lo:hi for each of the {n} joints, got {len(parts)}: {text!r}")
    out = []
    for i, p in enumerate(parts):
        try:
            lo, hi = (float(v) for v in p.split(":"))
        except ValueError:
            raise ValueError(f"--limits: joint {i + 1} must be lo:hi (two numbers), got {p!r}") from None
        out.append((lo, hi))
    return out


@app.command()
@_friendly_errors
def plan(robot: str = typer.Option(..., help=ROBOT_HELP),
         n: int = typer.Option(..., "--n", help="Postures to plan."),
         out: Path = typer.Option(..., help="CSV to write: q1..qn (or the joint columns of --candidates), in the "
                                  "order to measure them; every prefix is itself a plan."),
         candidates: Optional[Path] = typer.Option(None, help="CSV of feasible postures (collision-free, in the "
                                                   "tracker's sight) to choose from; nothing else is proposed."),
         samples: int = typer.Option(20000, help="Without --candidates: postures drawn uniformly within the joint "
                                     "limits."),
         limits: Optional[str] = typer.Option(None, help="Joint limits lo:hi,... (radians or metres; default: the "
                                              "URDF's, else one turn for revolute joints)."),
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
                    limits=_parse_limits(limits, k0.n_joints) if limits else None, existing=E, model=cal,
                    task="pose" if poses else "position", seed=seed, criterion=criterion, progress=_phases(t0))
    q = res.q.copy()
    if degrees:
        rev = np.asarray(k0.revolute, dtype=bool)
        q[:, rev] = np.rad2deg(q[:, rev])
    _write_csv(out, {c: q[:, i] for i, c in enumerate(names)})
    what = "the parametric stage's parameters and the kernel stage" if res.parametric else "the kernel stage"
    console.print(f"planned {n} postures for {what} in {res.seconds:.1f} s; mean posterior variance over the "
                  f"candidates {res.variance[-1]:.3g} of the kernel stage's prior; wrote {out}", highlight=False)


@app.command()
@_friendly_errors
def predict(model: Path = typer.Option(..., help="Model file (.dcal)."),
            joints: Path = typer.Option(..., help="CSV with columns q1..qn (other columns are ignored)."),
            out: Path = typer.Option(..., help="CSV to write: x,y[,z] (poses: x,y,z,qw,qx,qy,qz; and Jacobian "
                                     "columns)."),
            jacobian: bool = typer.Option(False, help="Also write Dk1 entries as columns d<x>_d<qj>."),
            frame: Frame = typer.Option(Frame.sensor, help="Frame of the output: sensor (the measurements', the "
                                        "default) or base (the robot's; needs a model with a rigid sensor stage)."),
            columns: Optional[str] = _columns_option(),
            degrees: bool = typer.Option(False, help="Joint angles are in degrees (also the Jacobian's denominator)."),
            units: Units = typer.Option(Units.m, help="Length unit of the output positions."),
            std: bool = typer.Option(False, "--std", help="Also write the posterior standard deviation of the "
                                     "calibrated model per posture: std_x,std_y[,std_z] (--units), std_pos (their "
                                     "RMS length), and for poses std_rx,std_ry,std_rz (degrees); warns about "
                                     "postures far outside the measured region.")):
    """Calibrated forward kinematics k1(q) (and its Jacobian) for every row of a CSV."""
    from diffeocal.io.data import LENGTH_UNITS, joint_columns, measurement_columns

    check_outputs({"--out": out}, inputs=(model, joints))
    cal = _load(model)
    r = cal.robot
    meas = _read(joints, r, columns=columns, degrees=degrees, positions="ignore", reach=None)
    _sensor_frame(cal, frame.value)  # refuses --frame base for a model without a sensor stage
    y = np.array(cal.predict_in(meas.q, frame.value), dtype=float)
    scale = 1.0 / LENGTH_UNITS[units.value]
    y[:, :r.dim] *= scale
    cols = {c: y[:, i] for i, c in enumerate(measurement_columns(y.shape[1]))}
    if jacobian:
        # Rows: the position's derivatives and, for full poses, the angular velocity (wx, wy, wz, rad per
        # joint unit) of the "hybrid" Jacobian.
        J = cal.jacobian_in(meas.q, frame.value)
        rows = ({2: ("x", "y"), 3: ("x", "y", "z"), 6: ("x", "y", "z", "wx", "wy", "wz")}.get(J.shape[1])
                if cal.robot.dim <= 3 else measurement_columns(r.dim))  # several points: x1..zP
        if rows is None:
            raise NotImplementedError(f"a Jacobian with {J.shape[1]} rows has no CSV columns")
        J[:, :r.dim] *= scale
        J[:, :, np.asarray(r.revolute)] *= np.pi / 180 if degrees else 1.0
        for a, c in enumerate(rows):
            for j, qc in enumerate(joint_columns(r.n_joints)):
                cols[f"d{c}_d{qc}"] = J[:, a, j]
    if std:
        cols.update(_std_columns(cal, meas.q, frame.value, scale))
        _warn_extrapolation(cal, meas)
    _write_csv(out, cols)
    console.print(f"wrote {len(y)} rows to {out} ({frame.value} frame, {units.value})", highlight=False)


@app.command()
@_friendly_errors
def evaluate(model: Path = typer.Option(..., help="Model file (.dcal)."),
             data: Path = typer.Option(..., help="Test " + DATA_HELP),
             columns: Optional[str] = _columns_option(),
             degrees: bool = typer.Option(False, help="Joint angles in the CSV are in degrees."),
             units: Units = typer.Option(Units.m, help="Length unit of the CSV positions and of the table."),
             ignore_orientation: bool = typer.Option(False, "--ignore-orientation", help=IGNORE_ORIENTATION_HELP),
             exclude: Optional[str] = _exclude_option(),
             json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the statistics as JSON.")):
    """Error statistics of the nominal and the calibrated model on measurements."""
    from diffeocal.compare import evaluate_model
    from diffeocal.io.data import LENGTH_UNITS

    check_outputs({"--json": json_out}, inputs=(model, data))
    cal = _load(model)
    meas = _read(data, cal.robot, columns=columns, degrees=degrees, units=units.value,
                 ignore_orientation=ignore_orientation, exclude=exclude)
    if meas.pose and cal.task != "pose":
        raise ValueError(f"full-pose evaluation needs a model calibrated on full poses: {data} has orientation "
                         f"columns, but this {cal.method} model predicts positions only. Pass --ignore-orientation "
                         f"to evaluate the positions")
    scores = evaluate_model(cal, meas.q, meas.y)
    n = int(meas.q.shape[0])
    console.print(_stats_table(f"Position error on {n} measurements of {data}", scores["positions"],
                               LENGTH_UNITS[units.value], units.value))
    result = {"data": str(data), "n": n, "unit": "m", "methods": scores["positions"]}
    if "orientation_deg" in scores:
        console.print(_stats_table(f"Orientation error on {n} poses", scores["orientation_deg"], 1.0, "deg"))
        result["orientation_deg"] = scores["orientation_deg"]
    from diffeocal.calibrators.base import UncertaintyUnavailable
    from diffeocal.compare import uncertainty_coverage

    try:
        cov = uncertainty_coverage(cal, meas.q, meas.y)
    except UncertaintyUnavailable as e:
        console.print(f"  no uncertainty calibration: {e}", highlight=False)
    else:
        result["uncertainty"] = cov
        parts = [f"{what} {100 * cov[what]['1']:.1f}% within 1 sigma, {100 * cov[what]['2']:.1f}% within 2"
                 for what in ("position", "orientation") if what in cov]
        console.print(f"uncertainty calibration (measured errors against the predicted std with the noise "
                      f"estimate, per coordinate; Gaussian: 68.3% and 95.4%): {'; '.join(parts)}", highlight=False)
        _warn_extrapolation(cal, meas)
    if json_out:
        _write_json(json_out, result)


def _targets_in_model_frame(cal, tg, path: Path, frame: str, what: str) -> np.ndarray:
    """Targets read from ``path`` (``tg``) in the model's frame (``frame``: where they were given), after
    checking that they and the model agree on positions against full poses."""
    if tg.pose and cal.task != "pose":
        raise ValueError(f"full-pose {what} needs a model calibrated on full poses: {path} has orientation columns, "
                         f"but this {cal.method} model predicts positions only; pass --ignore-orientation to solve "
                         f"for the positions")
    if cal.task == "pose" and not tg.pose:
        raise ValueError(f"this {cal.method} model was calibrated on full poses: its {what} needs targets with "
                         f"orientation columns qw,qx,qy,qz, which {path} lacks")
    S = _sensor_frame(cal, frame)
    if S is None:
        return tg.y
    from diffeocal.core.so3 import np_apply_frame

    return np_apply_frame(S, tg.y)


@app.command()
@_friendly_errors
def ik(model: Path = typer.Option(..., help="Model file (.dcal)."),
       targets: Path = typer.Option(..., help="CSV with columns x,y (planar arms), x,y,z (spatial arms) or "
                                    "x,y,z,qw,qx,qy,qz (full poses, for a model calibrated on poses); joint columns "
                                    "are ignored; see --columns."),
       out: Path = typer.Option(..., help="CSV to write: q1..qn."),
       elbow: Optional[int] = typer.Option(None, help="Elbow branch of a 2-link planar arm: +1 (default) or -1 "
                                           "(sign of q2)."),
       frame: Frame = typer.Option(Frame.sensor, help="Frame of the targets: sensor (the measurements', the "
                                   "default) or base (the robot's; needs a model with a rigid sensor stage)."),
       tol: float = typer.Option(1e-6, help="A target counts as reached when |k1(q) - target| <= tol (metres)."),
       angle_tol: float = typer.Option(1e-4, help="Full poses: and when the orientation is within this (degrees)."),
       columns: Optional[str] = _columns_option(),
       ignore_orientation: bool = typer.Option(False, "--ignore-orientation", help="Solve for the positions only, "
                                               "even where the targets "
                                               "have orientation columns."),
       degrees: bool = typer.Option(False, help="Write joint angles in degrees."),
       units: Units = typer.Option(Units.m, help="Length unit of the targets.")):
    """Calibrated inverse kinematics: joint targets that put the real arm where you mean.

    Damped least squares on the calibrated model, started from the nominal model's solution; reports which
    targets it reached (and which it did not, by line)."""
    from diffeocal.calibrators.ik import solve_targets
    from diffeocal.io.data import joint_columns, read_measurements

    check_outputs({"--out": out}, inputs=(model, targets))
    if elbow not in (None, 1, -1):
        raise ValueError(f"--elbow must be +1 or -1, got {elbow}")
    if not (tol > 0 and angle_tol > 0):
        raise ValueError(f"--tol and --angle-tol must be positive, got {tol} and {angle_tol}")
    cal = _load(model)
    _one_point(cal, "ik")
    r = cal.robot
    tg = read_measurements(targets, 0, r.dim, units=units.value, reach=r.reach, ignore_joint_columns=True,
                           columns=columns, orientation="ignore" if ignore_orientation else "auto")
    y, pose = _targets_in_model_frame(cal, tg, targets, frame.value, "IK"), tg.pose
    sol = solve_targets(cal, y, elbow=elbow, tol=tol, angle_tol=angle_tol)
    q, err, ang, inside, reached = sol.q, sol.error, sol.angle, sol.inside, sol.reached
    qo = q.copy()
    if degrees:
        rev = np.asarray(r.revolute, dtype=bool)
        qo[:, rev] = np.rad2deg(q[:, rev])
    _write_csv(out, {c: qo[:, i] for i, c in enumerate(joint_columns(q.shape[1]))})
    crit = f"|k1(q) - target| <= {tol:g} m" + (f" and within {angle_tol:g} deg" if pose else "")
    worst = f"largest residual {err.max():.3e} m" + (f", {ang.max():.3e} deg" if pose else "")
    console.print(f"reached {int(reached.sum())} of {len(q)} targets ({crit}; {worst})", highlight=False)
    if not reached.all():
        bad = np.flatnonzero(~reached)
        shown = ", ".join(f"line {int(tg.lines[i])} ({err[i]:.3g} m" + (f", {ang[i]:.3g} deg" if pose else "")
                          + ("" if inside[i] else ", beyond a joint limit") + ")" for i in bad[:10])
        more = f" and {bad.size - 10} more" if bad.size > 10 else ""
        err_console.print(f"[yellow]warning:[/] {bad.size} target(s) not reached: {shown}{more}; out of reach or "
                          f"beyond the joint limits? Their rows hold the closest configuration found",
                          highlight=False)
    console.print(f"wrote {len(q)} rows to {out}", highlight=False)


def _header(path: Path) -> list[str]:
    """The header row of a CSV file (read after ``read_measurements`` has checked the file)."""
    import csv

    with open(path, newline="", encoding="utf-8-sig") as f:
        for row in csv.reader(f):
            if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#"):
                return [c.strip() for c in row]
    return []


def _has_joints(path: Path, robot, columns: Optional[str]) -> bool:
    """Whether a targets file gives a posture per row: q1..qn, the robot's joint names, or --columns q=..."""
    from diffeocal.io.data import joint_columns, parse_columns

    mapped = parse_columns(columns, robot.n_joints, robot.dim) if columns else {}
    if any(c.startswith("q") and c[1:].isdigit() for c in mapped):
        return True
    header = set(_header(path))
    names = getattr(robot, "joint_names", None)
    return set(joint_columns(robot.n_joints)) <= header or bool(names and set(names) <= header)


def _rows_text(idx, what) -> str:
    """The first ten rows ``idx`` as ``what(i)``, and how many more."""
    shown = ", ".join(what(i) for i in idx[:10])
    return shown + (f" and {idx.size - 10} more" if idx.size > 10 else "")


@app.command()
@_friendly_errors
def compensate(model: Path = typer.Option(..., help="Model file (.dcal)."),
               targets: Optional[Path] = typer.Option(None, help="Cartesian program: CSV with x,y[,z] (or "
                                                      "x,y,z,qw,qx,qy,qz for a model calibrated on poses), in the "
                                                      "--frame; joint columns, where present, are each target's "
                                                      "posture (its branch is kept)."),
               joints: Optional[Path] = typer.Option(None, help="Joint program taught or planned on the nominal "
                                                     "model: CSV with q1..qn or the robot's joint names (other "
                                                     "columns are ignored); rows in path order."),
               out: Path = typer.Option(..., help="CSV to write: joint targets (the input's joint columns, else "
                                        "q1..qn) or, with --as cartesian, x,y,z,qw,qx,qy,qz (planar: x,y)."),
               as_: Output = typer.Option(Output.joints, "--as", help="joints: corrected joint targets q'; "
                                          "cartesian: k0(q'), the nominal model's pose at them, in the robot's "
                                          "base frame, for a controller that takes Cartesian targets and runs "
                                          "its own nominal model."),
               frame: Optional[DataFrame] = typer.Option(None, help="--targets: their frame, sensor (the "
                                                         "measurements', the default) or base (the robot's; needs a "
                                                         "model with a sensor stage). --joints: where the program's "
                                                         "nominal poses k0(q) are meant: base (the robot's base frame, "
                                                         "put in the sensor frame the model identified), sensor (the "
                                                         "measurements' frame: measurements taken in the robot's base "
                                                         "frame), or auto (base where the identified sensor frame is "
                                                         "more than 1% of the reach or 1 deg from the base; the "
                                                         "default)."),
               path: bool = typer.Option(False, "--path", help="--targets without postures: keep consecutive "
                                         "targets on one branch (each row that jumps is solved again from the "
                                         "previous row's solution)."),
               max_jump: float = typer.Option(0.1, help="Largest change (rad, or m for prismatic joints) of a "
                                              "joint's correction (--joints) or solution (--targets --path) between "
                                              "consecutive rows, and of a joint's correction itself, before a row "
                                              "is solved again and reported."),
               singular_tol: float = typer.Option(1e-2, help="Report rows where s_min/s_max of the calibrated "
                                                  "Jacobian is below this (near a singularity)."),
               tol: float = typer.Option(1e-6, help="A row counts as reached when |k1(q') - target| <= tol (m)."),
               angle_tol: float = typer.Option(1e-4, help="Full poses: and the orientation within this (deg)."),
               elbow: Optional[int] = typer.Option(None, help="--targets on a 2-link planar arm: elbow branch +1 "
                                                   "(default) or -1."),
               columns: Optional[str] = _columns_option(),
               ignore_orientation: bool = typer.Option(False, "--ignore-orientation", help="--targets: solve for "
                                                       "the positions only, even where the file has orientation "
                                                       "columns."),
               degrees: bool = typer.Option(False, help="Joint angles in the input and output are in degrees."),
               units: Units = typer.Option(Units.m, help="Length unit of the targets and of --as cartesian output."),
               json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the report per row "
                                                       "(residual, conditioning, jump) as JSON.")):
    """Correct a robot program so that the real robot goes where the program means.

    --targets: joint targets q' = k1^-1(y) on the calibrated model, within the joint limits. --joints: a
    program taught on the nominal model, corrected to q' = k1^-1(k0(q)) (started at q, so each posture keeps
    its branch). Reports the rows not reached, near singularities, and joint jumps along the path."""
    from diffeocal.calibrators.compensate import (compensate_joints, compensate_targets, filtered_targets,
                                                  program_frame)
    from diffeocal.io.data import LENGTH_UNITS, joint_columns, measurement_columns, read_measurements

    if (targets is None) == (joints is None):
        raise ValueError("give one program: --targets (Cartesian targets) or --joints (a joint program)")
    program = targets if targets is not None else joints
    check_outputs({"--out": out, "--json": json_out}, inputs=(model, program))
    if elbow not in (None, 1, -1):
        raise ValueError(f"--elbow must be +1 or -1, got {elbow}")
    if joints is not None and (path or elbow is not None or ignore_orientation):
        raise ValueError("--path, --elbow and --ignore-orientation are for --targets; a joint program keeps its own "
                         "postures along its path")
    if targets is not None and frame == DataFrame.auto:
        raise ValueError("--frame auto is for --joints; --targets are in the sensor (default) or the base frame")
    cal = _load(model)
    _one_point(cal, "compensate")
    r = cal.robot
    scale = LENGTH_UNITS[units.value]
    opts = dict(tol=tol, angle_tol=angle_tol, max_jump=max_jump, singular_tol=singular_tol)
    if joints is not None:
        meas = _read(joints, r, columns=columns, degrees=degrees, positions="ignore", reach=None)
        lines, names = meas.lines, [meas.columns.get(c, c) for c in joint_columns(r.n_joints)]
        where, why = program_frame(cal) if frame in (None, DataFrame.auto) else (frame.value, "--frame")
        if frame in (None, DataFrame.auto) and cal.has_sensor_frame:
            console.print(f"  the program's nominal poses are meant in the {where} frame ({why}; --frame base|sensor "
                          f"chooses)", highlight=False)
        res = compensate_joints(cal, meas.q, frame=where, **opts)
        pose = cal.task == "pose"
    else:
        postures, names = None, list(joint_columns(r.n_joints))
        if _has_joints(targets, r, columns):  # a posture beside each target: its branch is kept
            tg = _read(targets, r, columns=columns, degrees=degrees, units=units.value,
                       ignore_orientation=ignore_orientation, quiet=True)
            postures, names = tg.q, [tg.columns.get(c, c) for c in joint_columns(r.n_joints)]
        else:
            tg = read_measurements(targets, 0, r.dim, units=units.value, reach=r.reach, ignore_joint_columns=True,
                                   columns=columns, orientation="ignore" if ignore_orientation else "auto")
        pose = tg.pose
        y = _targets_in_model_frame(cal, tg, targets, "sensor" if frame is None else frame.value, "compensation")
        lines = tg.lines
        res = compensate_targets(cal, y, postures=postures, path=path, elbow=elbow, **opts)
    q = res.q
    if as_ == Output.cartesian:
        z = filtered_targets(cal, q)
        z[:, :r.dim] /= scale
        cols = {c: z[:, i] for i, c in enumerate(measurement_columns(z.shape[1]))}
    else:
        qo = q.copy()
        if degrees:
            rev = np.asarray(r.revolute, dtype=bool)
            qo[:, rev] = np.rad2deg(q[:, rev])
        cols = {c: qo[:, i] for i, c in enumerate(names)}
    _write_csv(out, cols)
    err, ang = res.error, res.angle
    crit = f"|k1(q') - target| <= {tol:g} m" + (f" and within {angle_tol:g} deg" if pose else "")
    worst = f"largest residual {err.max():.3e} m" + (f", {ang.max():.3e} deg" if pose else "")
    what = "postures of the joint program" if joints is not None else "targets"
    console.print(f"reached {int(res.reached.sum())} of {len(q)} {what} ({crit}; {worst})", highlight=False)
    if res.correction is not None:
        console.print(f"  largest joint correction {np.abs(res.correction).max():.3e} (rad or m); largest change "
                      f"of a correction between consecutive postures {res.jump.max():.3e}", highlight=False)
    warn = lambda msg: err_console.print(f"[yellow]warning:[/] {msg}", highlight=False, soft_wrap=True)  # noqa: E731
    bad = np.flatnonzero(~res.reached)
    if bad.size:
        warn(f"{bad.size} row(s) not reached: " + _rows_text(bad, lambda i: (
            f"line {int(lines[i])} ({err[i]:.3g} m" + (f", {ang[i]:.3g} deg" if pose else "")
            + ("" if res.inside[i] else ", beyond a joint limit") + ")"))
             + "; out of reach or beyond the joint limits? Their rows hold the closest configuration found")
    sing = np.flatnonzero(res.singular)
    if sing.size:
        warn(f"{sing.size} row(s) near a singularity (s_min/s_max < {singular_tol:g}): " + _rows_text(
            sing, lambda i: f"line {int(lines[i])} ({res.conditioning[i]:.2g})")
             + "; the correction there is ill-conditioned")
    flip = np.flatnonzero(res.flipped)
    if flip.size:
        warn(f"{flip.size} posture(s) corrected by more than {max_jump:g} in a joint (another branch?): "
             + _rows_text(flip, lambda i: f"line {int(lines[i])} ({np.abs(res.correction[i]).max():.3g})"))
    jumps = np.flatnonzero(res.jump > max_jump) if (joints is not None or path) else np.array([], dtype=int)
    if jumps.size:
        warn(f"{jumps.size} row(s) jump by more than {max_jump:g} in a joint from the row before: " + _rows_text(
            jumps, lambda i: f"line {int(lines[i])} ({res.jump[i]:.3g})"))
    written = f"k0(q') in the robot's base frame, {units.value}" if as_ == Output.cartesian else "joint targets"
    console.print(f"wrote {len(q)} rows to {out} ({written})", highlight=False)
    if json_out:
        _write_json(json_out, {
            "model": str(model), "program": str(program), "kind": "joints" if joints is not None else "targets",
            "n": int(len(q)), "reached": int(res.reached.sum()), "tol": tol, "angle_tol": angle_tol,
            "max_jump": max_jump, "singular_tol": singular_tol, "unit": "m",
            "rows": [{"line": int(lines[i]), "reached": bool(res.reached[i]), "error": float(err[i]),
                      **({"angle_deg": float(ang[i])} if pose else {}), "inside_limits": bool(res.inside[i]),
                      "conditioning": float(res.conditioning[i]), "jump": float(res.jump[i]),
                      **({"correction_max": float(np.abs(res.correction[i]).max()), "flipped": bool(res.flipped[i])}
                         if res.correction is not None else {})} for i in range(len(q))]})


@app.command()
@_friendly_errors
def export(model: Path = typer.Option(..., help="Model file (.dcal) with a parametric stage (parametric, rigid, "
                                      "parametric+X, rigid+X)."),
           format_: ExportFormat = typer.Option(..., "--format", help="urdf: the robot's URDF with the corrected "
                                                "joint origins, the measured point and the sensor frame as fixed "
                                                "joints; dh: the corrected DH table (TOML, DH robots)."),
           out: Path = typer.Option(..., help="File to write (.urdf or .toml)."),
           robot: Optional[Path] = typer.Option(None, help="--format urdf on a URDF robot: the robot's URDF file to "
                                                "correct (meshes, other branches and limits kept); without it a "
                                                "URDF of the chain alone is written."),
           data: Optional[Path] = typer.Option(None, help="Held-out " + DATA_HELP + " The exported model's error "
                                               "is compared with the full calibration's on it (default: the training "
                                               "errors the model file keeps)."),
           sensor_link: str = typer.Option("measurement_frame", help="URDF: name of the added link of the "
                                           "measurements' (sensor) frame, a child of the base link."),
           tool_link: str = typer.Option("measured_point", help="URDF: name of the added link at the measured "
                                         "point, a child of the tip link."),
           columns: Optional[str] = _columns_option(),
           degrees: bool = typer.Option(False, help="Joint angles in --data are in degrees."),
           units: Units = typer.Option(Units.m, help="Length unit of --data positions and of the report."),
           ignore_orientation: bool = typer.Option(False, "--ignore-orientation", help=IGNORE_ORIENTATION_HELP),
           exclude: Optional[str] = _exclude_option()):
    """Write the geometric part of a calibration for robot software: a corrected URDF or DH table.

    Only the parametric stage goes in (a kernel stage has no place in a URDF); the report says how much of
    the calibrated accuracy the exported model keeps."""
    from diffeocal.calibrators.export import export_model, exported_accuracy, training_rms
    from diffeocal.io.atomic import atomic_write
    from diffeocal.io.data import LENGTH_UNITS

    check_outputs({"--out": out}, inputs=(model, data, robot))
    cal = _load(model)
    _one_point(cal, "export")
    header = (f"diffeocal export --format dh of {model.name} ({cal.method}): the parametric stage's corrected DH "
              f"table.\nbase is the identified sensor-from-base motion times the nominal base: this table predicts "
              f"in the measurements' frame.")
    exp = export_model(cal, format_.value, source=robot, sensor_link=sensor_link, tool_link=tool_link,
                       header=header)
    _Interrupt.check()
    with atomic_write(out, "w") as f:
        f.write(exp.text)
    stage = exp.stage
    what = (f"the {stage.method} stage of this {cal.method} model; its {cal.second_.method} stage cannot go into "
            f"a {format_.value.upper()} file" if exp.kernel else f"this {cal.method} model, whole")
    console.print(f"wrote {out}: {what}", highlight=False)
    if format_ == ExportFormat.urdf:
        console.print(f"  predictions of the model = pose of link {tool_link!r} in link {sensor_link!r}",
                      highlight=False)
    u, s = units.value, LENGTH_UNITS[units.value]
    if data is not None:
        meas = _read(data, cal.robot, columns=columns, degrees=degrees, units=u, ignore_orientation=ignore_orientation,
                     exclude=exclude)
        if meas.pose and cal.task != "pose":
            raise ValueError(f"{data} has orientation columns, but this {cal.method} model predicts positions only; "
                             f"pass --ignore-orientation")
        acc = exported_accuracy(cal, meas.q, meas.y)
        console.print(_stats_table(f"Held-out position error on {meas.q.shape[0]} measurements of {data}",
                                   {"exported (geometric)": acc["exported"], f"full ({cal.method})": acc["full"]},
                                   s, u))
        if "exported_deg" in acc:
            console.print(_stats_table("Held-out orientation error", {"exported (geometric)": acc["exported_deg"],
                                                                      f"full ({cal.method})": acc["full_deg"]}, 1.0,
                                       "deg"))
        ratio = acc["exported"]["mean"] / max(acc["full"]["mean"], 1e-300)
        console.print(f"  the exported model's mean held-out error is {ratio:.3g}x the full calibration's",
                      highlight=False)
    else:
        tr = training_rms(cal)
        fmt = lambda v: "unknown" if v is None else f"{v / s:.3e} {u}"  # noqa: E731
        console.print(f"  training RMS position error (from the model file; give --data with held-out measurements "
                      f"to compare): exported {fmt(tr['exported'])}, full ({cal.method}) {fmt(tr['full'])}",
                      highlight=False)


THRESHOLD_HELP = ("The change that matters, metres (whatever --units): drift only where the largest change over the "
                  "postures also exceeds it (default 0: any significant change).")


def _significance_json(sig) -> dict:
    return {"method": sig.method, "statistic": sig.statistic, "dof": sig.dof, "p_value": sig.p_value, "n": sig.n,
            "effective_dof": sig.effective_dof}


def _significance_text(sig, what: str) -> str:
    if sig.method == "none":
        return "  no significance test: a model has no predictive uncertainty"
    how = {"joint": f"exact null with the covariance across {what} (effective dof {sig.effective_dof:.0f})",
           "bound": "a bound valid under any correlation between them (conservative)"}[sig.method]
    return (f"  test: T = mean squared Mahalanobis length over {sig.n} {what} = {sig.statistic:.3g} (expected {sig.dof} "
            f"under no change); p = {sig.p_value:.3g} ({how})")


@app.command()
@_friendly_errors
def drift(model: list[Path] = typer.Option(..., "--model", help="Model file (.dcal); give two: --model a.dcal "
                                           "--model b.dcal (two calibrations of one robot, the older first)."),
          threshold: float = typer.Option(0.0, help=THRESHOLD_HELP),
          alpha: float = typer.Option(0.01, help="Significance level: the false-alarm probability between "
                                      "calibrations of an unchanged robot."),
          samples: Optional[int] = typer.Option(None, help="Postures to compare at, uniform within the joint limits "
                                                "(default 300 for positions, 150 for poses)."),
          seed: int = typer.Option(0, help="Seed of the postures."),
          frame: Frame = typer.Option(Frame.sensor, help="Frame of the comparison: sensor (the measurements', the "
                                      "default) or base (the robot's, where the tracker moved between the "
                                      "calibrations; needs models with a rigid sensor stage)."),
          units: Units = typer.Option(Units.m, help="Length unit of the tables."),
          plot: Optional[Path] = typer.Option(None, "--plot", help="Also write a PNG: the change over the postures "
                                              "and the joints' regions that changed most."),
          json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the evidence as JSON.")):
    """Has the robot changed between two calibrations? Exit status 0: no significant change, 1: drifted, 2: error.

    Compares the two models' predictions at postures sampled within the joint limits against the uncertainty of
    both calibrations (docs/method.md section 17): mean, p95 and max change, a significance test, the joints'
    regions that changed most, the parametric stages' parameter changes and the kernel norm of the difference
    of the kernel stages' fields."""
    from diffeocal.calibrators.drift import compare_models
    from diffeocal.io.data import LENGTH_UNITS

    if len(model) != 2:
        raise ValueError(f"give two model files: --model a.dcal --model b.dcal (got {len(model)})")
    check_outputs({"--json": json_out, "--plot": plot}, inputs=tuple(model))
    a, b = _load(model[0]), _load(model[1])
    names = (str(model[0]), str(model[1]))
    rep = compare_models(a, b, samples=samples, seed=seed, alpha=alpha, threshold=threshold, frame=frame.value,
                         names=names)
    u, sc = units.value, LENGTH_UNITS[units.value]
    n, M = int(rep.inside.sum()), len(rep.q)
    console.print(f"comparing {model[0]} ({a.method}) with {model[1]} ({b.method}) at {M} postures within the joint "
                  f"limits (seed {seed}, {frame.value} frame)", highlight=False)
    console.print(_stats_table(f"Position change |k1_b - k1_a| over {n} postures", {"b - a": rep.stats(rep.position)},
                               sc, u))
    if rep.angle_deg is not None:
        console.print(_stats_table(f"Orientation change over {n} postures", {"b - a": rep.stats(rep.angle_deg)},
                                   1.0, "deg"))
    if rep.sigma is not None:
        console.print(f"  std of the change if nothing changed (both calibrations' uncertainty): median "
                      f"{np.nanmedian(rep.sigma) / sc:.3g} {u} (RMS length)", highlight=False)
    console.print(_significance_text(rep.significance, "postures"), highlight=False)
    for r in rep.regions[:3]:
        console.print(f"  {r.name}: explains {100 * r.eta2:.0f}% of the change's spread; largest where {r.name} in "
                      f"[{r.lo:.3g}, {r.hi:.3g}] (mean {r.peak / sc:.3g} {u} against {r.overall / sc:.3g} overall)",
                      highlight=False)
    if rep.parameters:
        top = ", ".join(f"{p.label} {p.change:+.3g} ({p.z:+.1f} sigma)" for p in rep.parameters[:3])
        console.print(f"  parametric stage, largest changes in units of their combined std: {top}", highlight=False)
    f = rep.field
    console.print("  kernel norm of the difference of the kernel stages' fields: "
                  + (f"{f.value:.3g} (|v_a| {f.norm_a:.3g}, |v_b| {f.norm_b:.3g})" if f.value is not None
                     else f.reason), highlight=False)
    for note in rep.notes:
        err_console.print(f"[yellow]note:[/] {escape(note)}", highlight=False, soft_wrap=True)
    if plot is not None:
        from diffeocal.plots import drift_figure

        _Interrupt.check()
        drift_figure(rep.position[rep.inside], None if rep.sigma is None else rep.sigma[rep.inside], threshold,
                     [(r.name, r.edges, r.profile) for r in rep.regions[:4]],
                     f"{model[1].name} - {model[0].name}: {rep.reason.split(':')[0]}", plot)
        console.print(f"wrote {plot}", highlight=False)
    if json_out:
        _write_json(json_out, {
            "models": list(names), "methods": [a.method, b.method], "drifted": rep.drifted, "reason": rep.reason,
            "significant": rep.significant, "exceeds_threshold": rep.exceeds, "alpha": alpha, "threshold": threshold,
            "unit": "m", "frame": frame.value, "seed": seed, "postures": M, "inside": n,
            "position_change": rep.stats(rep.position),
            **({"orientation_change_deg": rep.stats(rep.angle_deg)} if rep.angle_deg is not None else {}),
            "sigma_median": None if rep.sigma is None else float(np.nanmedian(rep.sigma)),
            "significance": _significance_json(rep.significance),
            "regions": [{"joint": r.name, "eta2": r.eta2, "lo": r.lo, "hi": r.hi, "peak": r.peak, "overall": r.overall,
                         "edges": list(r.edges), "profile": list(r.profile)} for r in rep.regions],
            "parameters": [{"label": p.label, "a": p.a, "b": p.b, "change": p.change,
                            "std": p.std if np.isfinite(p.std) else None, "z": p.z} for p in rep.parameters],
            "field_distance": {"value": f.value, "reason": f.reason, "task": f.task, "joint": f.joint,
                               "norm_a": f.norm_a, "norm_b": f.norm_b},
            "notes": list(rep.notes),
            "per_posture": {"q": rep.q.tolist(), "change": rep.change.tolist(), "inside": rep.inside.tolist(),
                            "sigma": None if rep.sigma is None else [None if not np.isfinite(v) else float(v)
                                                                     for v in rep.sigma]}})
    console.print(rep.reason, highlight=False, soft_wrap=True)
    if rep.drifted:
        raise typer.Exit(1)


@app.command()
@_friendly_errors
def validate(model: Path = typer.Option(..., help="Model file (.dcal)."),
             data: Path = typer.Option(..., help="New " + DATA_HELP + " In the model's (sensor) frame."),
             threshold: float = typer.Option(0.0, help="The error that matters, metres (whatever --units): out of "
                                             "calibration only where the largest position error also exceeds it "
                                             "(default 0: any significant disagreement)."),
             alpha: float = typer.Option(0.01, help="Significance level: the false-alarm probability for a robot "
                                         "still within its calibration."),
             columns: Optional[str] = _columns_option(),
             degrees: bool = typer.Option(False, help="Joint angles in the CSV are in degrees."),
             units: Units = typer.Option(Units.m, help="Length unit of the CSV positions and of the tables."),
             ignore_orientation: bool = typer.Option(False, "--ignore-orientation", help=IGNORE_ORIENTATION_HELP),
             exclude: Optional[str] = _exclude_option(),
             json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the evidence as JSON.")):
    """Is the robot still within its calibration? Exit status 0: yes, 1: out of calibration, 2: error.

    New measurements against the model's predicted uncertainty with its noise estimate: the fractions within 1
    and 2 sigma, a significance test, and the error statistics."""
    from diffeocal.calibrators.drift import validate as validate_model
    from diffeocal.io.data import LENGTH_UNITS

    check_outputs({"--json": json_out}, inputs=(model, data))
    cal = _load(model)
    meas = _read(data, cal.robot, columns=columns, degrees=degrees, units=units.value,
                 ignore_orientation=ignore_orientation, exclude=exclude)
    if meas.pose and cal.task != "pose":
        raise ValueError(f"{data} has orientation columns, but this {cal.method} model predicts positions only; pass "
                         f"--ignore-orientation to validate the positions")
    if cal.task == "pose" and not meas.pose:
        raise ValueError(f"this {cal.method} model was calibrated on full poses: validating it needs measurements with "
                         f"orientation columns qw,qx,qy,qz, which {data} lacks")
    rep = validate_model(cal, meas.q, meas.y, alpha=alpha, threshold=threshold)
    u, sc = units.value, LENGTH_UNITS[units.value]
    n = int(meas.q.shape[0])
    console.print(f"validating {model} ({cal.method}) on {n} measurements of {data}", highlight=False)
    console.print(_stats_table(f"Position error on {n} measurements", {cal.method: rep.stats(rep.position)}, sc, u))
    if rep.angle_deg is not None:
        console.print(_stats_table(f"Orientation error on {n} poses", {cal.method: rep.stats(rep.angle_deg)}, 1.0,
                                   "deg"))
    if rep.within is not None:
        parts = [f"positions {100 * rep.within['1']:.1f}% within 1 sigma, {100 * rep.within['2']:.1f}% within 2"]
        if rep.within_orientation is not None:
            parts.append(f"orientations {100 * rep.within_orientation['1']:.1f}%, "
                         f"{100 * rep.within_orientation['2']:.1f}%")
        console.print(f"  against the predicted std with the noise estimate (Gaussian: 68.3% and 95.4%): "
                      f"{'; '.join(parts)}", highlight=False)
    console.print(_significance_text(rep.significance, "measurements"), highlight=False)
    for note in rep.notes:
        err_console.print(f"[yellow]note:[/] {escape(note)}", highlight=False, soft_wrap=True)
    if json_out:
        _write_json(json_out, {
            "model": str(model), "method": cal.method, "data": str(data), "n": n, "ok": rep.ok, "reason": rep.reason,
            "significant": rep.significant, "exceeds_threshold": rep.exceeds, "alpha": alpha, "threshold": threshold,
            "unit": "m", "position_error": rep.stats(rep.position),
            **({"orientation_error_deg": rep.stats(rep.angle_deg)} if rep.angle_deg is not None else {}),
            "within": rep.within, "within_orientation": rep.within_orientation,
            "expected": {"1": 0.6827, "2": 0.9545}, "significance": _significance_json(rep.significance),
            "notes": list(rep.notes),
            "rows": [{"line": int(meas.lines[i]), "error": float(rep.position[i]),
                      **({"angle_deg": float(rep.angle_deg[i])} if rep.angle_deg is not None else {}),
                      "mahalanobis": (None if rep.significance.mahalanobis is None
                                      else float(rep.significance.mahalanobis[i]))} for i in range(n)]})
    console.print(rep.reason, highlight=False, soft_wrap=True)
    if not rep.ok:
        raise typer.Exit(1)


@app.command()
@_friendly_errors
def fleet(data_dir: Path = typer.Option(..., "--data-dir", help="Folder of measurement files, one robot each."),
          robot: str = typer.Option(..., help="The robots' type: " + ROBOT_HELP),
          out: Path = typer.Option(..., help="Folder for the models (<file stem>.dcal) and the summary fleet.csv, "
                                   "fleet.json (created if absent)."),
          scheduler: Optional[str] = typer.Option(None, help="Address of a running Dask scheduler "
                                                  "(tcp://host:8786); its workers must see --data-dir and --out at "
                                                  "the same paths. Default: a local cluster."),
          workers: Optional[int] = typer.Option(None, help="Worker processes of the local cluster (default: one "
                                                "per core, at most one per file)."),
          pattern: str = typer.Option("*.csv", help="Which files of --data-dir to calibrate (a glob)."),
          method: str = typer.Option("auto", help="As for calibrate: auto | " + METHOD_HELP),
          params: Optional[str] = typer.Option(None, help=PARAMS_HELP),
          columns: Optional[str] = _columns_option(),
          degrees: bool = typer.Option(False, help="Joint angles in the CSVs are in degrees."),
          units: Units = typer.Option(Units.m, help="Length unit of the CSV positions."),
          ignore_orientation: bool = typer.Option(False, "--ignore-orientation", help=IGNORE_ORIENTATION_HELP),
          frame: DataFrame = typer.Option(DataFrame.auto, help=DATA_FRAME_HELP),
          holdout: float = typer.Option(0.2, help="Share of each file's rows held out (seeded) for the held-out "
                                        "error; the model is fitted on the others."),
          seed: int = typer.Option(0, help="Seed of the held-out rows.")):
    """Calibrate one model per measurement file on a Dask cluster. Exit status 0: all calibrated, 1: some failed
    (each reported with its error; the others are written), 2: an error before any fit."""
    from diffeocal.fleet import calibrate_fleet, fleet_files, model_paths

    check_outputs({}, folders={"--out": out})
    files = fleet_files(data_dir, pattern)
    model_paths(files, out)  # before a cluster starts: outputs that would clash with inputs
    name = methods.get(method).name
    sel = _params(params, name)
    console.print(f"calibrating {len(files)} robot(s) of type {robot} from {data_dir} with method {name}, holding "
                  f"out {holdout:.0%} of each file", highlight=False)

    def report(r, done, total):
        _Interrupt.check()
        head = f"  [{done}/{total}] {Path(r.file).name}:"
        if r.ok:
            t = r.test
            err = f"held-out mean {1e3 * t['mean']:.4g} mm, max {1e3 * t['max']:.4g} mm" if t else "no held-out rows"
            console.print(f"{head} ok, {r.n_train} + {r.n_test} rows, {r.method}, {err}   [{r.seconds:.1f} s]",
                          highlight=False)
        else:
            err_console.print(f"{escape(head)} [red]failed[/]: {escape(r.error or '')}", highlight=False,
                              soft_wrap=True)

    res = calibrate_fleet(files, robot, out, method=name, params=sel, columns=columns, degrees=degrees,
                          units=units.value, ignore_orientation=ignore_orientation, frame=frame.value,
                          holdout=holdout, seed=seed, scheduler=scheduler, n_workers=workers, progress=report)
    t = Table(title=f"{len(res.ok)} of {len(res.robots)} calibrated on {res.scheduler} in {res.seconds:.0f} s")
    for c in ("file", "status", "n", "method", "held-out mean [mm]", "p95 [mm]", "max [mm]", "s"):
        t.add_column(escape(c), justify="left" if c in ("file", "status", "method") else "right")
    for r in res.robots:
        h = r.test or {}
        mm = [f"{1e3 * h[k]:.4g}" if k in h else "-" for k in ("mean", "p95", "max")]
        t.add_row(Path(r.file).name, "ok" if r.ok else "[red]failed[/]", str(r.n), r.method or "-", *mm,
                  f"{r.seconds:.1f}")
    console.print(t)
    console.print(f"wrote {len(res.ok)} model(s) to {out}, {res.csv} and {res.json}", highlight=False)
    if res.failed:
        raise typer.Exit(1)


def main():  # pragma: no cover  (the console script; tests call ``app``)
    """Run the command line. After Ctrl-C (exit status 130) the process ends at once once its message is out:
    outputs are written atomically, so nothing is pending, and JAX's compiler threads crashed the interpreter's
    teardown once (SIGSEGV instead of 130)."""
    try:
        app()
    except SystemExit as e:
        if e.code == 130:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        raise
