"""Coupled (mimic) joints (issue 19, item 4): URDF <mimic> and DH ``coupling`` rows load as a CoupledChain whose
coordinates are the independent joints; forward kinematics against yourdfpy's own, files and model files round
trip, gravity on the coordinates, the parametric and elastic stages, export, and every command on the CLI."""

from __future__ import annotations

import dataclasses
import io
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yourdfpy

from cli_matrix import invoke, run_every_command
from diffeocal.calibrators import load_model
from diffeocal.calibrators.parametric import ParametricCalibrator
from diffeocal.io.data import write_csv, write_measurements
from diffeocal.robots import DHChain, RobotSpecError, URDFChainError, from_spec, load_robot, ur5e
from diffeocal.robots.coupled import CoupledChain, CouplingError, couplings, resolve
from diffeocal.robots.gravity import (ElasticChain, elastic, gravity_torques, lumped_deflection, lumped_labels,
                                      lumped_pairs, potential_energy)

TILTED = np.array([1.2, -2.0, -9.5])
PAYLOAD = np.array([1.5, 0.01, -0.02, 0.06])


def _inertial(mass, xyz):
    return (f"<inertial><origin xyz='{xyz}'/><mass value='{mass}'/>"
            "<inertia ixx='0.01' ixy='0' ixz='0' iyy='0.01' iyz='0' izz='0.01'/></inertial>")


LINKS = (("l1", 4.0, "0 0 0.1"), ("l2", 3.0, "0 0 0.2"), ("l3", 2.0, "0 0.05 0.15"), ("l4", 1.5, "0.15 0 0"),
         ("l5", 0.8, "0.1 0 0"))
# name, parent, child, origin xyz, rpy, axis, limit
JOINTS = (("torso_yaw", "base_link", "l1", "0 0 0.3", "0 0 0", "0 0 1", 2), ("knee", "l1", "l2", "0.05 0 0.2", "0 0 0",
          "0 1 0", 1), ("hip", "l2", "l3", "0 0 0.4", "0 0 0", "0 1 0", 1), ("shoulder", "l3", "l4", "0 0.1 0.3",
          "0.2 0 0", "1 0 0", 2), ("elbow", "l4", "l5", "0.3 0 0", "0 0 0", "0 0 1", 2))


def torso_arm(mimics: dict) -> str:
    """A torso (a yaw, then a knee and a hip) and a two-joint arm, with links of mass, as URDF text; ``mimics``:
    joint name -> (leader, multiplier, offset)."""
    links = "".join(f"  <link name='{n}'>{_inertial(m, c)}</link>\n" for n, m, c in LINKS)
    joints = ""
    for name, parent, child, xyz, rpy, axis, lim in JOINTS:
        mimic = ""
        if name in mimics:
            leader, mult, off = mimics[name]
            mimic = f"<mimic joint='{leader}' multiplier='{mult}' offset='{off}'/>"
        joints += (f"  <joint name='{name}' type='revolute'><parent link='{parent}'/><child link='{child}'/>"
                   f"<origin xyz='{xyz}' rpy='{rpy}'/><axis xyz='{axis}'/>"
                   f"<limit lower='{-lim}' upper='{lim}' effort='1' velocity='1'/>{mimic}</joint>\n")
    return (f"<?xml version='1.0'?>\n<robot name='torso_arm'>\n  <link name='base_link'/>\n{links}  <link name='tip'/>\n"
            f"{joints}  <joint name='flange' type='fixed'><parent link='l5'/><child link='tip'/>"
            "<origin xyz='0.25 0 0.02' rpy='0 0 0'/></joint>\n</robot>\n")


# The parallelogram of a torso: hip = 0.1 - knee.
TORSO_ARM = torso_arm({"hip": ("knee", -1.0, 0.1)})


@pytest.fixture(scope="module")
def urdf_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("coupled") / "torso_arm.urdf"
    path.write_text(TORSO_ARM)
    return path


def _dh_table(tmp_path, coupling='coupling = { "2" = -1.0 }\ncoupling_offset = 5.0', name="arm.toml"):
    """The UR5e's first four rows in degrees, row 3 coupled to row 2 (``coupling``: its TOML lines)."""
    r = ur5e()
    rows = []
    for i in range(4):
        rows.append(f"[[joints]]\na = {float(r.a[i])}\nalpha = {np.degrees(float(r.alpha[i]))}\nd = {float(r.d[i])}\n"
                    f"theta = {np.degrees(float(r.theta[i]))}\nmass = {[3.7, 8.0, 2.8, 1.4][i]}\n"
                    f"com = [0.0, 0.01, {0.02 * i}]\n" + (coupling + "\n" if i == 2 else ""))
    path = tmp_path / name
    path.write_text('angle_unit = "deg"\ntool = [0.01, 0.05, 0.1]\n\n' + "\n".join(rows))
    return path


