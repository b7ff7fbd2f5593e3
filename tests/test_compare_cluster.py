"""``compare`` on a Dask cluster (issue 21, item 3): the methods fitted in parallel, one task each, on a 2-worker
``LocalCluster``: the same scores as in this process, a failing method recorded beside the others, the results in
the order asked for, and the command line's ``--workers`` and ``--scheduler``."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from typer.testing import CliRunner

from diffeocal.cli import app
from diffeocal.cluster import ClusterError, outcomes, worker_env
from diffeocal.compare import compare_methods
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
    assert seen[0].startswith("4 method(s) on ") and any(m.startswith("rigid: failed") for m in seen)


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
    assert "2 method(s) on local cluster (2 worker processes" in out and "fits on local cluster" in out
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
