"""The ``diffeocal`` command line: demo, calibrate, predict, evaluate, ik."""

from __future__ import annotations

import functools
import json
import sys
import time
from enum import Enum
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Robot kinematic calibration by diffeomorphisms: k1 = psi o k0 o chi.")
# Tables are wide; when piped (CI logs, files), do not squeeze them to 80 columns.
console = Console(width=None if sys.stdout.isatty() else 150)
err_console = Console(stderr=True, width=None if sys.stderr.isatty() else 150)


class Units(str, Enum):
    m = "m"
    mm = "mm"


class Integrator(str, Enum):
    rk2 = "rk2"
    rk4 = "rk4"
    euler = "euler"


def _friendly_errors(fn):
    """Turn the library's input errors into one red line and exit status 2 (no traceback)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from diffeocal.io.data import DataFileError
        from diffeocal.io.modelfile import ModelFileError
        from diffeocal.robots import RobotSpecError

        try:
            return fn(*args, **kwargs)
        except (DataFileError, ModelFileError, RobotSpecError, ValueError, NotImplementedError,
                FloatingPointError) as e:
            err_console.print(f"[bold red]error:[/] {e}", highlight=False)
            raise typer.Exit(2)

    return wrapper


def _progress(t0: float):
    def report(it: int, resid: float, step: float):
        what = "linearized solution" if it == 0 else f"Newton step {it} (step length {step:g})"
        console.print(f"  {what:<38} max residual {resid:9.3e} m   [{time.perf_counter() - t0:6.1f} s]",
                      highlight=False)
    return report


def _stats_table(title: str, rows: dict[str, dict], unit_scale: float = 1.0, unit: str = "m") -> Table:
    t = Table(title=title)
    t.add_column("model")
    for c in ("mean", "median", "p95", "max"):
        t.add_column(f"{c} [{unit}]", justify="right")
    for name, s in rows.items():
        t.add_row(name, *(f"{s[c] / unit_scale:.3e}" for c in ("mean", "median", "p95", "max")))
    return t


def _widths(text: str) -> float | list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--joint-width {text!r}: expected a number or comma-separated numbers, one per joint")
    return vals[0] if len(vals) == 1 else vals


@app.command()
@_friendly_errors
def demo(out: Path = typer.Option(Path("demo"), "--out", help="Folder for figures, results.json and the model."),
         figures: bool = typer.Option(True, help="Write the PNG figures."),
         integrator: Integrator = typer.Option(Integrator.rk2, help="Integrator of both flows."),
         steps: int = typer.Option(5, help="Integrator steps T over theta in [0, 1].")):
    """Reproduce the paper's benchmark: planar RR arm, 16x16 grid, 3000 random test configurations."""
    from diffeocal.demo import run_demo

    console.print("[bold]diffeocal demo[/]: the paper's RR benchmark (method.md section 9), fitting "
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


METHOD_HELP = ("diffeo | diffeo-linear | parametric | gp | parametric+gp | parametric+diffeo | "
               "parametric+diffeo-linear")


def _diffeo_options(joint_width, task_width, gamma, sigma, integrator, steps, max_iter, auto) -> dict:
    """Explicit kernel parameters switch the automatic choice off unless --auto is given too."""
    explicit = {k: v for k, v in (("joint_width", _widths(joint_width) if joint_width else None),
                                  ("task_width", task_width), ("gamma", gamma), ("sigma", sigma)) if v is not None}
    opts = {"integrator": integrator.value, "steps": steps, "max_iter": max_iter, **explicit}
    opts["auto"] = (not explicit) if auto is None else auto
    return opts


@app.command()
@_friendly_errors
def calibrate(
    robot: str = typer.Option(..., help="Built-in name (planar-rr, planar:1.0,0.5, ur5e), URDF (arm.urdf or arm.urdf#tip) or "
                                        "DH table file (.toml/.yaml/.json)."),
    data: Path = typer.Option(..., help="Training CSV: q1..qn, x,y[,z]."),
    out: Path = typer.Option(..., help="Model file to write (.dcal)."),
    method: str = typer.Option("auto", help="auto (parametric+diffeo where the robot's parameters are known, "
                               "else diffeo) | " + METHOD_HELP),
    degrees: bool = typer.Option(False, help="Joint angles in the CSV are in degrees."),
    units: Units = typer.Option(Units.m, help="Length unit of the CSV positions."),
    auto: Optional[bool] = typer.Option(None, "--auto/--no-auto", help="Choose kernel widths, gamma and sigma "
                                        "by leave-one-out (default, unless any of them is given)."),
    joint_width: Optional[str] = typer.Option(None, help="Joint kernel concentration b, one value or one per joint "
                                              "(paper: 1.0186)."),
    task_width: Optional[float] = typer.Option(None, help="Task kernel width a in exp(-|y-y'|^2/a), m^2 (paper: 1.027)."),
    gamma: Optional[float] = typer.Option(None, help="Weight of the joint-space kernel (paper: 8)."),
    sigma: Optional[float] = typer.Option(None, help="Data-term scale, metres: solves k1 + sigma^2 P = y (1e-5 "
                                          "without --auto)."),
    integrator: Integrator = typer.Option(Integrator.rk2, help="Integrator of both flows."),
    steps: int = typer.Option(5, help="Integrator steps T."),
    max_iter: int = typer.Option(20, help="Newton step limit."),
):
    """Fit a calibrated model (default: k1 = psi o k0 o chi) to measurements and save it."""
    from diffeocal.compare import make_calibrator, resolve_method
    from diffeocal.io.data import read_measurements
    from diffeocal.robots import load_robot

    k0 = load_robot(robot)
    meas = read_measurements(data, k0.n_joints, k0.dim, revolute=k0.revolute, degrees=degrees, units=units.value,
                             min_rows=max(3, k0.n_joints + 1), reach=k0.reach, check_duplicates=True)
    method = resolve_method(method, k0)
    console.print(f"calibrating {robot} ({k0.n_joints} joints) on {meas.q.shape[0]} measurements from {data} "
                  f"with method {method}", highlight=False)
    t0 = time.perf_counter()
    opts = _diffeo_options(joint_width, task_width, gamma, sigma, integrator, steps, max_iter, auto)
    if opts["auto"] and "diffeo" in method:
        console.print("  choosing kernel widths, gamma and sigma by leave-one-out ...", highlight=False)
    cal = make_calibrator(method, k0, diffeo_options={**opts, "callback": _progress(t0)})
    cal.fit(meas.q, meas.y)
    stage = getattr(cal, "second_", cal)
    sel = getattr(stage, "selection_", None)
    if sel is not None:
        jw = ", ".join(f"{v:.4g}" for v in sel.joint_width)
        console.print(f"  chosen: joint widths [{jw}], task width {sel.task_width:.4g} m^2, gamma {sel.gamma:.4g}, "
                      f"sigma {sel.sigma:.3g} m; leave-one-out rms {sel.loo_rms:.3e} m; noise estimate "
                      f"{stage.noise_:.3e} m per coordinate", highlight=False)
    rep = getattr(stage, "report_", None)
    if rep is not None:
        colour = "green" if rep.converged else "yellow"
        console.print(f"[{colour}]{rep.message}[/]", highlight=False)
        if not rep.converged:
            err_console.print("[yellow]warning:[/] the solver did not converge; the saved model is its best iterate")
    train = np.linalg.norm(cal.predict(meas.q) - meas.y, axis=1)
    console.print(f"training error: rms {np.sqrt(np.mean(train**2)):.3e} m, max {train.max():.3e} m; "
                  f"fit {time.perf_counter() - t0:.1f} s", highlight=False)
    cal.save(out)
    console.print(f"wrote {out}", highlight=False)


@app.command()
@_friendly_errors
def compare(
    robot: str = typer.Option(..., help="Robot, as for calibrate."),
    data: Path = typer.Option(..., help="Training CSV: q1..qn, x,y[,z]."),
    test: Path = typer.Option(..., help="Test CSV, same columns; never used for fitting."),
    out: Path = typer.Option(Path("compare"), help="Folder for compare.json and compare.png."),
    methods: str = typer.Option("", help="Comma-separated subset of: nominal, " + METHOD_HELP.replace(" |", ",")
                                + " (default: all)."),
    degrees: bool = typer.Option(False, help="Joint angles in the CSVs are in degrees."),
    units: Units = typer.Option(Units.m, help="Length unit of the CSV positions."),
):
    """Fit every method on the same training data and score all on the same test data."""
    from diffeocal.compare import METHOD_NAMES, compare_methods, format_table, plot_compare
    from diffeocal.io.data import read_measurements
    from diffeocal.robots import load_robot
    from diffeocal.stats import machine

    k0 = load_robot(robot)
    kw = dict(revolute=k0.revolute, degrees=degrees, units=units.value, reach=k0.reach)
    tr = read_measurements(data, k0.n_joints, k0.dim, min_rows=max(3, k0.n_joints + 1), check_duplicates=True, **kw)
    te = read_measurements(test, k0.n_joints, k0.dim, **kw)
    names = [m.strip() for m in methods.split(",") if m.strip()] or list(METHOD_NAMES)
    res = compare_methods(k0, tr.q, tr.y, te.q, te.y, names, diffeo_options={"auto": True},
                          progress=lambda msg: console.print(f"  {msg}", highlight=False))
    res["machine"] = machine()
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.json").write_text(json.dumps(res, indent=2))
    plot_compare(res, out / "compare.png")
    console.print(format_table(res))
    console.print(f"machine: {res['machine']}\nwrote {out / 'compare.json'} and {out / 'compare.png'}",
                  highlight=False)


def _load(model: Path):
    from diffeocal.calibrators import load_model

    return load_model(model)


@app.command()
@_friendly_errors
def predict(model: Path = typer.Option(..., help="Model file (.dcal)."),
            joints: Path = typer.Option(..., help="CSV with columns q1..qn (position columns are ignored)."),
            out: Path = typer.Option(..., help="CSV to write: x,y[,z] (and Jacobian columns)."),
            jacobian: bool = typer.Option(False, help="Also write Dk1 entries as columns d<x>_d<qj>."),
            degrees: bool = typer.Option(False, help="Joint angles are in degrees (also the Jacobian's denominator)."),
            units: Units = typer.Option(Units.m, help="Length unit of the output positions.")):
    """Calibrated forward kinematics k1(q) (and its Jacobian) for every row of a CSV."""
    from diffeocal.io.data import LENGTH_UNITS, POSITION_COLUMNS, joint_columns, read_measurements, write_csv

    cal = _load(model)
    r = cal.robot
    meas = read_measurements(joints, r.n_joints, r.dim, revolute=r.revolute, degrees=degrees, positions="ignore")
    scale = 1.0 / LENGTH_UNITS[units.value]
    y = cal.predict(meas.q) * scale
    pcols = POSITION_COLUMNS[r.dim]
    cols = {c: y[:, i] for i, c in enumerate(pcols)}
    if jacobian:
        J = cal.jacobian(meas.q) * scale
        rev = np.asarray(r.revolute)
        J[:, :, rev] *= np.pi / 180 if degrees else 1.0
        for a, c in enumerate(pcols):
            for j, qc in enumerate(joint_columns(r.n_joints)):
                cols[f"d{c}_d{qc}"] = J[:, a, j]
    write_csv(out, cols)
    console.print(f"wrote {len(y)} rows to {out}", highlight=False)


@app.command()
@_friendly_errors
def evaluate(model: Path = typer.Option(..., help="Model file (.dcal)."),
             data: Path = typer.Option(..., help="Test CSV: q1..qn, x,y[,z]."),
             degrees: bool = typer.Option(False, help="Joint angles in the CSV are in degrees."),
             units: Units = typer.Option(Units.m, help="Length unit of the CSV positions and of the table."),
             json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the statistics as JSON.")):
    """Error statistics of the nominal and the calibrated model on measurements."""
    import jax

    from diffeocal.io.data import LENGTH_UNITS, read_measurements
    from diffeocal.stats import error_norms, summary

    cal = _load(model)
    r = cal.robot
    meas = read_measurements(data, r.n_joints, r.dim, revolute=r.revolute, degrees=degrees, units=units.value,
                             reach=r.reach)
    nominal = np.asarray(jax.vmap(r.fk)(meas.q))
    rows = {"nominal": summary(error_norms(nominal, meas.y)),
            f"calibrated ({cal.method})": summary(error_norms(cal.predict(meas.q), meas.y))}
    console.print(_stats_table(f"Error on {meas.q.shape[0]} measurements of {data}", rows,
                               LENGTH_UNITS[units.value], units.value))
    if json_out:
        json_out.write_text(json.dumps({"data": str(data), "n": int(meas.q.shape[0]), "unit": "m", "methods": rows},
                                       indent=2))


@app.command()
@_friendly_errors
def ik(model: Path = typer.Option(..., help="Model file (.dcal)."),
       targets: Path = typer.Option(..., help="CSV with columns x,y (planar arms)."),
       out: Path = typer.Option(..., help="CSV to write: q1..qn."),
       elbow: int = typer.Option(1, help="Elbow branch: +1 or -1 (sign of q2)."),
       degrees: bool = typer.Option(False, help="Write joint angles in degrees."),
       units: Units = typer.Option(Units.m, help="Length unit of the targets.")):
    """Calibrated inverse kinematics: joint targets that put the real arm where you mean."""
    from diffeocal.io.data import read_targets, write_csv, joint_columns

    if elbow not in (1, -1):
        raise ValueError(f"--elbow must be +1 or -1, got {elbow}")
    cal = _load(model)
    y = read_targets(targets, cal.robot.dim, units=units.value, reach=cal.robot.reach)
    q, ok = cal.ik(y, elbow=elbow)
    if degrees:
        q = np.rad2deg(q)
    write_csv(out, {c: q[:, i] for i, c in enumerate(joint_columns(q.shape[1]))})
    if not ok.all():
        err_console.print(f"[yellow]warning:[/] {int((~ok).sum())} target(s) are outside the reachable workspace; "
                          f"their rows hold the nearest stretched or folded configuration")
    console.print(f"wrote {len(q)} rows to {out}", highlight=False)


def main():  # pragma: no cover
    app()