def _sample(robot, n, seed):
    lo = np.maximum(robot.lower if hasattr(robot, "limits") else -np.pi, -2.5)
    hi = np.minimum(robot.upper if hasattr(robot, "limits") else np.pi, 2.5)
    return np.random.default_rng(seed).uniform(lo, hi, (n, robot.n_joints))


# --- the chain ----------------------------------------------------------------------------------------

def test_urdf_mimic_gives_the_coordinates_and_yourdfpys_kinematics(urdf_path):
    r = load_robot(str(urdf_path))
    assert isinstance(r, CoupledChain)
    assert r.n_joints == 4 and r.n_moving == 5 and r.coordinates == (0, 1, 3, 4)
    assert r.joint_names == ("torso_yaw", "knee", "shoulder", "elbow")
    # knee's own limits are +-1; hip = 0.1 - knee must stay within its +-1 too: knee in [-0.9, 1]
    np.testing.assert_allclose(r.lower, [-2, -0.9, -2, -2])
    np.testing.assert_allclose(r.upper, [2, 1, 2, 2])
    np.testing.assert_array_equal(r.A[2], [0, -1, 0, 0])
    np.testing.assert_array_equal(r.b, [0, 0, 0.1, 0, 0])
    u = yourdfpy.URDF.load(str(urdf_path), build_scene_graph=True, load_meshes=False, load_collision_meshes=False)
    assert tuple(u.actuated_joint_names) == r.joint_names  # yourdfpy, too, leaves the mimic joint out
    for q in _sample(r, 5, 0):
        u.update_cfg(dict(zip(u.actuated_joint_names, q)))
        np.testing.assert_allclose(np.asarray(r.transform(jnp.asarray(q))), u.get_transform("tip", "base_link"),
                                   atol=1e-12)
    J = np.asarray(jax.jacfwd(r.fk)(jnp.asarray(_sample(r, 1, 1)[0])))
    assert J.shape == (3, 4)


def test_a_mimic_of_a_mimic_follows_the_coordinate(tmp_path):
    path = tmp_path / "chain.urdf"
    path.write_text(torso_arm({"knee": ("hip", 0.5, 0.0), "shoulder": ("knee", 4.0, 0.3)}))
    r = load_robot(str(path))
    assert r.joint_names == ("torso_yaw", "hip", "elbow")
    A, b = r.A, r.b
    np.testing.assert_allclose(A[1], [0, 0.5, 0])  # knee = 0.5 hip
    np.testing.assert_allclose(A[3], [0, 2.0, 0])  # shoulder = 4 knee + 0.3 = 2 hip + 0.3
    np.testing.assert_allclose(b, [0, 0, 0, 0.3, 0])
    assert couplings(r)[3] == {"joints": {2: 2.0}, "offset": 0.3}  # written back against the coordinate's joint


@pytest.mark.parametrize("mimics,tip,match", [
    ({"knee": ("hip", 1, 0), "hip": ("knee", 1, 0)}, "tip", r"cycle \('knee' -> 'hip' -> 'knee'\)|cycle \('hip'"),
    ({"knee": ("flange", 1, 0)}, "tip", "mimics 'flange', which is a fixed joint"),
    ({"torso_yaw": ("elbow", 1, 0)}, "l3", "mimics 'elbow', which is not on the chain 'base_link' -> 'l3'"),
])
def test_urdf_mimic_errors(tmp_path, mimics, tip, match):
    path = tmp_path / "arm.urdf"
    path.write_text(torso_arm(mimics))
    with pytest.raises(URDFChainError, match=match) as info:
        load_robot(f"{path}#{tip}")
    assert "arm.urdf" in str(info.value) and "\n" not in str(info.value)


