"""Spatial robot models: URDF, DH and PoE forward kinematics against each other and against yourdfpy;
specs, loading, errors; the simulated 6-axis arm and its benchmark."""

import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yourdfpy

import diffeocal  # noqa: F401  (float64)
from diffeocal.datasets import spatial_benchmark
from diffeocal.robots import (DHChain, PoEChain, RobotSpecError, URDFChain, URDFChainError, from_spec, load_robot,
                              poe_from_dh, poe_from_urdf, to_poe, ur5e, write_ur5e_urdf, write_urdf)
from diffeocal.robots.catalog import PUMA560_LOWER, PUMA560_UPPER, UR5E_LOWER, UR5E_UPPER
from diffeocal.robots.simulated import ElastoGeometricArm, measurement_noise, sample_configurations

TIAGO = Path(__file__).resolve().parents[2] / "shared" / "data" / "tiago" / "tiago_no_hand_mod.urdf"
needs_tiago = pytest.mark.skipif(not TIAGO.is_file(), reason=f"TIAGo URDF not found at {TIAGO}")


def batch_transform(model, q):
    return np.asarray(jax.jit(jax.vmap(model.transform))(jnp.asarray(q)))


def reference_transforms(path, q, joint_names, tip, base):
    """yourdfpy's own forward kinematics (scene graph, no meshes)."""
    ref = yourdfpy.URDF.load(str(path), load_meshes=False)
    out = []
    for qi in q:
        ref.update_cfg(dict(zip(joint_names, qi)))
        out.append(ref.get_transform(tip, base))
    return np.array(out)


@pytest.fixture(scope="module")
def ur5e_urdf(tmp_path_factory):
    return write_ur5e_urdf(tmp_path_factory.mktemp("urdf") / "ur5e.urdf")


@pytest.fixture(scope="module")
def tiago():
    return URDFChain.from_urdf(TIAGO, tip="arm_7_link", tool=(-0.001, 0.068, 0.131))


# --- URDF against yourdfpy ----------------------------------------------------------------------------

def test_ur5e_urdf_matches_yourdfpy(ur5e_urdf):
    chain = URDFChain.from_urdf(ur5e_urdf)
    assert chain.tip_link == "flange" and chain.base_link == "base_link" and chain.n_joints == 6
    np.testing.assert_array_equal(chain.lower, UR5E_LOWER)
    np.testing.assert_array_equal(chain.upper, UR5E_UPPER)
    q = sample_configurations(50, chain.lower, chain.upper, seed=3)
    ref = reference_transforms(ur5e_urdf, q, chain.joint_names, "flange", "base_link")
    np.testing.assert_allclose(batch_transform(chain, q), ref, rtol=0, atol=1e-12)


