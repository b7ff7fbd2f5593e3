"""Markers on several tips of one URDF tree (robots.tree): two arms that share a torso, fitted as one robot."""

from __future__ import annotations

import csv
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yourdfpy

from cli_matrix import invoke
from diffeocal.calibrators import ParametricCalibrator, RigidFrames, load_model
from diffeocal.calibrators.export import parametric_stage
from diffeocal.calibrators.frames import align_frames
from diffeocal.calibrators.parametric import parameterization
from diffeocal.robots import from_spec, load_robot
from diffeocal.robots.markers import MarkerChain, MarkerError, markers, point_links, with_points
from diffeocal.robots.tree import TreeChain, TreeError

# A torso (one revolute joint and a turned fixed mount) with two arms: a revolute-revolute left arm and a right arm
# with a prismatic joint and an oblique axis; a head on the mount (no moving joint of its own).
DUO = """<robot name="duo">
 <link name="base"/><link name="torso"/><link name="mount"/><link name="head"/>
 <link name="l1"/><link name="l2"/><link name="ltool"/>
 <link name="r1"/><link name="r2"/><link name="r3"/><link name="rtool"/>
 <joint name="waist" type="revolute"><parent link="base"/><child link="torso"/><origin xyz="0 0 0.3"/>
  <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
 <joint name="mount_fix" type="fixed"><parent link="torso"/><child link="mount"/><origin xyz="0 0 0.4" rpy="0 0.1 0"/></joint>
 <joint name="head_fix" type="fixed"><parent link="mount"/><child link="head"/><origin xyz="0 0 0.2"/></joint>
 <joint name="ls" type="revolute"><parent link="mount"/><child link="l1"/><origin xyz="0 0.2 0" rpy="0.2 0 0"/>
  <axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
 <joint name="le" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0.3 0 0"/>
  <axis xyz="0 0 1"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
 <joint name="lt" type="fixed"><parent link="l2"/><child link="ltool"/><origin xyz="0.25 0 0.01"/></joint>
 <joint name="rs" type="revolute"><parent link="mount"/><child link="r1"/><origin xyz="0 -0.2 0" rpy="-0.2 0 0"/>
  <axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
 <joint name="rp" type="prismatic"><parent link="r1"/><child link="r2"/><origin xyz="0.2 0 0"/>
  <axis xyz="1 0 0"/><limit lower="0" upper="0.1" effort="1" velocity="1"/></joint>
 <joint name="re" type="revolute"><parent link="r2"/><child link="r3"/><origin xyz="0.1 0 0"/>
  <axis xyz="1 0 1"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
 <joint name="rt" type="fixed"><parent link="r3"/><child link="rtool"/><origin xyz="0.2 0.02 0" rpy="0 0 0.5"/></joint>
</robot>"""
COLUMNS = "p1=lx,ly,lz;p2=rx,ry,rz"


@pytest.fixture
def duo(tmp_path):
    path = tmp_path / "duo.urdf"
    path.write_text(DUO)
    return path


def _postures(robot, n, seed=0):
    lo, hi = robot.lower, robot.upper
    return np.random.default_rng(seed).uniform(lo, hi, (n, robot.n_joints))


def _truth(model, seed=1):
    """``model`` with its joint geometry, zero offsets and sensor frame perturbed, and markers off the tips."""
    rng = np.random.default_rng(seed)
    t = model.chain
    S = np.eye(4)
    S[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    S[:3, 3] = [1.0, 2.0, 0.5]
    tree = dataclasses.replace(t, origin_xyz=t.origin_xyz + rng.normal(0, 2e-3, t.origin_xyz.shape),
                               origin_rpy=t.origin_rpy + rng.normal(0, 5e-3, t.origin_rpy.shape),
                               offsets=t.offsets + rng.normal(0, 5e-3, t.n_joints), base=jnp.asarray(S))
    return MarkerChain(tree, rng.normal(0, 0.02, (model.n_points, 3)))


def _measure(model, q):
    return np.asarray(jax.vmap(model.fk)(jnp.asarray(q)))


def _write(path, names, q, y):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*names, "lx", "ly", "lz", "rx", "ry", "rz"])
        w.writerows(np.hstack([q, y]).tolist())


