"""What a new user gets wrong, and what the tool then says (an exploratory session's findings, 2026-12-24): each a
clear refusal that names the option or file, or the right result, never an internal error or silent nonsense."""

from __future__ import annotations

import json
import zipfile

import jax
import numpy as np
import pytest

from cli_matrix import invoke
from diffeocal.io.data import write_csv, write_measurements


@pytest.fixture(scope="module")
def planar(tmp_path_factory):
    """The paper's arm, 40 noisy postures to fit, 20 to test, and a parametric model of it."""
    from diffeocal.robots.simulated import ElastoGeometricRR

    d = tmp_path_factory.mktemp("user-errors")
    rng = np.random.default_rng(3)
    real = ElastoGeometricRR()
    q, qt = rng.uniform(-np.pi, np.pi, (40, 2)), rng.uniform(-np.pi, np.pi, (20, 2))
    write_measurements(d / "train.csv", q, real(q) + rng.normal(0, 1e-5, (40, 2)))
    write_measurements(d / "test.csv", qt, real(qt))
    r = invoke("calibrate", "--robot", "planar-rr", "--data", d / "train.csv", "--method", "parametric", "--out",
               d / "par.dcal")
    assert r.exit_code == 0, r.output
    return d


def _said(r) -> str:
    return " ".join(r.output.split())


def test_calibrate_nominal_is_refused_before_any_fit(planar, tmp_path):
    r = invoke("calibrate", "--robot", "planar-rr", "--data", planar / "train.csv", "--method", "nominal", "--out",
               tmp_path / "n.dcal")
    assert r.exit_code == 2 and "method nominal fits nothing and saves no model" in _said(r)
    assert "training error" not in r.output and not (tmp_path / "n.dcal").exists()


def test_calibrate_never_replaces_a_file_that_is_not_a_model(planar, tmp_path):
    csv = tmp_path / "other.csv"
    csv.write_text((planar / "test.csv").read_text())
    before = csv.read_bytes()
    r = invoke("calibrate", "--robot", "planar-rr", "--data", planar / "train.csv", "--method", "parametric", "--out",
               csv)
    assert r.exit_code == 2 and "exists and is not a diffeocal model file" in _said(r)
    assert csv.read_bytes() == before
    # a model file is replaced as before (atomically)
    model = tmp_path / "m.dcal"
    for _ in range(2):
        r = invoke("calibrate", "--robot", "planar-rr", "--data", planar / "train.csv", "--method", "parametric",
                   "--out", model)
        assert r.exit_code == 0, r.output
    assert zipfile.is_zipfile(model)


def test_compare_warns_when_its_test_file_is_the_training_file(planar, tmp_path):
    r = invoke("compare", "--robot", "planar-rr", "--data", planar / "train.csv", "--test", planar / "train.csv",
               "--methods", "nominal,parametric", "--out", tmp_path / "cmp")
    assert r.exit_code == 0 and "is the training file: the errors below are training errors" in _said(r)
    assert "--folds" in _said(r)


def test_check_refuses_a_negative_repeat_tolerance(planar):
    r = invoke("check", "--robot", "planar-rr", "--data", planar / "train.csv", "--repeat-tol", "-1")
    assert r.exit_code == 2 and "--repeat-tol must be at least 0" in _said(r)


def test_export_names_the_file_type_robot_reads(tmp_path):
    from diffeocal.calibrators import ParametricCalibrator
    from diffeocal.robots import ur5e

    import jax

    from diffeocal.robots import load_robot

    q = np.random.default_rng(0).uniform(-2, 2, (20, 6))
    cal = ParametricCalibrator(ur5e()).fit(q, np.asarray(jax.vmap(ur5e().fk)(q)) + 1e-3)
    cal.save(tmp_path / "m.dcal")
    r = invoke("export", "--model", tmp_path / "m.dcal", "--format", "dh", "--out", tmp_path / "x.dh")
    assert r.exit_code == 2 and "name the file x.toml" in _said(r) and not (tmp_path / "x.dh").exists()
    r = invoke("export", "--model", tmp_path / "m.dcal", "--format", "dh", "--out", tmp_path / "x.toml")
    assert r.exit_code == 0, r.output
    assert load_robot(str(tmp_path / "x.toml")).n_joints == 6  # what --robot reads


def test_ik_refuses_metre_targets_read_as_millimetres(planar, tmp_path):
    r = invoke("ik", "--model", planar / "par.dcal", "--targets", planar / "test.csv", "--out", tmp_path / "q.csv",
               "--units", "mm")
    assert r.exit_code == 2 and "drop --units mm" in _said(r) and not (tmp_path / "q.csv").exists()


