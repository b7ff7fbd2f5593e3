"""Several measured points per posture (issue 19, item 4): markers on the last link, fitted together with one sensor
frame. The model against the chain's own forward kinematics, files and model files, the closed-form rigid frames,
the parametric recovery, the Jacobian, the column mapping, and every command on the CLI (or its refusal)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from cli_matrix import invoke
from diffeocal.calibrators import build, load_model
from diffeocal.calibrators.frames import align_frames
from diffeocal.calibrators.parametric import parameterization, small_motion
from diffeocal.io.data import ColumnSpecError, DataFileError, mapped_points, parse_columns, read_measurements
from diffeocal.robots import PlanarChain, from_spec, load_urdf, ur5e
from diffeocal.robots.coupled import CoupledChain
from diffeocal.robots.markers import MarkerChain, MarkerError, markers, point_labels
from diffeocal.core.errors import error_norms

POINTS = np.array([[0.05, 0.0, 0.02], [0.0, 0.06, 0.03], [-0.04, -0.03, 0.05]])
SENSOR = np.array([0.3, -0.2, 0.1, 0.1, 0.2, -0.3])  # a tracker 0.4 m away, turned about 22 degrees
COLUMNS = "q=j1,j2,j3,j4,j5,j6;p1=m1x,m1y,m1z;p2=m2x,m2y,m2z;p3=m3x,m3y,m3z"

URDF = """<?xml version='1.0'?>
<robot name='arm'>
  <link name='base'/><link name='l1'/><link name='l2'/><link name='tip'/>
  <joint name='a' type='revolute'><parent link='base'/><child link='l1'/><origin xyz='0 0 0.3' rpy='0 0 0'/>
    <axis xyz='0 0 1'/><limit lower='-3' upper='3' effort='1' velocity='1'/></joint>
  <joint name='b' type='revolute'><parent link='l1'/><child link='l2'/><origin xyz='0.1 0 0.2' rpy='0.3 0 0'/>
    <axis xyz='0 1 0'/><limit lower='-2' upper='2' effort='1' velocity='1'/></joint>
  <joint name='c' type='revolute'><parent link='l2'/><child link='tip'/><origin xyz='0.4 0 0' rpy='0 0 0.2'/>
    <axis xyz='1 0 0'/><limit lower='-3' upper='3' effort='1' velocity='1'/></joint>
</robot>
"""


def _true_arm(seed: int = 3):
    """The UR5e's table with millimetre errors, measured at the three markers."""
    r0 = ur5e()
    rng = np.random.default_rng(seed)
    rt = dataclasses.replace(r0, a=r0.a + rng.normal(0, 1e-3, 6), d=r0.d + rng.normal(0, 1e-3, 6),
                             theta=r0.theta + rng.normal(0, 1e-3, 6))
    return r0, MarkerChain(rt, POINTS)


def _measure(truth, q, noise=0.0, seed=0):
    S = np.asarray(small_motion(SENSOR))
    y = np.asarray(jax.vmap(truth.fk)(q)).reshape(len(q), -1, 3) @ S[:3, :3].T + S[:3, 3]
    return y.reshape(len(q), -1) + np.random.default_rng(seed).normal(0, noise, (len(q), y.shape[1] * 3))


