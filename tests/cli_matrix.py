"""Shared cases of the command-line matrix (tests/test_cli_matrix_*.py): every method the CLI accepts through
every command, on small planar, spatial-position and full-pose data sets."""

from __future__ import annotations

import dataclasses
import json
import re

import jax
import numpy as np
from typer.testing import CliRunner

from diffeocal.calibrators import load_model
from diffeocal.cli import app
from diffeocal.compare import ALL_METHODS
from diffeocal.io.data import read_measurements, write_csv, write_measurements

runner = CliRunner()
# Every value of calibrate --method: the comparison's methods less the nominal model.
CLI_METHODS = tuple(m for m in ALL_METHODS if m != "nominal")
POSE_METHODS = tuple(m for m in CLI_METHODS if "gp" not in m)  # the GP residual fits positions only


def invoke(*args: str):
    r = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in r.output, r.output
    return r


def assert_refused(case: dict, method: str, match: str, tmp_path) -> None:
    """calibrate with ``method`` on ``case`` fails before fitting: exit 2, ``match`` in the one line, no model."""
    r = invoke("calibrate", "--robot", case["robot"], "--data", case["dir"] / "train.csv", "--out",
               tmp_path / "m.dcal", "--method", method)
    assert r.exit_code == 2 and match in r.output, r.output
    assert not (tmp_path / "m.dcal").exists()


def planar_case(d):
    """The paper's arm (elastogeometric errors) at 20 random postures with 0.1 mm noise; 15 test postures."""
    from diffeocal.robots.simulated import ElastoGeometricRR

    rng = np.random.default_rng(11)
    real = ElastoGeometricRR()
    q, qt = rng.uniform(-np.pi, np.pi, (20, 2)), rng.uniform(-np.pi, np.pi, (15, 2))
    write_measurements(d / "train.csv", q, real(q) + rng.normal(0, 1e-4, (20, 2)))
    write_measurements(d / "test.csv", qt, real(qt))
    return {"robot": "planar-rr", "dir": d, "qt": qt, "yt": real(qt), "dim": 2}


def spatial_case(d, pose: bool):
    """A UR5e with DH errors of a millimetre and a marker offset, 24 postures with 20 um noise (positions, or
    full poses with 0.002 deg of orientation noise); 15 test postures."""
    from scipy.spatial.transform import Rotation

    from diffeocal.robots import load_robot

    rng = np.random.default_rng(5)
    r = load_robot("ur5e")
    real = dataclasses.replace(r, a=np.asarray(r.a) + rng.normal(0, 1e-3, 6), d=np.asarray(r.d) + rng.normal(0, 1e-3, 6),
                               theta=np.asarray(r.theta) + rng.normal(0, 2e-3, 6), tool=np.array([0.01, 0.0, 0.03]))

    def measure(q, noise):
        T = np.asarray(jax.vmap(real.transform)(q))
        p = T[:, :3, 3] + rng.normal(0, noise, (len(q), 3))
        if not pose:
            return p
        R = Rotation.from_rotvec(rng.normal(0, np.radians(2e-3) if noise else 0, (len(q), 3))) * \
            Rotation.from_matrix(T[:, :3, :3])
        xyzw = R.as_quat()
        return np.hstack([p, xyzw[:, 3:], xyzw[:, :3]])

    q, qt = rng.uniform(-np.pi, np.pi, (24, 6)), rng.uniform(-np.pi, np.pi, (15, 6))
    write_measurements(d / "train.csv", q, measure(q, 2e-5))
    yt = measure(qt, 0.0)
    write_measurements(d / "test.csv", qt, yt)
    return {"robot": "ur5e", "dir": d, "qt": qt, "yt": yt, "dim": 3}


