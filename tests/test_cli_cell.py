"""The command line in a real cell (issue: sensor frames, reports that say what they see): a nominal model in
another frame than the measurements is named, hyperparameters on a limit of their search are reported."""

import dataclasses

import numpy as np
import pytest

from cli_matrix import invoke


@pytest.fixture(scope="module")
def tracker_case(tmp_path_factory):
    """A UR5e measured by a tracker 2 m away and turned 60 degrees: the nominal model is metres off."""
    import jax
    from scipy.spatial.transform import Rotation

    from diffeocal.io.data import write_measurements
    from diffeocal.robots import load_robot

    d = tmp_path_factory.mktemp("tracker")
    r = load_robot("ur5e")
    rng = np.random.default_rng(2)
    q = rng.uniform(-np.pi, np.pi, (30, 6))
    R = Rotation.from_rotvec([0.1, 0.2, np.radians(60)])
    y = R.apply(np.array(jax.vmap(r.fk)(q))) + np.array([2.0, -1.0, 0.3]) + rng.normal(0, 2e-5, (30, 3))
    write_measurements(d / "train.csv", q, y)
    return d


def test_measurements_in_another_frame_get_the_rigid_frames_first(tracker_case, tmp_path):
    r = invoke("calibrate", "--robot", "ur5e", "--data", tracker_case / "train.csv", "--out", tmp_path / "m.dcal",
               "--method", "diffeo-linear")
    assert r.exit_code == 0, r.output
    out = " ".join(r.output.split())
    assert "look like they are in another frame" in out and "fitting rigid+diffeo-linear" in out
    assert "a rigid motion (61.4 deg" in out  # |(0.1, 0.2, pi/3)| = 1.071 rad
    from diffeocal.calibrators import load_model

    cal = load_model(tmp_path / "m.dcal")
    assert cal.method == "rigid+diffeo-linear"
    np.testing.assert_allclose(cal.sensor_from_base_[:3, 3], [2.0, -1.0, 0.3], atol=1e-3)


def test_another_frame_is_found_with_a_marker_far_from_the_nominal_tool():
    """A marker 8 cm from the nominal tool point, seen by a camera 0.5 m away: the motion alone leaves 8 cm
    (under the 10x rule), the motion with the marker's offset the noise."""
    import jax
    from scipy.spatial.transform import Rotation

    from diffeocal.calibrators.frames import FRAME_GAIN, align_frames, kabsch, other_frame_evidence
    from diffeocal.robots import load_robot

    r = load_robot("ur5e")
    rng = np.random.default_rng(4)
    q = rng.uniform(-np.pi, np.pi, (40, 6))
    T = np.array(jax.vmap(r.transform)(q))
    marker = np.array([0.05, -0.04, 0.05])  # in the frame transform() gives
    pts = np.einsum("nab,b->na", T[:, :3, :3], marker) + T[:, :3, 3]
    R0 = Rotation.from_rotvec([0.0, 0.1, 0.4])
    y = R0.apply(pts) + np.array([0.3, 0.4, 0.1]) + rng.normal(0, 1e-4, (40, 3))
    nominal = np.array(jax.vmap(r.fk)(q))
    R, t = kabsch(nominal, y)
    rms = np.sqrt(np.mean(np.sum((y - nominal) ** 2, axis=1)))
    assert rms < FRAME_GAIN * np.sqrt(np.mean(np.sum((y - nominal @ R.T - t) ** 2, axis=1)))
    S, _, left = align_frames(r, q, y)
    assert left < 3e-4
    np.testing.assert_allclose(S[:3, :3], R0.as_matrix(), atol=1e-3)
    assert "with the measured point's offset on the last link" in other_frame_evidence(r, q, y)
    # the same marker seen in the robot's own frame: the offset alone explains it, no other frame
    assert other_frame_evidence(r, q, pts + rng.normal(0, 1e-4, (40, 3))) is None


def test_frame_base_fits_as_told_and_parametric_without_base_is_warned(tracker_case, tmp_path):
    r = invoke("calibrate", "--robot", "ur5e", "--data", tracker_case / "train.csv", "--out", tmp_path / "m.dcal",
               "--method", "diffeo-linear", "--frame", "base")
    assert r.exit_code == 0 and "another frame" not in r.output, r.output
    r = invoke("calibrate", "--robot", "ur5e", "--data", tracker_case / "train.csv", "--out", tmp_path / "p.dcal",
               "--method", "parametric", "--params", "a,d")
    assert r.exit_code == 0 and "leaves that frame out: add base" in " ".join(r.output.split()), r.output
    r = invoke("calibrate", "--robot", "ur5e", "--data", tracker_case / "train.csv", "--out", tmp_path / "p.dcal",
               "--method", "parametric", "--params", "a,d", "--frame", "sensor")
    assert r.exit_code == 2 and "add base" in r.output


