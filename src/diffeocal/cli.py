"""The ``diffeocal`` command line: demo, calibrate, compare, check, predict, evaluate, ik."""

from __future__ import annotations

import os
import sys


class _Interrupt:
    """Ctrl-C raises KeyboardInterrupt and also sets this flag: JAX can swallow the exception in one of its
    callbacks (seen in its garbage-collection hook, ``Exception ignored in _xla_gc_callback``, in the first
    second of a run), and the flag then stops the run at its next progress report, and in any case before it
    writes a file. Installed when this module loads, before the heavy imports, where SIGINT has Python's
    default handler (not where the caller ignores it, as a shell does for background jobs)."""

    seen = False
    armed = False  # raise at once, or only set the flag (during imports: raised inside a native library's
    #                initialization, KeyboardInterrupt aborted the process)

    @classmethod
    def handler(cls, signum, frame):
        again, cls.seen = cls.seen, True
        if cls.armed or again:
            raise KeyboardInterrupt

    @classmethod
    def check(cls):
        """Raise KeyboardInterrupt if Ctrl-C was pressed, even where the first one was swallowed."""
        if cls.seen:
            raise KeyboardInterrupt


def _install_sigint_flag() -> None:
    import signal

    try:
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            signal.signal(signal.SIGINT, _Interrupt.handler)
    except ValueError:  # not the main thread (an embedding application): leave its handling alone
        return
    if sys.unraisablehook is sys.__unraisablehook__:
        sys.unraisablehook = _quiet_swallowed_interrupt


def _quiet_swallowed_interrupt(unraisable) -> None:
    """A Ctrl-C that a callback swallowed is not reported as 'Exception ignored in ...' with a traceback:
    the flag stops the command with its one line instead. Everything else goes to Python's own hook."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt) and _Interrupt.seen:
        return
    sys.__unraisablehook__(unraisable)


_install_sigint_flag()

# BLAS threads: on a small shared machine OpenBLAS's worker threads spin against each other, and a
# multithreaded Cholesky factorization was measured 33x slower than a single-threaded one on 2 shared
# cores. Unless the user chose a thread count (any of these variables set), use one thread. OpenBLAS reads
# the variable when it loads (after this module's first lines: the package's __init__ loads nothing); where
# NumPy was loaded already (an embedding program), the libraries loaded are limited through threadpoolctl.
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
               "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


def single_threaded_blas(environ=os.environ) -> bool:
    """Set every variable of :data:`THREAD_VARS` to 1 and limit loaded BLAS libraries to one thread, unless
    the user set any of them. Returns whether it did."""
    if any(k in environ for k in THREAD_VARS):
        return False
    for k in THREAD_VARS:
        environ[k] = "1"
    if "numpy" in sys.modules or "scipy" in sys.modules:
        try:
            from threadpoolctl import threadpool_limits

            threadpool_limits(1, user_api="blas")
        except Exception:  # pragma: no cover  (threadpoolctl missing or a library it cannot handle)
            pass
    return True


single_threaded_blas()

import contextlib  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from enum import Enum  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Optional  # noqa: E402

import numpy as np  # noqa: E402
import typer  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.markup import escape  # noqa: E402
from rich.table import Table  # noqa: E402

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Robot kinematic calibration by diffeomorphisms: k1 = psi o k0 o chi.")
# Tables are wide; when piped (CI logs, files), do not squeeze them to 80 columns.
console = Console(width=None if sys.stdout.isatty() else 150)
err_console = Console(stderr=True, width=None if sys.stderr.isatty() else 150)


class Units(str, Enum):
    m = "m"
    mm = "mm"


class Flow(str, Enum):
    geodesic = "geodesic"
    stationary = "stationary"


FLOW_HELP = ("Kind of flow: stationary (the initial fields held fixed: the group exponential) or geodesic (the "
             "momenta evolve along the landmark geodesic, the paper's); same linearization.")


class Integrator(str, Enum):
    rk2 = "rk2"
    rk4 = "rk4"
    euler = "euler"


class Loss(str, Enum):
    squared = "squared"
    huber = "huber"
    cauchy = "cauchy"
    auto = "auto"


@contextlib.contextmanager
def _sigint_flag():
    """A command's lifetime: JAX loads first with Ctrl-C only noted, then a Ctrl-C from before (the imports)
    stops the command at once and later ones raise; the flag is cleared when it ends, so that one process can
    run several commands (tests, notebooks)."""
    import jax  # every command computes; its native initialization must not be interrupted

    _use_compilation_cache(jax)
    _Interrupt.armed = True
    try:
        yield
    finally:
        _Interrupt.seen = _Interrupt.armed = False


class _Options:
    """Options of the command line as a whole (``diffeocal --no-cache COMMAND``)."""

    cache = True


CACHE_MAX_BYTES = 1 << 30  # JAX evicts the least recently used entries beyond this


def compilation_cache_dir(environ=os.environ) -> Path | None:
    """Where compiled XLA programs are kept between runs: ``$DIFFEOCAL_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/diffeocal/jax`` (``~/.cache/diffeocal/jax``); None where ``DIFFEOCAL_NO_CACHE`` is set."""
    if environ.get("DIFFEOCAL_NO_CACHE"):
        return None
    if environ.get("DIFFEOCAL_CACHE_DIR"):
        return Path(environ["DIFFEOCAL_CACHE_DIR"])
    return Path(environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "diffeocal" / "jax"


def _use_compilation_cache(jax) -> None:
    """JAX's persistent compilation cache in a per-user folder (private: JAX trusts what the cache holds): each
    command compiles the same programs again otherwise (predict of 100 postures with a saved TIAGo model: 2.8 s
    against 5.1 s, benchmarks/startup.py). Where the folder cannot be made, commands compile as before."""
    path = compilation_cache_dir() if _Options.cache else None
    if path is None:
        return
    try:
        path.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError:
        return
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # predict's programs compile in < 1 s
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)


def _fail(message: str, code: int = 2):
    # soft_wrap: one line, however long (scripts grep it; a terminal wraps it anyway)
    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def _os_message(e: OSError) -> str:
    where = f"{e.filename}: " if e.filename else ""
    return f"{where}{e.strerror or e}"


# typer's own exits and usage errors pass through (typer vendors click: find its ClickException by name)
_CLI_SIGNALS = (typer.Exit, typer.Abort) + tuple(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


def _friendly_errors(fn):
    """Every failure is one red line on stderr and exit status 2, never a traceback: the library's input
    errors as they are, operating-system errors with the file, anything else as an internal error
    (``DIFFEOCAL_DEBUG=1`` re-raises it). Ctrl-C is one line and exit status 130; outputs are written only
    at the end and atomically, so an interrupted or failed run leaves existing files as they were."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from diffeocal.io.atomic import OutputPathError
        from diffeocal.io.data import DataFileError
        from diffeocal.io.modelfile import ModelFileError
        from diffeocal.robots import RobotSpecError

        with _sigint_flag():
            try:
                _Interrupt.check()  # a Ctrl-C during the imports, swallowed there
                return fn(*args, **kwargs)
            except _CLI_SIGNALS:
                raise
            except KeyboardInterrupt:
                err_console.print("[bold red]interrupted[/]: stopped before writing; existing files are as they "
                                  "were", highlight=False, soft_wrap=True)
                raise typer.Exit(130)
            except (DataFileError, ModelFileError, RobotSpecError, OutputPathError, ValueError, NotImplementedError,
                    FloatingPointError) as e:
                _fail(str(e))
            except MemoryError:
                _fail("out of memory: the problem is too large for this machine (see the memory estimate above); "
                      "use fewer measurements or a method without kernel matrices (parametric)")
            except OSError as e:
                _fail(_os_message(e))
            except Exception as e:  # a bug: say so in one line, keep the traceback for those who ask
                if os.environ.get("DIFFEOCAL_DEBUG"):
                    raise
                from diffeocal.io.files import one_line

                if "RESOURCE_EXHAUSTED" in str(e):
                    _fail(f"out of memory in XLA ({one_line(e)}): use fewer measurements or a method without "
                          f"kernel matrices (parametric)")
                _fail(f"internal error ({type(e).__name__}: {one_line(e, 300)}). This is a bug in diffeocal; please "
                      f"report it with the command line. DIFFEOCAL_DEBUG=1 shows the traceback")

    return wrapper


