"""The command line end to end on a small case, and its error messages."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from diffeocal.cli import app
from diffeocal.io.data import read_measurements, write_csv, write_measurements

runner = CliRunner()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, small_bench):
    d = tmp_path_factory.mktemp("cli")
    write_measurements(d / "train.csv", small_bench.x_train, small_bench.y_train)
    write_measurements(d / "test.csv", small_bench.x_test, small_bench.y_test)
    r = runner.invoke(app, ["calibrate", "--robot", "planar-rr", "--data", str(d / "train.csv"),
                            "--out", str(d / "m.dcal"), "--no-auto"])
    assert r.exit_code == 0, r.output
    return d


def test_calibrate_reports_progress_and_writes_model(workdir):
    assert (workdir / "m.dcal").is_file()


def test_predict_and_jacobian(workdir, small_bench):
    r = runner.invoke(app, ["predict", "--model", str(workdir / "m.dcal"), "--joints", str(workdir / "test.csv"),
                            "--out", str(workdir / "y.csv"), "--jacobian"])
    assert r.exit_code == 0, r.output
    header = (workdir / "y.csv").read_text().splitlines()[0].split(",")
    assert header == ["x", "y", "dx_dq1", "dx_dq2", "dy_dq1", "dy_dq2"]
    y = np.loadtxt(workdir / "y.csv", delimiter=",", skiprows=1)
    err = np.linalg.norm(y[:, :2] - small_bench.y_test, axis=1)
    assert err.mean() < 1e-3
    # joint columns named by the file (--columns): the Jacobian's denominators carry those names
    text = (workdir / "test.csv").read_text().replace("q1,q2", "shoulder,elbow", 1)
    (workdir / "named.csv").write_text(text)
    r = runner.invoke(app, ["predict", "--model", str(workdir / "m.dcal"), "--joints", str(workdir / "named.csv"),
                            "--columns", "q=shoulder,elbow", "--out", str(workdir / "yn.csv"), "--jacobian"])
    assert r.exit_code == 0, r.output
    named = np.loadtxt(workdir / "yn.csv", delimiter=",", skiprows=1)
    assert (workdir / "yn.csv").read_text().splitlines()[0].split(",")[2:4] == ["dx_dshoulder", "dx_delbow"]
    np.testing.assert_array_equal(named, y)
    # and predict's output reads back as targets: its named Jacobian columns are ignored, and not kept by ik
    r = runner.invoke(app, ["ik", "--model", str(workdir / "m.dcal"), "--targets", str(workdir / "yn.csv"),
                            "--out", str(workdir / "qback.csv")])
    assert r.exit_code == 0, r.output
    assert (workdir / "qback.csv").read_text().splitlines()[0] == "q1,q2"


def test_evaluate_table_and_json(workdir):
    r = runner.invoke(app, ["evaluate", "--model", str(workdir / "m.dcal"), "--data", str(workdir / "test.csv"),
                            "--json", str(workdir / "e.json")])
    assert r.exit_code == 0, r.output
    assert "nominal" in r.output and "calibrated" in r.output
    res = json.loads((workdir / "e.json").read_text())
    assert res["methods"]["calibrated (parametric+diffeo)"]["mean"] < 0.01 * res["methods"]["nominal"]["mean"]


def test_ik_round_trip(workdir, small_bench):
    write_csv(workdir / "targets.csv", {"x": small_bench.y_test[:20, 0], "y": small_bench.y_test[:20, 1]})
    r = runner.invoke(app, ["ik", "--model", str(workdir / "m.dcal"), "--targets", str(workdir / "targets.csv"),
                            "--out", str(workdir / "q.csv")])
    assert r.exit_code == 0, r.output
    q = read_measurements(workdir / "q.csv", 2, 2, positions="ignore").q
    write_measurements(workdir / "q_only.csv", q)
    r = runner.invoke(app, ["predict", "--model", str(workdir / "m.dcal"), "--joints", str(workdir / "q_only.csv"),
                            "--out", str(workdir / "y_back.csv")])
    assert r.exit_code == 0, r.output
    y = np.loadtxt(workdir / "y_back.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(y, small_bench.y_test[:20], atol=1e-9)
    # a program's names go through (in the file's order); the targets' own joint and predict columns do not
    rows = [f"P{i},9.9,{float(x)!r},{float(y)!r},0.5" for i, (x, y) in enumerate(small_bench.y_test[:20])]
    (workdir / "named.csv").write_text("\n".join(["name,q1,x,y,dx_dq1", *rows]) + "\n")  # (as predict writes)
    r = runner.invoke(app, ["ik", "--model", str(workdir / "m.dcal"), "--targets", str(workdir / "named.csv"),
                            "--out", str(workdir / "qn.csv"), "--columns", "p=x,y"])
    assert r.exit_code == 0, r.output
    lines = (workdir / "qn.csv").read_text().splitlines()
    assert lines[0] == "name,q1,q2" and [ln.split(",")[0] for ln in lines[1:4]] == ["P0", "P1", "P2"]


def test_dh_robot_file_calibrates(tmp_path, rng):
    """A planar RR written as a DH table calibrates like the built-in arm (3-D positions)."""
    (tmp_path / "rr.toml").write_text(
        'convention = "standard"\n[[joints]]\na = 1.0\nalpha = 0.0\nd = 0.0\ntheta = 0.0\n'
        '[[joints]]\na = 0.5\nalpha = 0.0\nd = 0.0\ntheta = 0.0\n')
    from diffeocal.robots.simulated import ElastoGeometricRR

    q = rng.uniform(-np.pi, np.pi, (30, 2))
    y2 = ElastoGeometricRR(scale=0.3)(q)
    write_measurements(tmp_path / "t.csv", q, np.column_stack([y2, 0.001 * np.cos(q[:, 0])]))
    r = runner.invoke(app, ["calibrate", "--robot", str(tmp_path / "rr.toml"), "--data", str(tmp_path / "t.csv"),
                            "--out", str(tmp_path / "m.dcal"), "--method", "parametric+diffeo", "--no-auto"])
    assert r.exit_code == 0, r.output
    assert "converged" in r.output
    # the geometry's re-identification under the diffeo stage's kernels is reported, kept or not
    assert "generalized least squares" in r.output and "x the least-squares stage's" in r.output


@pytest.mark.parametrize("args,match", [
    (["calibrate", "--robot", "teapot", "--data", "x.csv", "--out", "m.dcal"], "not a built-in name"),
    (["calibrate", "--robot", "planar:1,-2", "--data", "x.csv", "--out", "m.dcal"], "positive"),
    (["predict", "--model", "absent.dcal", "--joints", "q.csv", "--out", "y.csv"], "no such model file"),
])
def test_errors_are_one_clear_line(tmp_path, args, match):
    r = runner.invoke(app, args)
    assert r.exit_code == 2
    assert match in r.output
    assert "Traceback" not in r.output


def test_calibrate_bad_csv_names_file_and_line(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("q1,q2,x,y\n" + "\n".join(f"{i * 0.1},0.2,1,1" for i in range(5)) + "\n0.3,nan,1,1\n")
    r = runner.invoke(app, ["calibrate", "--robot", "planar-rr", "--data", str(p), "--out", str(tmp_path / "m.dcal")])
    assert r.exit_code == 2
    assert "line 7, column q2" in r.output and "bad.csv" in r.output


def test_every_command_has_help_that_fits_80_columns():
    # Rich's option tables cut words to "…" at 80 columns (an option's text got 20 of them); plain click wraps.
    r = runner.invoke(app, ["--help"], terminal_width=80)
    commands = [c for c in app.registered_commands]
    assert r.exit_code == 0 and len(commands) >= 13
    for c in commands:
        name = c.name or c.callback.__name__
        assert f"  {name}  " in r.output and not any(name in line and line.rstrip().endswith("...")
                                                      for line in r.output.splitlines()), r.output
        h = runner.invoke(app, [name, "--help"], terminal_width=80)
        assert h.exit_code == 0 and "Usage" in h.output, h.output
        assert "…" not in h.output and max(map(len, h.output.splitlines())) <= 80, (name, h.output)


def test_calibrate_with_another_method_and_auto(workdir):
    r = runner.invoke(app, ["calibrate", "--robot", "planar-rr", "--data", str(workdir / "train.csv"),
                            "--out", str(workdir / "lin.dcal"), "--method", "diffeo-linear", "--auto"])
    assert r.exit_code == 0, r.output
    assert "chosen: joint widths" in r.output and "noise estimate" in r.output
    from diffeocal.io.modelfile import read_model

    meta, _ = read_model(workdir / "lin.dcal")
    assert meta["method"] == "diffeo-linear" and meta["config"]["auto"] is True
    assert meta["report"]["selection"]["loo_rms"] > 0


def test_compare_end_to_end(workdir):
    r = runner.invoke(app, ["compare", "--robot", "planar-rr", "--data", str(workdir / "train.csv"),
                            "--test", str(workdir / "test.csv"), "--out", str(workdir / "cmp"),
                            "--methods", "nominal,parametric,diffeo-linear"])
    assert r.exit_code == 0, r.output
    res = json.loads((workdir / "cmp" / "compare.json").read_text())
    assert set(res["methods"]) == {"nominal", "parametric", "diffeo-linear"}
    for name, entry in res["methods"].items():
        assert set(entry["test"]) >= {"mean", "median", "p95", "max"} and entry["fit_seconds"] >= 0
    assert res["methods"]["diffeo-linear"]["test"]["mean"] < res["methods"]["parametric"]["test"]["mean"]
    assert (workdir / "cmp" / "compare.png").stat().st_size > 1000


def test_unknown_method_is_a_clear_error(workdir):
    r = runner.invoke(app, ["calibrate", "--robot", "planar-rr", "--data", str(workdir / "train.csv"),
                            "--out", str(workdir / "x.dcal"), "--method", "magic"])
    assert r.exit_code == 2 and "unknown method 'magic'" in r.output