@pytest.mark.parametrize("tips", ["ltool,rtool", "rtool,ltool,ltool", "head,rtool"])
def test_each_point_is_its_tip_link_as_yourdfpy_places_it(duo, tips):
    m = load_robot(f"{duo}#{tips}")
    assert isinstance(m, MarkerChain) and isinstance(m.chain, TreeChain)
    assert m.n_points == len(tips.split(",")) and point_links(m) == tuple(tips.split(","))
    # the torso joint is one joint, shared by the branches
    assert m.joint_names.count("waist") == 1
    u = yourdfpy.URDF.load(str(duo), load_meshes=False, build_collision_scene_graph=False)
    for q in _postures(m, 4):
        u.update_cfg(dict(zip(m.joint_names, q)))
        want = np.concatenate([u.get_transform(t, "base")[:3, 3] for t in tips.split(",")])
        np.testing.assert_allclose(np.asarray(m.fk(jnp.asarray(q))), want, atol=1e-14)


def test_spec_round_trip_and_jacobian(duo):
    m = load_robot(f"{duo}#ltool,rtool")
    back = from_spec(json.loads(json.dumps(m.to_spec())))
    assert back == m
    q = jnp.asarray(_postures(m, 1, seed=4)[0])
    J = np.asarray(jax.jacfwd(m.fk)(q))
    h = 1e-6
    fd = np.stack([(np.asarray(m.fk(q + h * e)) - np.asarray(m.fk(q - h * e))) / (2 * h)
                   for e in np.eye(m.n_joints)], axis=1)
    np.testing.assert_allclose(J, fd, atol=1e-8)
    # a left-arm joint moves no right-arm point, and the waist moves both
    ls, rs = m.joint_names.index("ls"), m.joint_names.index("rs")
    assert np.all(J[3:, ls] == 0) and np.all(J[:3, rs] == 0) and np.any(J[:3, 0]) and np.any(J[3:, 0])


def test_shared_joints_are_identified_once(duo):
    m = load_robot(f"{duo}#ltool,rtool")
    geo = parameterization(m)
    n = m.n_joints  # 6 moving joints: waist, two on the left, three on the right
    assert n == 6
    assert len(geo.labels) == 6 + n * (1 + 3 + 3) + 3 * 2  # base, offsets, xyz, rpy, and the two markers


def test_rigid_frames_in_closed_form_and_parametric_noise_free(duo):
    m = load_robot(f"{duo}#ltool,rtool")
    truth = _truth(m)
    q = _postures(m, 60, seed=2)
    # nominal geometry, unknown sensor frame and markers: closed form
    rigid_truth = dataclasses.replace(truth, chain=dataclasses.replace(m.chain, base=truth.chain.base))
    S, t, rms = align_frames(m, q, _measure(rigid_truth, q))
    assert rms < 1e-12
    np.testing.assert_allclose(S, np.asarray(truth.chain.base), atol=1e-10)
    np.testing.assert_allclose(t, np.asarray(truth.points), atol=1e-10)
    # perturbed shared geometry: the parametric stage predicts held-out postures exactly; the rigid one cannot
    y = _measure(truth, q)
    qt = _postures(m, 20, seed=3)
    yt = _measure(truth, qt)
    par = ParametricCalibrator(m).fit(q, y)
    rig = RigidFrames(m).fit(q, y)
    assert np.abs(par.predict(qt) - yt).max() < 1e-9
    assert np.abs(rig.predict(qt) - yt).max() > 1e-4
    links = par.summary().frames.point_links
    assert links == ("ltool", "rtool")


def test_refusals(duo):
    with pytest.raises(TreeError, match="one tip is a serial chain"):
        load_robot(f"{duo}#ltool,ltool")
    with pytest.raises(TreeError, match="empty link name"):
        load_robot(f"{duo}#ltool,")
    with pytest.raises(Exception, match="no tip link named 'nope'"):
        load_robot(f"{duo}#ltool,nope")
    m = load_robot(f"{duo}#ltool,rtool")
    with pytest.raises(MarkerError, match="one --columns point per tip"):
        with_points(m, 3)
    assert with_points(m, 1) is m and with_points(m, 2) is m
    with pytest.raises(MarkerError, match="points on a tree whose tips hold 2"):
        MarkerChain(m.chain, np.zeros((3, 3)))
    with pytest.raises(TypeError, match="one frame per tip"):
        m.chain.transform(jnp.zeros(m.n_joints))
    with pytest.raises(ValueError, match="gravity torques of a tree"):
        ParametricCalibrator(m, ["default", "compliance"]).fit(_postures(m, 30), np.zeros((30, 6)))
    with pytest.raises(MarkerError, match="already has several"):
        markers(m, 2)


