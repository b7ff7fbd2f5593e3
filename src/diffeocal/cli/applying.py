"""Commands that use a model: predict, evaluate, ik, compensate, export."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from diffeocal.cli._runtime import _friendly_errors, _Interrupt, console, err_console
from diffeocal.cli.common import (_has_joints, _load, _one_point, _phases, _read, _rows_text, _sensor_frame,
                                  _stats_table, _with_other_columns, _write_csv, _write_json, app)
from diffeocal.cli.options import (DATA_HELP, IGNORE_ORIENTATION_HELP, DataFrame, ExportFormat, Frame, Output, Units,
                                   _columns_option, _exclude_option)
from diffeocal.io.atomic import check_outputs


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


def _warn_undetermined_frame(cal, q, std: bool = False, what: str = "predictions") -> None:
    text = cal.undetermined_warning(q, what, std)  # the base frame's split against the first joints
    if text:
        err_console.print(f"[yellow]warning:[/] {text}", highlight=False, soft_wrap=True)


@app.command(short_help="Calibrated forward kinematics of a CSV (--jacobian, --std).")
@_friendly_errors
def predict(model: Path = typer.Option(..., help="Model file (.dcal)."),
            joints: Path = typer.Option(..., help="CSV with columns q1..qn (other columns are ignored)."),
            out: Path = typer.Option(..., help="CSV to write: x,y[,z] (poses: x,y,z,qw,qx,qy,qz; and Jacobian "
                                     "columns)."),
            jacobian: bool = typer.Option(False, help="Also write Dk1 entries as columns d<x>_d<joint> (the joint's "
                                  "column in --joints: q1, or a URDF joint's name)."),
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
                cols[f"d{c}_d{meas.columns.get(qc, qc)}"] = J[:, a, j]  # the joint as the file names it
    if std:
        import warnings

        from diffeocal.calibrators.base import UndeterminedFrameWarning

        with warnings.catch_warnings():  # said below, once, as a line of this command's own
            warnings.simplefilter("ignore", UndeterminedFrameWarning)
            cols.update(_std_columns(cal, meas.q, frame.value, scale))
        _warn_extrapolation(cal, meas)
    if frame.value == "base":
        _warn_undetermined_frame(cal, meas.q, std)
    _write_csv(out, cols)
    console.print(f"wrote {len(y)} rows to {out} ({frame.value} frame, {units.value})", highlight=False)


@app.command(short_help="Errors of the nominal and the calibrated model on measurements.")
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


def _targets_in_model_frame(cal, tg, path: Path, frame: str, what: str, ignore_orientation: bool = False
                            ) -> np.ndarray:
    """Targets read from ``path`` (``tg``) in the model's frame (``frame``: where they were given), after
    checking that they and the model agree on positions against full poses."""
    if cal.task == "pose" and ignore_orientation:
        raise ValueError(f"--ignore-orientation: this {cal.method} model was calibrated on full poses, and its {what} "
                         f"solves for full poses: it needs targets with orientation columns qw,qx,qy,qz (drop "
                         f"--ignore-orientation where {path} has them), or a model calibrated on positions")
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


@app.command(short_help="Joint targets that put the real arm where you mean.")
@_friendly_errors
def ik(model: Path = typer.Option(..., help="Model file (.dcal)."),
       targets: Path = typer.Option(..., help="CSV with columns x,y (planar arms), x,y,z (spatial arms) or "
                                    "x,y,z,qw,qx,qy,qz (full poses, for a model calibrated on poses); joint columns "
                                    "are ignored; see --columns."),
       out: Path = typer.Option(..., help="CSV to write: q1..qn, and the targets' other columns (names, speeds) "
                                "unchanged."),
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
    from diffeocal.io.data import joint_columns, joint_or_prediction_column, read_measurements

    check_outputs({"--out": out}, inputs=(model, targets))
    if elbow not in (None, 1, -1):
        raise ValueError(f"--elbow must be +1 or -1, got {elbow}")
    if not (tol > 0 and angle_tol > 0):
        raise ValueError(f"--tol and --angle-tol must be positive, got {tol} and {angle_tol}")
    cal = _load(model)
    _one_point(cal, "ik")
    r = cal.robot
    tg = read_measurements(targets, 0, r.dim, units=units.value, reach=r.reach, ignore_joint_columns=True,
                           excludable=False, columns=columns, orientation="ignore" if ignore_orientation else "auto",
                           joint_names=getattr(r, "joint_names", None))
    y, pose = _targets_in_model_frame(cal, tg, targets, frame.value, "IK", ignore_orientation), tg.pose
    sol = solve_targets(cal, y, elbow=elbow, tol=tol, angle_tol=angle_tol, progress=_phases(time.perf_counter()))
    q, err, ang, inside, reached = sol.q, sol.error, sol.angle, sol.inside, sol.reached
    if frame.value == "base":
        _warn_undetermined_frame(cal, q, what="the positions these joint targets reach")
    qo = q.copy()
    if degrees:
        rev = np.asarray(r.revolute, dtype=bool)
        qo[:, rev] = np.rad2deg(q[:, rev])
    # (the targets' own joint or predict columns, which the read ignored, would stand beside the solution: not kept)
    names = getattr(r, "joint_names", None)
    _write_csv(out, _with_other_columns({c: qo[:, i] for i, c in enumerate(joint_columns(q.shape[1]))}, tg,
                                        drop=lambda h: joint_or_prediction_column(h, names)))
    crit = f"|k1(q) - target| <= {tol:g} m" + (f" and within {angle_tol:g} deg" if pose else "")
    worst = f"largest residual {err.max():.3e} m" + (f", {ang.max():.3e} deg" if pose else "")
    console.print(f"reached {int(reached.sum())} of {len(q)} targets ({crit}; {worst})", highlight=False)
    if not reached.all():
        bad = np.flatnonzero(~reached)
        shown = ", ".join(f"line {int(tg.lines[i])} ({err[i]:.3g} m" + (f", {ang[i]:.3g} deg" if pose else "")
                          + ("" if inside[i] else ", beyond a joint limit")
                          + ("" if sol.on_branch is None or sol.on_branch[i] else ", on the other elbow branch")
                          + ")" for i in bad[:10])
        more = f" and {bad.size - 10} more" if bad.size > 10 else ""
        near = bool(np.all(inside[bad] & (err[bad] <= NEAR_MISS * tol) & (ang[bad] <= NEAR_MISS * angle_tol)))
        why = (f"all within {NEAR_MISS:g}x the tolerance: loosen --tol{' or --angle-tol' if pose else ''} to the "
               f"precision you need." if near else "out of reach or beyond the joint limits?")
        err_console.print(f"[yellow]warning:[/] {bad.size} target(s) not reached: {shown}{more}; {why} Their rows "
                          f"hold the closest configuration found", highlight=False)
    console.print(f"wrote {len(q)} rows to {out}", highlight=False)


NEAR_MISS = 10.0  # ik: misses within this factor of the tolerance are precision, not reach


@app.command(short_help="Correct a robot program so that the real robot goes there.")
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
                                        "q1..qn) or, with --as cartesian, x,y,z,qw,qx,qy,qz (planar: x,y); the "
                                        "program's other columns (names, speeds) unchanged, in its order."),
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
    from diffeocal.calibrators.compensate import (TOOL_SHIFT, compensate_joints, compensate_targets,
                                                  filtered_targets, program_frame, tool_shift)
    from diffeocal.io.data import (LENGTH_UNITS, joint_columns, joint_or_prediction_column, measurement_columns,
                                   read_measurements)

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
        lines, order = meas.lines, meas.in_file_order(joint_columns(r.n_joints))
        where, why = program_frame(cal) if frame in (None, DataFrame.auto) else (frame.value, "--frame")
        if frame in (None, DataFrame.auto) and cal.has_sensor_frame:
            console.print(f"  the program's nominal poses are meant in the {where} frame ({why}; --frame base|sensor "
                          f"chooses)", highlight=False)
        shift = tool_shift(cal)
        if shift is not None and shift > TOOL_SHIFT:
            err_console.print(f"[yellow]warning:[/] the measured point this model was calibrated on is "
                              f"{1e3 * shift:.3g} mm from the nominal model's tool point: the corrected program "
                              f"puts the measured point where the nominal model puts its tool point, a correction "
                              f"of that offset as well as of the robot's error. Where the program was taught for "
                              f"the measured point, give the robot file that tool point (DH tool = [...], or a URDF "
                              f"tip link there) and calibrate again", highlight=False, soft_wrap=True)
        res = compensate_joints(cal, meas.q, frame=where, **opts)
        pose = cal.task == "pose"
    else:
        postures, order, meas = None, list(joint_columns(r.n_joints)), None
        if _has_joints(targets, r, columns):  # a posture beside each target: its branch is kept
            tg = _read(targets, r, columns=columns, degrees=degrees, units=units.value,
                       ignore_orientation=ignore_orientation, quiet=True)
            postures, order, meas = tg.q, tg.in_file_order(joint_columns(r.n_joints)), tg
        else:
            tg = read_measurements(targets, 0, r.dim, units=units.value, reach=r.reach, ignore_joint_columns=True,
                                   excludable=False, columns=columns,
                                   orientation="ignore" if ignore_orientation else "auto")
        pose = tg.pose
        y = _targets_in_model_frame(cal, tg, targets, "sensor" if frame is None else frame.value, "compensation",
                                    ignore_orientation)
        lines = tg.lines
        res = compensate_targets(cal, y, postures=postures, path=path, elbow=elbow,
                                 progress=_phases(time.perf_counter()), **opts)
    q = res.q
    if (where if joints is not None else ("sensor" if frame is None else frame.value)) == "base":
        _warn_undetermined_frame(cal, q, what="the positions these joint targets reach")
    if as_ == Output.cartesian:
        z = filtered_targets(cal, q)
        z[:, :r.dim] /= scale
        cols = {c: z[:, i] for i, c in enumerate(measurement_columns(z.shape[1]))}
    else:
        qo = q.copy()
        if degrees:
            rev = np.asarray(r.revolute, dtype=bool)
            qo[:, rev] = np.rad2deg(q[:, rev])
        index = {c: i for i, c in enumerate(joint_columns(r.n_joints))}  # (q's columns are the robot's joints)
        cols = {(meas.columns.get(c, c) if meas is not None else c): qo[:, index[c]] for c in order}
    # (a program is rewritten, not reformatted: its names and speeds stay; predict's columns would be stale)
    _write_csv(out, _with_other_columns(cols, meas if meas is not None else tg,
                                        drop=lambda h: joint_or_prediction_column(h, ())))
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
             + ("; a full-pose model of a {}-joint arm reaches few poses exactly (6 coordinates for {} joints): "
                "compensate with a model fitted on positions (calibrate --ignore-orientation).".format(r.n_joints,
                                                                                                   r.n_joints)
                if pose and r.n_joints < 6 else "; out of reach or beyond the joint limits?")
             + " Their rows hold the closest configuration found")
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


@app.command(short_help="Write a corrected URDF or DH table for robot software.")
@_friendly_errors
def export(model: Path = typer.Option(..., help="Model file (.dcal) with a parametric stage (parametric, rigid, "
                                      "parametric+X, rigid+X)."),
           format_: ExportFormat = typer.Option(..., "--format", help="urdf: the robot's URDF with the corrected "
                                                "joint origins, the measured point and the sensor frame as fixed "
                                                "joints; dh: the corrected DH table (TOML, DH robots)."),
           out: Path = typer.Option(..., help="File to write (.urdf or .toml)."),
           robot: Optional[Path] = typer.Option(None, help="--format urdf on a URDF robot: the robot's URDF file to "
                                                "correct (meshes, other branches and limits kept); without it a "
                                                "URDF of the chain alone is written (a model of several markers "
                                                "needs it)."),
           data: Optional[Path] = typer.Option(None, help=DATA_HELP + " The exported model's error is compared "
                                               "with the full calibration's on it; measurements left out of the fit "
                                               "say more (default: the training errors the model file keeps)."),
           sensor_link: str = typer.Option("measurement_frame", help="URDF: name of the added link of the "
                                           "measurements' (sensor) frame, a child of the base link."),
           tool_link: str = typer.Option("measured_point", help="URDF: name of the added link at the measured "
                                         "point, a child of the tip link (several markers: <name>_1, <name>_2, "
                                         "..., each on its link)."),
           columns: Optional[str] = _columns_option(),
           degrees: bool = typer.Option(False, help="Joint angles in --data are in degrees."),
           units: Units = typer.Option(Units.m, help="Length unit of --data positions and of the report."),
           ignore_orientation: bool = typer.Option(False, "--ignore-orientation", help=IGNORE_ORIENTATION_HELP),
           exclude: Optional[str] = _exclude_option()):
    """Write the geometric part of a calibration for robot software: a corrected URDF or DH table.

    Only the parametric stage goes in (a kernel stage has no place in a URDF); the report says how much of
    the calibrated accuracy the exported model keeps."""
    from diffeocal.calibrators.export import (TOOL_LENGTH, export_model, exported_accuracy, flange_turn, settled,
                                              training_rms, undetermined_base, undetermined_part)
    from diffeocal.robots import URDFChain
    from diffeocal.robots.coupled import inner as moving_chain
    from diffeocal.io.atomic import atomic_write
    from diffeocal.io.data import LENGTH_UNITS

    if robot is not None and "#" in robot.name and not robot.exists():
        robot = robot.with_name(robot.name.split("#")[0])  # calibrate's --robot file.urdf#tips: the file is the URDF
    check_outputs({"--out": out}, inputs=(model, data, robot))
    want = (".urdf",) if format_ == ExportFormat.urdf else (".toml",)
    if out.suffix.lower() not in want:
        raise ValueError(f"--out {out}: a {format_.value.upper()} export is written as {want[0]} (the file type "
                         f"--robot reads it by); name the file {out.with_suffix(want[0]).name}")
    cal = _load(model)
    from diffeocal.robots.markers import n_points

    points = n_points(cal.robot)
    if points > 1 and format_ != ExportFormat.urdf:
        _one_point(cal, "export --format dh")
    header = (f"diffeocal export --format dh of {model.name} ({cal.method}): the parametric stage's corrected DH "
              f"table.\nbase is the identified sensor-from-base motion times the nominal base: this table predicts "
              f"in the measurements' frame.")
    exp = export_model(cal, format_.value, source=robot, sensor_link=sensor_link, tool_link=tool_link,
                       header=header)
    _Interrupt.check()
    with atomic_write(out, "w") as f:
        f.write(exp.text)
    stage = exp.stage
    inner = getattr(cal, "chosen_", cal)
    ls = " (its least-squares fit: the model's own geometry was re-identified for its kernel stage, and is right " \
         "only beneath it)" if stage is not getattr(inner, "parametric_", stage) else ""
    what = (f"the {stage.method} stage of this {cal.method} model{ls}; its {inner.second_.method} stage cannot go "
            f"into a {format_.value.upper()} file" if exp.kernel else f"this {cal.method} model, whole")
    console.print(f"wrote {out}: {what}", highlight=False)
    if format_ == ExportFormat.urdf and points > 1:
        console.print(f"  predictions of the model = positions of links {tool_link}_1 .. {tool_link}_{points} (the "
                      f"markers p1 .. p{points}) in link {sensor_link!r}", highlight=False)
    elif format_ == ExportFormat.urdf:
        console.print(f"  predictions of the model = pose of link {tool_link!r} in link {sensor_link!r}",
                      highlight=False)
        if robot is None and "<limit " in exp.text:
            # (URDF requires effort and velocity on a joint's limit; the model has neither to give)
            own = (", or give the robot's own URDF with --robot to keep its limits"
                   if isinstance(moving_chain(cal.robot), URDFChain) else "")
            err_console.print("[yellow]note:[/] the limits of the revolute and prismatic joints carry effort=\"0\" "
                              "velocity=\"0\": the model knows no speeds or torques. Set the robot's before motion "
                              "planning with this URDF (a zero velocity limit stops MoveIt's time parameterization)"
                              f"{own}", highlight=False, soft_wrap=True)
    loose = undetermined_part(stage)
    if loose:
        shown = ", ".join(f"{k} {v:+.3g}" for k, v in list(loose.items())[:4])
        how = ("and the fit could not take them back to the nominal: it left them" if settled(stage) else
               "and this model's fit (saved before the fit took such combinations back to the nominal) left them")
        err_console.print(f"[yellow]warning:[/] the measurements did not determine some combinations of the exported "
                          f"parameters, {how} at one choice "
                          f"among many that predict the same points (largest parts, rad or m: {shown}), so a frame that depends on them (the flange's "
                          f"orientation from positions alone, the split of the sensor frame against the first "
                          f"joint) is not physical", highlight=False, soft_wrap=True)
    u, s = units.value, LENGTH_UNITS[units.value]
    if data is not None:
        meas = _read(data, cal.robot, columns=columns, degrees=degrees, units=u, ignore_orientation=ignore_orientation,
                     exclude=exclude)
        if meas.pose and cal.task != "pose":
            raise ValueError(f"{data} has orientation columns, but this {cal.method} model predicts positions only; "
                             f"pass --ignore-orientation")
        acc = exported_accuracy(cal, meas.q, meas.y)
        console.print(_stats_table(f"Position error on {meas.q.shape[0]} measurements of {data}",
                                   {"exported (geometric)": acc["exported"], f"full ({cal.method})": acc["full"]},
                                   s, u))
        if "exported_deg" in acc:
            console.print(_stats_table("Orientation error", {"exported (geometric)": acc["exported_deg"],
                                                                      f"full ({cal.method})": acc["full_deg"]}, 1.0,
                                       "deg"))
        ratio = acc["exported"]["mean"] / max(acc["full"]["mean"], 1e-300)
        console.print(f"  the exported model's mean error on {data.name} is {ratio:.3g}x the full calibration's",
                      highlight=False)
        exported_error = acc["exported"]["mean"]
    else:
        tr = training_rms(cal)
        fmt = lambda v: "unknown" if v is None else f"{v / s:.3e} {u}"  # noqa: E731
        console.print(f"  training RMS position error (from the model file; give --data with held-out measurements "
                      f"to compare): exported {fmt(tr['exported'])}, full ({cal.method}) {fmt(tr['full'])}",
                      highlight=False)
        exported_error = tr["exported"]
    base = undetermined_base(stage, meas.q if data is not None else None)
    if base:  # MoveIt and DH controllers compute from the base link: the split is theirs too
        err_console.print(f"[yellow]warning:[/] {base}", highlight=False, soft_wrap=True)
    turn = flange_turn(stage, meas.q if data is not None else None)
    if turn is not None:
        said = (f"the exported flange is turned {turn['mean_deg']:.3g} deg from the nominal model's (mean over "
                f"{'the postures of ' + data.name if data is not None else 'postures within the joint limits'}; max "
                f"{turn['max_deg']:.3g} deg), fitted to positions only, which fix the flange's turn only through the "
                f"wrist's lever arms; a point {1e3 * TOOL_LENGTH:g} mm out on the flange moves {turn['tool_m'] / s:.3g} "
                f"{u} by it")
        # A note, not a warning: the turn may be the robot's own (a joint offset turns the flange too); what
        # positions cannot do is tell that from a turn the fit took to absorb errors it does not model.
        if exported_error is not None and turn["tool_m"] > exported_error:
            err_console.print(f"[yellow]note:[/] {said}, more than the exported model's error at the measured "
                              f"point ({exported_error / s:.3g} {u}). The turn may be the robot's, or one the fit "
                              f"took to absorb errors it does not model; positions cannot tell. Before relying on a "
                              f"tool mounted on the exported flange, calibrate on full poses (qw,qx,qy,qz columns), "
                              f"which measure the turn, or measure the tool's point itself", highlight=False,
                              soft_wrap=True)
        else:
            console.print(f"  {said}", highlight=False)