def test_resolve_refuses_cycles_and_self_couplings():
    with pytest.raises(CouplingError, match="cycle"):
        resolve([None, {"joints": {2: 1.0}}, {"joints": {1: 1.0}}], 3)
    with pytest.raises(CouplingError, match="coupled to itself"):
        resolve([None, {"joints": {1: 1.0}}], 2)
    with pytest.raises(CouplingError, match="at least one must be independent"):
        resolve([{"joints": {1: 1.0}}, {"joints": {0: 1.0}}], 2)
    with pytest.raises(CouplingError, match="not a moving joint"):
        resolve([None, {"joints": {5: 1.0}}], 2)


def test_dh_coupling_rows(tmp_path):
    r = load_robot(str(_dh_table(tmp_path)))
    assert isinstance(r, CoupledChain) and r.n_joints == 3 and r.coordinates == (0, 1, 3)
    plain = r.chain
    assert isinstance(plain, DHChain) and plain.n_joints == 4
    for q in _sample(r, 4, 2):
        full = np.array([q[0], q[1], -q[1] + np.radians(5.0), q[2]])
        np.testing.assert_allclose(np.asarray(r.fk(jnp.asarray(q))), np.asarray(plain.fk(jnp.asarray(full))),
                                   atol=1e-14)
    assert getattr(r, "joint_names", None) is None  # a DH table names no joint
    # A combination of two rows; and the same table in YAML, whose keys are integers.
    path = _dh_table(tmp_path, 'coupling = { "1" = 0.5, "2" = 0.5 }', name="two.toml")
    np.testing.assert_array_equal(load_robot(str(path)).A[2], [0.5, 0.5, 0.0])
    import tomllib

    import yaml

    table = tomllib.loads(path.read_text())
    table["joints"][2]["coupling"] = {1: 0.5, 2: 0.5}
    (tmp_path / "two.yaml").write_text(yaml.safe_dump(table))
    again = load_robot(str(tmp_path / "two.yaml"))
    assert couplings(again) == couplings(load_robot(str(path)))


@pytest.mark.parametrize("coupling,match", [
    ('coupling = { "7" = 1.0 }', "joint 3 coupling names row '7'; rows are numbered 1 to 4"),
    ('coupling = { "x" = 1.0 }', "joint 3 coupling names row 'x'"),
    ('coupling = { "3" = 1.0 }', "coupled to itself"),
    ('coupling = 2', "joint 3 coupling must be a table"),
    ('coupling = { "2" = "one" }', r"joint 3 coupling\[2\] must be a finite number"),
    ('coupling_offset = 0.1', "joint 3 has coupling_offset but no coupling"),
    ('coupling = { "2" = 1.0 }\ncoupling_offset = 400', "coupling_offset = 400 deg is more than one turn"),
    ('coupling = { "2" = 1.0 }\ntype = "prismatic"', "a coupling must join joints of one kind"),
])
def test_dh_coupling_errors(tmp_path, coupling, match):
    with pytest.raises(RobotSpecError, match=match) as info:
        load_robot(str(_dh_table(tmp_path, coupling)))
    assert "arm.toml" in str(info.value) and "\n" not in str(info.value)


def test_coupled_chains_refuse_what_they_cannot_be(urdf_path, tmp_path):
    r = load_robot(str(urdf_path))
    with pytest.raises(CouplingError, match="must be a DH or URDF chain"):
        CoupledChain(r, r.A, r.b, r.coordinates)  # no coupling of a coupling
    with pytest.raises(CouplingError, match="coordinates must be integers"):
        CoupledChain(r.chain, r.A, r.b, (0, 1, 3.0, 4))
    with pytest.raises(CouplingError, match="finite"):
        CoupledChain(r.chain, r.A, np.full(5, np.nan), r.coordinates)
    path = tmp_path / "tight.urdf"
    path.write_text(torso_arm({"hip": ("knee", 1.0, 3.0)}))  # hip = knee + 3: no knee angle keeps hip within +-1
    with pytest.raises(URDFChainError, match="no value of coordinate 2 keeps it and the joints that follow it"):
        load_robot(str(path))


def test_write_urdf_of_a_coupled_dh_table(tmp_path):
    from diffeocal.robots import write_urdf

    r = load_robot(str(_dh_table(tmp_path)))
    write_urdf(r, tmp_path / "arm.urdf")
    back = load_robot(str(tmp_path / "arm.urdf#flange"))
    assert couplings(back) == couplings(r) and back.n_joints == 3
    q = jnp.asarray(_sample(r, 4, 14))
    np.testing.assert_allclose(jax.vmap(back.fk)(q), jax.vmap(dataclasses.replace(
        r, chain=dataclasses.replace(r.chain, tool=np.zeros(3), tool_rpy=np.zeros(3))).fk)(q), atol=1e-12)


