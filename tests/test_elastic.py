"""The elastic stage (issue 19): gravity torques from the nominal mass model, joint compliances identified with
the geometry (or, without masses, their lumped products with the mass moments), the model file and the
command line."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from typer.testing import CliRunner

from diffeocal.calibrators import ParametricCalibrator, ParametricThenDiffeoLinear, load_model
from diffeocal.calibrators.parametric import elastic_stage
from diffeocal.cli import app
from diffeocal.io.data import write_csv, write_measurements
from diffeocal.robots import DHChain, PlanarChain, PoEChain, URDFChain, from_spec, load_robot, load_urdf, ur5e
from diffeocal.robots.gravity import (ElasticChain, elastic, gravity_moments, gravity_torques, lateral_tilts,
                                      lumped_deflection, lumped_labels, lumped_pairs, potential_energy)
from diffeocal.robots.spec import RobotSpecError

ROOT = Path(__file__).resolve().parents[1]
TORSO_ARM = ROOT / "benchmarks" / "robots" / "torso_arm7.urdf"
TILTED = np.array([1.2, -2.0, -9.5])  # a base mounted off level
PAYLOAD = np.array([1.5, 0.01, -0.02, 0.06])


N = 4  # the UR5e's first four rows: small enough to compile in seconds


def _dh(modified=False, prismatic=False, masses=True):
    r = ur5e()
    rng = np.random.default_rng(4)
    rev = (True, True, not prismatic, True)
    return DHChain(a=r.a[:N], alpha=r.alpha[:N], d=r.d[:N], theta=r.theta[:N] + 0.1, revolute=rev, modified=modified,
                   tool=[0.01, 0.05, 0.1], masses=[3.7, 8.0, 2.8, 1.4] if masses else None,
                   coms=0.05 * rng.standard_normal((N, 3)) if masses else None)


def _potential_by_subchains(robot, q, g, payload):
    """``V(q) = -sum m_k g . c_k(q)`` with each centre of mass placed by the chain's own forward kinematics (a
    chain cut after joint ``k`` whose measured point is ``s_k``): independent of ``robots.gravity``'s frames."""
    n = robot.n_joints
    V = 0.0
    for k in range(n):
        if isinstance(robot, DHChain):
            sub = DHChain(a=robot.a[:k + 1], alpha=robot.alpha[:k + 1], d=robot.d[:k + 1], theta=robot.theta[:k + 1],
                          revolute=robot.revolute[:k + 1], modified=robot.modified, tool=robot.coms[k])
        elif isinstance(robot, URDFChain):
            sub = URDFChain(origin_xyz=robot.origin_xyz[:k + 1], origin_rpy=robot.origin_rpy[:k + 1],
                            axes=robot.axes[:k + 1], joint_types=robot.joint_types[:k + 1], tool=robot.coms[k],
                            offsets=robot.offsets[:k + 1], limits=robot.limits[:k + 1])
        else:
            sub = PoEChain(screws=robot.screws[:k + 1], revolute=robot.revolute[:k + 1], tool=robot.coms[k])
        V = V - robot.masses[k] * (g @ sub.fk(q[:k + 1]))
    if payload is not None:  # the flange frame: the chain without its tool point and base
        if isinstance(robot, DHChain):
            flange = DHChain(a=robot.a, alpha=robot.alpha, d=robot.d, theta=robot.theta, revolute=robot.revolute,
                             modified=robot.modified, tool=payload[1:])
        elif isinstance(robot, URDFChain):
            flange = URDFChain(origin_xyz=robot.origin_xyz, origin_rpy=robot.origin_rpy, axes=robot.axes,
                               joint_types=robot.joint_types, tip_xyz=robot.tip_xyz, tip_rpy=robot.tip_rpy,
                               tool=payload[1:], offsets=robot.offsets, limits=robot.limits)
        else:
            flange = PoEChain(screws=robot.screws, revolute=robot.revolute, home=robot.home, tool=payload[1:])
        V = V - payload[0] * (g @ flange.fk(q))
    return V


def _check_against_potential(robot, seed=0, k=3, own=False):
    q = jnp.asarray(np.random.default_rng(seed).uniform(-2.5, 2.5, (k, robot.n_joints)))
    for g, pl in ((np.array([0.0, 0.0, -9.81]), None), (TILTED, PAYLOAD)):
        g = jnp.asarray(g)
        tau = np.asarray(jax.jit(jax.vmap(lambda x: gravity_torques(robot, x, g, pl)))(q))
        ref = -np.asarray(jax.jit(jax.vmap(jax.grad(lambda x: _potential_by_subchains(robot, x, g, pl))))(q))
        np.testing.assert_allclose(tau, ref, rtol=1e-10, atol=1e-10)
        if own:
            mine = -np.asarray(jax.jit(jax.vmap(jax.grad(lambda x: potential_energy(robot, x, g, pl))))(q))
            np.testing.assert_allclose(tau, mine, rtol=1e-10, atol=1e-10)
    return tau


@pytest.mark.parametrize("modified,prismatic", [(False, False), (True, False), (False, True)])
def test_dh_torques_are_minus_the_potential_gradient(modified, prismatic):
    tau = _check_against_potential(_dh(modified, prismatic), own=not (modified or prismatic))
    assert np.abs(tau).max() > 1.0  # not trivially zero


def test_urdf_torques_are_minus_the_potential_gradient():
    robot = load_urdf(TORSO_ARM, tip="upper_1", tool=[0.0, 0.03, -0.02])  # 4 joints, the other arm and the head
    _check_against_potential(robot)
    # Prismatic joints and offsets too (the TIAGo's torso lifts).
    shifted = URDFChain(origin_xyz=robot.origin_xyz, origin_rpy=robot.origin_rpy + 0.05, axes=robot.axes,
                        joint_types=("prismatic",) + robot.joint_types[1:], tip_xyz=robot.tip_xyz,
                        offsets=np.linspace(-0.1, 0.1, robot.n_joints), limits=((0.0, 0.3),) + robot.limits[1:],
                        masses=robot.masses, coms=robot.coms)
    _check_against_potential(shifted, seed=1)