# --- the model ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["dh", "urdf", "coupled"])
def test_each_marker_is_the_chain_with_that_tool_point(kind, tmp_path):
    """Block j of the stacked ``fk`` is the chain's own ``fk`` with its tool point at marker j."""
    if kind == "dh":
        chain = dataclasses.replace(ur5e(), tool=np.zeros(3))
    else:
        (tmp_path / "a.urdf").write_text(URDF)
        chain = load_urdf(tmp_path / "a.urdf")
        if kind == "coupled":
            chain = CoupledChain(chain, [[1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], [0.0, 0.0, 0.1], (0, 1))
    m = MarkerChain(chain, POINTS)
    assert m.dim == 9 and m.n_points == 3 and m.n_joints == chain.n_joints
    q = np.random.default_rng(0).uniform(-1, 1, (5, chain.n_joints))
    stacked = np.asarray(jax.vmap(m.fk)(q))
    for j, t in enumerate(POINTS):
        one = (dataclasses.replace(chain, chain=dataclasses.replace(chain.chain, tool=t)) if kind == "coupled"
               else dataclasses.replace(chain, tool=t))
        np.testing.assert_allclose(stacked[:, 3 * j:3 * j + 3], np.asarray(jax.vmap(one.fk)(q)), atol=1e-14)


def test_default_markers_sit_at_the_robots_tool_point(tmp_path):
    """``markers(robot, P)`` moves the chain's tool point and measured-frame turn onto the markers: each starts at the
    robot's own measured point, a URDF's turned tip included."""
    (tmp_path / "a.urdf").write_text(URDF)
    urdf = dataclasses.replace(load_urdf(tmp_path / "a.urdf"), tool=np.array([0.02, 0.03, 0.04]),
                               tip_rpy=np.array([0.3, -0.2, 0.5]))
    dh = dataclasses.replace(ur5e(), tool=np.array([0.01, 0.0, 0.1]), tool_rpy=np.array([0.2, 0.1, 0.0]))
    for robot in (dh, urdf):
        m = markers(robot, 2)
        q = np.random.default_rng(1).uniform(-1, 1, (4, robot.n_joints))
        np.testing.assert_allclose(np.asarray(jax.vmap(m.fk)(q)), np.tile(np.asarray(jax.vmap(robot.fk)(q)), 2),
                                   atol=1e-14)
        assert not np.any(np.asarray(m.chain.tool))


def test_spec_and_model_file_round_trip(tmp_path):
    r0, truth = _true_arm()
    m = markers(r0, 3)
    back = from_spec(json.loads(json.dumps(m.to_spec())))
    assert isinstance(back, MarkerChain) and back.n_points == 3
    x = np.random.default_rng(3).uniform(-2, 2, (4, 6))
    np.testing.assert_array_equal(np.asarray(jax.vmap(back.fk)(x)), np.asarray(jax.vmap(m.fk)(x)))
    q = np.random.default_rng(2).uniform(-2, 2, (30, 6))
    cal = build("parametric", m).fit(q, _measure(truth, q, 1e-5))
    cal.save(tmp_path / "m.dcal")
    again = load_model(tmp_path / "m.dcal")
    assert isinstance(again.robot, MarkerChain)
    np.testing.assert_array_equal(again.predict(q), cal.predict(q))


def test_refusals():
    with pytest.raises(MarkerError, match="spatial robot"):
        markers(PlanarChain((1.0, 0.5)), 2)
    with pytest.raises(MarkerError, match="2 <= P"):
        MarkerChain(ur5e(), POINTS[:1])
    with pytest.raises(MarkerError, match="finite"):
        MarkerChain(ur5e(), np.array([[0.0, 0.0, np.nan], [0.0, 0.0, 0.1]]))
    with pytest.raises(MarkerError, match="already"):
        markers(markers(ur5e(), 2), 2)
    # a chain that keeps a tool point of its own would save a model file that cannot be read back
    with pytest.raises(MarkerError, match="no tool point"):
        MarkerChain(dataclasses.replace(ur5e(), tool=np.array([0.0, 0.0, 0.1])), POINTS)
    import jax.numpy as jnp

    from diffeocal.robots.gravity import elastic, lumped_labels

    # markers on an elastic chain ride on its deflected flange
    soft = elastic(ur5e(), "lumped", coef=np.full(len(lumped_labels(ur5e())), 1e-3))
    q = np.array([0.3, -1.0, 1.2, 0.4, -0.5, 0.2])
    T = np.asarray(soft.transform(jnp.asarray(q)))
    np.testing.assert_allclose(np.asarray(MarkerChain(soft, POINTS).fk(jnp.asarray(q))).reshape(-1, 3),
                               POINTS @ T[:3, :3].T + T[:3, 3], atol=1e-14)


# --- fitting ----------------------------------------------------------------------------------------------------

def test_rigid_frames_recover_sensor_and_markers_in_closed_form():
    """``y_ij = S (p_i + R_i t_j)`` with the nominal geometry: one sensor frame and all three markers, exactly."""
    r0 = ur5e()
    truth = MarkerChain(r0, POINTS)
    q = np.random.default_rng(4).uniform(-2, 2, (20, 6))
    S, t, rms = align_frames(markers(r0, 3), q, _measure(truth, q))
    np.testing.assert_allclose(S, np.asarray(small_motion(SENSOR)), atol=1e-10)
    np.testing.assert_allclose(t, POINTS, atol=1e-10)
    assert rms < 1e-10


def test_parametric_recovers_geometry_noise_free():
    """Joint geometry, sensor frame and markers from 30 noise-free postures: the held-out prediction is exact, and the
    marker labels are the identified ``tool`` group (the markers themselves trade off against the last link's frame,
    as a single tool point does: the SVD holds that direction fixed)."""
    r0, truth = _true_arm()
    k0 = markers(r0, 3)
    labels = parameterization(k0).labels
    assert set(point_labels(k0)) <= set(labels) and "tool.x" not in labels and "tool_rpy" not in str(labels)
    q, qt = np.random.default_rng(5).uniform(-2, 2, (30, 6)), np.random.default_rng(6).uniform(-2, 2, (50, 6))
    cal = build("parametric", k0).fit(q, _measure(truth, q))
    assert error_norms(cal.predict(qt), _measure(truth, qt), 3).max() < 1e-9


@pytest.mark.slow  # an accuracy study (20 s on the 2-core VM)
def test_three_markers_beat_one_for_the_same_postures():
    """With few postures and noise, three markers per posture identify the geometry better than one: marker 1's
    held-out error of the joint fit is below that of the fit on marker 1 alone."""
    r0, truth = _true_arm(seed=7)
    q, qt = np.random.default_rng(8).uniform(-2, 2, (12, 6)), np.random.default_rng(9).uniform(-2, 2, (100, 6))
    y, yt = _measure(truth, q, 5e-5, seed=1), _measure(truth, qt)
    both = build("parametric", markers(r0, 3)).fit(q, y)
    one = build("parametric", markers(r0, 3).chain).fit(q, y[:, :3])
    e3 = error_norms(both.predict(qt)[:, :3], yt[:, :3]).mean()
    e1 = error_norms(one.predict(qt), yt[:, :3]).mean()
    assert e3 < 0.8 * e1, (e3, e1)


def test_jacobian_matches_finite_differences():
    r0, truth = _true_arm()
    q = np.random.default_rng(10).uniform(-2, 2, (25, 6))
    cal = build("parametric+diffeo-linear", markers(r0, 3)).fit(q, _measure(truth, q, 2e-5))
    x = np.random.default_rng(11).uniform(-1.5, 1.5, (3, 6))
    J = cal.jacobian(x)
    assert J.shape == (3, 9, 6)
    h = 1e-6
    for k in range(6):
        dq = np.zeros(6)
        dq[k] = h
        fd = (cal.predict(x + dq) - cal.predict(x - dq)) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], fd, atol=1e-7)