def _robot_file(robot: str) -> Path | None:
    """The file behind a ``--robot`` value (``arm.urdf#tip`` names arm.urdf), or None for a built-in name."""
    path = Path(robot.split("#", 1)[0])
    return path if path.exists() else None


def _check_outputs(outputs: dict[str, Optional[Path]], inputs=(), folders: dict[str, Optional[Path]] | None = None):
    """Before any work: each output file can be written (its folder exists and is writable, it is not a folder)
    and is none of the inputs; two outputs are never one file. ``folders`` (``--out`` of compare and demo)
    may be created, but no part of their path may be an existing file."""
    from diffeocal.io.atomic import OutputPathError, check_output_path

    ins = [Path(p) for p in inputs if p is not None]
    seen: dict[str, str] = {}
    for opt, folder in (folders or {}).items():
        if folder is None:
            continue
        top = Path(os.path.abspath(folder))
        while not top.exists() and top != top.parent:
            top = top.parent
        if not top.is_dir():
            raise OutputPathError(f"{opt} {folder}: {top} is a file, not a folder")
        if not os.access(top, os.W_OK):
            raise OutputPathError(f"{opt} {folder}: the folder {top} is not writable")
    for opt, path in outputs.items():
        if path is None:
            continue
        key = os.path.abspath(path)
        if key in seen:
            raise OutputPathError(f"{opt} and {seen[key]} name the same file {path}")
        seen[key] = opt
        if Path(key).parent.exists() or not any(key.startswith(os.path.abspath(f) + os.sep)
                                                for f in (folders or {}).values() if f is not None):
            check_output_path(path, inputs=ins, what=opt)


def _orientation_scale(value: Optional[float], pose: bool) -> float:
    """--orientation-scale: positive, and only for full-pose data (0.1 m/rad unless given)."""
    if value is None:
        return 0.1
    if not pose:
        raise ValueError("--orientation-scale weighs orientation errors; it needs full-pose data (columns "
                         "qw,qx,qy,qz)")
    if not value > 0:
        raise ValueError(f"--orientation-scale must be positive (metres per radian), got {value}")
    return value


def _check_memory(method: str, meas) -> None:
    """Refuse, before anything is built, a fit whose dense kernel matrices exceed the machine's memory, and
    say what it will need when that is a good part of it."""
    from diffeocal.resources import check_fit_memory, kernel_stage

    coords = 6 if meas.pose else meas.y.shape[1]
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
    def report(it: int, resid: float, step: float):
        _Interrupt.check()
        what = "linearized solution" if it == 0 else f"Newton step {it} (step length {step:g})"
        console.print(f"  {what:<38} max residual {resid:9.3e} m   [{time.perf_counter() - t0:6.1f} s]",
                      highlight=False)
    return report


