"""One honest comparison: every method fitted on the same training data, scored on the same test data.

The score of a method on a point is the Euclidean norm of its position error ``|k(q) - y|`` (metres);
a table reports its mean, median, 95th percentile and maximum over the test set, the fit time (wall
clock, compilation included: what a user waits) and the query time (predicting the whole test set once
the code is compiled; best of three). With full poses (``task="pose"``) the orientation error, the
angle of ``R^T R'`` in degrees, is scored beside it, and methods that fit positions only are reported
as such rather than scored on half the data.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

import diffeocal._x64  # noqa: F401  (float64 before any array is made)

from diffeocal import methods as _methods
from diffeocal.calibrators import Calibrator, build
from diffeocal.core.so3 import np_pose_errors, np_rotation_errors_deg
from diffeocal.resources import relieve_mappings
from diffeocal.robots.markers import n_points
from diffeocal.core.errors import error_norms, summary

METHOD_NAMES = _methods.COMPARED_BY_DEFAULT  # what compare fits unless told
ALL_METHODS = _methods.ALL
RIGID_METHODS = _methods.RIGID
STATS = ("mean", "median", "p95", "max")


def error_stats(pred, truth, points: int = 1) -> dict:
    """``{"mean", "median", "p95", "max"}`` of the per-point Euclidean errors ``|pred_i - truth_i|`` (with ``points``
    measured points per row, each row's RMS over them: :func:`diffeocal.core.errors.error_norms`)."""
    return summary(error_norms(pred, truth, points))


def pose_error_stats(pred, truth) -> tuple[dict, dict]:
    """Statistics of the position errors (metres) and of the orientation errors (degrees) of poses ``(M, 7)``."""
    dp, dr = np_pose_errors(pred, truth)
    return summary(dp), summary(np.degrees(dr))


def resolve_method(name: str, robot=None) -> str:
    """``name`` if it is a method (:mod:`diffeocal.methods`), else a ValueError naming the known ones. ``auto``
    stays ``auto``: which pipeline it fits is decided in its ``fit`` (``est.choice_`` says what and why)."""
    return _methods.get(name).name


def make_calibrator(name: str, robot, *, diffeo_options: dict | None = None, parametric_options: dict | None = None,
                    gp_options: dict | None = None, task_options: dict | None = None) -> Calibrator:
    """The estimator called ``name`` (:func:`diffeocal.calibrators.build`; ``parametric_options["params"]`` is the
    geometric stage's selection)."""
    p = dict(parametric_options or {})
    params = p.pop("params", None)
    return build(name, robot, params=params, parametric=p, diffeo=diffeo_options, gp=gp_options,
                          task=task_options)


def uncertainty_coverage(cal: Calibrator, q, y, noise: bool = True, ks=(1, 2)) -> dict:
    """How well the predicted std describes the errors on measurements ``(q, y)``: for ``k`` in ``ks`` the
    fraction of the error coordinates within ``k`` predicted stds, ``{"position": {"1": f1, "2": f2},
    "orientation": {...} (poses), "expected": {"1": 0.683, "2": 0.954}, "noise_included": noise}``.

    Coordinates: the position error per axis (``pred - y``), and for poses the rotation error's tangent
    ``log(R_y R_pred^T)`` per axis (radians, the coordinates of :meth:`Calibrator.predict_std`). With
    ``noise`` (measured test data) the std includes the model's noise estimate; without it (exact test
    positions, as in a simulation) it is the model's alone."""
    import jax.numpy as jnp
    from scipy.stats import norm

    from diffeocal.core.uncertainty import coverage

    q, y = np.asarray(q, dtype=np.float64), np.asarray(y, dtype=np.float64)
    pred, std = cal.predict(q), cal.predict_std(q, noise=noise)
    d = cal.robot.dim
    out = {"position": {str(k): coverage(pred[:, :d] - y[:, :d], std[:, :d], k) for k in ks}}
    if cal.task == "pose" and y.shape[1] == 7:
        space = cal.task_space
        e = np.asarray(space.minus(jnp.asarray(cal._to_points(y)), jnp.asarray(cal._to_points(pred))))[:, 3:]
        out["orientation"] = {str(k): coverage(e / cal.orientation_scale, std[:, 3:], k) for k in ks}
    out["expected"] = {str(k): float(2 * norm.cdf(k) - 1) for k in ks}
    out["noise_included"] = bool(noise)
    return out


def evaluate_model(cal: Calibrator, q, y) -> dict:
    """Error statistics of a fitted model and of its nominal model on measurements ``(q, y)``: ``{"positions":
    {label: S}, "orientation_deg": {label: S}}`` (orientations where ``y`` holds poses ``(M, 7)``; ``S`` as in
    :func:`error_stats`, metres or degrees). Where the model identified a sensor frame, the nominal model is
    put in it (it knows none), so that its row shows what the rest of the calibration adds, the identified tool
    point or markers included (the label says so: a marker 0.15 m from the flange is most of that row)."""
    from diffeocal.calibrators.nominal import NominalModel
    from diffeocal.core.so3 import np_apply_frame

    q, y = np.asarray(q, dtype=np.float64), np.asarray(y, dtype=np.float64)
    pose = y.shape[1] == 7
    if pose and cal.task != "pose":
        raise ValueError(f"full-pose evaluation needs a model calibrated on full poses; this {cal.method} model "
                         f"predicts positions only")
    nominal = NominalModel(cal.robot, task="pose" if pose else "position").fit(q, y).predict(q)
    label = "nominal"
    if cal.has_sensor_frame:
        nominal = np_apply_frame(cal.sensor_from_base_, nominal)
        label = "nominal (in the identified sensor frame, nominal tool point)"
    pred, m, name = cal.predict(q), cal.robot.dim, f"calibrated ({cal.method})"
    k = n_points(cal.robot)
    out = {"positions": {label: error_stats(nominal[:, :m], y[:, :m], k), name: error_stats(pred[:, :m], y[:, :m], k)}}
    if pose:
        out["orientation_deg"] = {label: summary(np_rotation_errors_deg(nominal[:, 3:], y[:, 3:])),
                                  name: summary(np_rotation_errors_deg(pred[:, 3:], y[:, 3:]))}
    return out


def _check_data(robot, q, y, what: str, task: str = "position") -> tuple[np.ndarray, np.ndarray]:
    q, y = np.asarray(q, dtype=np.float64), np.asarray(y, dtype=np.float64)
    n, m = robot.n_joints, 7 if task == "pose" else robot.dim
    if q.ndim != 2 or q.shape[1] != n:
        raise ValueError(f"{what} configurations must have shape (M, {n}), got {q.shape}")
    if y.shape != (q.shape[0], m):
        raise ValueError(f"{what} {'poses' if task == 'pose' else 'positions'} must have shape ({q.shape[0]}, {m}), "
                         f"got {y.shape}")
    if q.shape[0] == 0:
        raise ValueError(f"{what} set is empty")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(y))):
        raise ValueError(f"{what} data hold NaN or infinite values")
    return q, y