def test_error_norms_per_point():
    pred, truth = np.zeros((1, 6)), np.array([[3.0, 4.0, 0.0, 0.0, 0.0, 0.0]])
    assert error_norms(pred, truth, 2)[0] == pytest.approx(np.sqrt(25.0 / 2))  # RMS of 5 m and 0 m
    assert error_norms(pred, truth)[0] == pytest.approx(5.0)
    assert error_norms(np.zeros((0, 6)), np.zeros((0, 6)), 2).shape == (0,)  # no pair of repeats: nothing


# --- files ----------------------------------------------------------------------------------------------------

def test_column_mapping_of_several_points(tmp_path):
    assert mapped_points(COLUMNS) == 3 and mapped_points("q=a,b;p=x,y,z") == 1 and mapped_points(None) == 1
    assert parse_columns("p2=u,v,w;p1=a,b,c", 0, 6) == {"x2": "u", "y2": "v", "z2": "w", "x1": "a", "y1": "b",
                                                         "z1": "c"}
    for bad, match in (("p1=a,b,c;p3=d,e,f", "without gaps"), ("p=a,b,c;p1=d,e,f", "not both"),
                       ("p1=a,b,c;p1=d,e,f", "without gaps")):
        with pytest.raises(ColumnSpecError, match=match):
            mapped_points(bad)
    with pytest.raises(ColumnSpecError, match="3 points per posture"):
        parse_columns("p=a,b,c", 0, 9)
    with pytest.raises(ColumnSpecError, match="needs 3"):
        parse_columns("p1=a,b;p2=c,d,e", 0, 6)
    # a file with several points read for one: the message says how to fit them together
    f = tmp_path / "m.csv"
    f.write_text("q1,q2,x1,y1,z1,x2,y2,z2\n0.1,0.2,1,2,3,4,5,6\n")
    with pytest.raises(DataFileError, match="p1=x1,y1,z1;p2=x2,y2,z2"):
        read_measurements(f, 2, 3)
    meas = read_measurements(f, 2, 6)  # the canonical header of two points
    np.testing.assert_array_equal(meas.y, [[1, 2, 3, 4, 5, 6]])
    f.write_text("q1,q2,x1,y1,z1,x2,y2,z2\n0.1,0.2,1,2,3,1,2,3\n0.3,0.2,1,2,4,1,2,4\n")
    with pytest.raises(DataFileError, match="the same point twice"):
        read_measurements(f, 2, 6)