def test_ik_reads_predicts_output_back(planar, tmp_path):
    """predict's Jacobian and std columns beside the positions are ignored by ik, as its help says."""
    r = invoke("calibrate", "--robot", "planar-rr", "--data", planar / "train.csv", "--method", "diffeo-linear",
               "--out", tmp_path / "d.dcal")
    assert r.exit_code == 0, r.output
    r = invoke("predict", "--model", tmp_path / "d.dcal", "--joints", planar / "test.csv", "--out",
               tmp_path / "y.csv", "--jacobian", "--std")
    assert r.exit_code == 0, r.output
    assert "dx_dq1" in (tmp_path / "y.csv").read_text().splitlines()[0]
    r = invoke("ik", "--model", tmp_path / "d.dcal", "--targets", tmp_path / "y.csv", "--out", tmp_path / "q.csv")
    assert r.exit_code == 0 and "reached 20 of 20" in _said(r), r.output


@pytest.mark.parametrize("method", ["parametric", "diffeo-linear"])
def test_ik_keeps_the_asked_elbow_branch_beyond_the_nominal_reach(planar, tmp_path, method):
    """The real arm reaches 1.6 m, the nominal 1.5 m: there the analytic start is the stretched arm (q2 = 0)
    and the iteration left it on either side. Both branches reach these targets (the model's own predictions
    at postures on each branch); each solution is on --elbow, at the posture the target came from."""
    model = planar / "par.dcal"
    if method != "parametric":
        model = tmp_path / "d.dcal"
        r = invoke("calibrate", "--robot", "planar-rr", "--data", planar / "train.csv", "--method", method,
                   "--out", model)
        assert r.exit_code == 0, r.output
    q1 = np.linspace(-3.0, 3.0, 12)
    for elbow in (1, -1):
        truth = np.stack([q1, elbow * np.linspace(0.1, 0.4, 12)], axis=1)
        write_csv(tmp_path / "truth.csv", {"q1": truth[:, 0], "q2": truth[:, 1]})
        r = invoke("predict", "--model", model, "--joints", tmp_path / "truth.csv", "--out", tmp_path / "t.csv")
        assert r.exit_code == 0, r.output
        y = np.loadtxt(tmp_path / "t.csv", delimiter=",", skiprows=1)[:, -2:]
        assert np.linalg.norm(y, axis=1).min() > 1.5  # beyond the nominal arm's reach
        r = invoke("ik", "--model", model, "--targets", tmp_path / "t.csv", "--out", tmp_path / "q.csv",
                   "--elbow", str(elbow))
        assert r.exit_code == 0 and "reached 12 of 12" in _said(r), r.output
        q = np.loadtxt(tmp_path / "q.csv", delimiter=",", skiprows=1)
        assert np.all(q[:, 1] * elbow > 0), q
        np.testing.assert_allclose(q, truth, atol=1e-6)


def test_plan_refuses_a_model_of_another_robot(planar, tmp_path):
    r = invoke("calibrate", "--robot", "planar-rr", "--data", planar / "train.csv", "--method", "diffeo-linear",
               "--out", tmp_path / "d.dcal")
    assert r.exit_code == 0, r.output
    r = invoke("plan", "--robot", "ur5e", "--n", "3", "--samples", "200", "--model", tmp_path / "d.dcal", "--out",
               tmp_path / "p.csv")
    assert r.exit_code == 2 and "the model is of another robot" in _said(r), r.output


