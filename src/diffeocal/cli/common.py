"""What the commands share: the application, reading and writing files, progress lines, model loading."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from diffeocal import methods
from diffeocal.cli._runtime import _Interrupt, _Options, console, err_console
from diffeocal.cli.options import _lines


app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None,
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
    from diffeocal.robots.coupled import innermost
    from diffeocal.robots.markers import n_points, point_links, where_points
    from diffeocal.robots.tree import TreeChain
    from diffeocal.robots.urdf import URDFChain

    k = n_points(cal.robot)
    if k > 1:
        advice = ("Calibrate one tip on one point (--robot file.urdf#tip_link --columns ...;p=X,Y,Z)"
                  if point_links(cal.robot) else "Calibrate on one point (--columns ...;p=X,Y,Z)")
        urdf = isinstance(innermost(cal.robot), (URDFChain, TreeChain))  # markers export to a URDF only
        where = ("; 'export --format urdf --robot ROBOT.urdf' writes them into the robot's URDF" if urdf else "")
        raise ValueError(f"{command} needs a model of one measured point; this {cal.method} model predicts {k} "
                         f"points per posture ({where_points(cal.robot)}), which no single joint target or "
                         f"robot table holds{where}. {advice} for {command}")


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


def _with_other_columns(cols: dict, meas, drop=lambda name: False) -> dict:
    """``cols`` to write for the rows of ``meas``, with the file's other columns (a program's point names and
    speeds: :func:`diffeocal.io.data.other_columns`) unchanged, in the file's order, but those ``drop`` names;
    a column both written and in the file is the written one, and written columns the file lacks come last."""
    from diffeocal.io.data import other_columns

    kept = {h: v for h, v in other_columns(meas).items() if not drop(h)}
    return {**{h: cols[h] if h in cols else kept[h] for h in meas.header if h in cols or h in kept},
            **{c: v for c, v in cols.items() if c not in meas.header}}


def _check_model_out(path: Path) -> None:
    """Refuse to replace an existing file that is not a model file with a model (a CSV named by mistake)."""
    import zipfile

    if path.is_file() and path.stat().st_size and path.suffix.lower() != ".dcal" and not zipfile.is_zipfile(path):
        raise ValueError(f"--out {path} exists and is not a diffeocal model file; refusing to replace it with a "
                         f"model (name a .dcal file, or remove it first)")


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


def _mimic_hint(robot, extra: Sequence[str]) -> str:
    """For an unexpected column (``extra``, the reader's) that is a coupled (URDF ``<mimic>``) joint: that it
    follows the independent ones, and the ``--columns`` that reads the file; else nothing."""
    from diffeocal.robots.coupled import CoupledChain

    coupled = robot
    while coupled is not None and not isinstance(coupled, CoupledChain):  # (markers or an elastic chain around it)
        coupled = vars(coupled).get("chain") if hasattr(coupled, "__dict__") else None
    if not extra or coupled is None:
        return ""
    try:
        moving, free = list(coupled.chain.joint_names), list(coupled.joint_names)
    except AttributeError:
        return ""
    followers = [n for n in moving if n not in free and n in set(extra)]
    if not followers:
        return ""
    what = "is a coupled (mimic) joint" if len(followers) == 1 else "are coupled (mimic) joints"
    return (f". {', '.join(followers)} {what} that the robot moves with the others, not a coordinate of its own: "
            f"leave the column out, or read the file with --columns 'q={','.join(free)}' (positions by their usual "
            f"names)")


def _read(path: Path, robot, *, columns, degrees=False, units="m", ignore_orientation=False, quiet=False,
          exclude=False, **kw):
    """Read a measurement CSV for ``robot`` and say which columns came from where when they were renamed.
    ``exclude``: the command's ``--exclude`` (None where not given); False for a command without the option (its
    errors then say to remove rows, not to exclude them)."""
    from diffeocal.io.data import DataFileError, angle_limit, read_measurements
    from diffeocal.robots.markers import point_links

    kw.setdefault("reach", robot.reach)
    kw.setdefault("angle_limit", angle_limit(robot))
    try:
        meas = read_measurements(path, robot.n_joints, robot.dim, revolute=robot.revolute, degrees=degrees,
                                 units=units, columns=columns, joint_names=getattr(robot, "joint_names", None),
                                 orientation="ignore" if ignore_orientation else "auto",
                                 exclude_lines=_lines(exclude or None), excludable=exclude is not False, **kw)
    except DataFileError as e:
        raise DataFileError(f"{e}{_mimic_hint(robot, e.extra)}", e.extra) from None
    if meas.pose:
        from diffeocal.calibrators.frames import scalar_last_evidence

        found = scalar_last_evidence(robot, meas.q, meas.y[:, 3:7])
        if found:
            w, x, y, z = (meas.columns.get(c, c) for c in ("qw", "qx", "qy", "qz"))
            raise DataFileError(f"{path}: {found}. Columns qw,qx,qy,qz hold a unit quaternion with its scalar first; "
                                f"reorder them, or map them with --columns 'quat={z},{w},{x},{y}' (the columns that "
                                f"hold w, x, y, z)")
    if meas.delimiter != "," and not quiet:
        console.print(f"  {path.name}: values separated by {'tabs' if meas.delimiter == chr(9) else repr(';')} "
                      f"(a decimal comma reads as a point)", highlight=False)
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
    names = getattr(robot, "joint_names", None)
    if (names and point_links(robot) and not quiet and not any(c.startswith("q") and c[1:].isdigit() and c != h
                                                             for c, h in meas.columns.items())):
        # A tree's joint order is the walk from the base, not obvious from the file: say it where q1..qn are used.
        shown = ", ".join(f"q{i} {n}" for i, n in enumerate(names, 1))
        console.print(f"  {path.name}: joint columns {shown}", highlight=False)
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


def _load(model: Path):
    from diffeocal.calibrators import load_model

    return load_model(model)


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
