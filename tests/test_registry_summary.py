"""The one method registry (diffeocal.methods), every estimator's summary() record, and the frame-aware
predict_in / jacobian_in that the command line uses."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import jax
import numpy as np
import pytest

from diffeocal import methods
from diffeocal.calibrators import build, load_model
from diffeocal.calibrators.summary import FitSummary, Note
from diffeocal.robots import load_robot


def test_registry_tables_are_derived_and_consistent():
    assert set(methods.COMPARED_BY_DEFAULT) < set(methods.ALL)
    assert "auto" not in methods.COMPARED_BY_DEFAULT and not set(methods.RIGID) & set(methods.COMPARED_BY_DEFAULT)
    for name, m in methods.REGISTRY.items():
        assert m.name == name
        assert m.flow <= m.diffeo  # every flow method has the diffeo options
        assert (name in methods.WITH_PARAMS) == (m.first is not None)
        assert m.poses == ("gp" not in name)
        if m.with_frames is not None:
            framed = methods.get(m.with_frames)
            assert framed.first == "rigid" and framed.kernel == m.kernel
    with pytest.raises(ValueError, match="unknown method 'magic': choose among nominal"):
        methods.get("magic")


def test_cli_option_tables_come_from_the_registry():
    from diffeocal.cli.options import METHOD_HELP, METHOD_OPTIONS

    assert METHOD_OPTIONS["--flow"] == methods.WITH_FLOW and METHOD_OPTIONS["--sigma"] == methods.WITH_DIFFEO
    for name in methods.ALL:
        if name not in ("nominal", "auto"):
            assert name in METHOD_HELP


def test_registry_and_command_line_load_without_jax():
    """``diffeocal --help`` must stay quick: the registry and the CLI's option tables are plain data."""
    code = "import sys, diffeocal.methods, diffeocal.cli.options; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_build_refuses_what_a_method_cannot_do(rr):
    with pytest.raises(ValueError, match="needs a spatial robot"):
        build("rigid+diffeo", rr)
    with pytest.raises(NotImplementedError, match="fits positions only"):
        build("gp", rr, task={"task": "pose"})
    with pytest.raises(NotImplementedError, match="fits positions only"):
        build("gp", rr, task="pose")  # the string form its docstring gives
    assert build("parametric+diffeo-linear", load_robot("ur5e"), task="pose").get_params()["task"] == "pose"
    with pytest.raises(TypeError, match="task must be"):
        build("parametric", rr, task=3)


@pytest.fixture(scope="module")
def planar_fits():
    """Small fits of the planar methods (fixed kernels where a kernel stage needs them: the summary is about
    the record, not the accuracy), and one ``auto`` fit."""
    from diffeocal.robots.simulated import ElastoGeometricRR
    from diffeocal.robots import PlanarChain

    rng = np.random.default_rng(3)
    q = rng.uniform(-np.pi, np.pi, (18, 2))
    y = ElastoGeometricRR()(q) + rng.normal(0, 1e-4, (18, 2))
    robot = PlanarChain((1.0, 0.5))
    fits = {}
    for name in ("nominal", "parametric", "gp", "parametric+gp", "diffeo-linear", "parametric+diffeo-linear",
                 "diffeo", "parametric+diffeo"):
        diffeo = {"sigma": 1e-3} if methods.get(name).diffeo else None
        fits[name] = build(name, robot, diffeo=diffeo).fit(q, y)
    fits["auto"] = build("auto", robot, diffeo={"nonlinear": False}).fit(q, y)
    return fits


def test_every_method_summarizes_its_fit(planar_fits):
    for name, est in planar_fits.items():
        s = est.summary()
        assert isinstance(s, FitSummary)
        m = methods.get(name)
        assert s.method == (est.chosen_.method if name == "auto" else name)
        assert (s.kernels is not None) == m.diffeo, name
        assert (s.parameters is not None) == (m.first is not None), name  # planar: lengths and offsets
        assert (s.choice is not None) == (name == "auto"), name
        if m.flow and name != "auto":  # this auto stops at its linearization (nonlinear=False)
            converged, message = s.solver
            assert converged is True and "converged" in message
        notes = s.notes()
        assert all(isinstance(n, Note) and n.level in ("info", "note", "warning") and n.text for n in notes)
    auto = planar_fits["auto"].summary()
    assert auto.kernels.loo_rms is not None and auto.kernels.loo_rms > 0  # chosen by leave-one-out
    assert auto.notes()[0].text.startswith(f"auto: fitted {auto.method}; ")
    assert planar_fits["diffeo"].summary().kernels.loo_rms is None  # given, not chosen