# --- the command line --------------------------------------------------------------------------------------------

# --- the kernel stages: one posture, one 3-D error --------------------------------------------------------

def _per_point_gram(G: np.ndarray, points: int) -> np.ndarray:
    """The Gram of ``points`` copies of a 3-D problem side by side (each point's coordinates on their own, with
    ``G``): index ``(i, p, a)`` of posture ``i``, point ``p``, coordinate ``a``."""
    n = G.shape[0] // 3
    G4 = G.reshape(n, 3, n, 3)
    big = np.zeros((n, points, 3, n, points, 3))
    for p in range(points):
        big[:, p, :, :, p, :] = G4
    return big.reshape(n * points * 3, n * points * 3)


@pytest.mark.parametrize("loss", ["squared", "huber", "cauchy"])
def test_irls_judges_identical_markers_as_one_point(loss):
    """Three markers with the same residuals, each on its own copy of a 3-D problem, get that problem's weights,
    scale, flags and errors (``points=3``): a posture is one 3-D error, not nine independent coordinates."""
    from diffeocal.core.robust import irls, judged

    rng = np.random.default_rng(0)
    n = 30
    A = rng.normal(size=(3 * n, 3 * n))
    G = A @ A.T / (3 * n) + 0.1 * np.eye(3 * n)
    r = rng.normal(0, 1e-3, (n, 3))
    r[[4, 17]] += 0.05  # two gross errors
    one = irls(G, r, 1e-6, loss)
    three = irls(_per_point_gram(G, 3), np.tile(r, 3), 1e-6, loss, points=3)
    assert one.outliers == three.outliers and {4, 17} <= set(one.outliers)
    np.testing.assert_allclose(three.weights, one.weights, rtol=1e-7)
    np.testing.assert_allclose(three.errors, one.errors, rtol=1e-9)
    assert three.scale == pytest.approx(one.scale, rel=1e-9) and three.threshold == pytest.approx(one.threshold)
    z, errors, m = judged(np.tile(r, 2), np.full(n, 4.0), 2)
    assert m == 3
    np.testing.assert_allclose(errors, np.linalg.norm(r, axis=1), rtol=1e-12)
    np.testing.assert_allclose(z, errors / 2.0, rtol=1e-12)
    with pytest.raises(ValueError, match="do not split into 4"):
        judged(np.tile(r, 3), np.ones(n), 4)