def test_compare_in_a_sensor_frame(tracker_case, tmp_path):
    """compare takes rigid and rigid+X, --params, and fits the nominal-frame methods with the frames first."""
    import json

    r = invoke("compare", "--robot", "ur5e", "--data", tracker_case / "train.csv", "--test",
               tracker_case / "train.csv", "--out", tmp_path / "cmp", "--methods", "nominal,rigid,diffeo-linear,parametric",
               "--params", "base,tool,d")
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert list(res["methods"]) == ["rigid", "rigid+diffeo-linear", "parametric"]
    assert res["methods"]["rigid"]["test"]["mean"] < 1e-4  # the tracker's frame found: only noise is left
    assert "fitted with the rigid frames first" in " ".join(r.output.split())


def test_values_on_a_limit_of_the_search_are_reported(rr, small_bench):
    from diffeocal.core.hyper import describe_limits, select_hyperparameters

    sel = select_hyperparameters(rr, small_bench.x_train, small_bench.y_train,
                                 limits={"gamma": (0.5, 0.5 * 1.001), "joint_width": (0.2, 20.0),
                                         "task_width": (0.01, 100.0)})
    assert ("gamma", "lower", pytest.approx(0.5, rel=0.01)) in [(p, s, v) for p, s, v, _, _ in sel.at_limits] or \
        ("gamma", "upper", pytest.approx(0.5, rel=0.01)) in [(p, s, v) for p, s, v, _, _ in sel.at_limits]
    described = describe_limits(sel)
    text = [t for t, _ in described]
    assert any(t.startswith("gamma 0.5") and "limit" in t for t in text)
    # A gamma on its limit is information; the widest task kernel (a frame offset?) is a note to the user.
    assert not any(worth for t, worth in described if t.startswith("gamma"))
    wide = dataclasses.replace(sel, at_limits=(("joint_width", "lower", 0.2, 0.2, (0,)),
                                               ("joint_width", "lower", 0.2, 0.2, (1,)),
                                               ("task_width", "upper", 46.0, 46.0, ())))
    mixed = dataclasses.replace(sel, at_limits=(("joint_width", "lower", 0.2, 0.2, (0,)),
                                                ("joint_width", "lower", 4e-4, 4e-4, (1,))))
    assert [t.split(" at ")[0] for t, _ in describe_limits(mixed)] == ["joint width of q1 0.2",
                                                                        "joint width of q2 0.0004"]
    assert describe_limits(wide, ["a", "b"]) == [
        ("joint width of a, b 0.2 at its lower limit 0.2 (the widest joint kernels allowed: a joint width is the "
         "torus kernel's concentration, larger is narrower)", False),
        ("task width 46 at its upper limit 46 (the widest task kernel allowed: a correction nearly constant over "
         "the workspace (a frame offset the nominal model lacks?))", True)]
    assert sel.to_dict()["at_limits"][0]["parameter"] in ("gamma", "joint_width", "task_width", "sigma")
    free = select_hyperparameters(rr, small_bench.x_train, small_bench.y_train, max_iter=0)
    assert all(p != "gamma" for p, *_ in free.at_limits)  # the paper's gamma = 8 starts inside its box


def test_calibrate_notes_values_on_a_limit(tracker_case, tmp_path):
    """The tracker case fitted by kernels alone: the task kernel is pushed to its widest (the issue's 46 m^2)."""
    r = invoke("calibrate", "--robot", "ur5e", "--data", tracker_case / "train.csv", "--out", tmp_path / "m.dcal",
               "--method", "diffeo-linear", "--frame", "base")
    out = " ".join(r.output.split())
    assert "note: on a limit of the search:" in out, out
    from diffeocal.io.modelfile import read_model

    meta, _ = read_model(tmp_path / "m.dcal")
    assert meta["report"]["selection"]["at_limits"] and meta["report"]["selection"]["limits"]["gamma"] == [0.1, 100.0]


def test_outlier_flags_of_the_first_stage_say_what_they_may_be(tracker_case, tmp_path):
    """A gross error on line 6: the rigid stage's leave-one-out flags it by the user's file line, and behind a
    kernel stage the warning says it may be unmodelled error rather than a bad measurement."""
    text = (tracker_case / "train.csv").read_text().splitlines()
    cells = text[5].split(",")
    cells[-1] = repr(float(cells[-1]) + 0.05)  # 5 cm off in z
    text[5] = ",".join(cells)
    (tmp_path / "bad.csv").write_text("\n".join(text) + "\n")
    r = invoke("calibrate", "--robot", "ur5e", "--data", tmp_path / "bad.csv", "--out", tmp_path / "m.dcal",
               "--method", "rigid+diffeo-linear")
    assert r.exit_code == 0, r.output
    out = " ".join(r.output.split())
    assert "large leave-one-out residual of the parametric stage" in out and "line(s) 6 of" in out
    assert "error that the geometry does not model and the kernel stage does" in out
    r = invoke("calibrate", "--robot", "ur5e", "--data", tmp_path / "bad.csv", "--out", tmp_path / "m.dcal",
               "--method", "rigid", "--exclude", "3")
    out = " ".join(r.output.split())
    assert "line(s) 6 of" in out and "error that the model lacks" in out  # still the file's own line numbers