def test_poe_torques_are_minus_the_potential_gradient():
    from diffeocal.robots import poe_from_dh

    r = _dh()
    p = poe_from_dh(DHChain(a=r.a, alpha=r.alpha, d=r.d, theta=r.theta, revolute=r.revolute, tool=r.tool))
    p = PoEChain(screws=p.screws, revolute=p.revolute, home=p.home, tool=p.tool,
                 masses=np.asarray(r.masses), coms=np.random.default_rng(1).uniform(-0.5, 0.5, (N, 3)))
    _check_against_potential(p)


def _potential_with_tilts(robot, q, tilts, g):
    """``V`` with each centre of mass placed by the chain's own ``transform`` of the chain cut after its body,
    tilted by ``tilts`` (independent of ``robots.gravity``'s frames and moments)."""
    V = 0.0
    for k in range(robot.n_joints):
        if isinstance(robot, DHChain):
            sub = DHChain(a=robot.a[:k + 1], alpha=robot.alpha[:k + 1], d=robot.d[:k + 1], theta=robot.theta[:k + 1],
                          revolute=robot.revolute[:k + 1], modified=robot.modified, tool=robot.coms[k])
        else:
            sub = URDFChain(origin_xyz=robot.origin_xyz[:k + 1], origin_rpy=robot.origin_rpy[:k + 1],
                            axes=robot.axes[:k + 1], joint_types=robot.joint_types[:k + 1], tool=robot.coms[k],
                            offsets=robot.offsets[:k + 1], limits=robot.limits[:k + 1])
        V = V - robot.masses[k] * (g @ sub.transform(q[:k + 1], tilts[:k + 1])[:3, 3])
    return V


@pytest.mark.parametrize("kind", ["dh", "modified", "urdf"])
def test_bending_tilts_each_joint_down_its_lateral_gravity_moment(kind):
    """With unit lateral compliance, joint ``i``'s tilt ``t_i`` (inserted by ``transform(q, tilts)``) rotates
    what it carries about the direction in which the potential falls fastest across the joint's axis, and
    ``|t_i|`` is that slope: ``d V / d theta = -|t_i|`` for the tilt ``theta t_i / |t_i|``, while a tilt along
    the axis itself is the joint's own motion (``-tau_i``)."""
    robot = {"dh": _dh(), "modified": _dh(modified=True),
             "urdf": load_urdf(TORSO_ARM, tip="upper_1", tool=[0.0, 0.03, -0.02])}[kind]
    n = robot.n_joints
    q = jnp.asarray(np.random.default_rng(3).uniform(-2.5, 2.5, n))
    g = jnp.asarray(TILTED)
    t = np.asarray(lateral_tilts(robot, q, jnp.ones(n), g))
    M = np.asarray(gravity_moments(robot, q, g))
    tau = np.asarray(gravity_torques(robot, q, g))
    zero = jnp.zeros((n, 3))
    for i in range(n):
        u = t[i] / np.linalg.norm(t[i])
        slope = jax.grad(lambda th: _potential_with_tilts(robot, q, zero.at[i].set(th * u), g))(0.0)
        assert float(slope) == pytest.approx(-np.linalg.norm(t[i]), rel=1e-9, abs=1e-9)
        assert np.linalg.norm(t[i]) == pytest.approx(np.sqrt(M[i] @ M[i] - tau[i] ** 2), rel=1e-9)
    assert np.abs(t).max() > 1.0  # not trivially zero


def test_urdf_inertials_fold_fixed_links_and_branches():
    robot = load_urdf(TORSO_ARM, tip="flange")
    # chest 14 kg + left arm 9 kg + head 4 kg hang on the torso pitch joint; every link's mass is counted once.
    assert robot.masses[1] == pytest.approx(27.0)
    assert robot.masses.sum() == pytest.approx(4 + 14 + 9 + 4 + 2.5 + 2 + 2.2 + 1.5 + 1.3 + 0.6 + 0.8)
    # The chest body's centre of mass, in the frame after torso_pitch: (14 (0,0,.22) + 9 (0,.30,.05) + 4 (0,0,.58)) / 27.
    np.testing.assert_allclose(robot.coms[1], np.array([0.0, 9 * 0.30, 14 * 0.22 + 9 * 0.05 + 4 * 0.58]) / 27,
                               atol=1e-12)
    spec = robot.to_spec()
    assert spec["joints"][1]["mass"] == pytest.approx(27.0)
    again = from_spec(json.loads(json.dumps(spec)))
    np.testing.assert_array_equal(np.asarray(again.coms), np.asarray(robot.coms))


def test_dh_file_masses_and_their_errors(tmp_path):
    rows = "".join(f"[[joints]]\na = {a}\nalpha = {al}\nd = {d}\ntheta = 0.0\nmass = {m}\ncom = [0.0, 0.0, 0.01]\n"
                   for a, al, d, m in ((0.0, 1.5708, 0.16, 3.7), (-0.42, 0.0, 0.0, 8.0), (-0.39, 0.0, 0.0, 2.8)))
    path = tmp_path / "arm.toml"
    path.write_text(rows)
    robot = load_robot(str(path))
    np.testing.assert_allclose(robot.masses, [3.7, 8.0, 2.8])
    assert from_spec(robot.to_spec()).masses is not None
    assert "mass" not in ur5e().to_spec()["joints"][0]  # specs without masses unchanged
    path.write_text(rows.replace("mass = 8.0", "mass = -8.0"))
    with pytest.raises(RobotSpecError, match="mass"):
        load_robot(str(path))
    path.write_text(rows.replace("com = [0.0, 0.0, 0.01]", "com = [0.0, 0.01]", 1))
    with pytest.raises(RobotSpecError, match="com"):
        load_robot(str(path))


