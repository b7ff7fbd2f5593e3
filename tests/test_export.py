"""Export of a calibration's geometric part (issue 20, item 2): the corrected URDF, loaded by yourdfpy, and the
corrected DH table, read back by ``load_robot``, reproduce the parametric stage; the robot's own URDF keeps
everything but the corrected origins; models without a parametric stage are refused; ``diffeocal export``."""

import io
import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yourdfpy
from typer.testing import CliRunner

from diffeocal.calibrators import DiffeoLinearCalibrator, ParametricCalibrator, ParametricThenDiffeoLinear, load_model
from diffeocal.calibrators.export import export_model, exported_accuracy, parametric_stage
from diffeocal.calibrators.nominal import NominalModel
from diffeocal.cli import app
from diffeocal.io.data import write_csv
from diffeocal.robots import PlanarChain, URDFChain, load_robot, write_urdf
from diffeocal.robots.export import ExportError

runner = CliRunner()
Q = np.random.default_rng(7).uniform(-2.5, 2.5, (6, 6))


def corrected(robot, scale: float, seed: int = 0, task: str = "position") -> ParametricCalibrator:
    """A parametric stage with every parameter off by ``scale`` (m or rad) times a seeded normal draw."""
    est = ParametricCalibrator(robot, task=task)
    n = len(est.parameterization.labels)
    est._set_state(scale * np.random.default_rng(seed).standard_normal(n), np.zeros(n))
    est.report_ = {}
    est.fitted_ = True
    return est


def urdf_poses(text: str, q, sensor="measurement_frame", tool="measured_point") -> np.ndarray:
    """``T(sensor -> tool)(q)`` (M, 4, 4) by yourdfpy from URDF text."""
    u = yourdfpy.URDF.load(io.StringIO(text), build_scene_graph=True, load_meshes=False, load_collision_meshes=False)
    out = []
    for qi in q:
        u.update_cfg(dict(zip(u.actuated_joint_names, qi)))
        out.append(u.get_transform(frame_to=tool, frame_from=sensor))
    return np.array(out)


def transforms(robot, q) -> np.ndarray:
    return np.asarray(jax.vmap(robot.transform)(jnp.asarray(q)))


@pytest.fixture(scope="module")
def dh_stage():
    return corrected(load_robot("ur5e"), 2e-3, task="pose")  # tool_rpy corrected as well


def test_dh_model_as_urdf_reproduces_the_stage(dh_stage):
    exp = export_model(dh_stage, "urdf")
    assert not exp.kernel and exp.stage is dh_stage
    T = urdf_poses(exp.text, Q)
    # The stage's poses in the measurements' frame: position and orientation, to 1e-9.
    np.testing.assert_allclose(T, transforms(dh_stage.robot_, Q), atol=1e-9)
    assert np.max(np.linalg.norm(T[:, :3, 3] - dh_stage.predict(Q)[:, :3], axis=1)) < 1e-9
    # base_link is the nominal base; the sensor frame sits at S^-1 in it.
    u = yourdfpy.URDF.load(io.StringIO(exp.text), build_scene_graph=True, load_meshes=False)
    np.testing.assert_allclose(u.get_transform(frame_to="measurement_frame", frame_from="base_link"),
                               np.linalg.inv(dh_stage.sensor_from_base_), atol=1e-12)


def test_dh_table_reads_back(dh_stage, tmp_path):
    path = tmp_path / "corrected.toml"
    path.write_text(export_model(dh_stage, "dh", header="a test\nof two lines").text)
    assert path.read_text().startswith("# a test\n# of two lines\n")
    back = load_robot(str(path))
    np.testing.assert_allclose(transforms(back, Q), transforms(dh_stage.robot_, Q), atol=1e-12)