def compare_methods(robot, q_train, y_train, q_test, y_test, methods: Sequence[str] = METHOD_NAMES,
                    diffeo_options: dict | None = None, progress: Callable[[str], None] | None = None, *,
                    parametric_options: dict | None = None, gp_options: dict | None = None,
                    on_error: str = "record", return_models: bool = False, task: str = "position",
                    orientation_scale: float = 0.1, scheduler=None, n_workers: int | None = None):
    """Fit each method on ``(q_train, y_train)``, score it on ``(q_test, y_test)``.

    Returns ``{"methods": {NAME: {"test": S, "train": S, "fit_seconds": F, "query_seconds": Q}},
    "n_train", "n_test", "robot"}`` with ``S = {"mean", "median", "p95", "max"}`` in metres. A method
    that fails gets ``{"error": message, "fit_seconds": F}`` instead (``on_error="raise"`` re-raises);
    one whose solver reports no convergence is scored but gets ``"converged": False`` and ``"note"``.
    ``task="pose"``: ``y`` are poses ``(M, 7)`` (x, y, z, qw, qx, qy, qz), every method that takes them fits
    them (``orientation_scale`` metres per radian), ``S`` are position errors and ``"test_orientation_deg"``,
    ``"train_orientation_deg"`` the orientation errors in degrees; positions-only methods get an ``"error"``.
    ``auto`` (not in the default list) also gets ``"auto"``: which pipeline it fitted and why
    (:class:`~diffeocal.calibrators.auto.AutoCalibrator`'s ``choice_``).
    ``parametric_options["params"]`` selects the parameters of the parametric methods (the ``rigid`` ones fit
    the rigid frames). ``progress(message)`` is called before and after each method. With ``return_models=True`` the
    result comes as ``(result, {NAME: fitted estimator})`` (to save them, or to look inside).

    ``scheduler`` (a ``dask.distributed`` scheduler's address or ``Client``) or ``n_workers`` (a local cluster of
    that many worker processes) fit the methods in parallel, one task each (:mod:`diffeocal.cluster`); the
    result also names the cluster (``"scheduler"``). The fits are the same; their times are each worker's. A task
    whose worker dies is recorded as that method's error. The models then stay on the workers
    (``return_models`` needs the fits in this process).
    """
    if task not in ("position", "pose"):
        raise ValueError(f"task must be 'position' or 'pose', got {task!r}")
    q_train, y_train = _check_data(robot, q_train, y_train, "training", task)
    q_test, y_test = _check_data(robot, q_test, y_test, "test", task)
    methods = _check_methods(methods, on_error)
    if (scheduler is not None or n_workers is not None) and return_models:
        raise ValueError("return_models needs the fits in this process; without scheduler and n_workers they run "
                         "here")
    say = progress or (lambda msg: None)
    out = {"robot": robot.to_spec(), "n_train": int(q_train.shape[0]), "n_test": int(q_test.shape[0]), "methods": {}}
    options = {"diffeo_options": diffeo_options, "parametric_options": parametric_options,
               "gp_options": gp_options, "task": task, "orientation_scale": orientation_scale}
    jobs = [(name, name, (q_train, y_train, q_test, y_test)) for name in methods]
    entries, models, where = _run(jobs, robot, options, on_error, scheduler, n_workers, say,
                                  f"{q_train.shape[0]} measurements each")
    out["methods"] = entries
    if where is not None:
        out["scheduler"], out["workers"] = where
    return (out, models) if return_models else out