def test_kernel_stage_reports_errors_per_point_and_flags_a_moved_posture():
    """The kernel stages' training rms and leave-one-out rms are metres of one point (the RMS over the markers, as
    ``evaluate`` prints), their task widths are sized for all the markers, and a posture whose markers all moved
    by 2 cm is flagged and left out by the default loss."""
    from diffeocal.core.hyper import default_limits

    r0, truth = _true_arm()
    q = np.random.default_rng(20).uniform(-2, 2, (40, 6))
    y = _measure(truth, q, 2e-5, seed=3)
    y[11] += np.tile([0.02, -0.01, 0.0], 3)
    cal = build("rigid+diffeo-linear", markers(r0, 3), diffeo={"auto": True}).fit(q, y)  # as the CLI
    lin = cal.second_
    assert lin.outliers_ == [11], lin.outliers_
    keep = np.arange(40) != 11
    w = np.asarray(lin.weights_)
    assert w[11] < 1e-20 and w[keep].min() > 0.25, w  # left out; the others at Cauchy weights of clean errors
    pred = cal.predict(q)
    per_point = np.sqrt(np.mean(error_norms(pred[keep], y[keep], 3) ** 2))
    assert lin.train_rms_ == pytest.approx(per_point, rel=1e-6)
    k = lin.summary().kernels
    assert k.loo_rms == pytest.approx(lin.selection_.loo_rms / np.sqrt(3))
    one, three = default_limits((True,) * 6, q, y[:, :3]), default_limits((True,) * 6, q, y, 3)
    ext = np.max(np.ptp(y, axis=0)) / np.max(np.ptp(y[:, :3], axis=0))
    np.testing.assert_allclose(np.array(three["task_width"]) / np.array(one["task_width"]), 3 * ext ** 2)


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """Train and test files of the three-marker UR5e (20 um noise), with their own header names."""
    d = tmp_path_factory.mktemp("markers")
    _, truth = _true_arm()
    header = [f"j{i}" for i in range(1, 7)] + [f"m{j}{c}" for j in (1, 2, 3) for c in "xyz"]
    out = {"dir": d}
    for name, n, seed in (("train", 40, 1), ("test", 25, 2)):
        q = np.random.default_rng(seed).uniform(-2, 2, (n, 6))
        y = _measure(truth, q, 2e-5, seed)
        np.savetxt(d / f"{name}.csv", np.hstack([q, y]), delimiter=",", header=",".join(header), comments="")
        out[name] = (q, y)
    return out


@pytest.mark.parametrize("method", ["rigid", "parametric", "parametric+gp", "rigid+diffeo-linear",
                                    "parametric+diffeo"])