def test_specs_and_robot_files_round_trip(urdf_path, tmp_path):
    for r in (load_robot(str(urdf_path)), load_robot(str(_dh_table(tmp_path)))):
        spec = json.loads(json.dumps(r.to_spec()))
        assert spec["kind"] == "coupled"
        q = jnp.asarray(_sample(r, 3, 3))
        back = from_spec(spec)
        np.testing.assert_array_equal(jax.vmap(back.fk)(q), jax.vmap(r.fk)(q))
        path = tmp_path / "saved.json"
        path.write_text(json.dumps(spec))
        np.testing.assert_array_equal(jax.vmap(load_robot(str(path)).fk)(q), jax.vmap(r.fk)(q))
        bad = dict(spec, matrix=[row[::-1] for row in spec["matrix"]])
        path.write_text(json.dumps(bad))
        with pytest.raises(RobotSpecError, match="each coordinate's own row must be e_k"):
            load_robot(str(path))
        path.write_text(json.dumps(dict(spec, coordinates=[0.5] * len(spec["coordinates"]))))
        with pytest.raises(RobotSpecError, match="coordinates must be integers"):
            load_robot(str(path))


# --- gravity --------------------------------------------------------------------------------------------

def test_gravity_on_the_coordinates_is_minus_the_potentials_gradient(urdf_path, tmp_path):
    for r in (load_robot(str(urdf_path)), load_robot(str(_dh_table(tmp_path)))):
        for q in _sample(r, 3, 4):
            tau = np.asarray(gravity_torques(r, jnp.asarray(q), TILTED, PAYLOAD))
            h = 1e-6
            fd = [-(float(potential_energy(r, jnp.asarray(q + h * e), TILTED, PAYLOAD))
                    - float(potential_energy(r, jnp.asarray(q - h * e), TILTED, PAYLOAD))) / (2 * h)
                  for e in np.eye(r.n_joints)]
            np.testing.assert_allclose(tau, fd, rtol=1e-7, atol=1e-7)
            full = np.asarray(gravity_torques(r.chain, r.expand(jnp.asarray(q)), TILTED, PAYLOAD))
            np.testing.assert_allclose(tau, r.A.T @ full, rtol=1e-13, atol=1e-12)


def test_lumped_deflection_of_coupled_joints(urdf_path):
    r = load_robot(str(urdf_path))
    C = np.array([1.0, 2.0, 3.0, 4.0]) * 1e-4
    coef = []
    for j, k in lumped_pairs(r):
        m, s = float(r.masses[k]), np.asarray(r.coms[k])
        coef += list(C[j] * np.array([m, *(m * s)]))
    assert len(coef) == len(lumped_labels(r))
    q = jnp.asarray(_sample(r, 1, 5)[0])
    np.testing.assert_allclose(lumped_deflection(r, q, jnp.asarray(coef), TILTED), C * gravity_torques(r, q, TILTED),
                               rtol=1e-11, atol=1e-15)
    # Without coupling the pairs are the plain chain's.
    assert lumped_pairs(r.chain) == lumped_pairs(5)
    # The same under jit with the robot as an argument (the coupling is static: which joints each coordinate
    # drives is known while tracing).
    np.testing.assert_allclose(jax.jit(lambda rr, x: lumped_deflection(rr, x, jnp.asarray(coef), TILTED))(r, q),
                               C * gravity_torques(r, q, TILTED), rtol=1e-11, atol=1e-15)


@pytest.mark.slow  # an identification study (about a minute on the 2-core VM)
def test_lumped_and_bending_stages_fit_a_coupled_chain(urdf_path):
    """The lumped mode (no masses) and the lateral group through the fit's compiled residual and Jacobian."""
    r = load_robot(str(urdf_path))
    light = dataclasses.replace(r, chain=dataclasses.replace(r.chain, masses=None, coms=None))
    q = _sample(r, 40, 13)
    est = ParametricCalibrator(light, ["default", "compliance"], gravity=TILTED).fit(q, np.asarray(
        jax.vmap(r.fk)(jnp.asarray(q))))
    assert est.robot_.mode == "lumped" and len(est.report_["elastic"]["estimable"]) > 0
    B = np.array([1e-3, 2e-3, 1.5e-3, 3e-3, 2e-3])  # one per moving joint, the mimic one included
    truth = elastic(r, gravity=TILTED, bend=B)
    y = np.asarray(jax.vmap(truth.fk)(jnp.asarray(q)))
    bent = ParametricCalibrator(r, ["default", "lateral"], gravity=TILTED).fit(q, y)
    assert np.linalg.norm(bent.predict(q) - y, axis=1).max() < 1e-9
    np.testing.assert_allclose([bent.params_[f"lateral[{i}]"] for i in range(5)], B, rtol=1e-6)
    assert bent.summary().parameters.joints["lateral[2]"] == "hip"  # one per moving joint, the mimic included