def cross_validate_methods(robot, q, y, methods: Sequence[str] = METHOD_NAMES, folds: int | np.ndarray = 5, *,
                           seed: int = 0, diffeo_options: dict | None = None, parametric_options: dict | None = None,
                           gp_options: dict | None = None, progress: Callable[[str], None] | None = None,
                           on_error: str = "record", task: str = "position", orientation_scale: float = 0.1,
                           scheduler=None, n_workers: int | None = None) -> dict:
    """K-fold cross-validation of each method on one set of measurements: every fold's model is fitted on the
    other folds and predicts its own, so every measurement is predicted once by a model that never saw it.

    ``folds``: their number ``K`` (a seeded random permutation dealt round-robin, ``seed``) or the fold of each
    measurement ``(N,)``. Returns :func:`compare_methods`' result with ``"test"`` the statistics of the ``N``
    held-out errors, ``"fold_means"`` each fold's mean, ``"fit_seconds"`` the mean fit time, ``"train"`` the
    mean over the folds of each statistic of the training error, and ``"folds"``, ``"fold_of"``, ``"n"``. A method
    fails as a whole where one of its folds fails (the error names the fold). The ``K x methods`` fits run one
    after the other here, or in parallel as one task each on a Dask cluster (``scheduler``, ``n_workers``: as
    for :func:`compare_methods`)."""
    if task not in ("position", "pose"):
        raise ValueError(f"task must be 'position' or 'pose', got {task!r}")
    q, y = _check_data(robot, q, y, "measurement", task)
    n = q.shape[0]
    if np.ndim(folds) == 0:
        k = int(folds)
        if k < 2:
            raise ValueError(f"cross-validation needs at least 2 folds, got {k}")
        from diffeocal.core.sparse import fold_ids

        fold_of = fold_ids(n, k, seed)
    else:
        fold_of = np.asarray(folds, dtype=int)
        if fold_of.shape != (n,):
            raise ValueError(f"folds: one fold per measurement ({n}), got shape {fold_of.shape}")
    ids = np.unique(fold_of)
    if ids.size < 2:
        raise ValueError("cross-validation needs at least 2 folds")
    methods = _check_methods(methods, on_error)
    say = progress or (lambda msg: None)
    options = {"diffeo_options": diffeo_options, "parametric_options": parametric_options,
               "gp_options": gp_options, "task": task, "orientation_scale": orientation_scale, "errors": True}
    jobs = [((name, int(f)), f"{name}, fold {i + 1} of {ids.size}",
             (q[fold_of != f], y[fold_of != f], q[fold_of == f], y[fold_of == f]))
            for name in methods for i, f in enumerate(ids)]
    entries, _, where = _run(jobs, robot, options, on_error, scheduler, n_workers, say,
                             f"{ids.size} folds of {n} measurements")
    out = {"robot": robot.to_spec(), "n": int(n), "n_train": f"{ids.size}-fold CV", "n_test": int(n),
           "folds": int(ids.size), "fold_of": fold_of.tolist(), "seed": seed, "methods": {}}
    for name in methods:
        parts = {f: entries[(name, int(f))] for f in ids}
        failed = [(i, e) for i, (f, e) in enumerate(parts.items()) if "error" in e]
        if failed:
            i, e = failed[0]
            out["methods"][name] = {"error": f"fold {i + 1} of {ids.size}: {e['error']}",
                                    "fit_seconds": e.get("fit_seconds")}
            continue
        err = np.zeros(n)
        for f, e in parts.items():
            err[fold_of == f] = e["test_errors"]
        entry = {"test": summary(err), "fold_means": [float(np.mean(parts[f]["test_errors"])) for f in ids],
                 "train": {s: float(np.mean([e["train"][s] for e in parts.values()])) for s in STATS},
                 "fit_seconds": float(np.mean([e["fit_seconds"] for e in parts.values()])),
                 "query_seconds": float(np.mean([e["query_seconds"] for e in parts.values()]))}
        if task == "pose":
            deg = np.zeros(n)
            for f, e in parts.items():
                deg[fold_of == f] = e["test_orientation_errors_deg"]
            entry["test_orientation_deg"] = summary(deg)
        notes = [f"fold {i + 1}: {e['note']}" for i, e in enumerate(parts.values()) if e.get("converged") is False]
        if notes:
            entry["converged"], entry["note"] = False, "; ".join(notes)
        autos = [e["auto"]["method"] for e in parts.values() if isinstance(e.get("auto"), dict) and "method" in e["auto"]]
        if autos:
            entry["auto_methods"] = autos  # auto: the pipeline each fold fitted
        out["methods"][name] = entry
        say(_outcome(f"{name} ({ids.size}-fold)", entry))
    if where is not None:
        out["scheduler"], out["workers"] = where
    return out


