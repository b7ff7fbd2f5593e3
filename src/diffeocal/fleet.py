"""Many robots, one model each, on a Dask cluster (``diffeocal fleet``): a fleet of arms of one type, or a
nightly batch of measurement files.

Each measurement file is one task on a ``dask.distributed`` cluster: a local one by default (worker processes
on this machine, one thread each), or the scheduler at an address. A task reads its file with the same reader
and checks as ``diffeocal calibrate``, holds out a seeded random fraction of the rows, fits the method on the
others (``auto`` by default, with its kernels chosen by leave-one-out, as ``calibrate`` does), measures the
held-out error, and writes the model to ``OUT/<stem>.dcal`` atomically. The model written is the one fitted
without the held-out rows, so the held-out error in the summary is that model's. A failure of one robot (a
corrupt file, too few rows, a fit that fails, a worker that dies) is caught and reported with its error; the
others go on. The results are one table, ``OUT/fleet.csv`` and ``OUT/fleet.json``, written atomically at the
end.

With ``scheduler=ADDRESS`` the workers read the measurement files and write the models at the same paths as
this process names them: the data and output folders must be on a file system that they share. The robot
travels as its spec (the model files' robot record), so a robot file need not be visible to them.
"""

from __future__ import annotations

import csv
import io
import json
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

import diffeocal._x64  # noqa: F401  (float64, here and in every worker: unpickling a task imports this module)
from diffeocal import methods as _methods
from diffeocal.cluster import client as dask_client
from diffeocal.cluster import outcomes, single_threaded_blas, worker_address
from diffeocal.cluster import worker_env, worker_state  # noqa: F401  (the fleet's API before diffeocal.cluster)
from diffeocal.io.atomic import _same_file, atomic_write
from diffeocal.io.files import one_line
from diffeocal.robots.markers import n_points

HOLDOUT = 0.2  # share of each file's rows held out for the held-out error
SUMMARY_CSV, SUMMARY_JSON = "fleet.csv", "fleet.json"
MODEL_SUFFIX = ".dcal"


class FleetInterrupted(KeyboardInterrupt):
    """A fleet run stopped by Ctrl-C: ``result`` holds the robots that finished (their models written) and the
    others as ``"interrupted"``; its summary files were written before this was raised."""

    def __init__(self, result: "FleetResult"):
        super().__init__("fleet interrupted")
        self.result = result


class FleetError(ValueError):
    """A fleet that cannot be run as given (no files, outputs that would clash, no cluster); the message says
    why. Errors of single robots are never raised: they are reported in their :class:`RobotResult`."""


@dataclass(frozen=True)
class RobotResult:
    """One robot's calibration. Lengths in metres; ``test`` and ``nominal_test`` are the held-out position
    errors (``mean``, ``median``, ``p95``, ``max``) of the saved model and of the nominal model."""

    file: str
    status: str  # "ok", "failed" or "interrupted" (the run stopped before it finished)
    error: str | None = None
    model: str | None = None
    method: str | None = None  # the method fitted (``auto``'s name; ``rigid+X`` where the frames were added)
    n: int = 0  # rows read
    n_train: int = 0
    n_test: int = 0
    train_rms: float | None = None
    train_max: float | None = None
    test: dict | None = None
    nominal_test: dict | None = None
    seconds: float = 0.0
    worker: str | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def row(self) -> dict:
        """The flat record of the summary table (CSV columns; empty where not known)."""
        t, nt = self.test or {}, self.nominal_test or {}
        return {"file": self.file, "status": self.status, "error": self.error or "", "n": self.n,
                "n_train": self.n_train, "n_test": self.n_test, "method": self.method or "",
                "train_rms": self.train_rms, "heldout_mean": t.get("mean"), "heldout_p95": t.get("p95"),
                "heldout_max": t.get("max"), "nominal_heldout_mean": nt.get("mean"), "model": self.model or "",
                "seconds": round(self.seconds, 3), "worker": self.worker or ""}


@dataclass(frozen=True)
class FleetResult:
    """Every robot's :class:`RobotResult`, in the order of the input files, and where the summary went."""

    robots: tuple[RobotResult, ...]
    csv: Path
    json: Path
    scheduler: str
    workers: int
    seconds: float

    @property
    def ok(self) -> tuple[RobotResult, ...]:
        return tuple(r for r in self.robots if r.ok)

    @property
    def failed(self) -> tuple[RobotResult, ...]:
        return tuple(r for r in self.robots if not r.ok)


