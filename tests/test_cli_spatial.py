"""The command line on spatial robots: sensor frames, full-pose files, column mappings, data checks, IK.

Small cases and the rigid and parametric methods only (the point is the command line, not the fit): a
UR5e-like arm measured in a tracker's frame, and the real TIAGo set where ``../shared`` is beside the repo.
"""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from typer.testing import CliRunner

from diffeocal.cli import THREAD_VARS, app, single_threaded_blas
from diffeocal.io.data import read_measurements, write_csv, write_measurements
from diffeocal.robots import load_robot

runner = CliRunner()
TIAGO_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "tiago"
TIAGO_CSV = TIAGO_DIR / "tiago_nov_30_64.csv"
TIAGO_ROBOT = f"{TIAGO_DIR / 'tiago_no_hand_mod.urdf'}#arm_7_link"
needs_tiago = pytest.mark.skipif(not TIAGO_CSV.is_file(), reason=f"TIAGo data not found at {TIAGO_DIR}")


def _sensor():
    """A tracker 1 m away, turned 0.5 rad about z and tilted a little."""
    from scipy.spatial.transform import Rotation

    S = np.eye(4)
    S[:3, :3] = Rotation.from_rotvec([0.02, -0.03, 0.5]).as_matrix()
    S[:3, 3] = (1.0, -0.5, 0.2)
    return S


@pytest.fixture(scope="module")
def ur5e_case(tmp_path_factory):
    """A 'real' UR5e (DH errors up to a millimetre, a marker offset), measured in mm in a tracker's frame."""
    d = tmp_path_factory.mktemp("ur5e")
    rng = np.random.default_rng(7)
    r = load_robot("ur5e")
    real = dataclasses.replace(r, a=np.asarray(r.a) + rng.normal(0, 5e-4, 6),
                               d=np.asarray(r.d) + rng.normal(0, 5e-4, 6),
                               theta=np.asarray(r.theta) + rng.normal(0, 1e-3, 6), tool=np.array([0.01, 0.02, 0.05]))
    S = _sensor()

    def measure(q):
        return np.asarray(jax.vmap(real.fk)(q)) @ S[:3, :3].T + S[:3, 3]

    q = rng.uniform(-np.pi, np.pi, (20, 6))
    write_measurements(d / "train.csv", q, 1e3 * measure(q))
    qt = rng.uniform(-np.pi, np.pi, (20, 6))
    yt = measure(qt)
    write_csv(d / "targets.csv", {"x": 1e3 * yt[:, 0], "y": 1e3 * yt[:, 1], "z": 1e3 * yt[:, 2]})
    r1 = runner.invoke(app, ["calibrate", "--robot", "ur5e", "--data", str(d / "train.csv"), "--units", "mm",
                             "--method", "parametric", "--params", "a,d,theta,base,tool", "--out", str(d / "p.dcal")])
    assert r1.exit_code == 0, r1.output
    return {"dir": d, "real": real, "S": S, "measure": measure, "qt": qt, "yt": yt, "output": r1.output}


def test_parametric_with_params_reports_frames(ur5e_case):
    out = ur5e_case["output"]
    assert "with method parametric" in out
    assert "sensor frame: robot base origin at (1.00000, -0.50000, " in out  # the tracker's x, y (z trades with d1)
    assert "measured point (marker) in the last link: (0.0" in out
    from diffeocal.io.modelfile import read_model

    meta, _ = read_model(ur5e_case["dir"] / "p.dcal")
    assert meta["method"] == "parametric" and meta["config"]["params"] == ["a", "d", "theta", "base", "tool"]


def test_spatial_ik_round_trip(ur5e_case):
    """Targets in the tracker's frame -> joints -> the real arm goes there (exact parameters: no noise)."""
    d = ur5e_case["dir"]
    r = runner.invoke(app, ["ik", "--model", str(d / "p.dcal"), "--targets", str(d / "targets.csv"), "--units", "mm",
                            "--out", str(d / "q.csv")])
    assert r.exit_code == 0, r.output
    assert "reached 20 of 20 targets" in r.output
    q = read_measurements(d / "q.csv", 6, 3, positions="ignore").q
    np.testing.assert_allclose(ur5e_case["measure"](q), ur5e_case["yt"], rtol=0, atol=1e-8)
    # ... and predict on those joints gives the targets back
    r = runner.invoke(app, ["predict", "--model", str(d / "p.dcal"), "--joints", str(d / "q.csv"),
                            "--out", str(d / "y.csv")])
    assert r.exit_code == 0, r.output
    np.testing.assert_allclose(np.loadtxt(d / "y.csv", delimiter=",", skiprows=1), ur5e_case["yt"], atol=1e-9)


