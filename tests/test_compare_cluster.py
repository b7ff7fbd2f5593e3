"""``compare`` on a Dask cluster (issue 21, item 3): the methods fitted in parallel, one task each, on a 2-worker
``LocalCluster``: the same scores as in this process, a failing method recorded beside the others, the results in
the order asked for, and the command line's ``--workers`` and ``--scheduler``; cross-validation of the methods on one
file (``--folds``), here and on the cluster."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from typer.testing import CliRunner

from diffeocal.cli import app
from diffeocal.cluster import ClusterError, outcomes, worker_env
from diffeocal.compare import compare_methods, cross_validate_methods
from diffeocal.datasets import rr_paper
from diffeocal.io.data import write_measurements
from diffeocal.robots import PlanarChain

runner = CliRunner()
# "rigid" needs a spatial robot: it fails on the planar arm, in a worker as here
METHODS = ["nominal", "parametric", "rigid", "diffeo-linear"]


@pytest.fixture(scope="module")
def bench():
    return rr_paper(n_grid=6, n_test=40, seed=3, noise=1e-5)


@pytest.fixture(scope="module")
def cluster():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=logging.ERROR, env=worker_env()) as c, Client(c) as client:
        yield client


def _fit(bench, **kw):
    return compare_methods(PlanarChain((1.0, 0.5)), bench.x_train, bench.y_train, bench.x_test, bench.y_test,
                           METHODS, diffeo_options={"auto": True}, **kw)


def test_methods_on_the_cluster_score_as_in_this_process(bench, cluster):
    seen = []
    here = _fit(bench)
    there = _fit(bench, scheduler=cluster, progress=seen.append)
    assert list(there["methods"]) == METHODS  # the order asked for, whatever the order of completion
    assert there["scheduler"] == cluster.scheduler.address and there["workers"] == 2
    assert "scheduler" not in here
    for name in ("nominal", "parametric", "diffeo-linear"):
        a, b = here["methods"][name], there["methods"][name]
        for s in ("mean", "max"):
            np.testing.assert_allclose(b["test"][s], a["test"][s], rtol=1e-7)
            np.testing.assert_allclose(b["train"][s], a["train"][s], rtol=1e-7, atol=1e-12)
    assert "spatial robot" in there["methods"]["rigid"]["error"] and "spatial robot" in here["methods"]["rigid"]["error"]
    assert there["methods"]["diffeo-linear"]["test"]["mean"] < 0.5 * there["methods"]["parametric"]["test"]["mean"]
    assert seen[0].startswith("4 fit(s) on ") and any(m.startswith("rigid: failed") for m in seen)


def test_a_raising_method_raises_with_on_error_raise(bench, cluster):
    with pytest.raises(ValueError, match="spatial robot"):
        _fit(bench, scheduler=cluster, on_error="raise")


def test_refusals(bench):
    with pytest.raises(ValueError, match="return_models needs the fits in this process"):
        _fit(bench, n_workers=2, return_models=True)
    with pytest.raises(ClusterError, match="--workers must be at least 1"):
        _fit(bench, n_workers=0)
    with pytest.raises(ClusterError, match="the cluster at --scheduler has its own"):
        _fit(bench, n_workers=2, scheduler="tcp://127.0.0.1:1")


def test_outcomes_report_a_task_that_raised(cluster):
    got = sorted(outcomes(cluster, divmod, [((7, 2), {}), ((1, 0), {})]), key=lambda t: t[0])
    assert got[0] == (0, (3, 1), None)
    assert got[1][1] is None and isinstance(got[1][2], ZeroDivisionError)


def test_cli_compare_with_workers_and_scheduler(bench, cluster, tmp_path):
    write_measurements(tmp_path / "train.csv", bench.x_train, bench.y_train)
    write_measurements(tmp_path / "test.csv", bench.x_test, bench.y_test)
    base = ["compare", "--robot", "planar-rr", "--data", str(tmp_path / "train.csv"), "--test",
            str(tmp_path / "test.csv"), "--methods", "nominal,parametric"]
    r = runner.invoke(app, [*base, "--out", str(tmp_path / "local"), "--workers", "2"])
    assert r.exit_code == 0, r.output
    out = " ".join(r.output.split())
    assert "2 fit(s) on local cluster (2 worker processes" in out and "fits on local cluster" in out
    res = json.loads((tmp_path / "local" / "compare.json").read_text())
    assert list(res["methods"]) == ["nominal", "parametric"] and res["workers"] == 2
    r = runner.invoke(app, [*base, "--out", str(tmp_path / "remote"), "--scheduler", cluster.scheduler.address])
    assert r.exit_code == 0, r.output
    again = json.loads((tmp_path / "remote" / "compare.json").read_text())
    assert again["methods"]["parametric"]["test"]["mean"] == pytest.approx(res["methods"]["parametric"]["test"]["mean"],
                                                                          rel=1e-9)
    r = runner.invoke(app, [*base, "--out", str(tmp_path / "bad"), "--workers", "0"])
    assert r.exit_code == 2 and "--workers must be at least 1" in " ".join(r.output.split())
    assert not (tmp_path / "bad" / "compare.json").exists()


# --- cross-validation ---------------------------------------------------------------------------------------

def test_cross_validation_predicts_every_measurement_by_a_fit_without_it(bench, cluster):
    """Each fold's model is fitted on the other folds (checked against explicit fits); a method failing on its
    folds fails as a whole and names the fold; on the cluster the same numbers come back."""
    from diffeocal.calibrators import ParametricCalibrator
    from diffeocal.core.sparse import fold_ids

    rr = PlanarChain((1.0, 0.5))
    q, y = bench.x_train, bench.y_train
    here = cross_validate_methods(rr, q, y, ["nominal", "parametric", "rigid"], 4, seed=2)
    fold_of = fold_ids(len(q), 4, 2)
    assert here["fold_of"] == fold_of.tolist() and here["folds"] == 4 and here["n"] == len(q)
    err = np.zeros(len(q))
    for f in range(4):
        test = fold_of == f
        cal = ParametricCalibrator(rr).fit(q[~test], y[~test])
        err[test] = np.linalg.norm(cal.predict(q[test]) - y[test], axis=1)
    par = here["methods"]["parametric"]
    np.testing.assert_allclose([par["test"]["mean"], par["test"]["max"]], [err.mean(), err.max()], rtol=1e-9)
    np.testing.assert_allclose(par["fold_means"], [err[fold_of == f].mean() for f in range(4)], rtol=1e-9)
    assert par["test"]["mean"] < 0.5 * here["methods"]["nominal"]["test"]["mean"]
    assert here["methods"]["rigid"]["error"].startswith("fold 1 of 4: ValueError")
    there = cross_validate_methods(rr, q, y, ["nominal", "parametric", "rigid"], fold_of, scheduler=cluster)
    assert there["scheduler"] == cluster.scheduler.address
    np.testing.assert_allclose(there["methods"]["parametric"]["test"]["mean"], par["test"]["mean"], rtol=1e-7)
    assert there["methods"]["rigid"]["error"].startswith("fold 1 of 4")
    with pytest.raises(ValueError, match="one fold per measurement"):
        cross_validate_methods(rr, q, y, ["nominal"], fold_of[:-1])
    with pytest.raises(ValueError, match="at least 2 folds"):
        cross_validate_methods(rr, q, y, ["nominal"], 1)


def test_cli_compare_folds(bench, tmp_path):
    write_measurements(tmp_path / "all.csv", bench.x_train, bench.y_train)
    base = ["compare", "--robot", "planar-rr", "--data", str(tmp_path / "all.csv"), "--methods", "nominal,parametric"]
    r = runner.invoke(app, [*base, "--folds", "3", "--out", str(tmp_path / "cv")])
    assert r.exit_code == 0, r.output
    out = " ".join(r.output.split())
    assert "3-fold cross-validation of 36 measurements" in out and "parametric, fold 3 of 3: fitting" in out
    res = json.loads((tmp_path / "cv" / "compare.json").read_text())
    assert res["folds"] == 3 and len(res["methods"]["parametric"]["fold_means"]) == 3
    assert (tmp_path / "cv" / "compare.png").stat().st_size > 1000
    for extra, match in ((["--folds", "3", "--test", str(tmp_path / "all.csv")], "give --test"), ([], "give --test"),
                         (["--folds", "1"], "at least 2"), (["--folds", "30"], "fewer than two per fold")):
        r = runner.invoke(app, [*base, *extra, "--out", str(tmp_path / "bad")])
        assert r.exit_code == 2 and match in " ".join(r.output.split()), r.output
    assert not (tmp_path / "bad").exists()


def test_table_shows_the_nominal_ratio_only_with_the_nominal_model():
    from rich.console import Console

    from diffeocal.compare import STATS, format_table

    row = {"test": {s: 1e-4 for s in STATS}, "fit_seconds": 1.0, "query_seconds": 0.01}
    nominal = {"test": {s: 1e-2 for s in STATS}, "fit_seconds": 0.0, "query_seconds": 0.01}
    for methods, shown in (({"parametric": row}, False), ({"nominal": nominal, "parametric": row}, True)):
        table = format_table({"methods": {**methods, "gp": {"error": "boom"}}})
        console = Console(width=250, record=True)
        console.print(table)
        text = console.export_text()
        assert ("vs nominal" in text) is shown and ("1e+02x" in text) is shown and "failed: boom" in text