def _run(jobs, robot, options: dict, on_error: str, scheduler, n_workers, say, what: str):
    """``(entries, models, where)``: :func:`score_method` for each job ``(key, label, (q_train, y_train, q_test,
    y_test))``, one after the other in this process (``models`` the fitted estimators, ``where`` None), or as one
    task each on a Dask cluster (``models`` empty, ``where = (description, workers)``); ``entries`` by key, in
    the order of ``jobs``."""
    entries, models = {}, {}
    if scheduler is None and n_workers is None:
        for key, label, data in jobs:
            relieve_mappings()  # many fits in one process: keep clear of the kernel's limit on mappings
            say(f"{label}: fitting on {data[0].shape[0]} measurements")
            entry, est = score_method(key if isinstance(key, str) else key[0], robot, *data, on_error=on_error,
                                      **options)
            entries[key] = entry
            if est is not None and isinstance(key, str):  # a fold's model goes at once (its Gram factor with it)
                models[key] = est
            if isinstance(key, str):
                say(_outcome(label, entry))
        return entries, models, None
    from diffeocal.cluster import client, outcomes

    with client(scheduler, n_workers, 1, len(jobs)) as (c, where, workers):
        say(f"{len(jobs)} fit(s) on {where}, {what}")
        spec = robot.to_spec()
        calls = [((key if isinstance(key, str) else key[0], spec, *data), {"on_error": on_error, **options})
                 for key, _, data in jobs]
        for i, entry, exc in outcomes(c, score_task, calls):
            key, label, _ = jobs[i]
            if exc is not None:
                if on_error == "raise" and not _lost_task(exc):
                    raise exc
                entry = {"error": f"the task failed on the cluster ({type(exc).__name__}: {exc})",
                         "fit_seconds": None}
            entries[key] = entry
            if isinstance(key, str) or "error" in entry:
                say(_outcome(label, entry))
    return {key: entries[key] for key, _, _ in jobs}, {}, (where, workers)