def test_summary_of_a_saved_model(planar_fits, tmp_path):
    for name in ("parametric+diffeo", "diffeo-linear", "parametric"):
        planar_fits[name].save(tmp_path / "m.dcal")
        s = load_model(tmp_path / "m.dcal").summary()
        assert s.method == name
        before = planar_fits[name].summary()
        if before.parameters is not None:
            assert s.parameters.values == before.parameters.values
        # what the fit chose and found reads back from the file's report (a kernel model's notes were lost);
        # the solver's own report is not kept
        solver = before.solver[1] if before.solver else None
        assert {n.text for n in before.notes() if n.text != solver} <= {n.text for n in s.notes()}, name
    from diffeocal.calibrators import DiffeoLinearCalibrator
    from diffeocal.datasets import rr_paper

    bench = rr_paper(n_grid=6, noise=1e-4, n_test=10)
    chosen = DiffeoLinearCalibrator(load_robot("planar-rr"), auto=True).fit(bench.x_train, bench.y_train)
    chosen.save(tmp_path / "c.dcal")
    after = [n.text for n in load_model(tmp_path / "c.dcal").summary().notes()]
    assert [n.text for n in chosen.summary().notes()] == after and any(t.startswith("chosen: joint widths")
                                                                       for t in after)


def test_outlier_flags_name_the_rows_given():
    from diffeocal.calibrators.summary import Outliers

    s = FitSummary("parametric", outliers=Outliers((3, 7), 0.002))
    (warning,) = [n for n in s.notes(lambda idx: f"line(s) {', '.join(str(i + 2) for i in idx)} of d.csv")]
    assert warning.level == "warning" and "line(s) 5, 9 of d.csv" in warning.text and "2 mm" in warning.text
    behind = s.join(FitSummary("diffeo"), "parametric+diffeo")
    assert behind.outliers.behind_kernel and "kernel stage" in behind.notes()[0].text
    # A kernel stage that judged the measurements itself: the rows it does not flag are error it models, said
    # as such, not warned about (clean data of a 6-axis arm had 28 of 1000 such rows)
    judged = s.join(FitSummary("diffeo", robust=("huber", (7,))), "parametric+diffeo")
    notes = judged.notes(lambda idx: f"line(s) {', '.join(str(i + 2) for i in idx)} of d.csv")
    (warning,) = [n for n in notes if n.level == "warning"]
    assert "line(s) 9 of d.csv" in warning.text and "line(s) 5" not in warning.text
    (modelled,) = [n for n in notes if "kernel stage models" in n.text]
    assert modelled.level == "info" and modelled.text.startswith("1 measurement(s)")
    clean = s.join(FitSummary("diffeo", robust=("huber", ())), "parametric+diffeo")
    assert not [n for n in clean.notes() if n.level == "warning"]



def test_a_parameter_that_trades_off_is_not_also_called_identified():
    """On five planar postures three parameters were listed as identified and as not separately identifiable:
    a value in a null-space combination is one of many, listed once, among those."""
    from diffeocal.calibrators.summary import Parameters

    p = Parameters({"lengths[0]": 1.04, "lengths[1]": 0.498, "offsets[0]": 0.04}, {"lengths[1]": 0.0085},
                   ("lengths[0]", "offsets[0]", "base.x"), 1)
    (ident,) = [n.text for n in FitSummary("parametric", parameters=p).notes() if n.text.startswith("identified")]
    assert ident == "identified: lengths[1] 0.498 +- 0.0085"
    (traded,) = [n.text for n in FitSummary("parametric", parameters=p).notes() if "not separately" in n.text]
    assert traded.endswith("3 parameter(s): lengths[0], offsets[0], base.x")
    none = Parameters({"lengths[0]": 1.04}, {}, ("lengths[0]",), 1)
    assert not [n for n in FitSummary("parametric", parameters=none).notes() if n.text.startswith("identified")]


def test_kernel_limits_are_notes_on_the_nominal_model_and_information_behind_a_geometry():
    """The widest task kernel on the nominal model may be a frame it lacks (a note); behind a parametric stage,
    which identifies the frames, the same limit is what clean data give (information)."""
    from diffeocal.calibrators.summary import Kernels

    wide = "task width 46 at its upper limit 46 (the widest task kernel allowed)"
    k = Kernels((0.2, 0.2), 46.0, 0.1, 1e-3, loo_rms=1e-4, at_limits=(wide,), bounded=("gamma 0.1 at its lower limit",))
    alone = FitSummary("diffeo", kernels=k).notes()
    assert [n.level for n in alone if wide in n.text] == ["note"]
    assert [n.level for n in alone if "gamma 0.1 at its lower limit" in n.text] == ["info"]
    behind = FitSummary("parametric").join(FitSummary("diffeo", kernels=k), "parametric+diffeo").notes()
    assert [n.level for n in behind if wide in n.text] == ["info"] and not [n for n in behind if n.level == "note"]