@pytest.fixture(scope="module")
def urdf_file(tmp_path_factory):
    """A UR5e URDF with what a real one has beside the chain: a fixed joint inside it, a side branch, a mesh-free
    visual, a comment."""
    path = tmp_path_factory.mktemp("urdf") / "arm.urdf"
    write_urdf(load_robot("ur5e"), path, name="arm")
    root = ET.fromstring(path.read_text())
    j3 = next(j for j in root.findall("joint") if j.get("name") == "joint_3")
    j3.find("parent").set("link", "link_2b")
    ET.SubElement(root, "link", name="link_2b")
    fixed = ET.SubElement(root, "joint", name="spacer", type="fixed")
    ET.SubElement(fixed, "parent", link="link_2")
    ET.SubElement(fixed, "child", link="link_2b")
    ET.SubElement(fixed, "origin", xyz="0.01 0 0.02", rpy="0.1 0 0")
    ET.SubElement(root, "link", name="camera")
    side = ET.SubElement(root, "joint", name="camera_mount", type="fixed")
    ET.SubElement(side, "parent", link="link_1")
    ET.SubElement(side, "child", link="camera")
    link1 = next(lk for lk in root.findall("link") if lk.get("name") == "link_1")
    ET.SubElement(ET.SubElement(ET.SubElement(link1, "visual"), "geometry"), "box", size="0.1 0.1 0.1")
    path.write_text('<?xml version="1.0"?>\n<!-- the arm -->\n' + ET.tostring(root, encoding="unicode"))
    return path


@pytest.fixture(scope="module")
def urdf_stage(urdf_file):
    robot = URDFChain.from_urdf(urdf_file, tip="flange", tool=(0.0, 0.01, 0.05))
    return corrected(robot, 2e-3, seed=3, task="pose")  # offsets, origins, base, tool and tip_rpy


@pytest.mark.parametrize("with_source", [True, False])
def test_urdf_model_reproduces_the_stage(urdf_stage, urdf_file, with_source):
    exp = export_model(urdf_stage, "urdf", source=urdf_file if with_source else None)
    np.testing.assert_allclose(urdf_poses(exp.text, Q), transforms(urdf_stage.robot_, Q), atol=1e-9)
    root = ET.fromstring(exp.text.split("\n", 1)[1])
    links = {lk.get("name") for lk in root.findall("link")}
    if with_source:  # the robot's own file: its side branch, visuals, fixed joints and name stay
        assert {"camera", "link_2b", "measurement_frame", "measured_point"} <= links
        assert root.get("name") == "arm" and root.find("link/visual/geometry/box") is not None
        spacer = next(j for j in root.findall("joint") if j.get("name") == "spacer")
        assert spacer.find("origin").get("xyz") == "0.01 0 0.02"
    else:
        assert "camera" not in links and {"measurement_frame", "measured_point"} <= links


def test_export_refusals(urdf_stage, urdf_file, dh_stage, tmp_path):
    rng = np.random.default_rng(0)
    q, y = rng.uniform(-1, 1, (5, 6)), rng.uniform(-0.5, 0.5, (5, 3))
    with pytest.raises(ExportError, match="no parametric stage"):
        export_model(NominalModel(load_robot("ur5e")).fit(q, y), "urdf")
    with pytest.raises(ExportError, match="--format dh needs a model of a DH robot"):
        export_model(urdf_stage, "dh")
    with pytest.raises(ExportError, match="a DH robot has no URDF file"):
        export_model(dh_stage, "urdf", source=urdf_file)
    with pytest.raises(ExportError, match="already has a link named 'camera'"):
        export_model(urdf_stage, "urdf", source=urdf_file, sensor_link="camera")
    other = tmp_path / "other.urdf"
    write_urdf(load_robot("puma560"), other)
    with pytest.raises(ExportError, match="not the model's nominal robot"):
        export_model(urdf_stage, "urdf", source=other)
    with pytest.raises(ExportError, match="--format urdf needs a model of a URDF or DH robot"):
        export_model(corrected(PlanarChain((1.0, 0.5)), 1e-3), "urdf")


def test_unphysical_geometry_is_refused():
    """Offsets along parallel axes that cancel (d of joints 2 and 3 of a UR5e: +-150 m) predict like the
    nominal arm but would not read back as a robot."""
    est = corrected(load_robot("ur5e"), 0.0)
    delta = est.delta_.copy()
    labels = est.parameterization.labels
    delta[labels.index("d[1]")], delta[labels.index("d[2]")] = 150.0, -150.0
    est._set_state(delta, np.zeros_like(delta))
    for fmt in ("dh", "urdf"):
        with pytest.raises(ExportError, match="joint 2 d = 150 m is more than 100 m.*determine.* not physical"):
            export_model(est, fmt)