def _stats_table(title: str, rows: dict[str, dict], unit_scale: float = 1.0, unit: str = "m") -> Table:
    t = Table(title=title)
    t.add_column("model")
    for c in ("mean", "median", "p95", "max"):
        t.add_column(escape(f"{c} [{unit}]"), justify="right")  # "[m]" would be read as console markup
    for name, s in rows.items():
        t.add_row(name, *(f"{s[c] / unit_scale:.3e}" for c in ("mean", "median", "p95", "max")))
    return t


def _widths(text: str) -> float | list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--joint-width {text!r}: expected a number or comma-separated numbers, one per joint")
    return vals[0] if len(vals) == 1 else vals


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

    _check_outputs({}, folders={"--out": out})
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


METHOD_HELP = ("rigid | parametric | diffeo | diffeo-linear | gp | parametric+gp | parametric+diffeo | "
               "parametric+diffeo-linear | rigid+gp | rigid+diffeo | rigid+diffeo-linear (rigid+X: the sensor "
               "frame and marker offset, then X)")
PARAMETRIC_METHODS = ("auto", "rigid", "parametric", "parametric+gp", "parametric+diffeo", "parametric+diffeo-linear",
                      "rigid+gp", "rigid+diffeo", "rigid+diffeo-linear")
ROBOT_HELP = ("Built-in name (planar-rr, planar:1.0,0.5, ur5e), URDF (arm.urdf or arm.urdf#tip_link) or DH table "
              "file (.toml/.yaml/.json).")
DATA_HELP = ("CSV: q1..qn,x,y[,z] (positions) or q1..qn,x,y,z,qw,qx,qy,qz (full poses, unit quaternion scalar "
             "first); a URDF robot's joint names may stand for q1..qn; see --columns.")
PARAMS_HELP = ("Parameters of the parametric stage, comma-separated groups or labels: URDF base,tool,offsets,xyz,rpy,"
               "tip_rpy; DH a,alpha,d,theta,base,tool,tool_rpy; planar lengths,offsets,base (default: all, without "
               "tool_rpy/tip_rpy for positions; for rigid: base,tool, and tool_rpy/tip_rpy for poses).")
OUTLIER_FLOOR = 1e-6  # metres: leave-one-out residuals below this are not worth a warning
IGNORE_ORIENTATION_HELP = "Read positions only, even where the CSV has orientation columns qw,qx,qy,qz."


class Frame(str, Enum):
    sensor = "sensor"
    base = "base"


class DataFrame(str, Enum):
    auto = "auto"
    sensor = "sensor"
    base = "base"


DATA_FRAME_HELP = ("Frame of the measured positions: base (the robot's own), sensor (a tracker's or camera's, unknown: "
                   "methods that start from the nominal model fit the rigid frames first, as rigid+...), or auto "
                   "(sensor where a rigid motion explains most of the nominal model's error; the default).")


def _columns_option():
    from diffeocal.io.data import COLUMNS_HELP

    return typer.Option(None, "--columns", help=COLUMNS_HELP)


def _exclude_option():
    return typer.Option(None, "--exclude", help="File line numbers to leave out, comma-separated (the header is "
                        "line 1), as `diffeocal check` lists them.")


def _lines(text: Optional[str]) -> tuple[int, ...]:
    if not text:
        return ()
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"--exclude {text!r}: expected comma-separated file line numbers, e.g. 11,24") from None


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


def _params(text: Optional[str], method: str) -> list[str] | None:
    if text is None:
        return None
    params = [p.strip() for p in text.split(",") if p.strip()]
    if not params:
        raise ValueError(f"--params {text!r}: expected comma-separated parameter groups or labels")
    if method not in PARAMETRIC_METHODS:
        raise ValueError(f"--params sets the parametric stage, but method {method!r} has none; use one of "
                         f"{', '.join(PARAMETRIC_METHODS)}")
    return params


def _make(method: str, robot, params, diffeo_options: dict, task_options: dict | None = None):
    """The estimator, from the one registry (``compare.make_calibrator``). ``task_options`` (``task="pose"``,
    ``orientation_scale``) go to every stage of a full-pose fit."""
    from diffeocal.compare import make_calibrator

    t = dict(task_options or {})
    p = {**({"params": params} if params is not None else {}), **t}
    return make_calibrator(method, robot, diffeo_options={**diffeo_options, **t}, parametric_options=p or None)


def supports_pose(cal) -> bool:
    """Whether a calibrator can fit full poses ``(x, y, z, qw, qx, qy, qz)``: its ``supports_pose`` (class
    attribute or property; such estimators take ``task="pose"``)."""
    return bool(getattr(cal, "supports_pose", False))


def is_pose_model(cal) -> bool:
    """Whether a fitted model was calibrated on full poses (its ``task``), so predicts ``(M, 7)`` poses."""
    return getattr(_chosen(cal), "task", "position") == "pose"


def _require_pose_support(cal, meas, method: str):
    if meas.y is not None and meas.pose and not supports_pose(cal):
        cols = ",".join(meas.columns[c] for c in ("qw", "qx", "qy", "qz"))
        raise ValueError(f"full-pose calibration needs a method that supports orientations: {meas.path} has "
                         f"orientation columns {cols}, but method {method!r} fits positions only. Pass "
                         f"--ignore-orientation to calibrate on the positions alone")


def _chosen(cal):
    """The fitted pipeline (``auto`` fits one of several and keeps it as ``chosen_``)."""
    return getattr(cal, "chosen_", None) or cal