def fleet_files(data_dir: str | Path, pattern: str = "*.csv") -> list[Path]:
    """The measurement files of ``data_dir`` that match ``pattern`` (a glob, not recursive), sorted by name."""
    d = Path(data_dir)
    if not d.is_dir():
        raise FleetError(f"--data-dir {d}: {'is not a folder' if d.exists() else 'does not exist'}")
    files = sorted(p for p in d.glob(pattern) if p.is_file())
    if not files:
        raise FleetError(f"--data-dir {d}: no file matches --pattern {pattern!r}")
    return files


def model_paths(files: Sequence[str | Path], out_dir: str | Path) -> list[Path]:
    """``out_dir/<stem>.dcal`` for each file, once it is known that no output is an input and that no two
    inputs share a model file (``a.csv`` and ``a.txt``); raises :class:`FleetError` naming the files."""
    files = [Path(f) for f in files]
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise FleetError(f"--out {out}: is a file, not a folder")
    models = [out / (f.stem + MODEL_SUFFIX) for f in files]
    seen: dict[str, Path] = {}
    for f, m in zip(files, models):
        if m.name in seen:
            raise FleetError(f"{seen[m.name]} and {f} would both write the model {m}: rename one, or narrow "
                             f"--pattern")
        seen[m.name] = f
    for o in [*models, out / SUMMARY_CSV, out / SUMMARY_JSON]:
        for f in files:
            if _same_file(o, f):
                raise FleetError(f"--out {out}: the output {o.name} would overwrite the input {f} (a summary of an "
                                 f"earlier run in --data-dir?); write to another folder or narrow --pattern")
    return models


# --- one robot, in a worker ----------------------------------------------------------------------------------


def fit_method(method: str, frame: str, robot, q, y, params=None) -> tuple[str, tuple[str, ...]]:
    """The method to fit and notes about the choice, as ``diffeocal calibrate`` decides it
    (:func:`diffeocal.methods.with_frames`)."""
    from diffeocal.calibrators.frames import other_frame_evidence

    choice = _methods.with_frames(method, frame, lambda: other_frame_evidence(robot, q, y), params)
    return choice.method, tuple(n for n in (choice.note, choice.warning) if n)