# --- the stages -------------------------------------------------------------------------------------------

def _perturbed(r, seed):
    """``r`` with every moving joint's origin off by a millimetre, zero offsets by 2 mrad and a marker offset."""
    rng = np.random.default_rng(seed)
    c = r.chain
    return dataclasses.replace(r, chain=dataclasses.replace(
        c, origin_xyz=np.asarray(c.origin_xyz) + rng.normal(0, 1e-3, (r.n_moving, 3)),
        offsets=np.asarray(c.offsets) + rng.normal(0, 2e-3, r.n_moving), tool=np.array([0.01, 0.0, 0.02])))


def test_parametric_and_elastic_stages_identify_coupled_chains(urdf_path):
    r = load_robot(str(urdf_path))
    C = np.array([3e-3, 2e-3, 4e-3, 5e-3])  # per coordinate, rad/(N m)
    truth = elastic(_perturbed(r, 1), gravity=TILTED, coef=C)
    q, qt = _sample(r, 60, 6), _sample(r, 20, 7)
    f = jax.vmap(truth.fk)
    y, yt = np.asarray(f(jnp.asarray(q))), np.asarray(f(jnp.asarray(qt)))
    geo = ParametricCalibrator(r).fit(q, y)
    est = ParametricCalibrator(r, ["default", "compliance"], gravity=TILTED).fit(q, y)
    assert isinstance(est.robot_, ElasticChain) and isinstance(est.robot_.chain, CoupledChain)
    err = np.linalg.norm(est.predict(qt) - yt, axis=1)
    err_geo = np.linalg.norm(geo.predict(qt) - yt, axis=1)
    assert err.max() < 1e-8 and err_geo.mean() > 100 * err.max()
    np.testing.assert_allclose([est.params_[f"compliance[{j}]"] for j in range(4)], C, rtol=1e-5)
    # the summary names each label's joint: the geometry's index the moving joints (hip, the mimic, is the
    # third), the compliances the commanded ones (the third is the shoulder)
    joints = est.summary().parameters.joints
    assert joints["offsets[2]"] == "hip" and joints["xyz[4].z"] == "elbow" and joints["compliance[2]"] == "shoulder"
    assert "hip" in " ".join(n.text for n in est.summary().notes())


# --- the command line -------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def coupled_case(urdf_path):
    d = urdf_path.parent
    r = load_robot(str(urdf_path))
    real = _perturbed(r, 2)
    rng = np.random.default_rng(8)
    q, qt = _sample(r, 40, 9), _sample(r, 15, 10)
    f = jax.vmap(real.fk)
    write_measurements(d / "train.csv", q, np.asarray(f(jnp.asarray(q))) + rng.normal(0, 2e-5, (40, 3)),
                       joint_names=r.joint_names)
    yt = np.asarray(f(jnp.asarray(qt)))
    write_measurements(d / "test.csv", qt, yt, joint_names=r.joint_names)
    return {"robot": str(urdf_path), "dir": d, "qt": qt, "yt": yt, "dim": 3}


def test_every_command_on_a_coupled_urdf(coupled_case, tmp_path):
    run_every_command(coupled_case, "parametric+diffeo-linear", tmp_path)
    r = invoke("check", "--robot", coupled_case["robot"], "--data", coupled_case["dir"] / "train.csv")
    assert r.exit_code == 0 and "40 measurements" in " ".join(r.output.split()), r.output