def _frame_stage(cal):
    """The stage that identified a sensor-from-base motion (``base`` parameters of a spatial robot), or None."""
    cal = _chosen(cal)
    stage = getattr(cal, "parametric_", cal)
    selected = getattr(stage, "selected", None)
    if getattr(cal.robot, "dim", None) != 3 or not selected or not any(s.startswith("base.") for s in selected):
        return None
    return stage


def _sensor_frame(cal, frame: str, option: str = "--frame"):
    """``S`` (4x4) when ``frame`` is base and the model has a sensor stage; None for the sensor frame."""
    if frame == "sensor":
        return None
    if _frame_stage(cal) is None:
        raise ValueError(f"{option} base needs a model with a rigid sensor-to-base stage (method rigid, or parametric "
                         f"and its hybrids with the base parameters); this {cal.method} model predicts in the frame "
                         f"of its training data only")
    return np.asarray(cal.sensor_from_base_, dtype=float)


def to_base_frame(y: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Sensor-frame positions ``(M, 3)`` or poses ``(M, 7)`` in the robot's base frame: ``S^-1 y``."""
    from diffeocal.robots.se3 import np_apply_frame

    return np_apply_frame(np.linalg.inv(S), y)


def to_sensor_frame(y: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Base-frame positions or poses in the sensor frame: ``S y``."""
    from diffeocal.robots.se3 import np_apply_frame

    return np_apply_frame(S, y)


def rotation_errors_deg(q_pred: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Angles (degrees) between unit quaternions row by row (:func:`~diffeocal.robots.se3.np_rotation_errors_deg`)."""
    from diffeocal.robots.se3 import np_rotation_errors_deg

    return np_rotation_errors_deg(q_pred, q_true)


def _report_frames(cal):
    """The rigid stage's result: where the robot's base is in the sensor frame, and the measured point."""
    stage = _frame_stage(cal)
    if stage is None:
        return
    from scipy.spatial.transform import Rotation

    S = np.asarray(cal.sensor_from_base_, dtype=float)
    rv = Rotation.from_matrix(S[:3, :3]).as_rotvec()
    ang = np.degrees(np.linalg.norm(rv))
    axis = rv / np.linalg.norm(rv) if np.linalg.norm(rv) > 0 else np.array([0.0, 0.0, 1.0])
    xyz = ", ".join(f"{v:.5f}" for v in S[:3, 3])
    console.print(f"  sensor frame: robot base origin at ({xyz}) m, rotated {ang:.3f} deg about "
                  f"({', '.join(f'{v:.3f}' for v in axis)}) (sensor-from-base rotation)", highlight=False)
    if any(s.startswith("tool.") for s in stage.selected):
        tip = getattr(cal.robot, "tip_link", None) or "the last link"
        if "tip.roll" in stage.selected:  # a URDF tool point is expressed in the tip frame, turned by tip_rpy
            tip += " (with its identified tip_rpy)"
        tool = ", ".join(f"{v:.5f}" for v in np.asarray(stage.robot_.tool, dtype=float))
        console.print(f"  measured point (marker) in {tip}: ({tool}) m", highlight=False)
    field = next((f for f, lab in (("tool_rpy", "tool.roll"), ("tip_rpy", "tip.roll")) if lab in stage.selected),
                 None)
    if field:
        rpy = ", ".join(f"{np.degrees(v):.4f}" for v in np.asarray(getattr(stage.robot_, field), dtype=float))
        console.print(f"  measured frame on the last link ({field}): roll, pitch, yaw ({rpy}) deg", highlight=False)


def _report_parameters(cal, limit: int = 12):
    """The parametric stage's identified values (other than the rigid frames, reported on their own)."""
    cal = _chosen(cal)
    stage = getattr(cal, "parametric_", cal)
    values, std = getattr(stage, "params_", None), getattr(stage, "std_", None)
    if not values:
        return
    labels = [k for k in values if not k.startswith(("base.", "tool.", "tip."))]
    if not labels:
        return
    info = _report_of(stage).get("identifiability", {})
    fixed = info.get("non_estimable") or []
    gls = _report_of(stage).get("generalized_check")
    if gls and "loo_generalized" in gls:
        ratio = gls["loo_generalized"] / max(gls["loo_least_squares"], 1e-300)
        console.print("  " + ("re-identified by generalized least squares under the diffeo stage's kernels"
                              if gls["kept"] else "kept the least-squares geometry: generalized least squares")
                      + f" (leave-one-out error {ratio:.3g}x the least-squares stage's)", highlight=False)
    if len(labels) > limit:
        console.print(f"  identified {len(labels)} parameters besides the frames (values and deviations in the "
                      f"model file's report)", highlight=False)
    else:
        shown = ", ".join(f"{k} {values[k]:.6g}" + (f" +- {std[k]:.2g}" if std and np.isfinite(std.get(k, np.inf))
                                                    else "") for k in labels)
        console.print(f"  identified: {shown}", highlight=False)
    if fixed:
        n_comb = len(info.get("unidentifiable") or [])
        console.print(f"  not separately identifiable from these measurements (they trade off against each other in "
                      f"{n_comb} combination(s), named in the model file's report): {len(fixed)} parameter(s), e.g. "
                      f"{', '.join(fixed[:4])}", highlight=False)


def _report_of(stage) -> dict:
    """A stage's report as a dict: parametric stages keep one, the flows a ``FitReport`` (no outlier section)."""
    rep = getattr(stage, "report_", None)
    return rep if isinstance(rep, dict) else {}


def _warn_outliers(cal, meas):
    cal = _chosen(cal)
    stage = getattr(cal, "parametric_", cal)
    rep = _report_of(stage).get("outliers")
    if not rep or not rep.get("outliers"):
        return
    # Below a micrometre a residual is rounding, not a bad measurement (exact synthetic data)
    loo = rep.get("loo_error") or []
    bad = [i for i in rep["outliers"] if i >= len(loo) or loo[i] is None or loo[i] > OUTLIER_FLOOR]
    if not bad:
        return
    lines = ", ".join(str(int(meas.lines[i])) for i in bad)
    # The flags judge the parametric stage's residuals: behind a kernel stage they may be the error that the
    # geometry does not model (an elastic arm flags its largest deflections in every fold), not bad data.
    why = ("bad measurements, or error that the geometry does not model and the kernel stage does"
           if getattr(cal, "second_", None) is not None else "bad measurements, or error that the model lacks")
    err_console.print(f"[yellow]warning:[/] {len(bad)} measurement(s) with a large leave-one-out residual of the "
                      f"parametric stage (above {1e3 * rep['threshold']:.3g} mm; {why}): line(s) {lines} of "
                      f"{meas.path}; see `diffeocal check`", highlight=False, soft_wrap=True)


FRAME_GAIN = 10.0  # a rigid motion that lowers the nominal residual this many times: another frame


def _other_frame(robot, meas) -> str | None:
    """Evidence that the measurements are in another frame than the nominal model's (a tracker's, a camera's),
    or None: the nominal residual is over 1% of the robot's reach, and a rigid motion alone (the rigid stage's
    closed-form start, ``calibrators.frames.kabsch``) lowers it :data:`FRAME_GAIN` times. Spatial robots only."""
    if getattr(robot, "dim", None) != 3 or not hasattr(robot, "transform") or len(meas.q) < 4:
        return None
    import jax
    from scipy.spatial.transform import Rotation

    from diffeocal.calibrators.frames import kabsch

    nominal = np.array(jax.vmap(robot.fk)(meas.q))
    y = meas.y[:, :3]
    rms = float(np.sqrt(np.mean(np.sum((y - nominal) ** 2, axis=1))))
    R, t = kabsch(nominal, y)
    rigid = float(np.sqrt(np.mean(np.sum((y - nominal @ R.T - t) ** 2, axis=1))))
    if rms > 0.01 * robot.reach and rms > FRAME_GAIN * rigid:
        shift = float(np.linalg.norm(y.mean(axis=0) - nominal.mean(axis=0)))
        return (f"they are {rms:.3g} m (rms) from the nominal model, and a rigid motion alone "
                f"({np.degrees(Rotation.from_matrix(R).magnitude()):.1f} deg, {shift:.3g} m) leaves {rigid:.3g} m")
    return None


def _has_frame_stage(method: str, params) -> bool:
    return method in PARAMETRIC_METHODS and (params is None or any(
        p.split(".")[0].split("[")[0] == "base" for p in params))


def _with_frames(method: str, frame: str, evidence, params, say: bool = True) -> str:
    """The method to fit: a method that starts from the nominal model in its own frame (``nominal``, ``gp``,
    ``diffeo``, ``diffeo-linear``) gets the rigid frames first (``rigid+...``) where the measurements are in
    a sensor's frame: ``--frame sensor``, or detected (:func:`_other_frame`) with ``--frame auto``. Left to
    them, kernels absorb a metres-large offset at their widest and score no better than the rigid fit.
    ``evidence()``: :func:`_other_frame`'s, computed only where it decides something (once, by the caller's
    cache)."""
    from diffeocal.compare import WITH_FRAMES

    if frame == "base" or (method not in WITH_FRAMES and _has_frame_stage(method, params)):
        return method
    evidence = evidence() if frame == "auto" else "--frame sensor"
    if evidence is None:
        return method
    if method in WITH_FRAMES:
        if frame == "auto" and say:
            console.print(f"  the measurements look like they are in another frame ({evidence}): fitting "
                          f"{WITH_FRAMES[method]}, the rigid frames first (--frame base fits {method} as it is)",
                          highlight=False)
        return WITH_FRAMES[method]
    if not _has_frame_stage(method, params):
        if frame == "sensor":
            raise ValueError(f"--frame sensor: the measurements' frame is identified by the base parameters, which "
                             f"--params {','.join(params)} leaves out: add base")
        if say:
            err_console.print(f"[yellow]warning:[/] the measurements look like they are in another frame ({evidence}); "
                              f"--params {','.join(params)} leaves that frame out: add base", highlight=False,
                              soft_wrap=True)
    return method


def _report_limits(selection, robot) -> None:
    """Say which chosen hyperparameters sit on a limit of the search (the report only printed values)."""
    from diffeocal.core.hyper import describe_limits

    found = describe_limits(selection, getattr(robot, "joint_names", None))
    if found:
        err_console.print(f"[yellow]note:[/] on a limit of the search: {'; '.join(found)}. Values on a limit mean "
                          f"that the kernels or their limits do not suit these data (the limits are in the model "
                          f"file's report)", highlight=False, soft_wrap=True)


def _report_robust(stage, meas):
    """What a robust data term did: which measurements it down-weighted (file lines)."""
    robust = getattr(stage, "robust_", None)
    if robust is None or robust.loss == "squared" or not len(robust.outliers):
        return
    lines = ", ".join(str(int(meas.lines[i])) for i in robust.outliers)
    err_console.print(f"[yellow]note:[/] the {robust.loss} loss down-weighted {len(robust.outliers)} measurement(s) "
                      f"that look like outliers: line(s) {lines} of {meas.path}", highlight=False)


DIFFEO_METHODS = ("auto", "diffeo", "diffeo-linear", "parametric+diffeo", "parametric+diffeo-linear", "rigid+diffeo",
                  "rigid+diffeo-linear")
FLOW_METHODS = ("auto", "diffeo", "parametric+diffeo", "rigid+diffeo")  # the ones that integrate a flow
KERNEL_OPTIONS = ("--joint-width", "--task-width", "--gamma", "--sigma")
# Which methods use each option: one given to a method that ignores it is an error, not silently dropped.
METHOD_OPTIONS = {**{o: DIFFEO_METHODS for o in ("--auto/--no-auto", *KERNEL_OPTIONS, "--loss", "--noise")},
                  **{o: FLOW_METHODS for o in ("--integrator", "--steps", "--max-iter", "--flow")}}


def _check_method_options(method: str, given: dict[str, object]) -> None:
    """Refuse options (given, i.e. not None) that ``method`` does not use, and kernel values beside --auto."""
    for opt, value in given.items():
        if value is not None and method not in METHOD_OPTIONS[opt]:
            raise ValueError(f"{opt.split('/')[0]} is not used by method {method}; it applies to "
                             f"{', '.join(METHOD_OPTIONS[opt])}")
    fixed = [o for o in KERNEL_OPTIONS if given.get(o) is not None]
    if given.get("--auto/--no-auto") and fixed:
        raise ValueError(f"--auto chooses kernel widths, gamma and sigma from the data, so it cannot keep the given "
                         f"{', '.join(fixed)}; drop --auto to fit with your values (the others at their defaults), "
                         f"or drop {', '.join(fixed)}")


def _diffeo_options(joint_width, task_width, gamma, sigma, integrator, steps, max_iter, auto, flow) -> dict:
    """The given options of the diffeomorphic stage (the estimators' defaults stand for the rest). Explicit
    kernel parameters switch the automatic choice off."""
    explicit = {k: v for k, v in (("joint_width", _widths(joint_width) if joint_width else None),
                                  ("task_width", task_width), ("gamma", gamma), ("sigma", sigma)) if v is not None}
    opts = {k: v for k, v in (("integrator", integrator.value if integrator else None), ("steps", steps),
                              ("max_iter", max_iter), ("flow", flow.value if flow else None)) if v is not None}
    opts.update(explicit)
    opts["auto"] = (not explicit) if auto is None else auto
    return opts


@app.command()
@_friendly_errors
def calibrate(
    robot: str = typer.Option(..., help=ROBOT_HELP),
    data: Path = typer.Option(..., help="Training " + DATA_HELP),
    out: Path = typer.Option(..., help="Model file to write (.dcal)."),
    method: str = typer.Option("auto", help="auto (diffeo or parametric+diffeo, chosen on the training data) | "
                               + METHOD_HELP),
    params: Optional[str] = typer.Option(None, help=PARAMS_HELP),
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
    task_width: Optional[float] = typer.Option(None, help="Task kernel width a in exp(-|y-y'|^2/a), m^2 (paper: 1.027)."),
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
):
    """Fit a calibrated model (default: k1 = psi o k0 o chi) to measurements and save it."""
    from diffeocal.compare import resolve_method
    from diffeocal.robots import load_robot

    _check_outputs({"--out": out}, inputs=(data, _robot_file(robot)))
    method = method if method == "rigid" else resolve_method(method, None)
    _check_method_options(method, {"--auto/--no-auto": auto, "--joint-width": joint_width, "--task-width": task_width,
                                   "--gamma": gamma, "--sigma": sigma, "--loss": loss, "--noise": noise,
                                   "--integrator": integrator, "--steps": steps, "--max-iter": max_iter,
                                   "--flow": flow})
    k0 = load_robot(robot)
    sel = _params(params, method)
    meas = _read(data, k0, columns=columns, degrees=degrees, units=units.value, ignore_orientation=ignore_orientation,
                 min_rows=max(3, k0.n_joints + 1), check_duplicates=True, exclude=exclude)
    method = _with_frames(method, frame.value, lambda: _other_frame(k0, meas), sel)
    _check_memory(method, meas)
    opts = _diffeo_options(joint_width, task_width, gamma, sigma, integrator, steps, max_iter, auto, flow)
    if noise is not None and not noise > 0:
        raise ValueError(f"--noise must be positive (metres), got {noise}")
    opts.update({k: v for k, v in (("loss", loss.value if loss else None), ("noise", noise)) if v is not None})
    if orientation_scale is not None and not orientation_scale > 0:
        raise ValueError(f"--orientation-scale must be positive (metres per radian), got {orientation_scale}")
    t0 = time.perf_counter()
    cal = _make(method, k0, sel, {**opts, "callback": _progress(t0)})
    _require_pose_support(cal, meas, method)
    if meas.pose:
        task = {"task": "pose", **({"orientation_scale": orientation_scale} if orientation_scale is not None else {})}
        cal = _make(method, k0, sel, {**opts, "callback": _progress(t0)}, task)
    elif orientation_scale is not None:
        raise ValueError("--orientation-scale weighs orientation errors; it needs full-pose data "
                         "(columns qw,qx,qy,qz)")
    what = "poses" if meas.pose else "measurements"
    console.print(f"calibrating {robot} ({k0.n_joints} joints) on {meas.q.shape[0]} {what} from {data} "
                  f"with method {method}", highlight=False)
    if opts["auto"] and "diffeo" in method:
        console.print("  choosing kernel widths, gamma and sigma by leave-one-out ...", highlight=False)
    cal.fit(meas.q, meas.y)  # full poses: y is (N, 7) and every stage was built with task="pose"
    choice = getattr(cal, "choice_", None)
    if choice:
        console.print(f"  auto: fitted {choice.get('method')}; {choice.get('reason', '')}", highlight=False)
    stage = getattr(_chosen(cal), "second_", _chosen(cal))
    chosen = getattr(stage, "selection_", None)
    steps = getattr(stage, "narrowing_", None)
    if steps and not choice:
        console.print(f"  {stage.narrowing_summary()}", highlight=False)
    if chosen is not None:
        jw = ", ".join(f"{v:.4g}" for v in chosen.joint_width)
        console.print(f"  chosen: joint widths [{jw}], task width {chosen.task_width:.4g} m^2, "
                      f"gamma {chosen.gamma:.4g}, "
                      f"sigma {chosen.sigma:.3g} m; leave-one-out rms {chosen.loo_rms:.3e} m; noise estimate "
                      f"{stage.noise_:.3e} m per coordinate", highlight=False)
        _report_limits(chosen, k0)
    rep = getattr(stage, "report_", None)
    if rep is not None and hasattr(rep, "converged"):
        colour = "green" if rep.converged else "yellow"
        console.print(f"[{colour}]{rep.message}[/]", highlight=False)
        if not rep.converged:
            err_console.print("[yellow]warning:[/] the solver did not converge; the saved model is its best iterate")
    elif isinstance(rep, dict) and rep.get("message"):
        console.print(f"  {rep['message']}", highlight=False)
    _report_frames(cal)
    _report_parameters(cal)
    pred = cal.predict(meas.q)
    train = np.linalg.norm(pred[:, :k0.dim] - meas.y[:, :k0.dim], axis=1)
    console.print(f"training error: rms {np.sqrt(np.mean(train**2)):.3e} m, max {train.max():.3e} m; "
                  f"fit {time.perf_counter() - t0:.1f} s", highlight=False)
    if meas.pose and pred.shape[1] == 7:
        ang = rotation_errors_deg(pred[:, 3:], meas.y[:, 3:])
        console.print(f"training orientation error: rms {np.sqrt(np.mean(ang**2)):.3e} deg, max {ang.max():.3e} deg",
                      highlight=False)
    _warn_outliers(cal, meas)
    _report_robust(stage, meas)
    _save_model(cal, out)
    console.print(f"wrote {out}", highlight=False)


@app.command()
@_friendly_errors
def compare(
    robot: str = typer.Option(..., help="Robot, as for calibrate."),
    data: Path = typer.Option(..., help="Training CSV: q1..qn, x,y[,z]."),
    test: Path = typer.Option(..., help="Test CSV, same columns; never used for fitting."),
    out: Path = typer.Option(Path("compare"), help="Folder for compare.json and compare.png."),
    methods: str = typer.Option("", help="Comma-separated subset of: nominal, auto, " + METHOD_HELP.replace(" |", ",")
                                + " (default: nominal, parametric, gp, parametric+gp, diffeo-linear, "
                                "parametric+diffeo-linear, diffeo, parametric+diffeo)."),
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
    from diffeocal.compare import METHOD_NAMES, compare_methods, format_table, plot_compare, resolve_method
    from diffeocal.robots import load_robot
    from diffeocal.stats import machine

    _check_outputs({"--out (compare.json)": out / "compare.json", "--out (compare.png)": out / "compare.png"},
                   inputs=(data, test, _robot_file(robot)), folders={"--out": out})
    names = [m.strip() for m in methods.split(",") if m.strip()] or list(METHOD_NAMES)
    for name in names:
        resolve_method(name, None)
    if flow is not None and not set(names) & set(FLOW_METHODS):
        raise ValueError(f"--flow is not used by the methods compared ({', '.join(names)}); it applies to "
                         f"{', '.join(m for m in FLOW_METHODS)}")
    sel = None
    if params is not None:
        staged = [n for n in names if n in PARAMETRIC_METHODS and not n.startswith("rigid")]
        if not staged:
            raise ValueError(f"--params sets the parametric stage, but none of the methods compared has one; use "
                             f"some of {', '.join(PARAMETRIC_METHODS)}")
        sel = _params(params, staged[0])
    k0 = load_robot(robot)
    kw = dict(columns=columns, degrees=degrees, units=units.value, ignore_orientation=ignore_orientation)
    tr = _read(data, k0, min_rows=max(3, k0.n_joints + 1), check_duplicates=True, **kw)
    te = _read(test, k0, quiet=True, **kw)
    if tr.pose != te.pose:
        raise ValueError(f"{data} and {test} must both hold poses or both positions (or pass --ignore-orientation)")
    orientation_scale = _orientation_scale(orientation_scale, tr.pose)
    evidence = functools.cache(lambda: _other_frame(k0, tr))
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
    from diffeocal.robots import load_robot

    _check_outputs({"--json": json_out}, inputs=(data, _robot_file(robot)))
    if not (0 < alpha < 1):
        raise ValueError(f"--alpha must be in (0, 1), got {alpha}")
    k0 = load_robot(robot)
    meas = _read(data, k0, columns=columns, degrees=degrees, units=units.value, ignore_orientation=ignore_orientation,
                 min_rows=max(3, k0.n_joints + 1), exclude=exclude)
    pose = bool(meas.pose)
    orientation_scale = _orientation_scale(orientation_scale, pose)
    if params is not None:
        sel = [p.strip() for p in params.split(",") if p.strip()]
    elif getattr(k0, "dim", None) == 3 and hasattr(k0, "transform"):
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
              **({"loo_position": rep["loo_position"][i], "loo_orientation": rep["loo_orientation"][i]} if pose else {}),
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
            units: Units = typer.Option(Units.m, help="Length unit of the output positions.")):
    """Calibrated forward kinematics k1(q) (and its Jacobian) for every row of a CSV."""
    from diffeocal.io.data import LENGTH_UNITS, joint_columns, measurement_columns

    _check_outputs({"--out": out}, inputs=(model, joints))
    cal = _load(model)
    r = cal.robot
    meas = _read(joints, r, columns=columns, degrees=degrees, positions="ignore", reach=None)
    S = _sensor_frame(cal, frame.value)
    y = cal.predict(meas.q)
    if S is not None:
        y = to_base_frame(y, S)
    scale = 1.0 / LENGTH_UNITS[units.value]
    pcols = measurement_columns(y.shape[1])
    y = np.array(y, dtype=float)
    y[:, :r.dim] *= scale
    cols = {c: y[:, i] for i, c in enumerate(pcols)}
    if jacobian:
        # Rows: the position's derivatives and, for full poses, the angular velocity (wx, wy, wz, rad per
        # joint unit) of the "hybrid" Jacobian.
        J = np.array(cal.jacobian(meas.q), dtype=float)
        rows = {2: ("x", "y"), 3: ("x", "y", "z"), 6: ("x", "y", "z", "wx", "wy", "wz")}.get(J.shape[1])
        if rows is None:
            raise NotImplementedError(f"a Jacobian with {J.shape[1]} rows has no CSV columns")
        if S is not None:
            for k in range(0, J.shape[1], 3):  # both blocks rotate: R^T J
                J[:, k:k + 3] = np.einsum("ba,kbn->kan", S[:3, :3], J[:, k:k + 3])
        J[:, :r.dim] *= scale
        rev = np.asarray(r.revolute)
        J[:, :, rev] *= np.pi / 180 if degrees else 1.0
        for a, c in enumerate(rows):
            for j, qc in enumerate(joint_columns(r.n_joints)):
                cols[f"d{c}_d{qc}"] = J[:, a, j]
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
    import jax

    from diffeocal.io.data import LENGTH_UNITS
    from diffeocal.stats import error_norms, summary

    _check_outputs({"--json": json_out}, inputs=(model, data))
    cal = _load(model)
    r = cal.robot
    meas = _read(data, r, columns=columns, degrees=degrees, units=units.value, ignore_orientation=ignore_orientation,
                 exclude=exclude)
    if meas.pose and not is_pose_model(cal):
        raise ValueError(f"full-pose evaluation needs a model calibrated on full poses: {data} has orientation "
                         f"columns, but this {cal.method} model predicts positions only. Pass --ignore-orientation "
                         f"to evaluate the positions")
    m = r.dim
    nominal = np.asarray(jax.vmap(r.fk)(meas.q))
    label = "nominal"
    if _frame_stage(cal) is not None:
        # The nominal model knows no sensor frame: put it in the one the model identified, so the row
        # shows what the rest of the calibration adds.
        nominal = to_sensor_frame(nominal, np.asarray(cal.sensor_from_base_, dtype=float))
        label = "nominal (in the identified sensor frame)"
    pred = cal.predict(meas.q)
    rows = {label: summary(error_norms(nominal, meas.y[:, :m])),
            f"calibrated ({cal.method})": summary(error_norms(pred[:, :m], meas.y[:, :m]))}
    console.print(_stats_table(f"Position error on {meas.q.shape[0]} measurements of {data}", rows,
                               LENGTH_UNITS[units.value], units.value))
    result = {"data": str(data), "n": int(meas.q.shape[0]), "unit": "m", "methods": rows}
    if meas.pose:
        from diffeocal.robots.se3 import np_transform_to_pose

        nom_pose = np_transform_to_pose(np.asarray(jax.vmap(r.transform)(meas.q)))
        if _frame_stage(cal) is not None:
            nom_pose = to_sensor_frame(nom_pose, np.asarray(cal.sensor_from_base_, dtype=float))
        nom_q = nom_pose[:, 3:]
        orows = {label: summary(rotation_errors_deg(nom_q, meas.y[:, 3:])),
                 f"calibrated ({cal.method})": summary(rotation_errors_deg(pred[:, 3:], meas.y[:, 3:]))}
        console.print(_stats_table(f"Orientation error on {meas.q.shape[0]} poses", orows, 1.0, "deg"))
        result["orientation_deg"] = orows
    if json_out:
        _write_json(json_out, result)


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

    _check_outputs({"--out": out}, inputs=(model, targets))
    if elbow not in (None, 1, -1):
        raise ValueError(f"--elbow must be +1 or -1, got {elbow}")
    if not (tol > 0 and angle_tol > 0):
        raise ValueError(f"--tol and --angle-tol must be positive, got {tol} and {angle_tol}")
    cal = _load(model)
    r = cal.robot
    tg = read_measurements(targets, 0, r.dim, units=units.value, reach=r.reach, ignore_joint_columns=True,
                           columns=columns, orientation="ignore" if ignore_orientation else "auto")
    y, pose = tg.y, tg.pose
    if pose and not is_pose_model(cal):
        raise ValueError(f"full-pose IK needs a model calibrated on full poses: {targets} has orientation columns, "
                         f"but this {cal.method} model predicts positions only; pass --ignore-orientation to solve "
                         f"for the positions")
    if is_pose_model(cal) and not pose:
        raise ValueError(f"this {cal.method} model was calibrated on full poses: its IK needs targets with "
                         f"orientation columns qw,qx,qy,qz, which {targets} lacks")
    S = _sensor_frame(cal, frame.value)
    if S is not None:
        y = to_sensor_frame(y, S)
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