def test_exported_accuracy_of_a_hybrid():
    """The exported geometric part of parametric+diffeo-linear is its parametric stage, and its error is the
    stage's, not the full model's."""
    from diffeocal.robots.simulated import ElastoGeometricRR

    rng = np.random.default_rng(1)
    q, qt = rng.uniform(-np.pi, np.pi, (30, 2)), rng.uniform(-np.pi, np.pi, (40, 2))
    real = ElastoGeometricRR()
    robot = PlanarChain((1.0, 0.5))
    par = ParametricCalibrator(robot).fit(q, real(q))
    lin = DiffeoLinearCalibrator(par.robot_, joint_width=1.0, task_width=1.0, gamma=1.0, sigma=1e-4).fit(q, real(q))
    hyb = ParametricThenDiffeoLinear(robot, parametric={}, joint_width=1.0, task_width=1.0, gamma=1.0, sigma=1e-4)
    hyb.parametric_, hyb.second_, hyb.fitted_ = par, lin, True
    assert parametric_stage(hyb) is par
    acc = exported_accuracy(hyb, qt, real(qt))
    np.testing.assert_allclose(acc["exported"]["mean"], np.linalg.norm(par.predict(qt) - real(qt), axis=1).mean())
    assert acc["full"]["mean"] < 0.5 * acc["exported"]["mean"]


# --- the command --------------------------------------------------------------------------------------------

def test_cli_export(dh_stage, tmp_path):
    stage = corrected(load_robot("ur5e"), 1e-3, seed=5)
    model = tmp_path / "arm.dcal"
    stage.save(model)
    data = tmp_path / "test.csv"
    y = stage.predict(Q) + 1e-5
    write_csv(data, {**{f"q{i + 1}": Q[:, i] for i in range(6)}, **{c: y[:, i] for i, c in enumerate("xyz")}})
    out = tmp_path / "arm.urdf"
    res = runner.invoke(app, ["export", "--model", str(model), "--format", "urdf", "--out", str(out), "--data",
                              str(data), "--sensor-link", "tracker"])
    assert res.exit_code == 0, res.output
    assert "exported (geometric)" in res.output and "1x the full calibration's" in res.output
    said = " ".join(res.output.split())
    assert 'effort="0" velocity="0": the model knows no speeds' in said and "--robot" not in said  # (a DH model)
    T = urdf_poses(out.read_text(), Q, sensor="tracker")
    np.testing.assert_allclose(T[:, :3, 3], stage.predict(Q), atol=1e-9)
    toml = tmp_path / "arm.toml"
    res = runner.invoke(app, ["export", "--model", str(model), "--format", "dh", "--out", str(toml)])
    assert res.exit_code == 0, res.output
    assert "training RMS position error" in res.output
    np.testing.assert_allclose(transforms(load_robot(str(toml)), Q)[:, :3, 3], stage.predict(Q), atol=1e-12)
    res = runner.invoke(app, ["export", "--model", str(model), "--format", "dh", "--out", str(model)])
    assert res.exit_code == 2  # never over an input
    assert model.stat().st_size > 0
    # A model without a parametric stage: refused, naming what to do.
    rng = np.random.default_rng(2)
    qp = rng.uniform(-np.pi, np.pi, (10, 2))
    plain = tmp_path / "plain.dcal"
    DiffeoLinearCalibrator(PlanarChain((1.0, 0.5)), joint_width=1.0, task_width=1.0, gamma=1.0,
                           sigma=1e-4).fit(qp, rng.uniform(-1, 1, (10, 2))).save(plain)
    res = runner.invoke(app, ["export", "--model", str(plain), "--format", "urdf", "--out", str(tmp_path / "p.urdf")])
    assert res.exit_code == 2 and "no parametric stage" in res.output
    assert not (tmp_path / "p.urdf").exists()


