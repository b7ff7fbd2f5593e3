"""Compensation of robot programs (issue 20, item 1): joint programs ``q' = k1^-1(S k0(q))``, Cartesian targets
``q' = k1^-1(y)``, branches, continuity along a path, singularities, and the ``diffeocal compensate`` command.

The calibrated models are parametric stages with a known correction (``_set_state``), not fits: the point is
the compensation, and a known ``k1`` that differs from ``k0`` by millimetres is what it needs."""

import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from typer.testing import CliRunner

from diffeocal.calibrators import ParametricCalibrator
from diffeocal.calibrators.compensate import (
    _continuity,
    compensate_joints,
    compensate_targets,
    filtered_targets,
    nominal_targets,
    program_frame,
)
from diffeocal.calibrators.ik import joint_limits
from diffeocal.cli import app
from diffeocal.core.so3 import np_apply_frame
from diffeocal.io.data import read_measurements, write_csv
from diffeocal.robots import PlanarChain, load_robot

runner = CliRunner()


def corrected(robot, scale: float, seed: int = 0) -> ParametricCalibrator:
    """A parametric stage of ``robot`` whose every parameter is off by ``scale`` (m or rad) times a seeded
    normal draw: a calibrated model known exactly."""
    est = ParametricCalibrator(robot)
    n = len(est.parameterization.labels)
    delta = scale * np.random.default_rng(seed).standard_normal(n)
    est._set_state(delta, np.zeros(n))
    est.report_ = {}
    est.fitted_ = True
    return est


@pytest.fixture(scope="module")
def arm():
    """A UR5e whose calibrated model differs from the nominal one by about 1 mm and 1 mrad per parameter,
    measured in a tracker's frame (the base correction: 0.6 m and 0.4 rad away)."""
    est = corrected(load_robot("ur5e"), 1e-3)
    base = [i for i, lab in enumerate(est.parameterization.labels) if lab.startswith("base.")]
    delta = est.delta_.copy()
    delta[base] = [0.5, -0.3, 0.2, 0.1, 0.2, -0.3]
    est._set_state(delta, np.zeros_like(delta))
    return est


@pytest.fixture(scope="module")
def planar():
    return corrected(PlanarChain((1.0, 0.5)), 5e-3, seed=1)