def test_lumped_deflection_is_the_compliance_times_the_mass_moments():
    r = _dh()
    C = np.arange(1, N + 1) * 1e-4
    coef = []
    for i, k in lumped_pairs(N):
        m, s = float(r.masses[k]), np.asarray(r.coms[k])
        coef += list(C[i] * np.array([m, *(m * s)]))
    q = jnp.asarray(np.random.default_rng(0).uniform(-2, 2, N))
    np.testing.assert_allclose(lumped_deflection(r, q, jnp.asarray(coef), TILTED),
                               C * gravity_torques(r, q, TILTED), rtol=1e-12, atol=1e-15)
    assert len(lumped_labels(N)) == 4 * N * (N + 1) // 2


def _elastic_arm(bend=None, scale=1.0):
    """A 4-joint arm with masses, DH errors and compliances (``scale`` times ``C``) under a tilted gravity and a
    payload (and lateral compliances ``bend``), measured in a turned frame, noise-free: ``(nominal, rng, measure,
    C)``, ``measure(q) -> (N, 3)``."""
    r = _dh()
    rng = np.random.default_rng(7)
    true = DHChain(a=r.a + 1e-3 * rng.standard_normal(N), alpha=r.alpha + 1e-3 * rng.standard_normal(N),
                   d=r.d + 1e-3 * rng.standard_normal(N), theta=r.theta + 1e-3 * rng.standard_normal(N),
                   revolute=r.revolute, tool=r.tool + 1e-3, masses=r.masses, coms=r.coms)
    C = scale * np.array([2e-4, 2e-4, 3e-4, 8e-4])
    truth = elastic(true, payload=PAYLOAD, gravity=TILTED, coef=C, bend=bend)
    S = np.eye(4)
    S[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    S[:3, 3] = [0.5, -0.2, 0.1]

    def measure(q):
        return np.asarray(jax.vmap(truth.fk)(jnp.asarray(q))) @ S[:3, :3].T + S[:3, 3]

    return r, rng, measure, C


@pytest.fixture(scope="module")
def elastic_data():
    """The arm of ``_elastic_arm`` at 50 postures within +-2.5 rad of every joint, noise-free."""
    r, rng, measure, C = _elastic_arm()
    q = rng.uniform(-2.5, 2.5, (50, N))
    return r, q, measure(q), C


def test_compliances_recovered_noise_free(elastic_data):
    r, q, y, C = elastic_data
    est = ParametricCalibrator(r, ["default", "compliance"], gravity=TILTED, payload=PAYLOAD).fit(q, y)
    assert isinstance(est.robot_, ElasticChain)
    err = np.linalg.norm(est.predict(q) - y, axis=1)
    rigid = dataclasses.replace(est.robot_, coef=jnp.zeros(N))  # the same geometry without the sag
    sag = np.linalg.norm(np.asarray(jax.vmap(rigid.fk)(jnp.asarray(q))) - y, axis=1)
    assert err.max() < 1e-9 and sag.mean() > 1e-4
    got = np.array([est.params_[f"compliance[{i}]"] for i in range(N)])
    np.testing.assert_allclose(got, C, rtol=1e-6)
    rep = est.report_["elastic"]
    assert rep["mode"] == "masses" and rep["non_estimable"] == [] and len(rep["estimable"]) == N
    # Gravity along the first axis: that joint's compliance sees no torque, and the report says so.
    up = ParametricCalibrator(r, ["default", "compliance"]).fit(q, y)
    assert "compliance[0]" in up.report_["elastic"]["non_estimable"]


BEND = np.array([1e-4, 3e-4, 2e-4, 5e-4])  # rad/(N m): a few millimetres of bending at reach


@pytest.mark.slow  # an identification study (about a minute on the 2-core VM)
def test_lateral_compliances_recovered_noise_free(tmp_path):
    r, rng, measure, C = _elastic_arm(bend=BEND)
    q = rng.uniform(-2.5, 2.5, (60, N))
    y = measure(q)
    both = ParametricCalibrator(r, ["default", "compliance", "lateral"], gravity=TILTED, payload=PAYLOAD).fit(q, y)
    assert isinstance(both.robot_, ElasticChain) and both.robot_.lateral
    assert np.linalg.norm(both.predict(q) - y, axis=1).max() < 1e-9
    np.testing.assert_allclose([both.params_[f"compliance[{i}]"] for i in range(N)], C, rtol=1e-6)
    np.testing.assert_allclose([both.params_[f"lateral[{i}]"] for i in range(N)], BEND, rtol=1e-6)
    assert both.report_["elastic"]["non_estimable"] == [] and both.report_["elastic"]["rank"] == 2 * N
    joint_only = ParametricCalibrator(r, ["default", "compliance"], gravity=TILTED, payload=PAYLOAD).fit(q, y)
    assert np.linalg.norm(joint_only.predict(q) - y, axis=1).mean() > 1e-5  # bending is not joint compliance
    both.save(tmp_path / "b.dcal")
    back = load_model(tmp_path / "b.dcal")
    np.testing.assert_allclose(back.predict(q[:5]), both.predict(q[:5]), atol=1e-13)
    spec = back.robot_.to_spec()
    np.testing.assert_allclose(spec["bend"], BEND, rtol=1e-6)
    np.testing.assert_allclose(from_spec(spec).fk(jnp.asarray(q[0])), back.robot_.fk(jnp.asarray(q[0])))
    assert "bend" not in joint_only.robot_.to_spec()  # specs without bending stay as they were


# (b, d, c) per joint: B = [[b + d, c], [c, b - d]] across each axis, up to 3:1 stiffer one way
BEND_2X2 = np.array([[1e-4, 5e-5, 2e-5], [3e-4, -1e-4, 4e-5], [2e-4, 8e-5, -3e-5], [5e-4, 2e-4, 1e-4]])


def test_anisotropic_tilts_contain_the_isotropic_ones_and_are_linear_in_the_2x2():
    robot = _dh()
    q = jnp.asarray(np.random.default_rng(4).uniform(-2.5, 2.5, N))
    g = jnp.asarray(TILTED)
    iso = np.asarray(lateral_tilts(robot, q, jnp.asarray(BEND[:N]), g))
    as_2x2 = np.stack([BEND[:N], np.zeros(N), np.zeros(N)], axis=1)
    np.testing.assert_allclose(np.asarray(lateral_tilts(robot, q, jnp.asarray(as_2x2), g)), iso, rtol=1e-12, atol=1e-17)
    t = lambda b: np.asarray(lateral_tilts(robot, q, jnp.asarray(b), g))  # noqa: E731
    np.testing.assert_allclose(t(BEND_2X2) + t(2 * BEND_2X2), t(3 * BEND_2X2), rtol=1e-12, atol=1e-18)
    # each tilt is across its joint's axis (a tilt along it would be the joint's own motion)
    from diffeocal.robots.gravity import chain_frames

    axes = np.asarray(chain_frames(robot, q)[0])
    tilted = np.asarray(robot.transform(q, jnp.asarray(t(BEND_2X2))))
    assert np.abs(tilted - np.asarray(robot.transform(q))).max() > 1e-8
    # the local tilt rotates about a direction orthogonal to the local axis: compare in the base frame
    from diffeocal.robots.gravity import _frames

    R = np.stack(_frames(robot, q)[6])
    base_tilts = np.einsum("iab,ib->ia", R, t(BEND_2X2))
    np.testing.assert_allclose(np.sum(base_tilts * axes, axis=1), 0.0, atol=1e-15)


@pytest.mark.slow  # an identification study (about a minute on the 2-core VM)
def test_anisotropic_bending_recovered_noise_free():
    """Bending stiffer one way than the other across each axis: the isotropic model leaves its part unexplained,
    the 2x2 (``lateral`` with ``anisotropic``) fits it to rounding and recovers it."""
    r, rng, measure, C = _elastic_arm(bend=BEND_2X2)
    q = rng.uniform(-2.5, 2.5, (80, N))
    y = measure(q)
    opts = dict(gravity=TILTED, payload=PAYLOAD)
    full = ParametricCalibrator(r, ["default", "compliance", "lateral", "anisotropic"], **opts).fit(q, y)
    assert full.robot_.anisotropic and np.asarray(full.robot_.bend).shape == (N, 3)
    assert np.linalg.norm(full.predict(q) - y, axis=1).max() < 1e-9
    rep = full.report_["elastic"]
    for i in range(N):
        for k, true in zip(("lateral", "lateral_d", "lateral_c"), BEND_2X2[i]):
            if f"{k}[{i}]" in rep["estimable"]:
                assert full.params_[f"{k}[{i}]"] == pytest.approx(true, rel=1e-5), (k, i)
    np.testing.assert_allclose([full.params_[f"compliance[{i}]"] for i in range(N)], C, rtol=1e-5)
    assert len(rep["estimable"]) >= 2 * N
    iso = ParametricCalibrator(r, ["default", "compliance", "lateral"], **opts).fit(q, y)
    assert np.linalg.norm(iso.predict(q) - y, axis=1).mean() > 1e-6  # the anisotropy is not isotropic bending
    back = from_spec(json.loads(json.dumps(full.robot_.to_spec())))
    np.testing.assert_allclose(np.asarray(back.bend), np.asarray(full.robot_.bend), rtol=1e-15)
    np.testing.assert_allclose(back.fk(jnp.asarray(q[0])), full.robot_.fk(jnp.asarray(q[0])), atol=1e-15)


def test_deflection_solves_the_fixed_point_and_old_specs_keep_one_step():
    """``q_a = q + C tau(q_a)``: three fixed-point steps leave a residual below 1e-4 of the deflection (one, the
    first-order model of the specs saved before, leaves about the relative sag); a spec without ``steps`` is one
    step."""
    r = _dh()
    stiff = elastic(r, payload=PAYLOAD, gravity=TILTED, coef=np.full(N, 3e-4))  # a few mrad of sag
    q = jnp.asarray(np.random.default_rng(5).uniform(-2.0, 2.0, N))
    res = {}
    for steps in (1, 3):
        e = dataclasses.replace(stiff, steps=steps)
        d = np.asarray(e.deflection(q))
        res[steps] = np.linalg.norm(d - np.asarray(e._spring(q + d))) / np.linalg.norm(d)
    assert stiff.steps == 3 and res[3] < 1e-4 and res[1] > 10 * res[3], res
    spec = stiff.to_spec()
    assert spec["steps"] == 3 and from_spec(spec).steps == 3
    spec.pop("steps")
    assert from_spec(spec).steps == 1


def test_lumped_mode_without_masses(elastic_data):
    r, q, y, C = elastic_data
    bare = _dh(masses=False)
    with pytest.raises(ValueError, match="mass"):
        ParametricCalibrator(bare, ["default", "compliance"], elastic_mode="masses")
    est = ParametricCalibrator(bare, ["default", "compliance"], gravity=TILTED).fit(q, y)
    rep = est.report_["elastic"]
    assert rep["mode"] == "lumped"
    assert len(rep["estimable"]) + len(rep["non_estimable"]) == 40
    # The products are identifiable in combinations (the mass moments of consecutive bodies overlap): some
    # columns are dead (the first joint's axis almost along gravity), the rest have a rank well below 40.
    assert rep["non_estimable"] and 5 <= rep["rank"] < 40
    # The payload lumps into the last body: noise-free data are fitted exactly, without any mass model.
    assert np.linalg.norm(est.predict(q) - y, axis=1).max() < 1e-8
    assert elastic_stage(bare)["mode"] == "lumped"


def test_elastic_stage_for_auto(elastic_data):
    r = elastic_data[0]
    st = elastic_stage(r)
    assert st["mode"] == "masses" and st["params"][-1] == "compliance" and st["n_params"] == N
    assert elastic_stage(PlanarChain([1.0, 0.5])) is None
    assert elastic_stage(_dh(masses=False), n_measurements=20) is None  # 60 equations for 40 + 25 parameters
    assert elastic_stage(_dh(masses=False), n_measurements=30)["n_params"] == 40
    ParametricCalibrator(r, st["params"])  # what auto will build


def test_clear_errors():
    with pytest.raises(ValueError, match="compliance"):
        ParametricCalibrator(PlanarChain([1.0, 0.5]), ["lengths", "compliance"])
    with pytest.raises(ValueError, match="compliance"):
        ParametricCalibrator(_dh(), gravity=TILTED)
    with pytest.raises(ValueError, match="gravity"):
        ParametricCalibrator(_dh(), ["default", "compliance"], gravity=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="payload"):
        ParametricCalibrator(_dh(), ["default", "compliance"], payload=[-1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="lateral .* needs a DH or URDF chain with a mass model"):
        ParametricCalibrator(_dh(masses=False), ["default", "lateral"])
    with pytest.raises(ValueError, match=r"4 finite lateral compliances \(or 4 x 3, anisotropic\) expected"):
        elastic(_dh(), bend=[1.0, 2.0])


def test_model_file_round_trip(elastic_data, tmp_path):
    r, q, y, C = elastic_data
    est = ParametricCalibrator(r, ["default", "compliance"], gravity=TILTED, payload=PAYLOAD).fit(q, y)
    est.save(tmp_path / "p.dcal")
    back = load_model(tmp_path / "p.dcal")
    np.testing.assert_allclose(back.predict(q[:5]), est.predict(q[:5]), atol=1e-13)
    assert back.params_ == est.params_ and back.get_config()["payload"] == list(PAYLOAD)
    spec = back.robot_.to_spec()
    assert spec["kind"] == "elastic"
    np.testing.assert_allclose(from_spec(spec).fk(jnp.asarray(q[0])), back.robot_.fk(jnp.asarray(q[0])))


def test_a_model_file_saved_before_the_fixed_point_keeps_its_one_step(elastic_data, tmp_path):
    """A config without ``deflection_steps`` (files before it) restores the one-step model it was fitted as, so its
    predictions do not move on load; a new file keeps its three."""
    r, q, y, C = elastic_data
    est = ParametricCalibrator(r, ["default", "compliance", "lateral"], gravity=TILTED, payload=PAYLOAD,
                               deflection_steps=1).fit(q, y)
    est.save(tmp_path / "new.dcal")
    with np.load(tmp_path / "new.dcal", allow_pickle=False) as z:
        entries = {k: z[k] for k in z.files}
    meta = json.loads(entries["meta.json"].tobytes())
    assert meta["config"].pop("deflection_steps") == 1
    entries["meta.json"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with open(tmp_path / "old.dcal", "wb") as f:
        np.savez(f, **entries)
    old = load_model(tmp_path / "old.dcal")
    assert old.robot_.steps == 1
    np.testing.assert_array_equal(old.predict(q[:5]), est.predict(q[:5]))
    three = ParametricCalibrator(r, ["default", "compliance"], gravity=TILTED, payload=PAYLOAD).fit(q, y)
    three.save(tmp_path / "three.dcal")
    assert load_model(tmp_path / "three.dcal").robot_.steps == 3 == three.robot_.steps
    with pytest.raises(ValueError, match="'anisotropic' .* needs 'lateral' too"):
        ParametricCalibrator(r, ["default", "compliance", "anisotropic"], gravity=TILTED, payload=PAYLOAD)


@pytest.mark.slow
def test_hybrid_model_file_round_trip(elastic_data, tmp_path):
    r, q, y, C = elastic_data
    hy = ParametricThenDiffeoLinear(r, ["default", "compliance"], parametric={"gravity": TILTED, "payload": PAYLOAD},
                                    auto=False, sigma=1e-4).fit(q, y)
    assert isinstance(hy.second_.robot, ElasticChain)  # the kernel stage sits on the elastic model
    hy.save(tmp_path / "h.dcal")
    back = load_model(tmp_path / "h.dcal")
    np.testing.assert_allclose(back.predict(q[:5]), hy.predict(q[:5]), atol=1e-12)


def _cli_files(tmp_path, elastic_data):
    r, q, y, C = elastic_data
    spec = {**r.to_spec(), "kind": "dh"}
    spec.pop("base")
    lines = [f"convention = \"{spec['convention']}\"", f"tool = {spec['tool']}"]
    for j in spec["joints"]:
        lines += ["[[joints]]"] + [f"{k} = {json.dumps(v)}" for k, v in j.items()]
    (tmp_path / "arm.toml").write_text("\n".join(lines) + "\n")
    write_measurements(tmp_path / "train.csv", q[:40], y[:40])
    write_measurements(tmp_path / "test.csv", q[40:], y[40:])


def _cli_run(tmp_path, elastic_data, method, extra=(), params="default,compliance"):
    y = elastic_data[2]
    _cli_files(tmp_path, elastic_data)
    runner = CliRunner()
    out = tmp_path / "m.dcal"
    res = runner.invoke(app, ["calibrate", "--robot", str(tmp_path / "arm.toml"), "--data", str(tmp_path / "train.csv"),
                              "--out", str(out), "--method", method, "--params", params,
                              "--gravity", ",".join(map(str, TILTED)), "--payload", ",".join(map(str, PAYLOAD)),
                              *extra])
    assert res.exit_code == 0, res.output
    model = load_model(out)
    stage = getattr(model, "parametric_", model)
    assert model.method == method and isinstance(stage.robot_, ElasticChain)
    res = runner.invoke(app, ["evaluate", "--model", str(out), "--data", str(tmp_path / "test.csv"),
                              "--json", str(tmp_path / "e.json")])
    assert res.exit_code == 0, res.output
    ev = json.loads((tmp_path / "e.json").read_text())
    assert ev["methods"][f"calibrated ({method})"]["mean"] < 1e-6
    res = runner.invoke(app, ["predict", "--model", str(out), "--joints", str(tmp_path / "test.csv"),
                              "--out", str(tmp_path / "y.csv")])
    assert res.exit_code == 0, res.output
    pred = np.loadtxt(tmp_path / "y.csv", delimiter=",", skiprows=1)
    assert np.abs(pred - y[40:]).max() < 1e-6
    return runner


def test_cli_lateral_compliance(tmp_path):
    r, rng, measure, C = _elastic_arm(bend=BEND)
    q = rng.uniform(-2.5, 2.5, (60, N))
    _cli_run(tmp_path, (r, q, measure(q), C), "parametric", params="default,compliance,lateral")
    assert load_model(tmp_path / "m.dcal").robot_.lateral


def test_cli_calibrate_predict_evaluate(tmp_path, elastic_data):
    runner = _cli_run(tmp_path, elastic_data, "parametric")
    res = runner.invoke(app, ["calibrate", "--robot", str(tmp_path / "arm.toml"), "--data", str(tmp_path / "train.csv"),
                              "--out", str(tmp_path / "x.dcal"), "--method", "parametric", "--payload", "1,0,0,0"])
    assert res.exit_code != 0 and "compliance" in res.output


@pytest.mark.slow
def test_cli_parametric_diffeo_on_the_elastic_stage(tmp_path, elastic_data):
    _cli_run(tmp_path, elastic_data, "parametric+diffeo", ["--no-auto", "--sigma", "1e-4", "--steps", "2"])


@pytest.mark.slow
def test_benchmark_quick(tmp_path):
    from benchmarks.elastic import main

    assert main(["--quick", "--no-tiago", "--no-auto", "--out", str(tmp_path)]) == 0  # auto: test_auto_*
    res = json.loads((tmp_path / "elastic.json").read_text())["simulated"]
    m = res["methods"]
    assert m["geometric+elastic"]["test"]["mean"] < 0.5 * m["geometric"]["test"]["mean"]


def test_export_keeps_the_geometry_of_an_elastic_model(elastic_data):
    from diffeocal.calibrators.export import export_model, exported_accuracy
    from diffeocal.robots.spec import _model_from_table

    import tomllib

    r, q, y, C = elastic_data
    est = ParametricCalibrator(r, ["default", "compliance"], gravity=TILTED, payload=PAYLOAD).fit(q, y)
    out = export_model(est, "dh")
    table = _model_from_table(Path("exported.toml"), tomllib.loads(out.text))
    assert isinstance(table, DHChain)
    acc = exported_accuracy(est, q, y)
    assert acc["full"]["max"] < 1e-9 < 1e-5 < acc["exported"]["mean"]  # the sag is not in a DH table


# --- auto's elastic candidate ---------------------------------------------------------------------------------

# Fixed kernels and no flows keep these tests to the first-stage comparison (the kernels' leave-one-out selection
# costs a minute on the shared 2-core VM and is tested with auto elsewhere; the slow test below runs it).
FAST_AUTO = {"auto": False, "sigma": 1e-4, "nonlinear": False}


def _covered(*arm):
    """The arm of ``_elastic_arm(*arm)`` at 50 postures spread over every joint's turn (the joint limits of a DH
    table without limits: leave-one-out decides), 20 um noise; 40 noise-free held-out postures."""
    r, _, measure, C = _elastic_arm(*arm)
    rng = np.random.default_rng(13)
    q, qt = rng.uniform(-np.pi, np.pi, (50, N)), rng.uniform(-np.pi, np.pi, (40, N))
    return r, q, measure(q) + 2e-5 * rng.standard_normal((50, 3)), C, qt, measure(qt)


@pytest.fixture(scope="module")
def elastic_covered():
    """``_covered``: the arm with joint compliance and no link bending."""
    return _covered()


def _held_out(est, qt, yt) -> dict:
    return {b: float(np.linalg.norm(m.predict(qt) - yt, axis=1).mean()) for b, m in est.candidates_.items()}


@pytest.mark.slow  # 150 s on the shared 2-core VM, nearly all compilation (the kernels on the elastic chains)
def test_auto_keeps_the_elastic_stage_where_it_helps(elastic_covered):
    """On the sagging arm auto's third candidate, the geometry with joint compliance (the robot has masses; gravity
    and payload given), has a leave-one-out error under half the geometric one's and recovers the compliances to
    10%. It beat the geometric one, so link bending is tried on top (the fourth candidate); whichever of the two
    has the lower leave-one-out error is the model, it keeps the elastic stage, and it is the best candidate on
    postures it never saw (the four bending terms absorb some of what the geometric selection leaves, so on this
    arm, which does not bend, they can still help)."""
    from diffeocal.calibrators.auto import AutoCalibrator

    r, q, y, C, qt, yt = elastic_covered
    est = AutoCalibrator(r, parametric={"gravity": TILTED, "payload": PAYLOAD}, **FAST_AUTO).fit(q, y)
    c = est.choice_
    assert c["candidates"] == ["parametric", "elastic", "nominal", "lateral"] and c["scored_by"] == "leave-one-out", c
    lat, loo = c["lateral"], c["loo_mean_error"]
    assert lat["params"] == ["default", "compliance", "lateral"] and lat["n_params"] == N, lat
    assert c["elastic"]["mode"] == "masses" and c["elastic"]["params"] == ["default", "compliance"]
    assert c["base"] == min(("elastic", "lateral"), key=loo.get) and lat["kept"] == (c["base"] == "lateral"), c
    assert loo["elastic"] < 0.5 * loo["parametric"] and "joint compliance" in c["reason"], c
    assert c["method"] == "parametric+diffeo-linear"
    stage = est.chosen_.parametric_
    assert isinstance(stage.robot_, ElasticChain) and stage.get_config()["payload"] == list(PAYLOAD)
    elastic_stage_ = est.candidates_["elastic"].parametric_
    np.testing.assert_allclose([elastic_stage_.params_[f"compliance[{i}]"] for i in range(N)], C, rtol=0.1)
    held = _held_out(est, qt, yt)
    assert held[c["base"]] == min(held.values()) and held["elastic"] < held["parametric"], held


@pytest.mark.slow  # 150 s on the shared 2-core VM (the kernels on the elastic chains, with and without bending)
def test_auto_adds_link_bending_where_it_helps(tmp_path):
    """An arm whose links bend (a few millimetres at reach) more than its joints give: the elastic candidate beats
    the geometric one, so auto tries link bending on top (the lateral candidate: compliance and lateral), which has
    the lowest leave-one-out error; it is the model, saved and read back as the hybrid it is, and on postures it
    never saw it is far better than the joint compliance alone."""
    from diffeocal.calibrators.auto import AutoCalibrator
    from diffeocal.io.modelfile import read_model

    r, q, y, _, qt, yt = _covered(2 * BEND, 0.25)
    est = AutoCalibrator(r, parametric={"gravity": TILTED, "payload": PAYLOAD}, **FAST_AUTO).fit(q, y)
    c = est.choice_
    assert c["candidates"] == ["parametric", "elastic", "nominal", "lateral"] and c["base"] == "lateral", c
    lat = c["lateral"]
    assert lat["kept"] and lat["params"] == ["default", "compliance", "lateral"] and lat["non_estimable"] == [], lat
    loo = c["loo_mean_error"]
    assert loo["lateral"] < 0.5 * loo["elastic"] and loo["elastic"] < loo["parametric"], loo
    assert "link bending" in c["reason"] and c["method"] == "parametric+diffeo-linear", c["reason"]
    stage = est.chosen_.parametric_
    assert stage.robot_.lateral and est.chosen_.params == ["default", "compliance", "lateral"]
    np.testing.assert_allclose([stage.params_[f"lateral[{i}]"] for i in range(N)], 2 * BEND, rtol=0.2)
    held = _held_out(est, qt, yt)
    assert held["lateral"] < 0.1 * held["elastic"] and held["elastic"] < held["parametric"], held
    est.save(tmp_path / "a.dcal")
    back = load_model(tmp_path / "a.dcal")
    np.testing.assert_allclose(back.predict(qt[:5]), est.predict(qt[:5]), atol=1e-12)
    assert read_model(tmp_path / "a.dcal")[0]["report"]["auto"]["lateral"]["kept"] is True


@pytest.mark.slow  # 20 s after the tests above (their compiled programs), 4 minutes alone on the shared 2-core VM
def test_auto_on_a_rigid_arm_with_masses_picks_the_best_held_out_candidate():
    """A rigid arm with masses: the elastic candidate's leave-one-out error is within a few percent of the
    geometric one's, and link bending is tried where it is below. Whatever auto keeps is within 5% of the best
    candidate on postures it never saw (leave-one-out, not a guess about which stage the arm "has", decides)."""
    from diffeocal.calibrators.auto import AutoCalibrator

    r, q, y, _, qt, yt = _covered(None, 0.0)
    est = AutoCalibrator(r, parametric={"gravity": TILTED, "payload": PAYLOAD}, **FAST_AUTO).fit(q, y)
    c = est.choice_
    loo = c["loo_mean_error"]
    assert abs(loo["elastic"] - loo["parametric"]) < 0.1 * loo["parametric"], loo
    lat = c["lateral"]
    if "skipped" in lat:  # the elastic candidate did not beat the geometric one: no fourth fit
        assert "not below the geometric one's" in lat["skipped"] and "lateral" not in c["candidates"], lat
    else:
        assert lat["kept"] == (c["base"] == "lateral"), c
    held = _held_out(est, qt, yt)
    assert held[c["base"]] <= 1.05 * min(held.values()), (c["base"], held)


def test_auto_tries_no_elastic_candidate_without_a_gravity_model(elastic_covered):
    """The same measurements with the arm's file without masses: no elastic candidate (a lumped one would be 40
    products). Given gravity, auto would try the lumped stage; a planar arm has none, and says so when asked."""
    from diffeocal.calibrators.auto import AutoCalibrator

    r, q, y = elastic_covered[:3]
    bare = _dh(masses=False)
    est = AutoCalibrator(bare, **FAST_AUTO).fit(q, y)
    c = est.choice_
    assert c["candidates"] == ["parametric", "nominal"] and set(est.candidates_) == {"parametric", "nominal"}
    assert "gravity model" in c["elastic"]["skipped"] and not isinstance(est.chosen_.robot_, ElasticChain)
    assert "needs the elastic candidate, which needs a gravity model" in c["lateral"]["skipped"], c["lateral"]
    lumped = AutoCalibrator(bare, parametric={"gravity": TILTED})
    assert lumped.elastic_plan["mode"] == "lumped" and "lumped" in lumped.lateral_plan["skipped"]
    # With masses: link bending adds a lateral compliance per joint to the elastic candidate's selection.
    plan = AutoCalibrator(r).lateral_plan
    assert plan["params"] == ["default", "compliance", "lateral"] and plan["n_params"] == N, plan
    assert plan["n_stage_params"] == AutoCalibrator(r).elastic_plan["n_stage_params"] + N
    # Asked for in params already: the parametric candidate is the elastic one, no third.
    assert "skipped" in AutoCalibrator(r, ["default", "compliance"]).elastic_plan
    planar = PlanarChain([1.0, 0.5])
    assert "skipped" in AutoCalibrator(planar).elastic_plan
    with pytest.raises(ValueError, match="elastic candidate"):
        AutoCalibrator(planar, parametric={"payload": PAYLOAD})
    # Too few measurements for the elastic stage's parameters in a training split: skipped before any fit.
    assert "more measurements" in AutoCalibrator(r)._elastic_for(8, 3)["skipped"]
    # 28 postures: a training split's 63 equations are twice the elastic stage's 29 parameters, not the lateral's 33.
    assert "params" in AutoCalibrator(r)._elastic_for(28, 3)
    assert "more measurements" in AutoCalibrator(r)._elastic_for(28, 3, "lateral")["skipped"]


@pytest.mark.slow  # the kernels' selection for three candidates and four refits of each stage (minutes)
def test_auto_picks_the_elastic_stage_by_blocked_cross_validation(elastic_data):
    """The default's own settings (kernels by leave-one-out) on postures within +-2.5 rad of a DH table without
    limits: part of the workspace is uncovered, the blocked folds decide, and they keep the elastic stage."""
    from diffeocal.calibrators.auto import AutoCalibrator

    r, q, y, C = elastic_data
    y = y + 2e-5 * np.random.default_rng(11).standard_normal(y.shape)
    est = AutoCalibrator(r, parametric={"gravity": TILTED, "payload": PAYLOAD}, nonlinear=False).fit(q, y)
    c = est.choice_
    assert c["scored_by"] == "blocked cross-validation" and c["base"] == "elastic", c
    assert c["cv_mean_error"]["elastic"] < 0.5 * min(c["cv_mean_error"]["parametric"], c["cv_mean_error"]["nominal"])
    measure = _elastic_arm()[2]
    qt = np.random.default_rng(14).uniform(-np.pi, np.pi, (40, N))
    held = _held_out(est, qt, measure(qt))
    assert held["elastic"] < min(held["parametric"], held["nominal"]), held


@pytest.mark.slow
def test_cli_auto_takes_gravity_and_payload(tmp_path, elastic_covered):
    """``calibrate`` (auto, the default) with --gravity and --payload and no compliance in --params: the elastic
    candidate is tried and the saved model keeps it."""
    r, q, y = elastic_covered[:3]
    _cli_files(tmp_path, (r, q, y, None))
    out = tmp_path / "a.dcal"
    res = CliRunner().invoke(app, ["calibrate", "--robot", str(tmp_path / "arm.toml"), "--data",
                                   str(tmp_path / "train.csv"), "--out", str(out), "--no-auto", "--sigma", "1e-4",
                                   "--gravity", ",".join(map(str, TILTED)), "--payload", ",".join(map(str, PAYLOAD))])
    assert res.exit_code == 0, res.output
    from diffeocal.io.modelfile import read_model

    assert read_model(out)[0]["report"]["auto"]["base"] in ("elastic", "lateral")  # (the lower leave-one-out)
    assert isinstance(load_model(out).parametric_.robot_, ElasticChain)


def test_markers_on_an_elastic_arm(tmp_path, elastic_data):
    """Three markers on the flange of the elastic arm (issue 19: markers with the elastic stage were refused):
    the compliances, the markers and the sensor frame recovered noise-free, in Python and through the command
    line, and the model file reads back to the same predictions."""
    from diffeocal.robots.markers import MarkerChain, markers

    r, q, _, C = elastic_data
    rng = np.random.default_rng(7)
    true = DHChain(a=r.a + 1e-3 * rng.standard_normal(N), alpha=r.alpha + 1e-3 * rng.standard_normal(N),
                   d=r.d + 1e-3 * rng.standard_normal(N), theta=r.theta + 1e-3 * rng.standard_normal(N),
                   revolute=r.revolute, masses=r.masses, coms=r.coms)
    pts = np.array([[0.05, 0.0, 0.02], [-0.03, 0.04, 0.06], [0.0, -0.05, 0.1]])
    truth = MarkerChain(elastic(true, payload=PAYLOAD, gravity=TILTED, coef=C), pts)
    y = np.asarray(jax.vmap(truth.fk)(jnp.asarray(q))) + np.tile([0.5, -0.2, 0.1], 3)  # a shifted sensor
    est = ParametricCalibrator(markers(r, 3), ["default", "compliance"], gravity=TILTED, payload=PAYLOAD).fit(q, y)
    assert isinstance(est.robot_, MarkerChain) and isinstance(est.robot_.chain, ElasticChain)
    np.testing.assert_allclose([est.params_[f"compliance[{i}]"] for i in range(N)], C, rtol=1e-6)
    assert np.abs(est.predict(q) - y).max() < 1e-9 and est.report_["elastic"]["rank"] == N
    est.save(tmp_path / "py.dcal")
    np.testing.assert_array_equal(load_model(tmp_path / "py.dcal").predict(q[:5]), est.predict(q[:5]))
    _cli_files(tmp_path, (r, q, y[:, :3], C))  # the robot file (the CSV it writes is replaced below)
    cols = {f"q{i + 1}": q[:40, i] for i in range(N)}
    cols.update({f"{c}{j + 1}": y[:40, 3 * j + k] for j in range(3) for k, c in enumerate("xyz")})
    write_csv(tmp_path / "train.csv", cols)
    res = CliRunner().invoke(app, ["calibrate", "--robot", str(tmp_path / "arm.toml"), "--data",
                                   str(tmp_path / "train.csv"), "--out", str(tmp_path / "m.dcal"), "--method",
                                   "parametric", "--params", "default,compliance", "--columns",
                                   "p1=x1,y1,z1;p2=x2,y2,z2;p3=x3,y3,z3", "--gravity", ",".join(map(str, TILTED)),
                                   "--payload", ",".join(map(str, PAYLOAD))])
    assert res.exit_code == 0, res.output
    cli = load_model(tmp_path / "m.dcal")
    np.testing.assert_allclose([cli.params_[f"compliance[{i}]"] for i in range(N)], C, rtol=1e-5)
