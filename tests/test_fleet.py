"""``diffeocal fleet`` and :func:`diffeocal.fleet.calibrate_fleet` on a 2-worker ``LocalCluster``: one model per
measurement file, a corrupt file and a too-short one reported with their errors while the others are written,
the summary files, the exit statuses, and the refusals before any fit."""

from __future__ import annotations

import csv
import json
import logging

import numpy as np
import pytest
from typer.testing import CliRunner

from diffeocal.cli import app
from diffeocal.datasets import rr_paper
from diffeocal.fleet import FleetError, calibrate_fleet, fleet_files, holdout_split, model_paths, worker_env, worker_state
from diffeocal.io.data import write_measurements

runner = CliRunner()
ARMS = ("arm0", "arm1", "arm2")
METHOD = "parametric"  # seconds per fit; the fleet machinery is the same for every method


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Three planar RR arms (the paper's elasto-geometric arm at three scales, 49 noisy grid postures each), a
    file with a NaN and a file too short for a held-out split."""
    d = tmp_path_factory.mktemp("fleet-data")
    for s, name in enumerate(ARMS):
        b = rr_paper(n_grid=7, n_test=1, seed=s, noise=1e-5, scale=1 + 0.05 * s)
        write_measurements(d / f"{name}.csv", b.x_train, b.y_train)
    (d / "corrupt.csv").write_text("q1,q2,x,y\n0.1,0.2,1.2,0.3\n0.3,nan,1.1,0.2\n0.5,0.6,0.9,0.4\n")
    b = rr_paper(n_grid=2, n_test=1)
    write_measurements(d / "short.csv", b.x_train[:3], b.y_train[:3])
    return d


@pytest.fixture(scope="module")
def fleet(data, tmp_path_factory):
    """The library on its default: a local cluster it starts itself (2 worker processes)."""
    out = tmp_path_factory.mktemp("fleet-out")
    seen = []
    res = calibrate_fleet(fleet_files(data), "planar-rr", out, method=METHOD, n_workers=2,
                          progress=lambda r, done, total: seen.append((r.file, done, total)))
    return res, out, seen


@pytest.fixture(scope="module")
def cluster():
    """A 2-worker local cluster for the command line's --scheduler (started after the library's has closed)."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=logging.ERROR, env=worker_env()) as c, Client(c) as client:
        yield c, client


def _by_name(res):
    return {r.file.rsplit("/", 1)[-1]: r for r in res.robots}


def test_good_robots_get_models_that_load_and_predict(fleet, data):
    from diffeocal import load_model
    from diffeocal.io.data import read_measurements

    res, out, _ = fleet
    rs = _by_name(res)
    assert res.workers == 2 and "local cluster" in res.scheduler
    for name in ARMS:
        r = rs[f"{name}.csv"]
        assert r.ok, r.error
        assert r.model == str(out / f"{name}.dcal") and (r.n, r.n_train, r.n_test) == (49, 39, 10)
        cal = load_model(r.model)
        meas = read_measurements(data / f"{name}.csv", 2, 2)
        train, test = holdout_split(49, 0.2, 0, f"{name}.csv")
        # the summary's held-out error is the saved model's, on the rows it was not fitted on
        err = np.linalg.norm(cal.predict(meas.q[test]) - meas.y[test], axis=1)
        assert np.isclose(err.mean(), r.test["mean"], rtol=1e-9) and np.isclose(err.max(), r.test["max"], rtol=1e-9)
        # and a parametric fit beats the nominal model on this arm (its link lengths are scaled)
        assert r.test["mean"] < 0.7 * r.nominal_test["mean"]
    assert sorted(p.name for p in out.glob("*.dcal")) == [f"{n}.dcal" for n in ARMS]


def test_failed_robots_are_reported_with_their_errors(fleet):
    res, out, seen = fleet
    rs = _by_name(res)
    bad = rs["corrupt.csv"]
    assert bad.status == "failed" and "corrupt.csv" in bad.error and "line 3, column q2" in bad.error
    short = rs["short.csv"]
    assert short.status == "failed" and "short.csv" in short.error and "holding out 1" in short.error
    assert bad.model is None and not (out / "corrupt.dcal").exists() and not (out / "short.dcal").exists()
    assert len(res.ok) == 3 and len(res.failed) == 2
    # progress: once per robot, as each finished, counting up to the total
    assert sorted(f.rsplit("/", 1)[-1] for f, _, _ in seen) == sorted(rs) and [d for _, d, _ in seen] == [1, 2, 3, 4, 5]