def _identified_frame(path):
    """The model's sensor-from-base motion (the true one up to what position data cannot tell apart, such as
    the base height against the first joint's d)."""
    from diffeocal.calibrators import load_model

    return load_model(path).sensor_from_base_


def test_ik_targets_in_base_frame_and_unreachable(ur5e_case, tmp_path):
    d = ur5e_case["dir"]
    S = _identified_frame(d / "p.dcal")
    yb = (ur5e_case["yt"] - S[:3, 3]) @ S[:3, :3]  # the same targets in the robot's base frame
    yb[-1] = (5.0, 0.0, 0.0)  # line 21: far out of reach
    write_csv(tmp_path / "tb.csv", {"x": yb[:, 0], "y": yb[:, 1], "z": yb[:, 2]})
    r = runner.invoke(app, ["ik", "--model", str(d / "p.dcal"), "--targets", str(tmp_path / "tb.csv"), "--frame",
                            "base", "--out", str(tmp_path / "q.csv")])
    assert r.exit_code == 0, r.output
    assert "reached 19 of 20 targets" in r.output and "1 target(s) not reached: line 21" in r.output
    said = " ".join(r.output.split())
    assert "out of reach or beyond the joint limits?" in said
    # its passes as they start (80 pose targets took 50 s without a line)
    assert "inverse kinematics of 20 target(s)" in said and "restart 1 of at most" in said, said
    q = read_measurements(tmp_path / "q.csv", 6, 3, positions="ignore").q
    np.testing.assert_allclose(ur5e_case["measure"](q[:-1]), ur5e_case["yt"][:-1], atol=1e-8)


def test_ik_says_when_misses_are_precision_not_reach(ur5e_case, tmp_path, monkeypatch):
    """A reachable target missed by 1.4e-6 m against the 1e-6 m tolerance is no "out of reach?": the warning
    says to loosen --tol when every miss lies within 10x the tolerance."""
    import dataclasses

    from diffeocal.calibrators import ik

    d = ur5e_case["dir"]
    write_csv(tmp_path / "t.csv", {c: ur5e_case["yt"][:, i] for i, c in enumerate("xyz")})
    solve = ik.solve_targets

    def missed_by(factor):
        def fake(cal, y, **kw):
            sol = solve(cal, y, **kw)
            err, reached = sol.error.copy(), sol.reached.copy()
            err[0], reached[0] = factor * kw["tol"], False
            return dataclasses.replace(sol, error=err, reached=reached)
        return fake

    for factor, phrase in ((1.4, "all within 10x the tolerance: loosen --tol"), (50.0, "out of reach or beyond")):
        monkeypatch.setattr(ik, "solve_targets", missed_by(factor))
        r = runner.invoke(app, ["ik", "--model", str(d / "p.dcal"), "--targets", str(tmp_path / "t.csv"), "--out",
                                str(tmp_path / "q.csv")])
        assert r.exit_code == 0, r.output
        said = " ".join(r.output.split())
        assert "1 target(s) not reached: line 2" in said and phrase in said, said


