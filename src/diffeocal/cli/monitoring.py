"""Commands that watch robots over time and in numbers: drift, validate, fleet."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from diffeocal import methods
from diffeocal.cli._runtime import _friendly_errors, _Interrupt, console, err_console
from diffeocal.cli.common import _load, _phases, _read, _stats_table, _write_json, app
from diffeocal.cli.options import (DATA_FRAME_HELP, DATA_HELP, IGNORE_ORIENTATION_HELP, METHOD_HELP, PARAMS_HELP,
                                   ROBOT_HELP, DataFrame, Frame, Units, _columns_option, _exclude_option, _params)
from diffeocal.io.atomic import check_outputs


THRESHOLD_HELP = ("The change that matters, metres (whatever --units): drift only where the largest change over the "
                  "postures also exceeds it (default 0: any significant change).")


def _significance_json(sig) -> dict:
    return {"method": sig.method, "statistic": sig.statistic, "dof": sig.dof, "p_value": sig.p_value, "n": sig.n,
            "effective_dof": sig.effective_dof}


def _significance_text(sig, what: str) -> str:
    if sig.method == "none":
        return "  no significance test: a model has no predictive uncertainty"
    if sig.method == "joint":  # (a GP stage's models give no effective dof: the bound's test has none)
        dof = "" if sig.effective_dof is None else f" (effective dof {sig.effective_dof:.0f})"
        how = f"exact null with the covariance across {what}{dof}"
    else:
        how = "a bound valid under any correlation between them (conservative)"
    return (f"  test: T = mean squared Mahalanobis length over {sig.n} {what} = {sig.statistic:.3g} (expected {sig.dof} "
            f"under no change); p = {sig.p_value:.3g} ({how})")


@app.command(short_help="Has the robot changed between two calibrations?")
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
                         names=names, progress=_phases(time.perf_counter()))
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
    groups = (("in units of their combined std", [p for p in rep.parameters if p.z is not None],
               lambda p: f"{p.label} {p.change:+.3g} ({p.z:+.1f} sigma)"),
              ("of parameters without a std (they trade off against others, and a change may be another's in "
               "the same combination; or the fit had no residual degrees of freedom), m or rad",
               [p for p in rep.parameters if p.z is None and p.change != 0.0], lambda p: f"{p.label} {p.change:+.3g}"))
    for what, changes, text in groups:
        if changes:
            console.print(f"  parametric stage, largest changes {what}: {', '.join(map(text, changes[:3]))}",
                          highlight=False)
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


@app.command(short_help="Is the robot still within its calibration?")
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


@app.command(short_help="Calibrate one model per file on a Dask cluster.")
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

    from diffeocal.fleet import FleetInterrupted

    try:
        res = calibrate_fleet(files, robot, out, method=name, params=sel, columns=columns, degrees=degrees,
                              units=units.value, ignore_orientation=ignore_orientation, frame=frame.value,
                              holdout=holdout, seed=seed, scheduler=scheduler, n_workers=workers, progress=report)
    except FleetInterrupted as e:
        done = [r for r in e.result.robots if r.status != "interrupted"]
        err_console.print(f"[bold red]interrupted[/]: {len(done)} of {len(e.result.robots)} robot(s) had finished "
                          f"(their models written); the others' model files may be new or as they were. "
                          f"{e.result.csv} and {e.result.json} say which is which", highlight=False,
                          soft_wrap=True)
        raise typer.Exit(130) from None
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