def test_joint_columns_follow_the_file_whatever_the_tips_order(duo):
    """``#rtool,ltool`` swaps the points, never the joint columns: q1..qn keep the file's order of the joints."""
    a, b = load_robot(f"{duo}#ltool,rtool"), load_robot(f"{duo}#rtool,ltool")
    assert a.joint_names == b.joint_names == ("waist", "ls", "le", "rs", "rp", "re")
    for q in _postures(a, 3, seed=5):
        fa, fb = np.asarray(a.fk(jnp.asarray(q))), np.asarray(b.fk(jnp.asarray(q)))
        np.testing.assert_allclose(fb, np.concatenate([fa[3:], fa[:3]]), atol=1e-15)


def test_joint_columns_go_from_the_base_however_the_file_lists_the_joints(tmp_path):
    """A file (from xacro, say) that lists the arms before the torso: q1 is still the torso's waist, as for the
    serial chain to one tip, and the tree's joints of one branch are that chain's, in its order."""
    lines = DUO.splitlines()
    waist = [i for i, t in enumerate(lines) if 'joint name="waist"' in t]
    i = waist[0]
    j = next(k for k in range(i, len(lines)) if "</joint>" in lines[k])
    moved = lines[:i] + lines[j + 1:-1] + lines[i:j + 1] + lines[-1:]  # the waist's joint last, before </robot>
    assert "".join(moved).index('name="waist"') > "".join(moved).index('name="re"')
    path = tmp_path / "late_torso.urdf"
    path.write_text("\n".join(moved))
    tree = load_robot(f"{path}#ltool,rtool")
    assert tree.joint_names == ("waist", "ls", "le", "rs", "rp", "re")
    assert load_robot(f"{path}#rtool").joint_names == ("waist", "rs", "rp", "re")
    # a file of q1..qn: the command line says which joint each column is (a header of names needs no telling)
    q = _postures(tree, 20, seed=3)
    _write(tmp_path / "m.csv", [f"q{i}" for i in range(1, 7)], q, _measure(tree, q))
    r = invoke("check", "--robot", f"{path}#ltool,rtool", "--data", tmp_path / "m.csv", "--columns", COLUMNS)
    assert "joint columns q1 waist, q2 ls, q3 le, q4 rs, q5 rp, q6 re" in " ".join(r.output.split()), r.output


def test_a_bare_tree_from_its_spec(duo):
    """The tree inside a markers model, read back alone (Python): ``with_points`` wraps it in its tips' points, and
    an estimator given it bare says what to do rather than failing on a missing attribute."""
    a = load_robot(f"{duo}#ltool,rtool")
    spec = a.chain.to_spec()
    spec["points_on"] = ["rtool", "ltool"]
    bare = from_spec(spec)
    assert isinstance(bare, TreeChain)
    m = with_points(bare, 1)
    assert isinstance(m, MarkerChain) and point_links(m) == ("rtool", "ltool") and with_points(bare, 2) == m
    with pytest.raises(AttributeError, match="with_points"):
        ParametricCalibrator(bare).fit(_postures(a, 30), np.zeros((30, 6)))
    with pytest.raises(MarkerError, match="hold 2 measured points, not 3"):
        markers(bare, 3)
    # its points in another order than its tips: the URDF export still finds its branches in the file
    from diffeocal.calibrators.export import export_model

    truth = _truth(m)
    q, qt = _postures(m, 40, seed=2), _postures(m, 5, seed=3)
    est = ParametricCalibrator(m).fit(q, _measure(truth, q))
    out = duo.parent / "c.urdf"
    out.write_text(export_model(est, "urdf", source=duo).text)
    got = _urdf_points(out, m.joint_names, qt, ("measured_point_1", "measured_point_2"), "measurement_frame")
    np.testing.assert_allclose(got, est.predict(qt), atol=1e-12)