def test_predict_frames(ur5e_case):
    d = ur5e_case["dir"]
    S = _identified_frame(d / "p.dcal")
    write_measurements(d / "qt.csv", ur5e_case["qt"])
    out = {}
    for frame in ("sensor", "base"):
        r = runner.invoke(app, ["predict", "--model", str(d / "p.dcal"), "--joints", str(d / "qt.csv"),
                                "--frame", frame, "--units", "mm", "--jacobian", "--out", str(d / f"{frame}.csv")])
        assert r.exit_code == 0, r.output
        out[frame] = np.loadtxt(d / f"{frame}.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(out["sensor"][:, :3], 1e3 * ur5e_case["yt"], atol=1e-6)
    np.testing.assert_allclose(out["base"][:, :3], 1e3 * (ur5e_case["yt"] - S[:3, 3]) @ S[:3, :3], atol=1e-6)
    np.testing.assert_allclose(S[:3, :3], ur5e_case["S"][:3, :3], atol=1e-3)  # near the true tracker pose
    # Jacobian columns rotate with the frame: J_base = R^T J_sensor
    Js = out["sensor"][:, 3:].reshape(-1, 3, 6)
    Jb = out["base"][:, 3:].reshape(-1, 3, 6)
    np.testing.assert_allclose(Jb, np.einsum("ba,kbn->kan", S[:3, :3], Js), atol=1e-9)


def test_frame_base_needs_a_sensor_stage(ur5e_case, tmp_path):
    d = ur5e_case["dir"]
    r = runner.invoke(app, ["calibrate", "--robot", "ur5e", "--data", str(d / "train.csv"), "--units", "mm",
                            "--method", "parametric", "--params", "tool", "--out", str(tmp_path / "t.dcal")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["predict", "--model", str(tmp_path / "t.dcal"), "--joints", str(d / "train.csv"),
                            "--frame", "base", "--out", str(tmp_path / "y.csv")])
    assert r.exit_code == 2 and "--frame base needs a model with a rigid sensor-to-base stage" in r.output


def _poses(S, robot, q):
    """Full poses ``(x, y, z, qw, qx, qy, qz)`` of ``robot`` at ``q``, in the frame ``S``."""
    from scipy.spatial.transform import Rotation

    T = S @ np.asarray(jax.vmap(robot.transform)(q))
    xyzw = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    return np.hstack([T[:, :3, 3], xyzw[:, 3:], xyzw[:, :3]])


@pytest.fixture(scope="module")
def pose_case(ur5e_case):
    """Full poses of a UR5e with a marker offset, in the tracker's frame; a rigid full-pose model."""
    d, S = ur5e_case["dir"], ur5e_case["S"]
    real = dataclasses.replace(load_robot("ur5e"), tool=np.array([0.01, 0.02, 0.05]))
    rng = np.random.default_rng(3)
    q, qt = rng.uniform(-np.pi, np.pi, (20, 6)), rng.uniform(-np.pi, np.pi, (5, 6))
    write_measurements(d / "pose_train.csv", q, _poses(S, real, q))
    write_measurements(d / "pose_test.csv", qt, _poses(S, real, qt))
    r = runner.invoke(app, ["calibrate", "--robot", "ur5e", "--data", str(d / "pose_train.csv"), "--method", "rigid",
                            "--out", str(d / "pose.dcal")])
    assert r.exit_code == 0, r.output
    return {"dir": d, "S": S, "real": real, "qt": qt, "yt": _poses(S, real, qt), "output": r.output}


def test_pose_calibrate_evaluate_predict(pose_case):
    d = pose_case["dir"]
    assert "on 20 poses" in pose_case["output"] and "training orientation error" in pose_case["output"]
    assert "sensor frame: robot base origin at (1.00000, -0.50000, 0.20000)" in pose_case["output"]
    r = runner.invoke(app, ["evaluate", "--model", str(d / "pose.dcal"), "--data", str(d / "pose_test.csv"),
                            "--json", str(d / "pose_eval.json")])
    assert r.exit_code == 0, r.output
    assert "Orientation error on 5 poses" in r.output
    res = json.loads((d / "pose_eval.json").read_text())
    assert res["methods"]["calibrated (rigid)"]["max"] < 1e-12
    assert res["orientation_deg"]["calibrated (rigid)"]["max"] < 1e-9
    for frame in ("sensor", "base"):
        r = runner.invoke(app, ["predict", "--model", str(d / "pose.dcal"), "--joints", str(d / "pose_test.csv"),
                                "--frame", frame, "--out", str(d / f"pose_{frame}.csv")])
        assert r.exit_code == 0, r.output
    assert (d / "pose_sensor.csv").read_text().startswith("x,y,z,qw,qx,qy,qz\n")
    ys = read_measurements(d / "pose_sensor.csv", 0, 3, ignore_joint_columns=True).y
    yb = read_measurements(d / "pose_base.csv", 0, 3, ignore_joint_columns=True).y
    from diffeocal.core.so3 import np_rotation_errors_deg as rotation_errors_deg

    np.testing.assert_allclose(ys[:, :3], pose_case["yt"][:, :3], atol=1e-12)
    assert rotation_errors_deg(ys[:, 3:], pose_case["yt"][:, 3:]).max() < 1e-9
    truth_b = _poses(np.eye(4), pose_case["real"], pose_case["qt"])  # the robot's own frame
    np.testing.assert_allclose(yb[:, :3], truth_b[:, :3], atol=1e-9)
    assert rotation_errors_deg(yb[:, 3:], truth_b[:, 3:]).max() < 1e-7


def test_check_flags_a_turned_pose_by_its_orientation(tmp_path):
    """Full poses with a marker turned 40 degrees on the flange and a little noise; one pose's orientation is
    off by 1 degree, its position intact. The check identifies the turn with the rigid frames and flags that
    pose alone, by its orientation."""
    from scipy.spatial.transform import Rotation

    S = _sensor()
    real = dataclasses.replace(load_robot("ur5e"), tool=np.array([0.01, 0.02, 0.05]),
                               tool_rpy=np.radians([10.0, -25.0, 30.0]))
    rng = np.random.default_rng(8)
    q = rng.uniform(-np.pi, np.pi, (40, 6))
    y = _poses(S, real, q)
    y[:, :3] += 1e-5 * rng.normal(size=(40, 3))
    turn = Rotation.from_rotvec(1e-4 * rng.normal(size=(40, 3)))
    off = np.where(np.arange(40)[:, None] == 17, np.radians(1.0) * np.array([0.6, 0.0, 0.8]), 0.0)
    turn = turn * Rotation.from_rotvec(off)
    R = Rotation.from_quat(y[:, [4, 5, 6, 3]]) * turn
    xyzw = R.as_quat()
    y[:, 3:] = np.hstack([xyzw[:, 3:], xyzw[:, :3]])
    write_measurements(tmp_path / "poses.csv", q, y)
    r = runner.invoke(app, ["check", "--robot", "ur5e", "--data", str(tmp_path / "poses.csv"),
                            "--json", str(tmp_path / "check.json")])
    assert r.exit_code == 0, r.output
    assert "checking 40 poses" in r.output and "base, tool, tool_rpy" in " ".join(r.output.split())
    assert "1 suspicious measurement(s) of 40" in r.output
    res = json.loads((tmp_path / "check.json").read_text())
    assert res["task"] == "pose" and [f["row"] for f in res["suspects"]] == [17]
    bad = res["suspects"][0]
    assert abs(np.degrees(bad["loo_orientation"]) - 1.0) < 0.05 and bad["loo_position"] < 1e-4
    # read as positions only, the same file has nothing to flag
    r = runner.invoke(app, ["check", "--robot", "ur5e", "--data", str(tmp_path / "poses.csv"), "--ignore-orientation"])
    assert r.exit_code == 0 and "no suspicious measurement" in r.output, r.output


def test_pose_ik_round_trip(pose_case, tmp_path):
    d = pose_case["dir"]
    yt = pose_case["yt"]
    write_csv(tmp_path / "t.csv", {c: yt[:, i] for i, c in enumerate(("x", "y", "z", "qw", "qx", "qy", "qz"))})
    r = runner.invoke(app, ["ik", "--model", str(d / "pose.dcal"), "--targets", str(tmp_path / "t.csv"),
                            "--out", str(tmp_path / "q.csv")])
    assert r.exit_code == 0, r.output
    assert "reached 5 of 5 targets" in r.output
    q = read_measurements(tmp_path / "q.csv", 6, 3, positions="ignore").q
    got = _poses(pose_case["S"], pose_case["real"], q)
    np.testing.assert_allclose(got[:, :3], yt[:, :3], atol=1e-8)


def test_pose_csv_needs_a_pose_method(ur5e_case, pose_case, tmp_path):
    """A full-pose file: a clear error for a positions-only method (or model), positions alone on request."""
    d = pose_case["dir"]
    args = ["calibrate", "--robot", "ur5e", "--data", str(d / "pose_train.csv"), "--method", "parametric+gp",
            "--out", str(tmp_path / "g.dcal")]
    r = runner.invoke(app, args)
    assert r.exit_code == 2, r.output
    assert "full-pose calibration needs a method that supports orientations" in r.output
    assert "pose_train.csv" in r.output and "--ignore-orientation" in r.output and "Traceback" not in r.output
    args = ["calibrate", "--robot", "ur5e", "--data", str(d / "pose_train.csv"), "--method", "rigid",
            "--out", str(tmp_path / "r.dcal")]
    r = runner.invoke(app, args + ["--ignore-orientation"])
    assert r.exit_code == 0, r.output
    assert "on 20 measurements" in r.output and "orientation" not in r.output
    r = runner.invoke(app, args + ["--ignore-orientation", "--orientation-scale", "0.2"])
    assert r.exit_code == 2 and "--orientation-scale weighs orientation errors" in r.output
    pos_model = ur5e_case["dir"] / "p.dcal"
    r = runner.invoke(app, ["evaluate", "--model", str(pos_model), "--data", str(d / "pose_test.csv")])
    assert r.exit_code == 2 and "full-pose evaluation needs a model calibrated on full poses" in r.output
    r = runner.invoke(app, ["evaluate", "--model", str(pos_model), "--data", str(d / "pose_test.csv"),
                            "--ignore-orientation"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["ik", "--model", str(pos_model), "--targets", str(d / "pose_test.csv"),
                            "--out", str(tmp_path / "q.csv")])
    assert r.exit_code == 2 and "full-pose IK needs a model calibrated on full poses" in r.output


def test_compare_scores_full_poses(pose_case, tmp_path):
    """compare on pose files: orientation errors beside position errors; positions-only methods are refused
    when named, as calibrate refuses them (the default list leaves them out and says so)."""
    d = pose_case["dir"]
    # --frame base: the nominal-frame methods as they are (by default the tracker's frame is detected and they
    # get the rigid frames first, tests/test_cli_cell.py)
    args = ["compare", "--robot", "ur5e", "--data", str(d / "pose_train.csv"), "--test", str(d / "pose_test.csv"),
            "--out", str(tmp_path), "--frame", "base"]
    r = runner.invoke(app, args + ["--methods", "nominal,parametric,gp"])
    assert r.exit_code == 2 and "gp fit(s) positions only" in " ".join(r.output.split()), r.output
    r = runner.invoke(app, args + ["--methods", "nominal,parametric"])
    assert r.exit_code == 0, r.output
    assert "orient" in r.output  # the table's orientation columns (headers wrap on a narrow console)
    res = json.loads((tmp_path / "compare.json").read_text())["methods"]
    # The tracker frame is turned 28.7 degrees: the nominal model's orientation error is that angle.
    assert res["nominal"]["test_orientation_deg"]["mean"] == pytest.approx(28.7, abs=0.1)
    assert res["parametric"]["test_orientation_deg"]["max"] < 1e-6 and res["parametric"]["test"]["max"] < 1e-9
    r = runner.invoke(app, ["compare", "--robot", "ur5e", "--data", str(d / "pose_train.csv"), "--test",
                            str(d / "pose_test.csv"), "--orientation-scale", "0", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--orientation-scale must be positive" in r.output


@pytest.mark.parametrize("args,match", [
    (["--method", "diffeo", "--params", "base"], "--params sets the parametric stage, but method 'diffeo' has none"),
    (["--method", "parametric", "--params", "wheels"], "unknown parameter 'wheels'"),
    (["--method", "rigid", "--params", "a"], "RigidFrames identifies only base, tool"),
    (["--method", "rigid", "--columns", "q=a,b"], r"'q=' names 2 column(s), but joints need 6"),
    (["--method", "rigid", "--exclude", "eleven"], "--exclude 'eleven': expected comma-separated file line numbers"),
])
def test_calibrate_argument_errors(ur5e_case, tmp_path, args, match):
    r = runner.invoke(app, ["calibrate", "--robot", "ur5e", "--data", str(ur5e_case["dir"] / "train.csv"), "--units",
                            "mm", "--out", str(tmp_path / "x.dcal")] + args)
    assert r.exit_code == 2, r.output
    assert match in r.output.replace("\n", " ") and "Traceback" not in r.output


def test_rigid_needs_a_spatial_robot(tmp_path):
    write_measurements(tmp_path / "p.csv", np.array([[0.1, 0.2], [0.3, 0.1], [0.5, 0.9], [1.0, 0.3]]),
                       np.array([[1.2, 0.5], [1.1, 0.3], [0.5, 1.0], [0.9, 0.9]]))
    r = runner.invoke(app, ["calibrate", "--robot", "planar-rr", "--data", str(tmp_path / "p.csv"), "--method", "rigid",
                            "--out", str(tmp_path / "x.dcal")])
    assert r.exit_code == 2 and "method rigid (sensor frame and marker offset) needs a spatial robot" in r.output


def test_elbow_is_for_planar_arms(ur5e_case, tmp_path):
    r = runner.invoke(app, ["ik", "--model", str(ur5e_case["dir"] / "p.dcal"), "--targets",
                            str(ur5e_case["dir"] / "targets.csv"), "--units", "mm", "--elbow", "-1",
                            "--out", str(tmp_path / "q.csv")])
    assert r.exit_code == 2 and "--elbow picks a branch of a 2-link planar arm" in r.output


# --- the real TIAGo set ------------------------------------------------------------------------------

@needs_tiago
def test_check_flags_the_readme_suspicious_tiago_posture(tmp_path):
    """The dataset README: row 9 (0-based; line 11) is a stale joint reading. The tool must find it alone."""
    r = runner.invoke(app, ["check", "--robot", TIAGO_ROBOT, "--data", str(TIAGO_CSV), "--columns", "p=x1,y1,z1",
                            "--json", str(tmp_path / "check.json")])
    assert r.exit_code == 0, r.output
    assert "1 suspicious measurement(s) of 35" in r.output and "same posture as line 10" in r.output
    res = json.loads((tmp_path / "check.json").read_text())
    assert [(s["line"], s["row"]) for s in res["suspects"]] == [(11, 9)]
    assert res["repeats"][0]["lines"] == [10, 11] and res["params"] == ["base", "tool"]
    assert res["suspects"][0]["loo_error"] > 0.05  # 56-68 mm off, as the README says


@needs_tiago
def test_tiago_rigid_calibrate_predict_frames(tmp_path):
    """The TIAGo file as it is (its joint names, marker 1): rigid frames, a warning about line 11, and
    predictions in the mocap frame or the robot's base frame."""
    model = tmp_path / "rigid.dcal"
    r = runner.invoke(app, ["calibrate", "--robot", TIAGO_ROBOT, "--data", str(TIAGO_CSV), "--columns", "p=x1,y1,z1",
                            "--method", "rigid", "--out", str(model)])
    assert r.exit_code == 0, r.output
    assert "q1,q2,q3,q4,q5,q6,q7,q8 <- torso_lift_joint,arm_1_joint" in r.output.replace("\n", "")
    assert "measured point (marker) in arm_7_link" in r.output
    assert "line(s) 11 of" in r.output  # the outlier warning names the line
    from diffeocal.calibrators import load_model

    cal = load_model(model)
    S = cal.sensor_from_base_
    np.testing.assert_allclose(S[:3, 3], [0.004, 0.200, -0.330], atol=0.01)  # the README's base origin
    for frame in ("sensor", "base"):
        r = runner.invoke(app, ["predict", "--model", str(model), "--joints", str(TIAGO_CSV), "--frame", frame,
                                "--out", str(tmp_path / f"{frame}.csv")])
        assert r.exit_code == 0, r.output
    ys = np.loadtxt(tmp_path / "sensor.csv", delimiter=",", skiprows=1)
    yb = np.loadtxt(tmp_path / "base.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(yb @ S[:3, :3].T + S[:3, 3], ys, atol=1e-12)
    meas = read_measurements(TIAGO_CSV, 8, 3, columns="q=" + ",".join(cal.robot.joint_names) + ";p=x1,y1,z1")
    keep = np.arange(35) != 9
    assert np.mean(np.linalg.norm(ys - meas.y, axis=1)[keep]) < 0.006  # a few mm: rigid frames only
    r = runner.invoke(app, ["evaluate", "--model", str(model), "--data", str(TIAGO_CSV), "--columns", "p=x1,y1,z1",
                            "--exclude", "11", "--units", "mm"])
    assert r.exit_code == 2 and "drop --units mm" in r.output  # metres read as millimetres: caught
    # IK back to the predicted marker positions, within the URDF's joint limits (the torso stops at 0.35 m)
    r = runner.invoke(app, ["ik", "--model", str(model), "--targets", str(tmp_path / "sensor.csv"),
                            "--out", str(tmp_path / "q.csv")])
    assert r.exit_code == 0, r.output
    assert "reached 35 of 35 targets" in r.output
    q = read_measurements(tmp_path / "q.csv", 8, 3, positions="ignore").q
    assert np.all(q >= cal.robot.lower - 1e-12) and np.all(q <= cal.robot.upper + 1e-12)
    np.testing.assert_allclose(cal.predict(q), ys, atol=1e-6)


# --- start-up ----------------------------------------------------------------------------------------

def test_single_threaded_blas_respects_the_user():
    env = {"OMP_NUM_THREADS": "4"}
    assert single_threaded_blas(env) is False and env == {"OMP_NUM_THREADS": "4"}
    env = {}
    assert single_threaded_blas(env) is True and all(env[k] == "1" for k in THREAD_VARS)


def test_cli_starts_with_one_blas_thread():
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    code = ("import os, diffeocal.cli; from threadpoolctl import threadpool_info; "
            "print(os.environ['OPENBLAS_NUM_THREADS'], sorted({i['num_threads'] for i in threadpool_info() "
            "if i['user_api'] == 'blas'}))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[0] == "1" and out.stdout.strip().endswith("[1]")