def _check_methods(methods: Sequence[str], on_error: str) -> list[str]:
    methods = list(methods)
    unknown = [m for m in methods if m not in ALL_METHODS]
    if unknown or not methods:
        raise ValueError(f"unknown method(s) {', '.join(map(repr, unknown)) or '(none given)'}: "
                         f"choose among {', '.join(ALL_METHODS)}")
    if on_error not in ("record", "raise"):
        raise ValueError(f"on_error must be 'record' or 'raise', got {on_error!r}")
    return methods


def _outcome(name: str, entry: dict) -> str:
    if "error" in entry:
        return f"{name}: failed ({entry['error']})"
    return f"{name}: mean test error {entry['test']['mean']:.3e} m, fit {entry['fit_seconds']:.2f} s"


def _lost_task(exc: Exception) -> bool:
    """Whether a task never ran to its end on a worker (the worker died), as opposed to a fit that raised."""
    return type(exc).__name__ in ("KilledWorker", "CancelledError", "CommClosedError", "FutureCancelledError")


def score_task(name: str, robot_spec: dict, q_train, y_train, q_test, y_test, **options) -> dict:
    """:func:`score_method` as a task on a worker: the robot as its spec (model files' record), one BLAS
    thread, the entry only."""
    from diffeocal.cluster import single_threaded_blas
    from diffeocal.robots import from_spec

    relieve_mappings()  # a worker fits method after method
    with single_threaded_blas():
        return score_method(name, from_spec(robot_spec), q_train, y_train, q_test, y_test, **options)[0]