def test_cli_calibrate_evaluate_predict(cell, method, tmp_path):
    d = cell["dir"]
    model = tmp_path / "m.dcal"
    r = invoke("calibrate", "--robot", "ur5e", "--data", d / "train.csv", "--columns", COLUMNS, "--method", method,
               "--out", model)
    assert r.exit_code == 0, r.output
    cal = load_model(model)
    assert isinstance(cal.robot, MarkerChain) and cal.robot.n_points == 3
    r = invoke("evaluate", "--model", model, "--data", d / "test.csv", "--columns", COLUMNS, "--json",
               tmp_path / "e.json")
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "e.json").read_text())["methods"][f"calibrated ({cal.method})"]
    qt, yt = cell["test"]
    assert res["mean"] == pytest.approx(error_norms(cal.predict(qt), yt, 3).mean(), rel=1e-12)
    limit = 5e-3 if method.startswith("rigid") else 2e-4  # the rigid frames leave the table's millimetre errors
    assert res["mean"] < limit, res
    r = invoke("predict", "--model", model, "--joints", d / "test.csv", "--columns", "q=j1,j2,j3,j4,j5,j6",
               "--out", tmp_path / "y.csv", "--jacobian", "--frame", "base", "--std")
    assert r.exit_code == 0, r.output
    header = (tmp_path / "y.csv").read_text().splitlines()[0].split(",")
    assert header[:9] == ["x1", "y1", "z1", "x2", "y2", "z2", "x3", "y3", "z3"] and "dz3_dj6" in header  # (--columns)
    assert header[-10:] == [f"std_{c}{j}" for j in (1, 2, 3) for c in "xyz"] + ["std_pos"]
    written = np.loadtxt(tmp_path / "y.csv", delimiter=",", skiprows=1)
    S = cal.sensor_from_base_
    sensor = written[:, :9].reshape(-1, 3, 3) @ S[:3, :3].T + S[:3, 3]  # base frame back to the sensor's
    np.testing.assert_allclose(sensor.reshape(-1, 9), cal.predict(qt), atol=1e-12)


def test_cli_default_check_compare_drift_and_refusals(cell, tmp_path):
    d = cell["dir"]
    r = invoke("calibrate", "--robot", "ur5e", "--data", d / "train.csv", "--columns", COLUMNS, "--out",
               tmp_path / "a.dcal", "--uncertainty-map", tmp_path / "map.png")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "map.png").stat().st_size > 1000
    assert isinstance(load_model(tmp_path / "a.dcal").robot, MarkerChain)
    r = invoke("check", "--robot", "ur5e", "--data", d / "train.csv", "--columns", COLUMNS)
    assert r.exit_code == 0 and "no suspicious measurement" in r.output, r.output
    r = invoke("compare", "--robot", "ur5e", "--data", d / "train.csv", "--test", d / "test.csv", "--columns",
               COLUMNS, "--methods", "rigid,parametric", "--out", tmp_path / "cmp")
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "cmp" / "compare.json").read_text())["methods"]
    assert res["parametric"]["test"]["mean"] < res["rigid"]["test"]["mean"] / 10
    r = invoke("calibrate", "--robot", "ur5e", "--data", d / "test.csv", "--columns", COLUMNS, "--method",
               "parametric", "--out", tmp_path / "b.dcal")
    assert r.exit_code == 0, r.output
    r = invoke("drift", "--model", tmp_path / "a.dcal", "--model", tmp_path / "b.dcal")
    assert r.exit_code == 0 and "no significant drift" in r.output, r.output  # one robot, two samples
    one = tmp_path / "one.dcal"
    r = invoke("calibrate", "--robot", "ur5e", "--data", d / "train.csv", "--columns",
               "q=j1,j2,j3,j4,j5,j6;p=m1x,m1y,m1z", "--method", "parametric", "--out", one)
    assert r.exit_code == 0, r.output
    r = invoke("drift", "--model", tmp_path / "b.dcal", "--model", one)
    assert r.exit_code == 2 and "3 against 1 measured point" in " ".join(r.output.split()), r.output
    for args in (["ik", "--targets", d / "test.csv", "--out", tmp_path / "q.csv"],
                 ["compensate", "--targets", d / "test.csv", "--out", tmp_path / "q.csv"],
                 ["export", "--format", "urdf", "--out", tmp_path / "x.urdf"]):
        r = invoke(args[0], "--model", tmp_path / "a.dcal", *args[1:])
        said = " ".join(r.output.split())
        # (export --format urdf writes markers on a URDF robot, tests/test_tree.py; this one is DH)
        assert r.exit_code == 2 and ("needs a model of one measured point" in said or (
            args[0] == "export" and "needs a URDF robot; this one is a DHChain" in said)), r.output
        assert "writes them into the robot's URDF" not in said  # a DH robot's markers go into no URDF
        assert not (tmp_path / "q.csv").exists() and not (tmp_path / "x.urdf").exists()
    r = invoke("calibrate", "--robot", "planar-rr", "--data", d / "train.csv", "--columns", COLUMNS, "--out",
               tmp_path / "p.dcal")
    assert r.exit_code == 2 and "spatial robot" in r.output, r.output
    with pytest.raises(ValueError, match="one measured point"):
        load_model(tmp_path / "a.dcal").ik(cell["test"][1][:2])