def test_mimic_joint_on_the_shared_torso(duo, tmp_path):
    text = DUO.replace('<joint name="rs" type="revolute">', '<joint name="rs" type="revolute"><mimic joint="ls" '
                       'multiplier="-1" offset="0.1"/>')
    path = tmp_path / "mimic.urdf"
    path.write_text(text)
    m = load_robot(f"{path}#ltool,rtool")
    assert "rs" not in m.joint_names and m.n_joints == 5
    u = yourdfpy.URDF.load(str(path), load_meshes=False, build_collision_scene_graph=False)
    assert set(u.actuated_joint_names) == set(m.joint_names)
    for q in _postures(m, 3, seed=6):
        u.update_cfg(dict(zip(m.joint_names, q)))
        want = np.concatenate([u.get_transform(t, "base")[:3, 3] for t in ("ltool", "rtool")])
        np.testing.assert_allclose(np.asarray(m.fk(jnp.asarray(q))), want, atol=1e-13)
    assert from_spec(m.to_spec()) == m


def _urdf_points(urdf, names, q, links, frame):
    u = yourdfpy.URDF.load(str(urdf), load_meshes=False, build_collision_scene_graph=False)
    out = []
    for qi in q:
        u.update_cfg(dict(zip(names, qi)))
        out.append(np.concatenate([u.get_transform(k, frame)[:3, 3] for k in links]))
    return np.array(out)


def test_command_line_calibrate_evaluate_predict_export(duo, tmp_path):
    robot = f"{duo}#ltool,rtool"
    m = load_robot(robot)
    truth = _truth(m)
    q, qt = _postures(m, 40, seed=7), _postures(m, 15, seed=8)
    rng = np.random.default_rng(9)
    _write(tmp_path / "train.csv", m.joint_names, q, _measure(truth, q) + rng.normal(0, 2e-5, (40, 6)))
    _write(tmp_path / "test.csv", m.joint_names, qt, _measure(truth, qt))
    nominal_err = None
    for method in ("rigid", "parametric", "rigid+diffeo-linear"):
        out = tmp_path / f"{method}.dcal"
        r = invoke("calibrate", "--robot", robot, "--data", tmp_path / "train.csv", "--columns", COLUMNS,
                   "--method", method, "--out", out)
        assert r.exit_code == 0, r.output
        text = " ".join(r.output.split())
        assert "p1 on ltool" in text and "p2 on rtool" in text, text
        r = invoke("evaluate", "--model", out, "--data", tmp_path / "test.csv", "--columns", COLUMNS, "--json",
                   tmp_path / f"{method}.json")
        assert r.exit_code == 0, r.output
        rep = json.loads((tmp_path / f"{method}.json").read_text())["methods"]
        err = rep[f"calibrated ({method})"]["mean"]
        nominal_err = next(v["mean"] for k, v in rep.items() if k.startswith("nominal"))
        assert err < (1e-4 if method == "parametric" else 0.5 * nominal_err), (method, err, nominal_err)
    cal = load_model(tmp_path / "parametric.dcal")
    r = invoke("predict", "--model", tmp_path / "parametric.dcal", "--joints", tmp_path / "test.csv", "--out",
               tmp_path / "pred.csv")
    assert r.exit_code == 0, r.output
    np.testing.assert_allclose(np.loadtxt(tmp_path / "pred.csv", delimiter=",", skiprows=1)[:, -6:],
                               cal.predict(qt), atol=1e-12)
    # export: the robot's URDF with every joint corrected once and a link at each marker
    r = invoke("export", "--model", tmp_path / "parametric.dcal", "--format", "urdf", "--out", tmp_path / "c.urdf")
    assert r.exit_code == 2 and "give it with --robot" in r.output, r.output
    r = invoke("export", "--model", tmp_path / "parametric.dcal", "--format", "urdf", "--robot", robot, "--out",
               tmp_path / "c.urdf", "--data", tmp_path / "test.csv", "--columns", COLUMNS)
    assert r.exit_code == 0, r.output  # calibrate's --robot as it was given, tips and all: the file is the URDF
    got = _urdf_points(tmp_path / "c.urdf", m.joint_names, qt, ("measured_point_1", "measured_point_2"),
                       "measurement_frame")
    np.testing.assert_allclose(got, parametric_stage(cal).predict(qt), atol=1e-12)
    assert np.abs(got - _measure(truth, qt)).max() < 2e-4
    # joint targets and programs need one point
    for cmd in (["ik", "--targets", tmp_path / "test.csv", "--out", tmp_path / "ik.csv"],
                ["export", "--format", "dh", "--out", tmp_path / "c.toml"]):
        r = invoke(cmd[0], "--model", tmp_path / "parametric.dcal", *cmd[1:])
        text = " ".join(r.output.split())
        assert r.exit_code != 0 and "markers on links ltool, rtool" in text, r.output
        assert "'export --format urdf --robot ROBOT.urdf' writes them into the robot's URDF" in text, r.output
    from diffeocal.calibrators.export import export_model
    from diffeocal.robots.export import ExportError

    with pytest.raises(ExportError, match=r"needs a model of a DH robot; this one is a TreeChain \(use --format urdf"):
        export_model(cal, "dh")