def holdout_split(n: int, fraction: float, seed: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Training and held-out row indices: ``round(fraction * n)`` rows (at least one where ``fraction > 0``)
    drawn by a generator seeded with ``seed`` and the file's name, so that a file's split is the same whatever
    else is in the fleet and in whichever order the tasks run."""
    k = 0 if fraction <= 0 else max(1, int(round(fraction * n)))
    rng = np.random.default_rng([seed, zlib.crc32(name.encode("utf-8"))])
    perm = rng.permutation(n)
    return np.sort(perm[k:]), np.sort(perm[:k])


def calibrate_file(path: str | Path, robot_spec: dict, model_path: str | Path, *, method: str = "auto",
                   params=None, columns=None, degrees: bool = False, units: str = "m",
                   ignore_orientation: bool = False, frame: str = "auto", holdout: float = HOLDOUT,
                   seed: int = 0) -> RobotResult:
    """Calibrate one robot from one file and write its model: the task :func:`calibrate_fleet` runs on a
    worker. Never raises for the robot's own failures (returns ``status="failed"`` with the message, which
    names the file); only Ctrl-C and the like pass through."""
    t0 = time.perf_counter()
    path, model_path = Path(path), Path(model_path)
    worker = worker_address()
    n = n_train = n_test = 0
    try:
        import jax

        # this module's import (the worker unpickling this function) set float64; another task on a shared
        # worker may have turned it off since
        if not jax.config.jax_enable_x64:  # pragma: no cover
            raise RuntimeError("JAX float64 is off in this worker; diffeocal needs it")
        from diffeocal.resources import relieve_mappings

        relieve_mappings()  # a worker fits file after file: keep clear of the kernel's limit on mappings
        with single_threaded_blas():
            return _calibrate_file(path, robot_spec, model_path, t0, worker, method=method, params=params,
                                   columns=columns, degrees=degrees, units=units,
                                   ignore_orientation=ignore_orientation, frame=frame, holdout=holdout, seed=seed)
    except Exception as e:
        from diffeocal.io.data import DataFileError

        text = one_line(e, 400)
        if not (isinstance(e, DataFileError) or str(path) in text):  # the reader's messages name the file already
            text = f"{path}: {type(e).__name__}: {text}"
        return RobotResult(file=str(path), status="failed", error=text, n=n, n_train=n_train, n_test=n_test,
                           seconds=time.perf_counter() - t0, worker=worker)


def _calibrate_file(path: Path, robot_spec: dict, model_path: Path, t0: float, worker, *, method, params, columns,
                    degrees, units, ignore_orientation, frame, holdout, seed) -> RobotResult:
    from diffeocal.calibrators import build
    from diffeocal.calibrators.nominal import NominalModel
    from diffeocal.io.data import DataFileError, angle_limit, read_measurements
    from diffeocal.resources import check_fit_memory
    from diffeocal.robots import from_spec
    from diffeocal.core.errors import error_norms, summary

    robot = from_spec(robot_spec)
    min_rows = max(3, robot.n_joints + 1)  # calibrate's minimum, for the training part
    meas = read_measurements(path, robot.n_joints, robot.dim, revolute=robot.revolute, degrees=degrees, units=units,
                             excludable=False, columns=columns, joint_names=getattr(robot, "joint_names", None),
                             orientation="ignore" if ignore_orientation else "auto", reach=robot.reach,
                             min_rows=min_rows, check_duplicates=True, angle_limit=angle_limit(robot))
    n = len(meas.q)
    train, test = holdout_split(n, holdout, seed, path.name)
    if len(train) < min_rows:
        raise DataFileError(f"{path}: {n} rows; holding out {len(test)} of them for the held-out error leaves "
                            f"{len(train)}, fewer than the {min_rows} a fit of {robot.n_joints} joints needs "
                            f"(measure more postures, or lower the held-out fraction {holdout:g})")
    q, y = meas.q[train], meas.y[train]
    fitted, notes = fit_method(method, frame, robot, q, y, params)
    if meas.pose and not _methods.get(fitted).poses:
        raise ValueError(f"{path} has orientation columns, but method {fitted!r} fits positions only (ignore the "
                         f"orientations to calibrate on the positions alone)")
    check_fit_memory(fitted, len(q), 6 if meas.pose else y.shape[1])
    task = {"task": "pose"} if meas.pose else None
    cal = build(fitted, robot, params=params, diffeo={"auto": True}, task=task)  # calibrate's default: --auto
    cal.fit(q, y)
    dim, k = robot.dim, n_points(robot)
    train_err = error_norms(cal.predict(q)[:, :dim], y[:, :dim], k)
    test_stats = nominal_stats = None
    if len(test):
        qt, yt = meas.q[test], meas.y[test]
        test_stats = summary(error_norms(cal.predict(qt)[:, :dim], yt[:, :dim], k))
        nominal = NominalModel(robot, **(task or {})).fit(q, y)
        nominal_stats = summary(error_norms(nominal.predict(qt)[:, :dim], yt[:, :dim], k))
    lines = meas.lines[train]
    fit_summary = cal.summary()
    fitted = fit_summary.method or fitted  # auto: the pipeline it chose
    notes = notes + tuple(n.text for n in fit_summary.notes(
        lambda idx: f"line(s) {', '.join(str(int(lines[i])) for i in idx)} of {path}",
        getattr(robot, "joint_names", None)))
    cal.save(model_path)  # atomically (io.modelfile.write_model)
    return RobotResult(file=str(path), status="ok", model=str(model_path), method=fitted, n=n, n_train=len(train),
                       n_test=len(test), train_rms=float(np.sqrt(np.mean(train_err ** 2))),
                       train_max=float(train_err.max()), test=test_stats, nominal_test=nominal_stats,
                       seconds=time.perf_counter() - t0, worker=worker, notes=notes)


# --- the fleet, from this process ----------------------------------------------------------------------------


def calibrate_fleet(files: Sequence[str | Path], robot, out_dir: str | Path, *, method: str = "auto",
                    params=None, columns=None, degrees: bool = False, units: str = "m",
                    ignore_orientation: bool = False, frame: str = "auto", holdout: float = HOLDOUT, seed: int = 0,
                    scheduler=None, n_workers: int | None = None, threads_per_worker: int = 1,
                    progress: Callable[[RobotResult, int, int], None] | None = None) -> FleetResult:
    """One model per measurement file, fitted on a Dask cluster; see the module's docstring.

    ``robot``: a robot model or a ``--robot`` value (``load_robot``). ``scheduler``: None (a local cluster of
    ``n_workers`` processes, default one per core up to the number of files), a scheduler address
    (``tcp://host:8786``) or a ``distributed.Client``. ``progress(result, done, total)`` is called here as each
    robot finishes. Outputs: ``out_dir/<stem>.dcal`` per robot that succeeded (folder created if absent),
    ``out_dir/fleet.csv`` and ``out_dir/fleet.json``. Raises :class:`FleetError` (nothing fitted) for outputs
    that would overwrite an input, an unknown method, a held-out fraction outside [0, 1) or no cluster."""
    from diffeocal.robots import load_robot

    files = [Path(f) for f in files]
    if not files:
        raise FleetError("no measurement files")
    if not 0 <= holdout < 1:
        raise FleetError(f"--holdout must be in [0, 1), got {holdout:g}")
    method = _methods.get(method).name
    if method == "nominal":
        raise FleetError("method nominal fits nothing and saves no model; choose a calibration method")
    from diffeocal.io.data import mapped_points
    from diffeocal.robots.markers import with_points

    k0 = load_robot(robot) if isinstance(robot, str) else robot
    k0 = with_points(k0, mapped_points(columns)) if n_points(k0) == 1 else k0  # --columns p1=..;p2=..
    spec = k0.to_spec()
    out = Path(out_dir)
    models = model_paths(files, out)
    kw = {"method": method, "params": params, "columns": columns, "degrees": degrees, "units": units,
          "ignore_orientation": ignore_orientation, "frame": frame, "holdout": holdout, "seed": seed}
    t0 = time.perf_counter()
    results: list[RobotResult | None] = [None] * len(files)
    where, workers, stopped = None, 0, False
    try:
        with dask_client(scheduler, n_workers, threads_per_worker, len(files), error=FleetError) as (c, where,
                                                                                                    workers):
            out.mkdir(parents=True, exist_ok=True)  # once a cluster is there to fill it
            calls = [((str(f), spec, str(m)), kw) for f, m in zip(files, models)]
            for done, (i, r, exc) in enumerate(outcomes(c, calibrate_file, calls), 1):
                if exc is not None:  # the task never returned: its worker died (KilledWorker), or unpickling failed
                    r = RobotResult(file=str(files[i]), status="failed",
                                    error=f"{files[i]}: the task failed on the cluster ({type(exc).__name__}: "
                                          f"{one_line(exc, 300)})")
                results[i] = r
                if progress is not None:
                    progress(r, done, len(files))
    except KeyboardInterrupt:
        # The finished robots' models are written (each atomically, as its task ended), and a task stopped midway
        # may have written its own: the summary must say which are which, not describe the last run's models.
        if not any(r is not None for r in results) and not out.is_dir():
            raise
        stopped = True
        results = [r if r is not None else RobotResult(
            file=str(f), status="interrupted", error=f"{f}: the run was interrupted before this robot finished; "
                                                     f"its model file {m.name} may be the new one or the one before")
            for r, f, m in zip(results, files, models)]
    res = FleetResult(robots=tuple(results), csv=out / SUMMARY_CSV, json=out / SUMMARY_JSON, scheduler=where,
                      workers=workers, seconds=time.perf_counter() - t0)
    write_summary(res, {"robot": robot if isinstance(robot, str) else spec.get("kind"),
                        **{k: v for k, v in kw.items() if k != "columns"}, "columns": columns})
    if stopped:
        raise FleetInterrupted(res)
    return res


def _json_value(v):
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v


def write_summary(res: FleetResult, settings: dict | None = None) -> None:
    """``fleet.csv`` (one row per robot, :meth:`RobotResult.row`) and ``fleet.json`` (the settings, the cluster,
    and every field of every record), each written atomically."""
    rows = [r.row() for r in res.robots]
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    for row in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    with atomic_write(res.csv, "w", newline="") as f:
        f.write(buf.getvalue())
    doc = {"settings": settings or {}, "scheduler": res.scheduler, "workers": res.workers,
           "seconds": res.seconds, "ok": len(res.ok), "failed": len(res.failed), "unit": "m",
           "robots": [{k: _json_value(v) for k, v in asdict(r).items()} for r in res.robots]}
    with atomic_write(res.json, "w") as f:
        f.write(json.dumps(doc, indent=1, default=_json_value) + "\n")