def test_a_fit_through_the_measurements_is_said_to_be_no_measure_of_accuracy():
    """On the real TIAGo set, rigid+diffeo-linear fits 34 noisy postures to 8.5e-12 m (3.3 mm left out)."""
    from diffeocal.calibrators.summary import Kernels

    s = FitSummary("diffeo-linear", kernels=Kernels((1.0,), 0.1, 8.0, 1e-4, loo_rms=3.3e-3))
    note = s.interpolation_note(8.5e-12)
    assert note.level == "info" and "passes through the measurements" in note.text and "3.30e-03" in note.text
    assert s.interpolation_note(1e-3) is None  # a third of the leave-one-out error: an ordinary fit
    assert FitSummary("diffeo-linear", kernels=Kernels((1.0,), 0.1, 8.0, 1e-4)).interpolation_note(0.0) is None
    assert FitSummary("parametric").interpolation_note(0.0) is None  # no leave-one-out error to compare with


@pytest.fixture(scope="module")
def ur5e_in_a_sensor_frame():
    """A UR5e measured by a tracker turned 30 degrees and shifted: positions and full poses."""
    from scipy.spatial.transform import Rotation

    from diffeocal.robots import load_robot
    from diffeocal.core.so3 import np_apply_frame, np_transform_to_pose

    robot = load_robot("ur5e")
    S = np.eye(4)
    S[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.5]).as_matrix()
    S[:3, 3] = [0.8, -0.3, 0.2]
    q = np.random.default_rng(0).uniform(-np.pi, np.pi, (30, 6))
    poses = np_apply_frame(S, np_transform_to_pose(np.asarray(jax.vmap(robot.transform)(q))))
    return robot, S, q, poses


@pytest.mark.parametrize("task", ["position", "pose"])
def test_predict_and_jacobian_in_the_base_frame(ur5e_in_a_sensor_frame, task):
    """The rigid fit recovers S; predict_in(base) undoes it (positions and poses); jacobian_in(base) is the
    derivative of predict_in(base), checked by central differences."""
    from diffeocal.calibrators import RigidFrames

    robot, S, q, poses = ur5e_in_a_sensor_frame
    y = poses if task == "pose" else poses[:, :3]
    est = RigidFrames(robot, task=task).fit(q, y)
    assert est.has_sensor_frame
    np.testing.assert_allclose(est.sensor_from_base_, S, atol=1e-8)
    base = est.predict_in(q, "base")
    nominal = np.asarray(jax.vmap(robot.fk)(q))
    np.testing.assert_allclose(base[:, :3], nominal, atol=1e-8)
    J = est.jacobian_in(q[:3], "base")
    h = 1e-6
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = h
        fd = (est.predict_in(q[:3] + dq, "base")[:, :3] - est.predict_in(q[:3] - dq, "base")[:, :3]) / (2 * h)
        np.testing.assert_allclose(J[:, :3, j], fd, atol=1e-6)
    with pytest.raises(ValueError, match="frame must be"):
        est.predict_in(q, "world")


def test_evaluate_puts_the_nominal_model_in_the_identified_frame(ur5e_in_a_sensor_frame):
    from diffeocal.calibrators import RigidFrames
    from diffeocal.compare import evaluate_model

    robot, S, q, poses = ur5e_in_a_sensor_frame
    scores = evaluate_model(RigidFrames(robot, task="pose").fit(q, poses), q, poses)
    (nominal, calibrated) = scores["positions"]
    assert nominal == "nominal (in the identified sensor frame, nominal tool point)" and calibrated == "calibrated (rigid)"
    assert scores["positions"][nominal]["max"] < 1e-8 and scores["orientation_deg"][calibrated]["max"] < 1e-6
    positions_only = build("rigid", robot).fit(q, poses[:, :3])
    with pytest.raises(ValueError, match="full-pose evaluation"):
        evaluate_model(positions_only, q, poses)


def test_frames_summary(ur5e_in_a_sensor_frame):
    from diffeocal.calibrators import RigidFrames

    robot, S, q, poses = ur5e_in_a_sensor_frame
    s = RigidFrames(robot, task="pose").fit(q, poses).summary()
    np.testing.assert_allclose(s.frames.sensor_from_base, S, atol=1e-8)
    assert s.frames.tool is not None and s.frames.rpy_field == "tool_rpy"
    text = " ".join(n.text for n in s.notes())
    assert "sensor frame: robot base origin at (0.80000, -0.30000, 0.20000) m" in text
    assert dataclasses.replace(s, frames=None).notes() != s.notes()


def test_the_parametric_solver_outcome_is_said_in_words(planar_fits):
    """SciPy's "`ftol` termination condition is satisfied." reached the command line as it was."""
    texts = [n.text for n in planar_fits["parametric"].summary().notes()]
    (said,) = [t for t in texts if t.startswith("Levenberg-Marquardt")]
    assert "converged" in said and "evaluations" in said and not any("`" in t for t in texts)