def score_method(name: str, robot, q_train, y_train, q_test, y_test, *, diffeo_options: dict | None = None,
                 parametric_options: dict | None = None, gp_options: dict | None = None, task: str = "position",
                 orientation_scale: float = 0.1, on_error: str = "record",
                 errors: bool = False) -> tuple[dict, Calibrator | None]:
    """``(entry, fitted estimator)`` of one method of :func:`compare_methods` (``(error entry, None)`` where it
    failed and ``on_error="record"``). ``errors``: the entry also holds each test row's error, ``"test_errors"``
    (metres; for poses also ``"test_orientation_errors_deg"``)."""
    task_options = {} if task == "position" else {"task": task, "orientation_scale": orientation_scale}
    t0 = time.perf_counter()
    est = None
    try:
        # the rigid methods fit the rigid frames whatever parameters the parametric ones are given
        p_opts = ({k: v for k, v in parametric_options.items() if k != "params"}
                  if parametric_options and name in RIGID_METHODS else parametric_options)
        est = make_calibrator(name, robot, diffeo_options=diffeo_options, parametric_options=p_opts,
                              gp_options=gp_options, task_options=task_options)
        est.fit(q_train, y_train)
        fit_seconds = time.perf_counter() - t0
        train_pred = est.predict(q_train)
        est.predict(q_test)  # warm-up: compile for the test shape
        times, pred = [], None
        for _ in range(3):
            t1 = time.perf_counter()
            pred = est.predict(q_test)
            times.append(time.perf_counter() - t1)
        if not np.all(np.isfinite(pred)):
            raise FloatingPointError("non-finite predictions on the test set")
    except Exception as e:  # one failing method must not hide the others' results
        if on_error == "raise":
            raise
        msg = f"{type(e).__name__}: {e}"
        note = _fit_message(est) if est is not None else None
        if note:
            msg += f" (fit: {note})"
        return {"error": msg, "fit_seconds": time.perf_counter() - t0}, None
    if task == "pose":
        (test, test_deg), (train, train_deg) = pose_error_stats(pred, y_test), pose_error_stats(train_pred, y_train)
        entry = {"test": test, "train": train, "test_orientation_deg": test_deg, "train_orientation_deg": train_deg}
        if errors:
            dp, dr = np_pose_errors(pred, y_test)
            entry.update(test_errors=[float(v) for v in dp], test_orientation_errors_deg=np.degrees(dr).tolist())
    else:
        k = n_points(robot)
        entry = {"test": error_stats(pred, y_test, k), "train": error_stats(train_pred, y_train, k)}
        if errors:
            entry["test_errors"] = error_norms(pred, y_test, k).tolist()
    entry.update(fit_seconds=fit_seconds, query_seconds=min(times))
    note = _fit_message(est)
    if note:  # scored anyway (the numbers say how bad), but flagged
        entry["converged"] = False
        entry["note"] = note
    if getattr(est, "choice_", None) is not None:  # auto: which pipeline it fitted, and why
        entry["auto"] = est.choice_
    return entry, est


def _fit_message(est) -> str | None:
    """The solver's own account of a fit that did not converge, if the method keeps one."""
    for stage in (est, getattr(est, "second_", None)):
        rep = getattr(stage, "report_", None)
        if rep is not None and getattr(rep, "converged", True) is False:
            return getattr(rep, "message", None)
    return None


def _label(name: str, entry: dict) -> str:
    chose = f" = {entry['auto']['method']}" if "auto" in entry else ""
    return name + chose + (" (not converged)" if entry.get("converged") is False else "")


def format_table(result: dict, title: str | None = None):
    """A ``rich.table.Table`` of the comparison: error statistics (m), fit and query times (s)."""
    from rich.table import Table

    table = Table(title=title or f"held-out position error (m), {result.get('n_train', '?')} training / "
                                 f"{result.get('n_test', '?')} test points")
    table.add_column("method", no_wrap=True)
    for s in STATS:
        table.add_column(s, justify="right", no_wrap=True)
    methods = result["methods"]
    ref = methods.get("nominal", {}).get("test", {}).get("mean")
    if ref:  # (without the nominal among the methods the column had nothing to show)
        table.add_column("vs nominal", justify="right", no_wrap=True)
    poses = any("test_orientation_deg" in r for r in methods.values())
    if poses:
        for s in ("mean", "p95"):
            table.add_column(f"orient. {s} [deg]", justify="right", no_wrap=True)
    table.add_column("fit [s]", justify="right", no_wrap=True)
    table.add_column("query [s]", justify="right", no_wrap=True)
    for name, r in methods.items():
        if "error" in r:
            table.add_row(name, f"[red]failed: {r['error']}[/red]", *[""] * (len(STATS) + bool(ref) + 1 + 2 * poses))
            continue
        t = r["test"]
        gain = [f"{ref / t['mean']:.2g}x" if t["mean"] > 0 else ""] if ref else []
        orient = [f"{r['test_orientation_deg'][s]:.4f}" for s in ("mean", "p95")] if poses else []
        table.add_row(_label(name, r), *[f"{t[s]:.2e}" for s in STATS], *gain, *orient, f"{r['fit_seconds']:.2f}",
                      f"{r['query_seconds']:.4f}")
    return table