@needs_tiago
def test_tiago_matches_yourdfpy(tiago):
    assert tiago.n_joints == 8
    assert tiago.joint_names == ("torso_lift_joint",) + tuple(f"arm_{i}_joint" for i in range(1, 8))
    assert tiago.joint_types[0] == "prismatic" and tiago.revolute == (False,) + (True,) * 7
    assert tiago.base_link == "base_footprint" and tiago.tip_link == "arm_7_link"
    assert tiago.limits[0] == (0.0, 0.35)
    q = sample_configurations(50, tiago.lower, tiago.upper, seed=4)
    ref = reference_transforms(TIAGO, q, tiago.joint_names, "arm_7_link", "base_footprint")
    ref_tool = ref.copy()
    ref_tool[:, :3, 3] += ref[:, :3, :3] @ np.asarray(tiago.tool)
    np.testing.assert_allclose(batch_transform(tiago, q), ref_tool, rtol=0, atol=1e-12)
    fk = np.asarray(jax.vmap(tiago.fk)(jnp.asarray(q)))
    np.testing.assert_allclose(fk, ref_tool[:, :3, 3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(batch_transform(to_poe(tiago), q), ref_tool, rtol=0, atol=1e-12)
    assert np.all(np.linalg.norm(fk, axis=1) <= tiago.reach)


@needs_tiago
def test_tiago_default_tip_and_base_link():
    assert URDFChain.from_urdf(TIAGO).tip_link == "wrist_ft_tool_link"  # the deepest link below the arm
    sub = URDFChain.from_urdf(TIAGO, base_link="torso_lift_link", tip="arm_7_link")
    assert sub.joint_names == tuple(f"arm_{i}_joint" for i in range(1, 8))
    q = sample_configurations(10, sub.lower, sub.upper, seed=5)
    ref = reference_transforms(TIAGO, np.hstack([np.zeros((10, 1)), q]), ("torso_lift_joint",) + sub.joint_names,
                               "arm_7_link", "torso_lift_link")
    np.testing.assert_allclose(batch_transform(sub, q), ref, rtol=0, atol=1e-12)


# --- DH, PoE and URDF against each other -----------------------------------------------------------

def random_modified_chain(rng):
    """A modified-DH chain with a prismatic joint, a rotated base and a tool point: what the UR5e lacks."""
    n = 5
    base = np.eye(4)
    c, s = np.cos(0.3), np.sin(0.3)
    base[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    base[:3, 3] = (0.1, -0.2, 0.05)
    return DHChain(a=rng.uniform(-0.3, 0.3, n), alpha=rng.uniform(-np.pi, np.pi, n), d=rng.uniform(-0.2, 0.2, n),
                   theta=rng.uniform(-np.pi, np.pi, n), revolute=(True, False, True, True, True), modified=True,
                   base=base, tool=(0.01, 0.02, 0.08))


@pytest.mark.parametrize("which", ["ur5e", "ur5e-tool", "ur5e-tool-rpy", "puma560", "modified-prismatic"])
def test_dh_poe_urdf_agree(which, tmp_path):
    rng = np.random.default_rng(7)
    if which == "modified-prismatic":
        dh = random_modified_chain(rng)
        lower, upper = np.array([-np.pi, 0.0, -np.pi, -np.pi, -np.pi]), np.array([np.pi, 0.4, np.pi, np.pi, np.pi])
    elif which == "puma560":
        dh = load_robot("puma560")
        lower, upper = np.array(PUMA560_LOWER), np.array(PUMA560_UPPER)
    else:
        dh = ur5e(tool=(0.02, -0.03, 0.05) if which.startswith("ur5e-tool") else None)
        if which == "ur5e-tool-rpy":  # a turned measured frame: the same pose in every model and in yourdfpy
            dh = dataclasses.replace(dh, tool_rpy=jnp.array([0.4, -1.1, 2.5]))
        lower, upper = np.array(UR5E_LOWER), np.array(UR5E_UPPER)
    path = write_urdf(dh, tmp_path / "arm.urdf", lower=lower, upper=upper)
    urdf = URDFChain.from_urdf(path)
    assert urdf.tip_link == ("flange" if which in ("ur5e", "puma560") else "tool_point")
    q = sample_configurations(200, lower, upper, seed=8)
    T = batch_transform(dh, q)
    for model in (poe_from_dh(dh), urdf, poe_from_urdf(urdf)):
        np.testing.assert_allclose(batch_transform(model, q), T, rtol=0, atol=1e-12)
    ref = reference_transforms(path, q[:20], urdf.joint_names, urdf.tip_link, "base_link")
    np.testing.assert_allclose(T[:20], ref, rtol=0, atol=1e-12)
    for model in (dh, poe_from_dh(dh), urdf):
        assert np.all(np.linalg.norm(T[:, :3, 3], axis=1) <= model.reach + 1e-12)


def test_ur5e_known_pose():
    # At q = 0 the UR5e is stretched out along -x: flange at (a2 + a3, -(d4 + d6), d1 - d5).
    np.testing.assert_allclose(np.asarray(ur5e().fk(jnp.zeros(6))), [-0.8172, -0.2329, 0.0628], atol=1e-15)
    # Puma 560 at q = 0 (upper arm horizontal along x, forearm up): flange at (a2 + a3, -d3, d1 + d4); the
    # shoulder offset d3 runs along z1 = -y0 (alpha1 = pi/2).
    np.testing.assert_allclose(np.asarray(load_robot("puma560").fk(jnp.zeros(6))),
                               [0.4318 + 0.0203, -0.15005, 0.672 + 0.4318], atol=1e-15)



@pytest.mark.parametrize("modified", [False, True])
def test_dh_closed_form_links_are_the_matrix_products(modified):
    """The untilted chain composes each joint by rotating its frame's axes; the tilted path multiplies the 4x4
    matrices of the convention: with zero tilts they agree, for revolute and prismatic joints, a base and a tool."""
    rng = np.random.default_rng(3)
    n = 5
    base = np.eye(4)
    base[:3, :3] = np.asarray(jax.scipy.linalg.expm(jnp.array([[0, -0.3, 0.2], [0.3, 0, -0.1], [-0.2, 0.1, 0]])))
    base[:3, 3] = [0.1, -0.2, 0.3]
    r = DHChain(a=rng.uniform(-0.3, 0.3, n), alpha=rng.uniform(-np.pi, np.pi, n), d=rng.uniform(-0.2, 0.2, n),
                theta=rng.uniform(-np.pi, np.pi, n), revolute=(True, False, True, True, False), modified=modified,
                base=base, tool=(0.01, 0.02, 0.05), tool_rpy=(0.1, -0.2, 0.3))
    for q in rng.uniform(-2.0, 2.0, (4, n)):
        fast = np.asarray(r.transform(jnp.asarray(q)))
        slow = np.asarray(r.transform(jnp.asarray(q), jnp.zeros((n, 3))))
        np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-14)
        np.testing.assert_allclose(fast[3], [0.0, 0.0, 0.0, 1.0], atol=0)
        np.testing.assert_allclose(fast[:3, :3] @ fast[:3, :3].T, np.eye(3), atol=1e-14)

def test_dh_chain_joints_are_revolute_unless_said():
    planar = DHChain(a=[0.1, 0.2], alpha=[0.0, 0.0], d=[0.0, 0.0], theta=[0.0, 0.0])
    assert planar.revolute == (True, True)
    np.testing.assert_allclose(np.asarray(planar.fk(jnp.array([0.0, np.pi / 2]))), [0.1, 0.2, 0.0], atol=1e-15)
    slide = DHChain(a=[0.1, 0.0], alpha=[0.0, 0.0], d=[0.0, 0.0], theta=[0.0, 0.0], revolute=(True, False))
    np.testing.assert_allclose(np.asarray(slide.fk(jnp.array([0.0, 0.3]))), [0.1, 0.0, 0.3], atol=1e-15)
    with pytest.raises(ValueError, match="one entry per joint"):
        DHChain(a=[0.1, 0.2], alpha=[0.0, 0.0], d=[0.0, 0.0], theta=[0.0, 0.0], revolute=(True,))

# --- JAX: jit, vmap, jacfwd, pytrees ---------------------------------------------------------------

def models(ur5e_urdf, tiago_chain):
    dh = ur5e(tool=(0.0, 0.05, 0.1))
    out = {"dh": dh, "poe": poe_from_dh(dh), "urdf": URDFChain.from_urdf(ur5e_urdf, tool=(0.0, 0.05, 0.1))}
    if tiago_chain is not None:
        out["tiago"] = tiago_chain
    return out


def test_jacobian_against_finite_differences(ur5e_urdf):
    tiago_chain = URDFChain.from_urdf(TIAGO, tip="arm_7_link") if TIAGO.is_file() else None
    rng = np.random.default_rng(9)
    for name, m in models(ur5e_urdf, tiago_chain).items():
        q = rng.uniform(-1.0, 1.0, m.n_joints)
        if name == "tiago":
            q[0] = 0.2
        J = np.asarray(jax.jit(jax.jacfwd(m.fk))(jnp.asarray(q)))
        h, E = 1e-6, np.eye(m.n_joints)
        fk = jax.jit(jax.vmap(m.fk))
        fd = ((np.asarray(fk(q + h * E)) - np.asarray(fk(q - h * E))) / (2 * h)).T
        assert J.shape == (3, m.n_joints)
        np.testing.assert_allclose(J, fd, rtol=0, atol=1e-8, err_msg=name)


def test_models_are_pytrees(ur5e_urdf):
    for name, m in models(ur5e_urdf, None).items():
        leaves = jax.tree.leaves(m)
        assert all(np.asarray(x).dtype == np.float64 for x in leaves), name
        moved = jax.tree.map(lambda x: x + 1e-3, m)  # what a parametric calibration does
        assert type(moved) is type(m) and moved.n_joints == m.n_joints
        q = jnp.linspace(-1.0, 1.0, m.n_joints)
        f = jax.jit(lambda model, q: model.fk(q))
        assert not np.allclose(f(moved, q), f(m, q))


def test_jacobian_with_respect_to_the_model(ur5e_urdf):
    """What a parametric calibration differentiates: d fk / d (model's own parameters)."""
    m = URDFChain.from_urdf(ur5e_urdf, tool=(0.0, 0.05, 0.1))
    q = jnp.linspace(-1.0, 1.0, 6)
    J = jax.jit(jax.jacfwd(lambda model: model.fk(q)))(m)
    assert type(J) is URDFChain and J.origin_xyz.shape == (3, 6, 3)
    # A translation of the tool point moves the measured point by the tip rotation.
    np.testing.assert_allclose(np.asarray(J.tool), np.asarray(m.transform(q))[:3, :3], atol=1e-12)
    h = 1e-6
    plus = dataclasses.replace(m, origin_xyz=m.origin_xyz.at[2, 0].add(h))  # joint 3's origin, x
    fd = (np.asarray(plus.fk(q)) - np.asarray(m.fk(q))) / h
    np.testing.assert_allclose(np.asarray(J.origin_xyz)[:, 2, 0], fd, atol=1e-8)


# --- specs and loading ------------------------------------------------------------------------------

def roundtrip(model):
    return from_spec(json.loads(json.dumps(model.to_spec())))


@needs_tiago
def test_spec_roundtrip_urdf(tiago):
    spec = json.loads(json.dumps(tiago.to_spec()))
    assert spec["kind"] == "urdf" and len(spec["joints"]) == 8 and spec["joints"][0]["type"] == "prismatic"
    back = from_spec(spec)
    assert back.joint_names == tiago.joint_names and back.limits == tiago.limits
    q = sample_configurations(20, tiago.lower, tiago.upper, seed=10)
    np.testing.assert_array_equal(batch_transform(back, q), batch_transform(tiago, q))


def test_spec_roundtrip_poe_dh_and_continuous(ur5e_urdf, tmp_path):
    q = sample_configurations(20, UR5E_LOWER, UR5E_UPPER, seed=11)
    dh = ur5e(tool=(0.0, 0.0, 0.1))
    turned = dataclasses.replace(dh, tool_rpy=jnp.array([0.1, 0.2, -0.3]))
    assert "tool_rpy" not in dh.to_spec() and "tool_rpy" in turned.to_spec()  # old specs stay as they were
    for model in (poe_from_dh(dh), dh, turned, URDFChain.from_urdf(ur5e_urdf)):
        back = roundtrip(model)
        assert type(back) is type(model)
        np.testing.assert_array_equal(batch_transform(back, q), batch_transform(model, q))
    # A continuous joint has no limits: they are saved as null, not as a non-JSON infinity.
    text = ur5e_urdf.read_text().replace('type="revolute"', 'type="continuous"', 1)
    cont = URDFChain.from_urdf(_write(tmp_path / "cont.urdf", text))
    assert cont.joint_types[0] == "continuous" and cont.limits[0] == (-math.inf, math.inf)
    spec_text = json.dumps(cont.to_spec(), allow_nan=False)
    assert roundtrip(cont).limits == cont.limits
    saved = _write(tmp_path / "saved.json", spec_text)
    np.testing.assert_array_equal(batch_transform(load_robot(str(saved)), q), batch_transform(cont, q))


def _write(path, text):
    path.write_text(text)
    return path


def test_load_robot_names_and_files(ur5e_urdf, tmp_path):
    r = load_robot("ur5e")
    assert isinstance(r, DHChain) and r.n_joints == 6 and r.dim == 3
    u = load_robot(str(ur5e_urdf))
    assert isinstance(u, URDFChain) and u.tip_link == "flange"
    part = load_robot(f"{ur5e_urdf}#link_3")
    assert part.n_joints == 3 and part.tip_link == "link_3"
    q = np.array([[0.1, -0.7, 1.2, 0.0, 0.0, 0.0]])
    ref = reference_transforms(ur5e_urdf, q, u.joint_names, "link_3", "base_link")
    np.testing.assert_allclose(batch_transform(part, q[:, :3]), ref, rtol=0, atol=1e-12)
    spec = _write(tmp_path / "poe.json", json.dumps(poe_from_dh(ur5e()).to_spec()))
    assert isinstance(load_robot(str(spec)), PoEChain)
    dh_toml = _write(tmp_path / "arm.toml", 'convention = "standard"\n[[joints]]\na = 0.3\nalpha = 0.0\n'
                                            'd = 0.1\ntheta = 0.0\ntype = "revolute"\n')
    assert isinstance(load_robot(str(dh_toml)), DHChain)
    # A turned measured frame, in the file's angle unit; a bad one names the file.
    turned = _write(tmp_path / "turned.toml", 'angle_unit = "deg"\ntool_rpy = [0.0, 0.0, 90.0]\n[[joints]]\na = 0.3\n'
                                              'alpha = 0.0\nd = 0.1\ntheta = 0.0\n')
    np.testing.assert_allclose(np.asarray(load_robot(str(turned)).tool_rpy), [0.0, 0.0, np.pi / 2], atol=1e-15)
    bad = _write(tmp_path / "bad.toml", turned.read_text().replace("[0.0, 0.0, 90.0]", "[0.0, 90.0]"))
    with pytest.raises(RobotSpecError, match="bad.toml: tool_rpy"):
        load_robot(str(bad))
    with pytest.raises(RobotSpecError, match="ur5e"):
        load_robot("no-such-robot")
    with pytest.raises(RobotSpecError, match="nolink"):
        load_robot(f"{ur5e_urdf}#nolink")
    with pytest.raises(RobotSpecError, match="ur5e.urdf"):
        load_robot(f"{ur5e_urdf}#nolink")
    with pytest.raises(RobotSpecError, match="'poe'.*joints"):
        from_spec({"kind": "poe"})
    with pytest.raises(RobotSpecError, match="unknown robot kind"):
        from_spec({"kind": "scara"})


# --- errors that name the file ----------------------------------------------------------------------

def _urdf(joints: str, links=("a", "b", "c")) -> str:
    return "<robot name='t'>" + "".join(f"<link name='{n}'/>" for n in links) + joints + "</robot>"


J_AB = "<joint name='j1' type='revolute'><parent link='a'/><child link='b'/><axis xyz='0 0 1'/>" \
       "<limit lower='-1' upper='1'/></joint>"


def test_urdf_errors_name_the_file(tmp_path):
    floating = _write(tmp_path / "floating.urdf", _urdf(
        J_AB + "<joint name='free' type='floating'><parent link='b'/><child link='c'/></joint>"))
    with pytest.raises(URDFChainError, match=r"floating\.urdf.*'free'.*floating"):
        URDFChain.from_urdf(floating, tip="c")
    assert URDFChain.from_urdf(floating, tip="b").n_joints == 1  # outside the chain it does not matter
    planar = _write(tmp_path / "planar.urdf", _urdf(
        J_AB + "<joint name='p' type='planar'><parent link='b'/><child link='c'/></joint>"))
    with pytest.raises(URDFChainError, match=r"planar\.urdf.*'p'"):
        URDFChain.from_urdf(planar, tip="c")
    with pytest.raises(URDFChainError, match=r"floating\.urdf.*no link named 'zz'"):
        URDFChain.from_urdf(floating, tip="zz")
    with pytest.raises(URDFChainError, match="not below"):
        URDFChain.from_urdf(floating, tip="a", base_link="b")
    with pytest.raises(URDFChainError, match=r"missing\.urdf"):
        URDFChain.from_urdf(tmp_path / "missing.urdf")
    broken = _write(tmp_path / "broken.urdf", "<robot name='t'><link name='a'>")
    with pytest.raises(URDFChainError, match=r"broken\.urdf"):
        URDFChain.from_urdf(broken)
    two_arms = _write(tmp_path / "two.urdf", _urdf(
        J_AB + J_AB.replace("j1", "j2").replace("'b'", "'c'")))
    with pytest.raises(URDFChainError, match="tip="):
        URDFChain.from_urdf(two_arms)
    no_limit = _write(tmp_path / "slide.urdf", _urdf(
        "<joint name='s' type='prismatic'><parent link='a'/><child link='b'/><axis xyz='1 0 0'/></joint>",
        links=("a", "b")))
    with pytest.raises(URDFChainError, match=r"slide\.urdf.*'s'.*limit"):
        URDFChain.from_urdf(no_limit, tip="b")


# --- the simulated arm ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def arm():
    return ElastoGeometricArm(seed=0)


@pytest.fixture(scope="module")
def q_test(arm):
    return arm.sample(2000, seed=1)


def test_simulated_error_parameters_in_range(arm):
    e, deg = arm.errors, np.pi / 180
    for k in ("a", "d"):
        assert np.all((np.abs(e[k]) >= 1e-4) & (np.abs(e[k]) <= 1e-3)), k
    for k in ("alpha", "theta", "offset"):
        assert np.all((np.abs(e[k]) >= 0.01 * deg) & (np.abs(e[k]) <= 0.1 * deg)), k
    assert np.all((e["gear1"] >= 0.005 * deg) & (e["gear1"] <= 0.02 * deg))
    assert np.all(arm.compliance > 0)


def test_simulated_error_magnitudes(arm, q_test):
    nominal = np.asarray(jax.vmap(ur5e().fk)(jnp.asarray(q_test)))
    y = arm(q_test)
    dev = np.linalg.norm(y - nominal, axis=1)
    assert 1e-3 < dev.mean() < 5e-3  # a few millimetres, as a real uncalibrated arm
    # Compliance alone: 0.5 mm at the stretched-out pose, sub-millimetre everywhere.
    sag = np.linalg.norm(y - arm.without("compliance")(q_test), axis=1)
    assert sag.max() < 1e-3 and sag.mean() > 5e-5
    q0 = np.zeros((1, 6))
    np.testing.assert_allclose(np.linalg.norm(arm(q0) - arm.without("compliance")(q0)), 0.5e-3, rtol=1e-3)
    # Gear errors: sub-millimetre but far above the noise floor.
    gear = np.linalg.norm(y - arm.without("gear")(q_test), axis=1)
    assert 2e-5 < gear.mean() < 5e-4
    # Without compliance and gear errors the arm is a DH chain.
    rigid = arm.without("gear", "compliance")
    np.testing.assert_allclose(rigid(q_test), np.asarray(jax.vmap(arm.true_chain.fk)(jnp.asarray(q_test))),
                               rtol=0, atol=1e-12)
    # Every source off: the nominal arm.
    np.testing.assert_allclose(arm.without("geometry", "offsets", "gear", "compliance")(q_test), nominal,
                               rtol=0, atol=1e-12)


def test_simulated_poses_and_determinism(arm, q_test):
    T = arm(q_test[:50], poses=True)
    assert T.shape == (50, 4, 4)
    np.testing.assert_allclose(T[:, :3, 3], arm(q_test[:50]), atol=0)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_array_equal(ElastoGeometricArm(seed=0)(q_test[:50]), arm(q_test[:50]))
    assert not np.allclose(ElastoGeometricArm(seed=1)(q_test[:50]), arm(q_test[:50]), atol=1e-5)
    with pytest.raises(ValueError, match="shape"):
        arm(np.zeros((3, 5)))
    # A nominal model with a turned measured frame: the same points, the frames turned by it.
    rpy = np.array([0.2, -0.4, 1.0])
    turned = dataclasses.replace(arm, nominal=dataclasses.replace(arm.nominal, tool_rpy=jnp.asarray(rpy)))
    Tt = turned(q_test[:50], poses=True)
    from diffeocal.core.so3 import np_rpy_matrix

    np.testing.assert_array_equal(Tt[:, :3, 3], T[:, :3, 3])
    np.testing.assert_allclose(Tt[:, :3, :3], R @ np_rpy_matrix(rpy), atol=1e-14)


def test_sampler_and_noise(arm, q_test):
    assert q_test.shape == (2000, 6)
    assert np.all(q_test >= np.array(UR5E_LOWER)) and np.all(q_test <= np.array(UR5E_UPPER))
    np.testing.assert_array_equal(arm.sample(5, seed=1), q_test[:5])
    cont = sample_configurations(1000, [-np.inf, 0.0], [np.inf, 0.35], seed=2)
    assert np.all(np.abs(cont[:, 0]) <= np.pi) and np.all((cont[:, 1] >= 0) & (cont[:, 1] <= 0.35))
    y = np.zeros((20000, 3))
    noisy = measurement_noise(y, seed=3)
    assert abs(noisy.std() - 20e-6) < 1e-6 and abs(noisy.mean()) < 1e-6
    np.testing.assert_array_equal(measurement_noise(y, seed=3), noisy)
    T = measurement_noise(arm(q_test[:10], poses=True), sigma=1e-5, sigma_rot=1e-4, seed=4)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)


def test_spatial_benchmark():
    b50, b100 = spatial_benchmark(50, n_test=300), spatial_benchmark(100, n_test=300)
    assert b50.x_train.shape == (50, 6) and b50.y_train.shape == (50, 3) and b50.x_test.shape == (300, 6)
    np.testing.assert_array_equal(b50.x_test, b100.x_test)  # one test set for a learning curve
    np.testing.assert_array_equal(b50.x_train, b100.x_train[:50])  # nested training sets
    real = ElastoGeometricArm(seed=0)
    np.testing.assert_array_equal(b50.y_test, real(b50.x_test))  # test positions exact
    resid = b50.y_train - real(b50.x_train)
    assert 5e-6 < resid.std() < 4e-5
    assert np.all(spatial_benchmark(50, n_test=300, noise=0.0).y_train == real(b50.x_train))
    assert not np.array_equal(spatial_benchmark(50, n_test=300, seed=1).x_test, b50.x_test)


def test_frame_changes_and_rotation_errors_against_matrices(rng):
    """core.so3.np_apply_frame and np_rotation_errors_deg (SciPy's Rotation) against plain matrix algebra."""
    from scipy.spatial.transform import Rotation

    from diffeocal.core.so3 import np_apply_frame, np_rotation_errors_deg, np_transform_to_pose

    S = np.eye(4)
    S[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix()
    S[:3, 3] = (0.5, -1.0, 2.0)
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 1, (5, 3))).as_matrix()
    T[:, :3, 3] = rng.normal(0, 1, (5, 3))
    moved = np_apply_frame(S, np_transform_to_pose(T))
    want = np_transform_to_pose(S @ T)
    np.testing.assert_allclose(moved[:, :3], want[:, :3], atol=1e-12)
    assert np_rotation_errors_deg(moved[:, 3:], want[:, 3:]).max() < 1e-9
    back = np_apply_frame(np.linalg.inv(S), moved)
    np.testing.assert_allclose(back[:, :3], T[:, :3, 3], atol=1e-12)
    # a known angle, tiny angles accurately, and q = -q
    q0 = np.array([[1.0, 0.0, 0.0, 0.0]])
    q1 = Rotation.from_rotvec([[0.0, 0.0, np.radians(30.0)]]).as_quat(scalar_first=True)
    assert np_rotation_errors_deg(q1, q0)[0] == pytest.approx(30.0, abs=1e-12)
    tiny = Rotation.from_rotvec([[1e-9, 0.0, 0.0]]).as_quat(scalar_first=True)
    assert np_rotation_errors_deg(tiny, q0)[0] == pytest.approx(np.degrees(1e-9), rel=1e-6)
    assert np_rotation_errors_deg(-q1, q1)[0] < 1e-12