def smooth_path(n: int, lo, hi, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(lo), np.asarray(hi)
    t = np.linspace(0, 1, n)[:, None]
    return 0.5 * (lo + hi) + (hi - lo) / 4 * np.sin(2 * np.pi * rng.uniform(0.5, 1.0, lo.size) * t
                                                    + rng.uniform(0, 2 * np.pi, lo.size))


def test_joint_program_reaches_what_the_nominal_model_meant(arm):
    q = smooth_path(25, -np.full(6, 2.5), np.full(6, 2.5))
    res = compensate_joints(arm, q)
    S = arm.sensor_from_base_
    meant = np_apply_frame(S, np.asarray(jax.vmap(arm.robot.fk)(jnp.asarray(q))))
    assert arm.has_sensor_frame and not np.allclose(S, np.eye(4))
    np.testing.assert_allclose(res.targets, meant, atol=1e-12)
    # k1(q') = S k0(q); the program as taught misses by millimetres on the calibrated model.
    assert np.max(np.linalg.norm(arm.predict(res.q) - meant, axis=1)) < 1e-9
    assert np.min(np.linalg.norm(arm.predict(q) - meant, axis=1)) > 1e-4
    assert res.reached.all() and not res.flipped.any() and not res.singular.any()
    # Small corrections that change smoothly along the path (consecutive postures 0.1 rad apart at most).
    assert np.abs(res.correction).max() < 0.05
    assert res.jump.max() < 0.02 and res.jump[0] == 0.0
    np.testing.assert_allclose(res.correction, res.q - q)


def test_pose_model_compensates_position_and_orientation():
    """A model calibrated on full poses: the corrected joints put the calibrated tool frame where the nominal
    one was meant (position and orientation), and Cartesian pose targets are reached as poses."""
    from diffeocal.core.so3 import np_rotation_errors_deg

    est = ParametricCalibrator(load_robot("ur5e"), task="pose")
    est._set_state(corrected(load_robot("ur5e"), 1e-3, seed=8).delta_, np.zeros_like(est.parameterization.nominal))
    est.report_, est.fitted_ = {}, True
    # Away from the elbow (q3 = 0) and wrist (q5 = 0) singularities, where a pose correction needs large joint
    # changes (there the rows are flagged instead).
    q = smooth_path(6, [-1, -2, 0.8, -1, 0.6, -1], [1, -0.5, 2.0, 1, 1.5, 1], seed=9)
    res = compensate_joints(est, q, frame="base")
    meant = nominal_targets(est, q, "base")
    assert meant.shape == (6, 7) and res.reached.all() and not res.flipped.any() and not res.singular.any()
    pred = est.predict(res.q)
    assert np.max(np.linalg.norm(pred[:, :3] - meant[:, :3], axis=1)) < 1e-9
    assert np.max(np_rotation_errors_deg(pred[:, 3:], meant[:, 3:])) < 1e-7
    assert np.max(np_rotation_errors_deg(est.predict(q)[:, 3:], meant[:, 3:])) > 1e-2  # uncorrected: turned
    tg = compensate_targets(est, meant, postures=q)
    assert tg.reached.all() and np.max(np.abs(tg.q - res.q)) < 1e-6  # six joints, six constraints: one answer


def test_a_program_beyond_half_a_turn_keeps_its_turn():
    """The corrected joints stay next to the program's (cal.ik from a given start wraps within half a turn of
    it, not of the middle of the range: a program at 4 rad came back at -2.3 rad, every row flagged)."""
    est = corrected(load_robot("ur5e"), 1e-3, seed=8)
    q = smooth_path(5, [3.6, -2, 0.8, -1, 0.6, 3.5], [4.2, -0.5, 2.0, 1, 1.5, 4.0], seed=9)
    res = compensate_joints(est, q, frame="base")
    assert res.reached.all() and not res.flipped.any()
    assert np.abs(res.q - q).max() < 0.05


def test_program_frame_tells_a_sensor_from_a_base_correction(arm):
    assert program_frame(arm)[0] == "base"
    small = corrected(load_robot("ur5e"), 1e-3)  # measured in the base frame: S a millimetre-sized correction
    frame, why = program_frame(small)
    assert frame == "sensor" and "a correction of the base" in why
    q = smooth_path(4, -np.ones(6), np.ones(6), seed=5)
    meant = np.asarray(jax.vmap(small.robot.fk)(jnp.asarray(q)))
    res = compensate_joints(small, q)
    np.testing.assert_allclose(small.predict(res.q), meant, atol=1e-9)
    res = compensate_joints(small, q, frame="base")
    np.testing.assert_allclose(small.predict(res.q), np_apply_frame(small.sensor_from_base_, meant), atol=1e-9)
    with pytest.raises(ValueError, match="frame must be"):
        compensate_joints(small, q, frame="world")


def test_joint_program_keeps_the_elbow_branch(planar):
    q = np.stack([np.linspace(-1.0, 1.0, 12), np.linspace(-2.0, -0.6, 12)], axis=1)  # elbow down
    res = compensate_joints(planar, q)
    assert res.reached.all()
    assert np.all(res.q[:, 1] < 0)
    np.testing.assert_allclose(planar.predict(res.q), nominal_targets(planar, q), atol=1e-9)


def test_targets_from_postures_keep_their_branch(planar):
    q_down = np.stack([np.linspace(-0.5, 0.5, 8), np.full(8, -1.2)], axis=1)
    y = planar.predict(q_down)
    with_postures = compensate_targets(planar, y, postures=q_down + 0.02)
    assert with_postures.reached.all()
    np.testing.assert_allclose(with_postures.q, q_down, atol=1e-8)  # two links: one solution per branch
    # Without postures, the default (elbow +1) branch: the same targets, the other elbow.
    default = compensate_targets(planar, y)
    assert default.reached.all() and np.all(default.q[:, 1] > 0)
    with pytest.raises(ValueError, match="8 targets but 3 postures"):
        compensate_targets(planar, y, postures=q_down[:3])


def test_continuity_pass_repairs_a_branch_flip(planar):
    q_up = np.stack([np.linspace(-0.5, 0.5, 10), np.linspace(1.0, 1.3, 10)], axis=1)
    y = planar.predict(q_up)
    flipped = compensate_targets(planar, y[5:6], postures=q_up[5:6] * [1, -1]).q  # row 5 on the other elbow
    assert flipped[0, 1] < 0 and np.linalg.norm(planar.predict(flipped) - y[5:6]) < 1e-9
    q = q_up.copy()
    q[5] = flipped[0]
    lo, hi = joint_limits(planar.robot)
    err = np.linalg.norm(planar.predict(q) - y, axis=1)
    fixed, e, _ = _continuity(planar, y, q, err, np.zeros(10), lo, hi, np.zeros_like(q), 0.1,
                              lambda e, a: e <= 1e-6, corrections=False)
    np.testing.assert_allclose(fixed, q_up, atol=1e-8)
    assert e.max() < 1e-9


def test_near_singular_and_unreachable_rows_are_reported(planar):
    # The middle posture is stretched out on the calibrated arm (its elbow angle q2 + offsets[1] is 1e-5 rad).
    q = np.array([[0.3, 1.0], [0.2, 1e-5 - planar.params_["offsets[1]"]], [0.1, -0.8]])
    res = compensate_joints(planar, q)
    assert res.singular.tolist() == [False, True, False]
    assert res.conditioning[1] < 1e-3 < res.conditioning[0]
    far = compensate_targets(planar, np.array([[0.8, 0.6], [1.9, 0.0]]))  # reach about 1.5 m
    assert far.reached.tolist() == [True, False]
    assert far.error[1] > 0.3


def test_filtered_targets_are_the_nominal_poses_of_the_corrected_joints(arm):
    q = smooth_path(5, -np.ones(6), np.ones(6), seed=2)
    res = compensate_joints(arm, q)
    z = filtered_targets(arm, res.q)
    assert z.shape == (5, 7)
    np.testing.assert_allclose(np.linalg.norm(z[:, 3:], axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(z[:, :3], np.asarray(jax.vmap(arm.robot.fk)(jnp.asarray(res.q))), atol=1e-14)


def test_bad_options_are_refused(planar):
    with pytest.raises(ValueError, match="max_jump"):
        compensate_joints(planar, np.zeros((2, 2)), max_jump=0.0)
    with pytest.raises(ValueError, match="shape"):
        compensate_joints(planar, np.zeros((2, 3)))


# --- the command --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def model_file(arm, tmp_path_factory):
    path = tmp_path_factory.mktemp("comp") / "arm.dcal"
    arm.save(path)
    return path


def test_cli_joint_program_keeps_its_columns(arm, model_file, tmp_path):
    q = smooth_path(8, -np.full(6, 2.0), np.full(6, 2.0), seed=3)
    names = ["a", "b", "c", "d", "e", "f"]
    prog = tmp_path / "prog.csv"
    write_csv(prog, {"name": [f"P{i}" for i in range(8)], **{n: np.rad2deg(q[:, i]) for i, n in enumerate(names)},
                     "speed": ["0.50"] * 8, "dx_dq1": ["9"] * 8})  # (a stale predict column: not kept)
    out, rep = tmp_path / "corrected.csv", tmp_path / "report.json"
    res = runner.invoke(app, ["compensate", "--model", str(model_file), "--joints", str(prog), "--out", str(out),
                              "--columns", "q=" + ",".join(names), "--degrees", "--json", str(rep)])
    assert res.exit_code == 0, res.output
    assert "reached 8 of 8 postures" in res.output
    # the program's other columns (names, speeds) go through as written, in the file's order
    lines = out.read_text().splitlines()
    assert lines[0] == "name," + ",".join(names) + ",speed"
    assert [ln.split(",")[0] for ln in lines[1:]] == [f"P{i}" for i in range(8)]
    assert {ln.split(",")[-1] for ln in lines[1:]} == {"0.50"}
    qc = np.deg2rad(np.loadtxt(out, delimiter=",", skiprows=1, usecols=range(1, 7)))
    meant = nominal_targets(arm, q)
    assert np.max(np.linalg.norm(arm.predict(qc) - meant, axis=1)) < 1e-9
    report = json.loads(rep.read_text())
    assert report["n"] == 8 and report["reached"] == 8 and [r["line"] for r in report["rows"]] == list(range(2, 10))
    cart = tmp_path / "cartesian.csv"
    res = runner.invoke(app, ["compensate", "--model", str(model_file), "--joints", str(prog), "--out", str(cart),
                              "--columns", "q=" + ",".join(names), "--degrees", "--as", "cartesian", "--units", "mm"])
    assert res.exit_code == 0, res.output
    assert cart.read_text().splitlines()[0] == "name,speed,x,y,z,qw,qx,qy,qz"
    z = read_measurements(cart, 0, 3, ignore_joint_columns=True, units="mm", columns="p=x,y,z;quat=qw,qx,qy,qz")
    assert z.pose
    np.testing.assert_allclose(z.y, filtered_targets(arm, qc), atol=1e-12)


def test_cli_targets_report_the_rows_not_reached(arm, model_file, tmp_path):
    q = smooth_path(6, -np.full(6, 2.0), np.full(6, 2.0), seed=4)
    y = np.array(arm.predict(q))
    y[3] = [2.5, 0.0, 0.2]  # beyond the UR5e's reach (about 1 m)
    tg = tmp_path / "targets.csv"
    write_csv(tg, {c: y[:, i] for i, c in enumerate("xyz")})
    out = tmp_path / "q.csv"
    res = runner.invoke(app, ["compensate", "--model", str(model_file), "--targets", str(tg), "--out", str(out),
                              "--path"])
    assert res.exit_code == 0, res.output
    assert "reached 5 of 6 targets" in res.output and "line 5 (" in res.output
    qo = np.loadtxt(out, delimiter=",", skiprows=1)
    ok = np.arange(6) != 3
    assert np.max(np.linalg.norm(arm.predict(qo[ok]) - y[ok], axis=1)) < 1e-6
    # Postures beside the targets: each solved from its own.
    both = tmp_path / "both.csv"
    write_csv(both, {**{f"q{i + 1}": q[ok, i] + 0.01 for i in range(6)}, **{c: y[ok, i] for i, c in enumerate("xyz")}})
    res = runner.invoke(app, ["compensate", "--model", str(model_file), "--targets", str(both), "--out", str(out)])
    assert res.exit_code == 0, res.output
    qo = np.loadtxt(out, delimiter=",", skiprows=1)
    assert np.max(np.abs(qo - q[ok])) < 0.05  # near its posture (position targets leave the arm 3 free joints)


@pytest.mark.parametrize("args, message", [
    ([], "give one program"),
    (["--targets", "{prog}", "--joints", "{prog}"], "give one program"),
    (["--joints", "{prog}", "--path"], "are for --targets"),
    (["--targets", "{prog}", "--frame", "auto"], "--frame auto is for --joints"),
    (["--joints", "{prog}", "--max-jump", "-1"], "max_jump"),
])
def test_cli_bad_options_exit_2(model_file, tmp_path, args, message):
    prog = tmp_path / "prog.csv"
    write_csv(prog, {f"q{i + 1}": np.zeros(2) + 0.1 * i for i in range(6)})
    args = [a.format(prog=prog) for a in args]
    res = runner.invoke(app, ["compensate", "--model", str(model_file), "--out", str(tmp_path / "o.csv"), *args])
    assert res.exit_code == 2
    assert message in res.output


def test_cli_pose_targets_need_a_pose_model(model_file, tmp_path):
    tg = tmp_path / "poses.csv"
    write_csv(tg, {"x": [0.3], "y": [0.2], "z": [0.4], "qw": [1.0], "qx": [0.0], "qy": [0.0], "qz": [0.0]})
    res = runner.invoke(app, ["compensate", "--model", str(model_file), "--targets", str(tg), "--out",
                              str(tmp_path / "o.csv")])
    assert res.exit_code == 2 and "--ignore-orientation" in res.output


def test_cli_joint_names_of_a_urdf_robot(tmp_path):
    """A URDF robot's program under its joint names comes back under them."""
    from diffeocal.robots import URDFChain, write_urdf

    robot = URDFChain.from_urdf(write_urdf(load_robot("ur5e"), tmp_path / "arm.urdf"))
    est = corrected(robot, 1e-3, seed=6)
    model = tmp_path / "arm.dcal"
    est.save(model)
    q = smooth_path(4, -np.ones(6), np.ones(6), seed=7)
    prog, out = tmp_path / "prog.csv", tmp_path / "out.csv"
    write_csv(prog, {n: q[:, i] for i, n in enumerate(robot.joint_names)})
    res = runner.invoke(app, ["compensate", "--model", str(model), "--joints", str(prog), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.read_text().splitlines()[0] == ",".join(robot.joint_names)
    qc = np.loadtxt(out, delimiter=",", skiprows=1)
    frame = program_frame(est)[0]
    np.testing.assert_allclose(est.predict(qc), nominal_targets(est, q, frame), atol=1e-9)
    # a program listing its joints in another order is written back in that order (a controller reading the
    # columns by position must not get them swapped)
    order = [3, 0, 5, 1, 4, 2]
    write_csv(prog, {robot.joint_names[i]: q[:, i] for i in order})
    res = runner.invoke(app, ["compensate", "--model", str(model), "--joints", str(prog), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.read_text().splitlines()[0] == ",".join(robot.joint_names[i] for i in order)
    np.testing.assert_allclose(np.loadtxt(out, delimiter=",", skiprows=1), qc[:, order], atol=1e-12)


@pytest.mark.slow
def test_benchmark_runs_end_to_end(tmp_path):
    """``benchmarks/compensate.py`` in a tiny configuration (a parametric calibration): it writes its result
    and meets the issue's criteria of continuity and URDF reproduction."""
    import importlib

    mod = importlib.import_module("benchmarks.compensate")
    assert mod.main(["--out", str(tmp_path), "--method", "parametric", "--n-train", "40", "--n-test", "40",
                     "--n-targets", "8", "--n-path", "30"]) == 0
    res = json.loads((tmp_path / "compensate.json").read_text())["results"]
    assert res["path"]["flips"] == 0 and res["export"]["urdf_reproduction_m"] < 1e-9
    assert res["targets"]["compensated_mm"]["mean"] < 0.5 * res["targets"]["uncompensated_mm"]["mean"]


def test_a_measured_point_off_the_nominal_tool_point_is_said(tmp_path):
    """A marker 50 mm out on a flange whose nominal model has no tool: the corrected program puts the marker where
    the nominal model puts its tool point, a correction of that offset too (a new user saw 13 degrees and the
    hint "another branch?"). compensate --joints says so; a model whose measured point is the nominal tool point
    (within the millimetres that the last joint's errors trade into it) does not."""
    import dataclasses

    from diffeocal.calibrators import load_model
    from diffeocal.calibrators.compensate import tool_shift
    from diffeocal.io.data import write_measurements

    rng = np.random.default_rng(5)
    r = load_robot("ur5e")
    q = rng.uniform(-np.pi, np.pi, (30, 6))
    runner = CliRunner()
    for tool, warned in ((0.05, True), (0.0, False)):
        real = dataclasses.replace(r, d=np.asarray(r.d) + rng.normal(0, 1e-3, 6), tool=np.array([0.0, 0.0, tool]))
        write_measurements(tmp_path / "m.csv", q, np.asarray(jax.vmap(real.fk)(jnp.asarray(q))))
        res = runner.invoke(app, ["calibrate", "--robot", "ur5e", "--data", str(tmp_path / "m.csv"), "--method",
                                  "parametric", "--out", str(tmp_path / f"{tool}.dcal")])
        assert res.exit_code == 0, res.output
        cal = load_model(tmp_path / f"{tool}.dcal")
        assert abs(tool_shift(cal) - tool) < 5e-3  # (the last joint's d trades into it: millimetres)
        res = runner.invoke(app, ["compensate", "--model", str(tmp_path / f"{tool}.dcal"), "--joints",
                                  str(tmp_path / "m.csv"), "--out", str(tmp_path / "c.csv")])
        said = " ".join(res.output.split())
        assert res.exit_code == 0, res.output
        assert ("mm from the nominal model's tool point" in said) == warned, res.output
        if warned:  # 50 mm, and the millimetres the last joint's d trades into it
            assert re.search(r"calibrated on is (4[5-9]|5[0-5])\.\d mm", said), res.output