def test_cli_two_markers_rigid(cell, tmp_path):
    """Two points are six columns, as wide as a pose's tangent: ``predict --std`` still writes position columns only,
    and the rigid stage's ``tool_`` holds both markers."""
    d = cell["dir"]
    cols = "q=j1,j2,j3,j4,j5,j6;p1=m1x,m1y,m1z;p2=m2x,m2y,m2z"
    r = invoke("calibrate", "--robot", "ur5e", "--data", d / "train.csv", "--columns", cols, "--method", "rigid",
               "--out", tmp_path / "m.dcal")
    assert r.exit_code == 0, r.output
    assert "measured points (markers) in the last link: p1 (" in " ".join(r.output.split()), r.output
    cal = load_model(tmp_path / "m.dcal")
    assert cal.tool_.shape == (2, 3)
    r = invoke("predict", "--model", tmp_path / "m.dcal", "--joints", d / "test.csv", "--columns",
               "q=j1,j2,j3,j4,j5,j6", "--out", tmp_path / "y.csv", "--std")
    assert r.exit_code == 0, r.output
    header = (tmp_path / "y.csv").read_text().splitlines()[0].split(",")
    assert header == ["x1", "y1", "z1", "x2", "y2", "z2"] + [f"std_{c}{j}" for j in (1, 2) for c in "xyz"] + [
        "std_pos"]


TIAGO = Path(__file__).resolve().parents[2] / "shared" / "data" / "tiago"
TIAGO_Q = ("q=torso_lift_joint,arm_1_joint,arm_2_joint,arm_3_joint,arm_4_joint,arm_5_joint,arm_6_joint,"
           "arm_7_joint")


@pytest.mark.skipif(not (TIAGO / "tiago_nov_30_64.csv").is_file(), reason=f"TIAGo data not found at {TIAGO}")
def test_cli_tiago_three_markers(tmp_path):
    """The real motion-capture set: markers 1-3 fitted together; marker 4, a copy of marker 3, is refused."""
    robot, data = f"{TIAGO / 'tiago_no_hand_mod.urdf'}#arm_7_link", TIAGO / "tiago_nov_30_64.csv"
    pts = ";".join(f"p{j}=x{j},y{j},z{j}" for j in (1, 2, 3))
    r = invoke("calibrate", "--robot", robot, "--data", data, "--columns", f"{TIAGO_Q};{pts};p4=x4,y4,z4",
               "--method", "parametric", "--exclude", "11", "--out", tmp_path / "m.dcal")
    assert r.exit_code == 2 and "x4,y4,z4 repeat x3,y3,z3" in " ".join(r.output.split()), r.output
    r = invoke("calibrate", "--robot", robot, "--data", data, "--columns", f"{TIAGO_Q};{pts}", "--method",
               "parametric", "--exclude", "11", "--out", tmp_path / "m.dcal")
    assert r.exit_code == 0, r.output
    cal = load_model(tmp_path / "m.dcal")
    meas = read_measurements(data, 8, 9, columns=f"{TIAGO_Q};{pts}", exclude_lines=[11])
    err = error_norms(cal.predict(meas.q), meas.y, 3)
    # the markers' cluster is rigid to 1e-7 m: a fit of all three leaves the arm's own error, a few millimetres
    assert 0.5e-3 < np.sqrt(np.mean(err ** 2)) < 5e-3