def format_markdown(result: dict) -> str:
    """The same table as Markdown (for a README)."""
    head = "| method | " + " | ".join(STATS) + " | fit [s] | query [s] |"
    rows = [head, "|" + "---|" * (len(STATS) + 3)]
    for name, r in result["methods"].items():
        if "error" in r:
            rows.append(f"| {name} | failed: {r['error']} |" + " |" * (len(STATS) + 1))
            continue
        rows.append(f"| {_label(name, r)} | " + " | ".join(f"{r['test'][s]:.2e}" for s in STATS)
                    + f" | {r['fit_seconds']:.2f} | {r['query_seconds']:.4f} |")
    return "\n".join(rows)


def _figure(width=7.0, height=4.0):
    # A canvas of our own, not pyplot: no global backend switch, nothing left open.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=120)
    FigureCanvasAgg(fig)
    return fig


def plot_compare(result: dict, path: str | Path, title: str | None = None) -> Path:
    """Bar chart PNG: mean and 95th-percentile test error per method, log scale."""
    names = [n for n, r in result["methods"].items() if "error" not in r]
    if not names:
        raise ValueError("no successful method to plot")
    mean = [result["methods"][n]["test"]["mean"] for n in names]
    p95 = [result["methods"][n]["test"]["p95"] for n in names]
    fig = _figure(max(6.0, 1.2 * len(names) + 2), 4.2)
    ax = fig.add_subplot()
    x = np.arange(len(names))
    w = 0.38
    for off, vals, label in ((-w / 2, mean, "mean"), (w / 2, p95, "95th percentile")):
        bars = ax.bar(x + off, vals, w, label=label)
        for b, v in zip(bars, vals):
            ax.annotate(f"{v:.1e}", (b.get_x() + b.get_width() / 2, v), ha="center", va="bottom", fontsize=7)
    ax.set_yscale("log")
    ax.set_xticks(x, names, rotation=20, ha="right")
    ax.set_ylabel("test position error (m)")
    ax.set_title(title or f"{result.get('n_train', '?')} training points, {result.get('n_test', '?')} test points")
    ax.legend()
    ax.grid(axis="y", which="major", alpha=0.3)
    fig.tight_layout()
    from diffeocal.plots import save_figure

    return save_figure(fig, path)


def plot_learning_curve(curve: dict[int, dict], path: str | Path, stat: str = "mean",
                        title: str | None = None) -> Path:
    """PNG of test error ``stat`` against the number of training points, one line per method.

    ``curve``: ``{N: compare_methods result}``.
    """
    ns = sorted(curve)
    names = list(dict.fromkeys(n for N in ns for n in curve[N]["methods"]))
    fig = _figure(6.5, 4.5)
    ax = fig.add_subplot()
    for name in names:
        pts = [(N, curve[N]["methods"][name]["test"][stat]) for N in ns
               if name in curve[N]["methods"] and "error" not in curve[N]["methods"][name]]
        if pts:
            ax.plot(*zip(*pts), marker="o", label=name)
    from matplotlib.ticker import NullLocator

    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.xaxis.set_minor_locator(NullLocator())  # only the N of the curve, not 2x10^1 between them
    ax.set_xticks(ns, [str(N) for N in ns])
    ax.set_xlabel("training configurations N")
    ax.set_ylabel(f"{stat} test position error (m)")
    ax.set_title(title or "learning curve")
    ax.grid(which="major", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    from diffeocal.plots import save_figure

    return save_figure(fig, path)