def test_a_model_file_with_a_nan_in_its_robot_is_refused(planar, tmp_path):
    from diffeocal.calibrators import load_model

    with np.load(planar / "par.dcal") as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(arrays["meta.json"].tobytes())
    meta["robot"]["lengths"][0] = float("nan")  # Python's json writes NaN, as an edit by hand would
    arrays["meta.json"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez_compressed(tmp_path / "bad.npz", **arrays)
    (tmp_path / "bad.npz").rename(tmp_path / "bad.dcal")
    with pytest.raises(Exception, match=r"robot\.lengths\[0\] = nan"):
        load_model(tmp_path / "bad.dcal")
    write_csv(tmp_path / "j.csv", {"q1": [0.1], "q2": [0.2]})
    r = invoke("predict", "--model", tmp_path / "bad.dcal", "--joints", tmp_path / "j.csv", "--out", tmp_path / "y.csv")
    assert r.exit_code == 2 and "finite numbers only" in _said(r) and not (tmp_path / "y.csv").exists()


def test_public_names_of_the_package():
    import diffeocal

    for name in ("DiffeoCalibrator", "DiffeoLinearCalibrator", "ParametricCalibrator", "build", "load_model"):
        assert name in diffeocal.__all__ and getattr(diffeocal, name) is not None


def test_parametric_keeps_barely_determined_directions_at_nominal():
    """The UR5e's axes 2-4 are parallel: d2..d4 trade off exactly at the nominal geometry, and once the fitted
    alphas move by a milliradian they are determined at 1e-7 of the largest singular value only. The fit keeps
    the nominal's subspace: the offsets stay physical (they ran to tens of metres before, with the same
    held-out error)."""
    from diffeocal.calibrators import ParametricCalibrator
    from diffeocal.robots import ur5e
    from diffeocal.robots.catalog import UR5E_LOWER, UR5E_UPPER
    from diffeocal.robots.simulated import ElastoGeometricArm, sample_configurations

    arm = ElastoGeometricArm(nominal=ur5e(tool=[0, 0, 0.05]), seed=0)
    lo, hi = np.array(UR5E_LOWER) / 2, np.array(UR5E_UPPER) / 2
    q, qt = sample_configurations(80, lo, hi, seed=1), sample_configurations(200, lo, hi, seed=2)
    y = arm(q) + 2e-5 * np.random.default_rng(11).standard_normal((80, 3))
    cal = ParametricCalibrator(ur5e()).fit(q, y)
    d = np.asarray(cal.robot_.d) - np.asarray(ur5e().d)
    assert np.max(np.abs(d)) < 0.01, d
    assert np.linalg.norm(cal.predict(qt) - arm(qt), axis=1).mean() < 0.5e-3
    assert any(lab.startswith("d[") for lab in cal.report_["identifiability"]["non_estimable"])


@pytest.mark.parametrize("method", ["parametric", "diffeo-linear", "parametric+diffeo-linear", "gp", "auto"])
def test_python_fits_refuse_millimetres_and_degrees_as_the_command_line_does(method):
    """A fit on positions in millimetres or angles in degrees ran, its lengths absorbing the factor (a
    parametric UR5e put its base 142 m up with a training error that read like 0.18 mm)."""
    import diffeocal
    from diffeocal.robots.simulated import ElastoGeometricRR

    rng = np.random.default_rng(0)
    q = rng.uniform(-np.pi, np.pi, (30, 2))
    y = ElastoGeometricRR()(q)
    est = diffeocal.build(method, diffeocal.PlanarChain((1.0, 0.5)))
    with pytest.raises(ValueError, match="are the positions in millimetres"):
        est.fit(q, 1000 * y)
    with pytest.raises(ValueError, match="are the angles in degrees"):
        est.fit(np.degrees(q), y)


@pytest.fixture(scope="module")
def limited_arm(tmp_path_factory):
    """A UR5e URDF with tight joint limits (the elbow +-2.5, the wrist's middle joint +-2) and a parametric fit
    of its noise-free poses, and of its positions."""
    import jax

    import diffeocal
    from diffeocal.core.so3 import np_transform_to_pose
    from diffeocal.robots import load_robot, ur5e
    from diffeocal.robots.urdf import write_urdf

    lo = np.array([-np.pi, -np.pi, -2.5, -np.pi, -2.0, -np.pi])
    path = write_urdf(ur5e(), tmp_path_factory.mktemp("limited") / "u.urdf", lower=lo, upper=-lo, name="u")
    r = load_robot(path)
    rng = np.random.default_rng(0)
    q, qt = rng.uniform(lo, -lo, (40, 6)), rng.uniform(lo, -lo, (12, 6))
    poses = np_transform_to_pose(np.asarray(jax.vmap(r.transform)(q)))
    return (diffeocal.ParametricCalibrator(r, task="pose").fit(q, poses),
            diffeocal.ParametricCalibrator(r).fit(q, poses[:, :3]), qt)


def test_ik_of_a_target_does_not_depend_on_its_batch(limited_arm, monkeypatch):
    """Restarts are seeded by the target itself: a target alone gets what it gets among others (one was reached
    alone and missed among 59 others). Without restarts some of these targets are missed: they ran."""
    import diffeocal.calibrators.ik as ik

    cal, _, qt = limited_arm  # full poses: some need the restarts
    y = cal.predict(qt)
    batch = ik.solve_targets(cal, y)
    assert batch.reached.all()
    with monkeypatch.context() as m:
        m.setattr(ik, "IK_RESTARTS", 0)
        first = ik.solve_targets(cal, y)
    hard = np.flatnonzero(~first.reached)
    assert hard.size, "every target was reached from the first start: the restarts were not exercised"
    for i in (int(hard[0]), 0):
        np.testing.assert_allclose(ik.solve_targets(cal, y[i:i + 1]).q[0], batch.q[i], atol=1e-9)


def test_pose_ik_solves_again_within_the_joint_limits(limited_arm):
    """Poses had no pass within the limits: 8 of 60 measured poses came back 'beyond a joint limit'."""
    from diffeocal.calibrators.ik import solve_targets

    cal, _, qt = limited_arm
    sol = solve_targets(cal, cal.predict(qt))
    assert sol.inside.all() and sol.reached.all(), (sol.error, sol.angle, sol.inside)


def test_ik_and_compensate_on_a_three_link_planar_arm(tmp_path):
    """A 3-link planar arm has no analytic IK ('analytic IK is for 2-link planar chains' stopped ik and compensate
    --targets): the damped least squares of every other arm solves it."""
    from diffeocal.robots import PlanarChain

    rng = np.random.default_rng(5)
    real = PlanarChain(np.array([0.5012, 0.3995, 0.3008]), offsets=np.array([0.002, -0.001, 0.003]))
    q = rng.uniform(-np.pi, np.pi, (40, 3))
    write_measurements(tmp_path / "train.csv", q, np.asarray(__import__("jax").vmap(real.fk)(q)))
    (tmp_path / "arm.toml").write_text('kind = "planar"\nlengths = [0.5, 0.4, 0.3]\n')
    r = invoke("calibrate", "--robot", tmp_path / "arm.toml", "--data", tmp_path / "train.csv", "--method",
               "parametric", "--out", tmp_path / "m.dcal")
    assert r.exit_code == 0, r.output
    qt = rng.uniform(-2.0, 2.0, (10, 3))
    write_csv(tmp_path / "qt.csv", {f"q{i + 1}": qt[:, i] for i in range(3)})
    r = invoke("predict", "--model", tmp_path / "m.dcal", "--joints", tmp_path / "qt.csv", "--out", tmp_path / "y.csv")
    assert r.exit_code == 0, r.output
    for cmd in ("ik", "compensate"):
        r = invoke(cmd, "--model", tmp_path / "m.dcal", "--targets", tmp_path / "y.csv", "--out", tmp_path / "q.csv")
        assert r.exit_code == 0 and "reached 10 of 10" in _said(r), r.output


def test_compare_refuses_position_only_methods_on_poses_up_front(tmp_path, monkeypatch):
    """``compare`` accepted gp on pose data and reported its row as failed (exit 0); calibrate refused it."""
    import jax

    from diffeocal.core.so3 import np_transform_to_pose
    from diffeocal.robots import ur5e

    q = np.random.default_rng(1).uniform(-2, 2, (20, 6))
    p = np_transform_to_pose(np.asarray(jax.vmap(ur5e().transform)(q)))
    write_csv(tmp_path / "p.csv", {**{f"q{i + 1}": q[:, i] for i in range(6)},
                                   **{c: p[:, i] for i, c in enumerate(("x", "y", "z", "qw", "qx", "qy", "qz"))}})
    r = invoke("compare", "--robot", "ur5e", "--data", tmp_path / "p.csv", "--folds", "2", "--methods", "parametric,gp")
    assert r.exit_code == 2 and "gp fit(s) positions only" in _said(r) and "--ignore-orientation" in _said(r), r.output
    # the default list leaves them out and says so
    from diffeocal import methods

    monkeypatch.setattr(methods, "COMPARED_BY_DEFAULT", ("nominal", "rigid", "gp"))
    r = invoke("compare", "--robot", "ur5e", "--data", tmp_path / "p.csv", "--folds", "2", "--out", tmp_path / "c")
    assert r.exit_code == 0 and "gp fit(s) positions only: left out on full poses" in _said(r), r.output
    assert "gp" not in json.loads((tmp_path / "c" / "compare.json").read_text())["methods"]


def test_export_of_a_dh_model_to_urdf_names_the_option_to_leave_out(tmp_path):
    import jax

    from diffeocal.calibrators import ParametricCalibrator
    from diffeocal.robots import ur5e, write_ur5e_urdf

    q = np.random.default_rng(0).uniform(-2, 2, (20, 6))
    ParametricCalibrator(ur5e()).fit(q, np.asarray(jax.vmap(ur5e().fk)(q)) + 1e-3).save(tmp_path / "m.dcal")
    r = invoke("export", "--model", tmp_path / "m.dcal", "--format", "urdf", "--out", tmp_path / "x.urdf", "--robot",
               write_ur5e_urdf(tmp_path / "ur5e.urdf"))
    assert r.exit_code == 2 and "leave out the source (export's --robot)" in _said(r), r.output


# --- a fourth exploratory session (2026-12-25) ------------------------------------------------------------------

def test_a_comment_line_after_the_header_says_where_comments_go(planar, tmp_path):
    lines = (planar / "train.csv").read_text().splitlines()
    bad = tmp_path / "c.csv"
    bad.write_text("\n".join([*lines[:5], "# moved the tracker here", *lines[5:]]) + "\n")
    r = invoke("check", "--robot", "planar-rr", "--data", bad)
    assert r.exit_code == 2 and "line 6: 1 fields, but the header has 4; a line starting with # is a comment only " \
                                 "before the header" in _said(r)


def test_frame_base_on_a_method_that_identifies_the_frame_says_it_changes_nothing(planar, tmp_path):
    r = invoke("calibrate", "--robot", "ur5e", "--data", _ur5e_csv(tmp_path), "--method", "rigid", "--frame", "base",
               "--out", tmp_path / "r.dcal")
    assert r.exit_code == 0 and "frame base changes nothing for rigid: it identifies the measurements' frame " \
                                "itself" in _said(r)


def _ur5e_csv(tmp_path):
    from diffeocal.datasets import spatial_benchmark

    b = spatial_benchmark(30, 5)
    path = tmp_path / "u.csv"
    write_measurements(path, b.x_train, b.y_train)
    return path


def test_export_of_a_planar_model_says_neither_format_holds_it(planar, tmp_path):
    for fmt, ext in (("dh", "toml"), ("urdf", "urdf")):
        r = invoke("export", "--model", planar / "par.dcal", "--format", fmt, "--out", tmp_path / f"p.{ext}")
        assert r.exit_code == 2 and "neither format holds it: its identified parameters are in the model file's " \
                                    "report" in _said(r), r.output
        assert "use --format urdf" not in _said(r)


def test_fixed_kernels_do_not_call_a_noise_free_grid_outliers():
    """The README's Python example (the paper's kernels on an exact grid) flagged 20 of 100 postures."""
    import diffeocal
    from diffeocal.datasets import rr_paper

    b = rr_paper(n_grid=10, n_test=10)
    cal = diffeocal.DiffeoCalibrator(diffeocal.PlanarChain([1.0, 0.5])).fit(b.x_train, b.y_train)
    assert len(cal.robust_.outliers) > 0  # the squared loss's leave-one-out flags, kept in the fit
    assert not [n for n in cal.summary().notes() if "outlier" in n.text]


def test_repeated_configurations_in_the_api_are_warned_about():
    """The command line refuses repeated configurations; through the API a fit averages their measurements, and
    says so (an exploratory user's two sets 5 cm apart were fitted without a word)."""
    import warnings

    from diffeocal.calibrators import DiffeoLinearCalibrator, ParametricCalibrator
    from diffeocal.io.data import repeated_configurations
    from diffeocal.robots import PlanarChain

    r = PlanarChain((1.0, 0.5))
    rng = np.random.default_rng(0)
    q = rng.uniform(-3, 3, (12, 2))
    q = np.vstack([q, q[:3] - np.sign(q[:3]) * np.array([2 * np.pi, 0.0])])  # a turn apart: the same configuration
    y = np.asarray(jax.vmap(r.fk)(q)) + np.r_[np.zeros((12, 2)), np.full((3, 2), 0.05)]
    assert repeated_configurations(q, r.revolute) == [[0, 12], [1, 13], [2, 14]]
    for est in (ParametricCalibrator(r), DiffeoLinearCalibrator(r, joint_width=1.0, task_width=1.0, gamma=1.0,
                                                                sigma=1e-3)):
        with pytest.warns(UserWarning, match="repeat some joint configurations: the fit averages"):
            est.fit(q, y)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ParametricCalibrator(r).fit(q[:12], y[:12])  # none without repeats


def test_complex_or_boolean_configurations_and_one_target_are_named():
    """NumPy would drop a complex q's imaginary part (with a ComplexWarning) and read booleans as 0/1 radians;
    a single target gets the reshape hint that a single posture gets."""
    from diffeocal.calibrators import ParametricCalibrator
    from diffeocal.robots import PlanarChain

    r = PlanarChain((1.0, 0.5))
    q = np.random.default_rng(1).uniform(-3, 3, (8, 2))
    est = ParametricCalibrator(r).fit(q, np.asarray(jax.vmap(r.fk)(q)))
    for bad in (q + 1j, q > 0):
        with pytest.raises(ValueError, match="configurations must be real numbers, got an array of"):
            est.predict(bad)
    with pytest.raises(ValueError, match=r"positions must have shape \(M, 2\), got \(2,\) \(one: y.reshape\(1, -1\)\)"):
        est.ik(np.array([0.5, 0.5]))