def test_export_keeps_the_mimic(coupled_case, tmp_path):
    model, d = tmp_path / "m.dcal", coupled_case["dir"]
    r = invoke("calibrate", "--robot", coupled_case["robot"], "--data", d / "train.csv", "--out", model, "--method",
               "parametric")
    assert r.exit_code == 0, r.output
    stage = load_model(model)
    qt = coupled_case["qt"]
    for source in (["--robot", coupled_case["robot"]], []):
        out = tmp_path / "cal.urdf"
        r = invoke("export", "--model", model, "--format", "urdf", "--out", out, *source)
        assert r.exit_code == 0, r.output
        u = yourdfpy.URDF.load(io.StringIO(out.read_text()), build_scene_graph=True, load_meshes=False,
                               load_collision_meshes=False)
        assert tuple(u.actuated_joint_names) == ("torso_yaw", "knee", "shoulder", "elbow")
        for qi, yi in zip(qt[:4], stage.predict(qt[:4])):
            u.update_cfg(dict(zip(u.actuated_joint_names, qi)))
            np.testing.assert_allclose(u.get_transform("measured_point", "measurement_frame")[:3, 3], yi, atol=1e-9)


def test_cli_on_a_coupled_dh_table_and_its_export(tmp_path):
    table = _dh_table(tmp_path)
    r = load_robot(str(table))
    c = r.chain
    real = dataclasses.replace(r, chain=dataclasses.replace(c, a=np.asarray(c.a) + 1e-3, d=np.asarray(c.d) - 1e-3,
                                                            theta=np.asarray(c.theta) + 2e-3, tool=np.array([0.01, 0.05, 0.11])))
    q = _sample(r, 30, 11)
    write_measurements(tmp_path / "train.csv", q, np.asarray(jax.vmap(real.fk)(jnp.asarray(q))))
    model = tmp_path / "m.dcal"
    out = invoke("calibrate", "--robot", table, "--data", tmp_path / "train.csv", "--out", model, "--method",
                 "parametric")
    assert out.exit_code == 0, out.output
    cal = load_model(model)
    assert isinstance(cal.robot, CoupledChain)
    out = invoke("export", "--model", model, "--format", "dh", "--out", tmp_path / "cal.toml")
    assert out.exit_code == 0, out.output
    back = load_robot(str(tmp_path / "cal.toml"))
    assert couplings(back) == couplings(r)
    qt = np.asarray(_sample(r, 5, 12))
    np.testing.assert_allclose(np.asarray(jax.vmap(back.fk)(jnp.asarray(qt))), cal.predict(qt), atol=1e-9)
    np.testing.assert_allclose(np.asarray(jax.vmap(real.fk)(jnp.asarray(qt))), cal.predict(qt), atol=1e-8)


def test_drift_refuses_calibrations_of_differently_coupled_robots(tmp_path):
    from types import SimpleNamespace

    from diffeocal.calibrators.drift import check_same_robot

    a = load_robot(str(_dh_table(tmp_path)))
    b = load_robot(str(_dh_table(tmp_path, 'coupling = { "2" = 1.0 }', name="other.toml")))
    check_same_robot(SimpleNamespace(robot=a, task="position"), SimpleNamespace(robot=a, task="position"))
    with pytest.raises(ValueError, match="different couplings of the joints"):
        check_same_robot(SimpleNamespace(robot=a, task="position"), SimpleNamespace(robot=b, task="position"))


def test_a_mimic_joints_column_is_named_as_one(urdf_path, tmp_path):
    """A file that logs every moving joint, the mimic one (hip) included: refused, saying that hip follows the
    others and how to read the file; with that --columns it calibrates."""
    r = load_robot(str(urdf_path))
    q = _sample(r, 20, 4)
    moving = np.asarray(q @ r.A.T + r.b)  # every moving joint's angle, in the URDF's joint order
    y = np.asarray(jax.vmap(r.fk)(jnp.asarray(q)))
    cols = {n: moving[:, i] for i, n in enumerate(r.chain.joint_names)} | {c: y[:, i] for i, c in enumerate("xyz")}
    write_csv(tmp_path / "all.csv", cols)
    args = ("calibrate", "--robot", str(urdf_path), "--data", tmp_path / "all.csv", "--method", "parametric",
            "--out", tmp_path / "m.dcal")
    out = invoke(*args)
    text = " ".join(out.output.split())
    assert out.exit_code == 2 and "unexpected column(s) hip" in text, text
    assert "hip is a coupled (mimic) joint" in text and f"--columns 'q={','.join(r.joint_names)}'" in text, text
    assert not (tmp_path / "m.dcal").exists()
    ok = invoke(*args, "--columns", f"q={','.join(r.joint_names)}")
    assert ok.exit_code == 0, ok.output