def test_export_says_how_far_a_positions_only_fit_turned_the_flange(tmp_path):
    """A positions-only fit fixes the flange's turn only through the wrist's lever arms (an exploratory user's
    6-axis arm: 0.78 deg, a 100 mm tool 1.4 mm off, the nominal flange closer to the truth). ``flange_turn``
    measures it relative to the robot's base, whatever the sensor frame; export warns where it moves a point
    100 mm out by more than the exported model's error, and says it as information otherwise."""
    from diffeocal.calibrators.export import TOOL_LENGTH, flange_turn

    robot = load_robot("ur5e")
    stage = corrected(robot, 0.0)
    labels = list(stage.parameterization.labels)
    delta = np.zeros(len(labels))
    delta[labels.index("alpha[4]")] = 0.01
    for k in ("base.rx", "base.rz", "base.tx"):  # a sensor frame turned and moved: not the flange's turn
        delta[labels.index(k)] = 0.2
    stage._set_state(delta, np.zeros(len(labels)))
    turn = flange_turn(stage)
    np.testing.assert_allclose([turn["mean_deg"], turn["max_deg"]], np.degrees(0.01), rtol=1e-6)
    np.testing.assert_allclose(turn["tool_m"], TOOL_LENGTH * 2 * np.sin(0.005), rtol=1e-6)
    assert flange_turn(corrected(robot, 0.0))["max_deg"] < 1e-6
    assert flange_turn(corrected(robot, 0.0, task="pose")) is None  # poses measure the turn
    # a prismatic joint without limits: no postures to draw unless given (export once crashed after writing)
    from diffeocal.robots import DHChain

    rrp = DHChain(a=np.array([0.3, 0.2, 0.0]), alpha=np.array([0.0, np.pi / 2, 0.0]), d=np.array([0.1, 0.0, 0.1]),
                  theta=np.zeros(3), revolute=(True, True, False))
    assert flange_turn(corrected(rrp, 1e-3)) is None
    assert flange_turn(corrected(rrp, 1e-3), np.array([[0.1, 0.2, 0.05], [0.3, -0.2, 0.1]]))["max_deg"] > 0
    for est, name, says in ((stage, "turned", "note: the exported flange is turned 0.573 deg"),
                            (corrected(robot, 0.0), "straight", "the exported flange is turned 0 deg")):
        model, data = tmp_path / f"{name}.dcal", tmp_path / f"{name}.csv"
        est.save(model)
        y = est.predict(Q) + 1e-5
        write_csv(data, {**{f"q{i + 1}": Q[:, i] for i in range(6)}, **{c: y[:, i] for i, c in enumerate("xyz")}})
        res = runner.invoke(app, ["export", "--model", str(model), "--format", "urdf", "--out",
                                  str(tmp_path / f"{name}.urdf"), "--data", str(data)])
        text = " ".join(res.output.split())
        assert res.exit_code == 0 and says in text, text
        assert ("positions cannot tell" in text) == (name == "turned") and "warning" not in text
        assert "a point 100 mm out on the flange moves" in text