def test_solve_targets_reaches_what_the_model_reaches_and_wraps_angles(rng):
    """calibrators.ik.solve_targets (the ik command's solver) on a UR5e parametric model: targets the model
    reaches are reached, within the joint limits, with revolute angles within half a turn of the range's middle."""
    from diffeocal.calibrators import ParametricCalibrator
    from diffeocal.calibrators.ik import joint_limits, solve_targets
    from diffeocal.robots import load_robot

    robot = load_robot("ur5e")
    q = rng.uniform(-np.pi, np.pi, (30, 6))
    y = np.asarray(jax.vmap(robot.fk)(q)) + np.array([0.001, 0.0, -0.002])
    cal = ParametricCalibrator(robot, ["base"]).fit(q, y)
    qt = rng.uniform(-np.pi, np.pi, (12, 6))
    sol = solve_targets(cal, cal.predict(qt), tol=1e-8)
    assert sol.reached.all() and sol.inside.all() and sol.error.max() <= 1e-8
    lo, hi = joint_limits(robot)
    bounded = np.isfinite(lo) & np.isfinite(hi)
    mid = np.where(bounded, 0.5 * (np.where(bounded, lo, 0) + np.where(bounded, hi, 0)), 0.0)  # 0 without limits
    assert np.all(np.abs(sol.q - mid) <= np.pi + 1e-9)
    with pytest.raises(ValueError, match="elbow"):
        solve_targets(cal, cal.predict(qt), elbow=2)