def test_summary_files(fleet, data):
    res, out, _ = fleet
    rows = list(csv.DictReader((out / "fleet.csv").open()))
    assert [r["file"] for r in rows] == [str(p) for p in fleet_files(data)]  # input order, not finishing order
    for row in rows:
        ok = row["file"].endswith(tuple(f"{n}.csv" for n in ARMS))
        assert row["status"] == ("ok" if ok else "failed")
        assert (row["error"] == "") == ok and (row["model"] != "") == ok
        if ok:
            assert float(row["heldout_mean"]) <= float(row["heldout_p95"]) <= float(row["heldout_max"])
            assert row["method"] == METHOD and int(row["n"]) == 49 and float(row["seconds"]) > 0
    doc = json.loads((out / "fleet.json").read_text())
    assert doc["ok"] == 3 and doc["failed"] == 2 and doc["workers"] == 2 and doc["unit"] == "m"
    assert doc["settings"]["method"] == METHOD and doc["settings"]["holdout"] == 0.2
    by_file = {r["file"]: r for r in doc["robots"]}
    for r in res.robots:
        assert by_file[r.file]["status"] == r.status and by_file[r.file]["test"] == r.test
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporary file behind


def test_workers_compute_in_float64_with_one_blas_thread(cluster):
    _, client = cluster
    states = client.run(worker_state)  # on every worker
    assert len(states) == 2
    for s in states.values():
        assert s["x64"] and s["dtype"] == "float64" and s["openblas_env"] == "1"
        assert all(n == 1 for n in s["blas_threads"]), s
        import jax

        # the run's compilation cache (conftest), shared with the workers: they compile each program once
        assert s["cache_dir"] == jax.config.jax_compilation_cache_dir


def test_cli_reports_failures_and_exits_1(cluster, data, tmp_path):
    c, _ = cluster
    before = {p.name: p.read_bytes() for p in data.iterdir()}
    r = runner.invoke(app, ["fleet", "--data-dir", str(data), "--robot", "planar-rr", "--out", str(tmp_path / "o"),
                            "--scheduler", c.scheduler_address, "--method", METHOD])
    assert r.exit_code == 1, r.output
    assert "3 of 5 calibrated" in r.output and "failed" in r.output and "corrupt.csv" in r.output
    assert "line 3, column q2" in r.output and "Traceback" not in r.output
    assert sorted(p.name for p in (tmp_path / "o").glob("*.dcal")) == [f"{n}.dcal" for n in ARMS]
    assert {p.name: p.read_bytes() for p in data.iterdir()} == before  # inputs untouched


def test_cli_exits_0_when_every_robot_calibrates(cluster, data, tmp_path):
    c, _ = cluster
    r = runner.invoke(app, ["fleet", "--data-dir", str(data), "--robot", "planar-rr", "--out", str(tmp_path),
                            "--scheduler", c.scheduler_address, "--method", METHOD, "--pattern", "arm*.csv",
                            "--holdout", "0.3", "--seed", "5"])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "fleet.json").read_text())
    assert doc["ok"] == 3 and {x["n_test"] for x in doc["robots"]} == {15}


@pytest.mark.parametrize("extra,match", [
    (["--pattern", "*.nothing"], "no file matches --pattern"),
    (["--holdout", "1.5"], "--holdout must be in [0, 1)"),
    (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "--workers sets the size of the local cluster"),
    (["--method", "magic"], "unknown method 'magic'"),
])
def test_cli_usage_errors_exit_2_before_any_fit(data, tmp_path, extra, match):
    r = runner.invoke(app, ["fleet", "--data-dir", str(data), "--robot", "planar-rr", "--out", str(tmp_path / "o"),
                            *extra])
    assert r.exit_code == 2, r.output
    assert match in " ".join(r.output.split()) and "Traceback" not in r.output
    assert not (tmp_path / "o" / "fleet.csv").exists()