def run_every_command(case: dict, method: str, tmp_path) -> None:
    """calibrate, then predict (with the Jacobian), evaluate (with --json), ik and predict again on its joints:
    exit codes, the files written, that the model loads and predicts what predict wrote, and that the
    calibration beats the nominal model on held-out postures."""
    d, robot = case["dir"], case["robot"]
    model = tmp_path / "m.dcal"
    r = invoke("calibrate", "--robot", robot, "--data", d / "train.csv", "--out", model, "--method", method)
    assert r.exit_code == 0, r.output
    assert f"wrote {model}" in r.output
    cal = load_model(model)
    assert cal.method == method or method == "auto"  # auto saves the pipeline it chose

    r = invoke("predict", "--model", model, "--joints", d / "test.csv", "--out", tmp_path / "y.csv", "--jacobian")
    assert r.exit_code == 0, r.output
    written = np.loadtxt(tmp_path / "y.csv", delimiter=",", skiprows=1)
    width = cal.predict(case["qt"][:1]).shape[1]
    assert written.shape[0] == len(case["qt"]) and np.all(np.isfinite(written))
    np.testing.assert_allclose(written[:, :width], cal.predict(case["qt"]), rtol=0, atol=1e-12)

    r = invoke("evaluate", "--model", model, "--data", d / "test.csv", "--json", tmp_path / "e.json")
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "e.json").read_text())
    nominal = next(v for k, v in res["methods"].items() if k.startswith("nominal"))
    calibrated = res["methods"][f"calibrated ({cal.method})"]
    if not (method == "gp" and case["dim"] == 3):  # a GP residual alone learns no marker offset from 24 postures
        assert calibrated["mean"] < nominal["mean"], res

    targets = tmp_path / "targets.csv"
    yt = cal.predict(case["qt"])  # where the calibrated model says the arm goes: every target is within its reach
    cols = "xyz"[:case["dim"]]
    write_csv(targets, {c: yt[:, i] for i, c in enumerate(cols)}
              | ({c: yt[:, 3 + i] for i, c in enumerate(("qw", "qx", "qy", "qz"))} if yt.shape[1] == 7 else {}))
    r = invoke("ik", "--model", model, "--targets", targets, "--out", tmp_path / "q.csv")
    assert r.exit_code == 0, r.output
    reached = int(re.search(r"reached (\d+) of (\d+) targets", r.output).group(1))
    q = read_measurements(tmp_path / "q.csv", len(case["qt"][0]), case["dim"], positions="ignore").q
    assert q.shape == case["qt"].shape and np.all(np.isfinite(q))
    err = np.linalg.norm(cal.predict(q)[:, :case["dim"]] - yt[:, :case["dim"]], axis=1)
    assert np.sum(err <= 1e-6) >= reached  # what ik calls reached, the model confirms
    assert reached == len(q), r.output

    # compensate: a joint program (joints out, and the nominal model's poses at them for a Cartesian controller)
    for as_ in ("joints", "cartesian"):
        r = invoke("compensate", "--model", model, "--joints", d / "test.csv", "--out", tmp_path / f"c_{as_}.csv",
                   "--as", as_)
        assert r.exit_code == 0, r.output
        assert np.all(np.isfinite(np.loadtxt(tmp_path / f"c_{as_}.csv", delimiter=",", skiprows=1)))
    # validate on the test postures, drift of the model against itself: a decision, never an internal error
    r = invoke("validate", "--model", model, "--data", d / "test.csv", "--json", tmp_path / "v.json")
    assert r.exit_code in (0, 1) and "internal error" not in r.output, r.output
    assert json.loads((tmp_path / "v.json").read_text())
    r = invoke("drift", "--model", model, "--model", model, "--samples", "20", "--json", tmp_path / "d.json")
    assert r.exit_code == 0 and "internal error" not in r.output, r.output  # no change at all
    # export: the geometric part where the model has one, else a one-line refusal
    r = invoke("export", "--model", model, "--format", "urdf", "--out", tmp_path / "x.urdf")
    geometric = cal.method.startswith(("parametric", "rigid"))  # a model with a parametric stage exports it
    if geometric and case["dim"] == 3:
        assert r.exit_code == 0 and (tmp_path / "x.urdf").is_file(), r.output
    else:  # the planar arm has no URDF; a kernel model alone has no geometry of its own
        assert r.exit_code == 2 and "error:" in r.output and not (tmp_path / "x.urdf").exists(), r.output