def test_export_of_markers_on_a_serial_urdf_chain(tmp_path):
    """Three markers on one URDF chain's last link: the same export (before, refused)."""
    from diffeocal.robots import write_ur5e_urdf

    urdf = write_ur5e_urdf(tmp_path / "ur5e.urdf")
    m = with_points(load_robot(str(urdf)), 3)
    rng = np.random.default_rng(2)
    c = m.chain
    S = np.eye(4)
    S[:3, 3] = [0.5, -0.2, 0.1]
    truth = MarkerChain(dataclasses.replace(c, origin_xyz=c.origin_xyz + rng.normal(0, 1e-3, c.origin_xyz.shape),
                                            base=jnp.asarray(S)), rng.normal(0, 0.05, (3, 3)))
    q = _postures(m, 40, seed=1) if np.all(np.isfinite(m.lower)) else rng.uniform(-3, 3, (40, m.n_joints))
    cal = ParametricCalibrator(m).fit(q, _measure(truth, q))
    from diffeocal.calibrators.export import export_model

    text = export_model(cal, "urdf", source=urdf).text
    (tmp_path / "c.urdf").write_text(text)
    qt = rng.uniform(-2, 2, (5, m.n_joints))
    got = _urdf_points(tmp_path / "c.urdf", m.joint_names, qt, [f"measured_point_{j}" for j in (1, 2, 3)],
                       "measurement_frame")
    np.testing.assert_allclose(got, cal.predict(qt), atol=1e-11)
    np.testing.assert_allclose(got, _measure(truth, qt), atol=1e-8)


def test_command_line_check_compare_plan_drift_validate(duo, tmp_path):
    robot = f"{duo}#ltool,rtool"
    m = load_robot(robot)
    truth = _truth(m, seed=4)
    q, qt = _postures(m, 30, seed=10), _postures(m, 12, seed=11)
    rng = np.random.default_rng(12)
    y = _measure(truth, q) + rng.normal(0, 2e-5, (30, 6))
    _write(tmp_path / "clean.csv", m.joint_names, q, y)
    y[5, :3] += 0.02  # one gross error on the left arm's marker
    _write(tmp_path / "train.csv", m.joint_names, q, y)
    _write(tmp_path / "test.csv", m.joint_names, qt, _measure(truth, qt))
    r = invoke("check", "--robot", robot, "--data", tmp_path / "train.csv", "--columns", COLUMNS)
    assert r.exit_code == 0 and "--exclude 7" in " ".join(r.output.split()), r.output  # row 5: file line 7
    r = invoke("compare", "--robot", robot, "--data", tmp_path / "clean.csv", "--test", tmp_path / "test.csv",
               "--columns", COLUMNS, "--methods", "rigid,parametric", "--out", tmp_path / "cmp")
    assert r.exit_code == 0 and "parametric" in r.output, r.output
    r = invoke("plan", "--robot", robot, "--n", "5", "--samples", "300", "--out", tmp_path / "plan.csv")
    assert r.exit_code == 0, r.output
    assert np.loadtxt(tmp_path / "plan.csv", delimiter=",", skiprows=1).shape == (5, m.n_joints)
    for name in ("a", "b"):
        r = invoke("calibrate", "--robot", robot, "--data", tmp_path / "train.csv", "--columns", COLUMNS,
                   "--method", "parametric", "--exclude", "7", "--out", tmp_path / f"{name}.dcal")
        assert r.exit_code == 0, r.output
    r = invoke("drift", "--model", tmp_path / "a.dcal", "--model", tmp_path / "b.dcal")
    assert r.exit_code == 0 and "no significant drift" in " ".join(r.output.split()), r.output
    r = invoke("validate", "--model", tmp_path / "a.dcal", "--data", tmp_path / "test.csv", "--columns", COLUMNS)
    assert r.exit_code == 0, r.output