def test_outputs_never_overwrite_inputs(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    for name in ("a.csv", "a.txt", "fleet.csv"):
        (d / name).write_text("q1,q2,x,y\n")
    with pytest.raises(FleetError, match="a.csv and .*a.txt would both write the model"):
        model_paths([d / "a.csv", d / "a.txt"], tmp_path / "o")
    with pytest.raises(FleetError, match="the output fleet.csv would overwrite the input"):
        model_paths(fleet_files(d), d)
    r = runner.invoke(app, ["fleet", "--data-dir", str(d), "--robot", "planar-rr", "--out", str(d)])
    assert r.exit_code == 2 and "would overwrite the input" in r.output
    assert (d / "fleet.csv").read_text() == "q1,q2,x,y\n"


def test_holdout_split_is_seeded_per_file():
    a = holdout_split(50, 0.2, 0, "arm0.csv")
    assert len(a[1]) == 10 and len(a[0]) == 40 and not set(a[0]) & set(a[1])
    assert all(np.array_equal(x, y) for x, y in zip(a, holdout_split(50, 0.2, 0, "arm0.csv")))
    assert not np.array_equal(a[1], holdout_split(50, 0.2, 0, "arm1.csv")[1])
    assert not np.array_equal(a[1], holdout_split(50, 0.2, 1, "arm0.csv")[1])
    assert len(holdout_split(50, 0.0, 0, "x")[1]) == 0


class _Unloadable:
    """Pickles, but fails to unpickle (``int("unloadable")``): a task that the cluster cannot load, as where the
    scheduler or a worker runs another environment (the error surfaces on the future, not in the task)."""

    def __reduce__(self):
        return int, ("unloadable",)


class _RobotThatNoWorkerCanLoad:
    n_joints, dim = 2, 2

    def to_spec(self):
        return {"kind": "planar", "lengths": [1.0, 0.5], "extra": _Unloadable()}


def test_a_task_that_fails_on_the_cluster_is_reported_not_raised(cluster, data, tmp_path):
    _, client = cluster
    res = calibrate_fleet([data / "arm0.csv", data / "arm1.csv"], _RobotThatNoWorkerCanLoad(), tmp_path,
                          scheduler=client)
    assert [r.status for r in res.robots] == ["failed", "failed"]
    for r, name in zip(res.robots, ("arm0.csv", "arm1.csv")):
        assert name in r.error and "the task failed on the cluster" in r.error and "deserializ" in r.error
    assert json.loads((tmp_path / "fleet.json").read_text())["failed"] == 2


@pytest.mark.slow
def test_benchmark_quick_run(tmp_path):
    import importlib

    bench = importlib.import_module("benchmarks.fleet")
    assert bench.main(["--quick", "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "fleet.json").read_text())
    assert rep["ok"] == 3 and rep["failed"] == 1 and "header has 9" in rep["robots"][-1]["error"]
    assert all(r["test"]["mean"] < 0.5 * r["nominal_test"]["mean"] for r in rep["robots"] if r["status"] == "ok")


def test_an_interrupted_fleet_says_which_models_are_new(data, tmp_path, monkeypatch):
    """Ctrl-C after one robot of three: its model is written and the summary lists it, the others are marked
    'interrupted' (their model files may be new or old), and the command line says so instead of claiming that
    nothing was written."""
    import contextlib

    import diffeocal.fleet as fleet_mod
    from diffeocal.fleet import FleetInterrupted, RobotResult

    files = [data / "arm0.csv", data / "arm1.csv", data / "arm2.csv"]

    @contextlib.contextmanager
    def no_cluster(*args, **kwargs):
        yield None, "no cluster (test)", 1

    def one_then_ctrl_c(client, fn, calls):
        (args, kw), = calls[:1]
        yield 0, fn(*args, **kw), None
        raise KeyboardInterrupt

    monkeypatch.setattr(fleet_mod, "dask_client", no_cluster)
    monkeypatch.setattr(fleet_mod, "outcomes", one_then_ctrl_c)
    with pytest.raises(FleetInterrupted) as e:
        calibrate_fleet(files, "planar-rr", tmp_path, method=METHOD)
    status = [r.status for r in e.value.result.robots]
    assert status == ["ok", "interrupted", "interrupted"] and isinstance(e.value.result.robots[1], RobotResult)
    rows = list(csv.DictReader((tmp_path / "fleet.csv").open()))
    assert [r["status"] for r in rows] == status and (tmp_path / "arm0.dcal").exists()
    r = CliRunner().invoke(app, ["fleet", "--data-dir", str(data), "--robot", "planar-rr", "--out",
                                 str(tmp_path / "cli"), "--method", METHOD])
    assert r.exit_code == 130, r.output
    said = " ".join(r.output.split())
    assert "1 of" in said and "had finished" in said and "stopped before writing" not in said