def test_the_fit_settles_what_the_measurements_did_not_determine_and_export_warns_where_it_could_not(
        tmp_path, monkeypatch):
    """From positions alone a UR5e's last twist and joint 6's offset are undetermined (against the tool point):
    the LM turned them by 0.15 rad each, which an exported URDF carried. The fit now takes what the data left
    undetermined back to the nominal geometry at no cost in fit; export warns where a model still holds some
    (here a fit with the settling switched off, as a model whose settling was refused)."""
    from diffeocal.calibrators import parametric
    from diffeocal.calibrators.export import undetermined_part
    from diffeocal.robots.simulated import ElastoGeometricArm

    real = ElastoGeometricArm(seed=0)
    q, q_new = real.sample(60, seed=1), real.sample(200, seed=2)
    settled = ParametricCalibrator(load_robot("ur5e")).fit(q, real(q))
    monkeypatch.setattr(parametric, "SETTLE_ROUNDS", 0)
    loose = ParametricCalibrator(load_robot("ur5e")).fit(q, real(q))
    labels = settled.parameterization.labels
    for name in ("alpha[5]", "theta[5]"):
        i = labels.index(name)
        assert abs(loose.delta_[i]) > 0.05 and abs(settled.delta_[i]) < 1e-4, name
    assert settled.report_["settled"] >= 1 and loose.report_["settled"] == 0
    # the same fit: training error and predictions on new postures
    assert settled.report_["train_rms"] == pytest.approx(loose.report_["train_rms"], rel=1e-3)
    assert np.abs(settled.predict(q_new) - loose.predict(q_new)).max() < 1e-6
    assert undetermined_part(settled) == {}
    part = undetermined_part(loose)
    assert set(list(part)[:2]) == {"alpha[5]", "theta[5]"} and set(part) <= set(loose.selected)
    for name, stage in (("settled", settled), ("loose", loose)):
        stage.save(tmp_path / f"{name}.dcal")
        res = runner.invoke(app, ["export", "--model", str(tmp_path / f"{name}.dcal"), "--format", "urdf", "--out",
                                  str(tmp_path / f"{name}.urdf")])
        assert res.exit_code == 0, res.output
        said = " ".join(res.output.split())
        assert ("did not determine some combinations" in said) == (name == "loose"), said
    assert "alpha[5]" in said or "theta[5]" in said
    # a model whose every combination is determined: no warning
    rigid = ParametricCalibrator(load_robot("ur5e"), ["base"]).fit(q, real(q))
    assert undetermined_part(rigid) == {}


def test_export_writes_the_least_squares_geometry_where_the_model_reidentified_it_by_gls(tmp_path):
    """Beneath a diffeo stage the geometry is re-identified by generalized least squares, right only with the
    kernel stage on top: a wide task kernel took over a near-constant part, and the exported GLS geometry of a
    UR5e erred 1.10 mm held out where its least-squares fit erred 0.21 mm (200 postures). The hybrid keeps the
    least-squares fit; export writes it, and the model file keeps it."""
    from diffeocal.robots.simulated import ElastoGeometricArm, measurement_noise, sample_configurations

    real = ElastoGeometricArm(seed=0)
    q = sample_configurations(200, real.lower, real.upper, seed=1)
    y = measurement_noise(real(q), sigma=20e-6, seed=101)
    q_test = sample_configurations(100, real.lower, real.upper, seed=2)
    cal = ParametricThenDiffeoLinear(load_robot("ur5e"), auto=True).fit(q, y)
    gls, ols = cal.parametric_, getattr(cal.parametric_, "least_squares_", None)
    assert gls.report_["generalized_check"]["kept"] and isinstance(ols, ParametricCalibrator)
    assert parametric_stage(cal) is ols and not ols.report_.get("generalized")
    held_out = {name: float(np.mean(np.linalg.norm(s.predict(q_test) - real(q_test), axis=1)))
                for name, s in (("gls", gls), ("ols", ols))}
    assert held_out["ols"] < held_out["gls"], held_out
    exp = export_model(cal, "dh")
    assert exp.stage is ols
    cal.save(tmp_path / "m.dcal")
    back = load_model(tmp_path / "m.dcal")
    np.testing.assert_array_equal(back.parametric_.least_squares_.delta_, ols.delta_)
    np.testing.assert_array_equal(back.parametric_.delta_, gls.delta_)
    assert export_model(back, "dh").text == exp.text
    res = runner.invoke(app, ["export", "--model", str(tmp_path / "m.dcal"), "--format", "dh", "--out",
                              str(tmp_path / "m.toml")])
    assert res.exit_code == 0 and "its least-squares fit" in " ".join(res.output.split()), res.output
    # a model file from before: no least-squares arrays, so the model's own geometry is exported as it was
    from diffeocal.io.modelfile import read_model

    meta, arrays = read_model(tmp_path / "m.dcal")
    old = type(back)._restore(back.robot, meta["config"], meta["report"],
                              {k: v for k, v in arrays.items() if not k.startswith("least_squares.")})
    assert getattr(old.parametric_, "least_squares_", None) is None and parametric_stage(old) is old.parametric_
    np.testing.assert_array_equal(parametric_stage(old).delta_, gls.delta_)