def test_command_line_names_the_mistakes_of_a_tree(duo, tmp_path):
    """What a user gets wrong with a tree, said: the tips named in another order than the columns' points (a fit
    far off, warned by calibrate and check), --poses in plan, link bending asked for, a reference marker on the
    base as p1 (accepted: another point moves), and repeated postures in check (listed, no Python warning)."""
    flat = lambda r: " ".join(r.output.split())  # noqa: E731
    robot, swapped = f"{duo}#ltool,rtool", f"{duo}#rtool,ltool"
    m = load_robot(robot)
    q = _postures(m, 30, seed=10)
    _write(tmp_path / "d.csv", m.joint_names, q, _measure(_truth(m, seed=4), q))
    common = ("--data", tmp_path / "d.csv", "--columns", COLUMNS)
    r = invoke("calibrate", "--robot", swapped, *common, "--method", "parametric", "--out", tmp_path / "s.dcal")
    assert r.exit_code == 0 and "of the robot's reach" in flat(r) and "order of the columns' points" in flat(r), r.output
    r = invoke("calibrate", "--robot", robot, *common, "--method", "parametric", "--out", tmp_path / "a.dcal")
    assert r.exit_code == 0 and "reach" not in flat(r), r.output
    r = invoke("check", "--robot", swapped, *common)
    assert r.exit_code == 0 and "the median leave-one-out error is" in flat(r), r.output
    r = invoke("plan", "--robot", robot, "--n", "3", "--samples", "30", "--poses", "--out", tmp_path / "p.csv")
    assert r.exit_code == 2 and "positions only" in flat(r) and not (tmp_path / "p.csv").exists(), r.output
    r = invoke("calibrate", "--robot", robot, *common, "--method", "parametric", "--params", "default,lateral",
               "--out", tmp_path / "l.dcal")
    assert r.exit_code == 2 and "params 'lateral'" in flat(r), r.output
    # a reference marker fixed to the base, named first: the other point moves, so the positions are no mix-up
    ref = load_robot(f"{duo}#base,ltool")
    qr = _postures(ref, 30, seed=11)
    _write(tmp_path / "ref.csv", ref.joint_names, qr, _measure(_truth(ref, seed=4), qr))
    r = invoke("calibrate", "--robot", f"{duo}#base,ltool", "--data", tmp_path / "ref.csv", "--columns", COLUMNS,
               "--method", "rigid", "--out", tmp_path / "ref.dcal")
    assert r.exit_code == 0, r.output
    # repeated postures: check lists them (calibrate refuses them) and shows no Python warning
    y = _measure(_truth(m, seed=4), q)
    _write(tmp_path / "rep.csv", m.joint_names, np.vstack([q, q[:1]]), np.vstack([y, y[:1]]))
    r = invoke("check", "--robot", robot, "--data", tmp_path / "rep.csv", "--columns", COLUMNS)
    assert r.exit_code == 0 and "repeat 1 joint configuration(s): lines 2, 32" in flat(r), r.output
    assert "--exclude 32" in flat(r) and "UserWarning" not in r.output, r.output


def test_orientation_columns_with_a_tree(duo, tmp_path):
    """A file with a quaternion beside a tree's points: refused naming --ignore-orientation, read with it."""
    from diffeocal.cli.common import _read

    robot = f"{duo}#ltool,rtool"
    m = load_robot(robot)
    q = _postures(m, 12, seed=3)
    y = _measure(_truth(m), q)
    path = tmp_path / "poses.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*m.joint_names, "x1", "y1", "z1", "x2", "y2", "z2", "qw", "qx", "qy", "qz"])
        w.writerows(np.hstack([q, y, np.tile([1.0, 0, 0, 0], (12, 1))]).tolist())
    with pytest.raises(ValueError, match=r"\(--ignore-orientation reads the positions alone\).*2 measured points"):
        _read(path, m, columns=None)
    meas = _read(path, m, columns=None, ignore_orientation=True)
    np.testing.assert_allclose(meas.y, y, atol=1e-12)


def test_a_missing_joint_is_named(duo, tmp_path):
    """A header with the robot's joint names but one: the message names that joint, not q1..qn."""
    from diffeocal.cli.common import _read

    m = load_robot(f"{duo}#ltool,rtool")
    q = _postures(m, 8, seed=3)
    names = [n if n != "le" else "elbow" for n in m.joint_names]
    _write(tmp_path / "d.csv", names, q, _measure(m, q))
    with pytest.raises(ValueError, match=r"missing column\(s\) le;"):
        _read(tmp_path / "d.csv", m, columns=COLUMNS)
