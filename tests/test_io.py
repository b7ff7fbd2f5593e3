"""Measurement and model files: round trips, and clear errors that name the file, line and column."""

import json
import zipfile

import numpy as np
import pytest

import diffeocal
from diffeocal.io.data import DataFileError, read_measurements, read_targets, write_measurements
from diffeocal.io.modelfile import ModelFileError, read_model


def _write(tmp_path, text, name="data.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD = "q1,q2,x,y\n0.1,0.2,1.2,0.5\n0.3,-0.4,1.1,0.3\n1.0,2.0,0.1,0.9\n"


def test_reads_good_file(tmp_path):
    m = read_measurements(_write(tmp_path, GOOD), 2, 2)
    np.testing.assert_array_equal(m.q, [[0.1, 0.2], [0.3, -0.4], [1.0, 2.0]])
    np.testing.assert_array_equal(m.y[:, 0], [1.2, 1.1, 0.1])
    assert list(m.lines) == [2, 3, 4]


def test_column_order_and_units(tmp_path):
    p = _write(tmp_path, "y,x,q2,q1\n500,1200,20,10\n")
    m = read_measurements(p, 2, 2, degrees=True, units="mm")
    np.testing.assert_allclose(m.q, [[np.deg2rad(10), np.deg2rad(20)]])
    np.testing.assert_allclose(m.y, [[1.2, 0.5]])


def test_round_trip(tmp_path, rng):
    q, y = rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
    write_measurements(tmp_path / "r.csv", q, y)
    m = read_measurements(tmp_path / "r.csv", 2, 2)
    np.testing.assert_array_equal(m.q, q)
    np.testing.assert_array_equal(m.y, y)


@pytest.mark.parametrize("text,match", [
    ("q1,q2,x,y\n0.1,nan,1,1\n", r"line 2, column q2: value 'nan' is not finite"),
    ("q1,q2,x,y\n0.1,0.2,inf,1\n", r"line 2, column x: value 'inf' is not finite"),
    ("q1,q2,x,y\n0.1,abc,1,1\n", r"line 2, column q2: 'abc' is not a number"),
    ("q1,x,y\n0.1,1,1\n", r"missing column\(s\) q2"),
    ("q1,q2,x\n0.1,0.2,1\n", r"missing column\(s\) y"),
    ("q1,q2,x,y,z\n0.1,0.2,1,1,1\n", r"unexpected column\(s\) z"),
    ("q1,q2,q3,x,y\n0.1,0.2,0.3,1,1\n", r"unexpected column\(s\) q3"),
    ("q1,q2,x,y\n0.1,0.2,1\n", r"line 2: 3 fields, but the header has 4"),
    ("q1,q2,x,y\n", r"0 measurement row\(s\); at least 3"),
    ("", r"the file is empty"),
    ("q1,q2,x,y\n10,95,1,1\n0,0,1,1\n1,1,1,1\n", r"line 2, column q2: 95 rad .* --degrees"),
    ("q1,q2,x,y\n0.1,0.2,1200,500\n0.2,0.2,1,1\n0.3,0.2,1,1\n", r"line 2: position .* --units mm"),
    ("q1,q2,x,y\n0.1,0.2,1,1\n0.5,0.5,1,1\n0.1,0.2,1.1,1\n", r"lines 2 and 4 hold the same joint configuration; "
     r"remove or average repeated measurements before calibrating \(or leave the repeats out, e.g. calibrate "
     r"--exclude 4\)"),
    # every group at once: two pairs and a triple
    ("q1,q2,x,y\n0.1,0.2,1,1\n0.5,0.5,1,1\n0.1,0.2,1.1,1\n0.7,0.1,1,1\n0.5,0.5,1,1\n0.3,0.3,1,1\n0.5,0.5,1,1\n"
     "0.7,0.1,1,1\n", r"3 joint configurations repeat: lines 2 and 4; 3, 6, 8; 5 and 9; .* --exclude 4,6,8,9\)"),
])
def test_bad_files_name_the_problem(tmp_path, text, match):
    p = _write(tmp_path, text)
    with pytest.raises(DataFileError, match=match) as e:
        read_measurements(p, 2, 2, min_rows=3, reach=1.5, check_duplicates=True)
    assert str(p) in str(e.value)


def test_every_line_with_nan_is_named_with_the_exclude_that_drops_them(tmp_path):
    """A tracker writes NaN where it lost the target, often on many rows: the error names every such line (a
    row with two NaN once) and the --exclude that leaves them out, which then reads the rest."""
    rng = np.random.default_rng(0)
    rows = [f"{a:.3f},{b:.3f},1,1" for a, b in rng.uniform(-3, 3, (30, 2))]
    for i in (3, 7, 8, 20):
        rows[i] = rows[i].rsplit(",", 2)[0] + ",nan,nan" if i == 7 else rows[i].rsplit(",", 1)[0] + ",inf"
    p = _write(tmp_path, "q1,q2,x,y\n" + "\n".join(rows) + "\n")
    with pytest.raises(DataFileError, match=r"line 5, column y: value .inf. is not finite .*; 4 lines hold empty, "
                                            r"NaN or infinite values \(5, 9, 10, 22\); leave them out with "
                                            r"--exclude 5,9,10,22$"):
        read_measurements(p, 2, 2)
    assert len(read_measurements(p, 2, 2, exclude_lines=(5, 9, 10, 22)).q) == 26
    many = _write(tmp_path, "q1,q2,x,y\n" + "\n".join(f"{i * 1e-3},0,nan,1" for i in range(60)) + "\n")
    with pytest.raises(DataFileError, match=r"60 lines hold empty, NaN or infinite values \(2, 3, .*, 11 and 50 "
                                            r"more\); remove those rows from the file$"):
        read_measurements(many, 2, 2)
    # blank fields (a tracker's dropout written empty) are named with the NaN ones, not one per rerun
    rows[12] = rows[12].rsplit(",", 2)[0] + ",,"
    blank = _write(tmp_path, "q1,q2,x,y\n" + "\n".join(rows) + "\n")
    with pytest.raises(DataFileError, match=r"line 5, .*; 5 lines hold empty, NaN or infinite values \(5, 9, 10, 14, "
                                            r"22\); leave them out with --exclude 5,9,10,14,22$"):
        read_measurements(blank, 2, 2)
    with pytest.raises(DataFileError, match=r"line 14, column x: empty; leave the line out with "
                                            r"--exclude 5,9,10,14,22$"):
        read_measurements(blank, 2, 2, exclude_lines=(5, 9, 10, 22))
    # a command without --exclude (predict, ik, compare, fleet) says to remove the rows
    with pytest.raises(DataFileError, match=r"remove the rows of 5 lines \(5, 9, 10, 14, 22\) from the file$"):
        read_measurements(blank, 2, 2, excludable=False)


def test_duplicate_modulo_two_pi(tmp_path):
    p = _write(tmp_path, f"q1,q2,x,y\n3.0,0.2,1,1\n{3.0 - 2 * np.pi!r},0.2,1,1\n")
    with pytest.raises(DataFileError, match="same joint configuration"):
        read_measurements(p, 2, 2, check_duplicates=True)


def test_missing_file(tmp_path):
    with pytest.raises(DataFileError, match="no such file"):
        read_measurements(tmp_path / "nope.csv", 2, 2)


def test_targets_ignore_joint_columns(tmp_path):
    y = read_targets(_write(tmp_path, GOOD), 2)
    assert y.shape == (3, 2)


# --- model files -------------------------------------------------------------------------------

def test_saved_model_predicts_bit_identically(fitted, small_bench, tmp_path):
    path = tmp_path / "m.dcal"
    fitted.save(path)
    loaded = diffeocal.load_model(path)
    np.testing.assert_array_equal(loaded.predict(small_bench.x_test), fitted.predict(small_bench.x_test))
    np.testing.assert_array_equal(loaded.jacobian(small_bench.x_test[:5]), fitted.jacobian(small_bench.x_test[:5]))
    meta, arrays = read_model(path)
    assert meta["method"] == "diffeo" and meta["format_version"] == 1
    assert meta["config"]["gamma"] == 8.0 and meta["report"]["converged"]
    # the fitted state, and what the posterior variance needs (docs/method.md section 15)
    assert set(arrays) == {"x", "P", "uncertainty", "uncertainty_weights"}


def _rewrite_meta(src, dst, change):
    with np.load(src, allow_pickle=False) as z:
        entries = {k: z[k] for k in z.files}
    meta = json.loads(entries["meta.json"].tobytes())
    change(meta)
    entries["meta.json"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with open(dst, "wb") as f:
        np.savez(f, **entries)


@pytest.mark.parametrize("change,match", [
    (lambda m: m.update(format_version=99), r"format version 99 is not supported"),
    (lambda m: m.update(format="other"), r"not a diffeocal model file"),
    (lambda m: m.update(method="magic"), r"unknown calibration method 'magic'"),
    (lambda m: m["robot"].update(kind="teapot"), r"corrupt model file"),
    (lambda m: m.update(arrays=["x", "P", "Q"]), r"arrays missing: Q"),
    # a config value of the wrong type or range is named, never a NumPy message or a silent load
    (lambda m: m["config"].update(sigma="abc"), r"sigma must be a number > 0, got 'abc'"),
    (lambda m: m["config"].update(gamma=None), r"gamma must be a number > 0, got None"),
    (lambda m: m["config"].update(steps=2.5), r"steps must be a whole number >= 1 and <= 1000, got 2.5"),
    (lambda m: m["config"].update(auto="yes"), r"auto must be True or False, got 'yes'"),
    (lambda m: m["config"].update(orientation_scale="x"), r"orientation_scale \(m/rad\) must be a number"),
    (lambda m: m["config"].update(integrator=[1]), r"integrator must be one of 'euler', 'rk2', 'rk4', got \[1\]"),
    (lambda m: m["config"].update(joint_width=[1.0, "a"]), r"joint_width must be a number > 0, got 'a'"),
    (lambda m: m["config"].update(max_iter={}), r"max_iter must be a whole number >= 1, got \{\}"),
    (lambda m: m["config"].update(stepz=5), r"unexpected keyword argument 'stepz'"),
])
def test_bad_model_files(fitted, tmp_path, change, match):
    good, bad = tmp_path / "good.dcal", tmp_path / "bad.dcal"
    fitted.save(good)
    _rewrite_meta(good, bad, change)
    with pytest.raises(ModelFileError, match=match):
        diffeocal.load_model(bad)


def test_model_file_from_before_the_flow_option_loads_as_geodesic(small_bench, tmp_path):
    fitted = diffeocal.DiffeoCalibrator(diffeocal.PlanarChain((1.0, 0.5)), flow="geodesic")
    fitted.fit(small_bench.x_train, small_bench.y_train)
    good, old = tmp_path / "good.dcal", tmp_path / "old.dcal"
    fitted.save(good)
    _rewrite_meta(good, old, lambda m: m["config"].pop("flow"))
    loaded = diffeocal.load_model(old)
    assert loaded.flow == "geodesic"
    np.testing.assert_array_equal(loaded.predict(small_bench.x_test), fitted.predict(small_bench.x_test))
    _rewrite_meta(good, old, lambda m: m["config"].update(flow="lddmm"))
    with pytest.raises(ModelFileError, match="flow must be one of 'geodesic', 'stationary', got 'lddmm'"):
        diffeocal.load_model(old)


def test_hybrid_model_file_from_before_the_flow_option_refits_as_geodesic(small_bench, tmp_path):
    from diffeocal.calibrators.hybrid import ParametricThenDiffeo

    est = ParametricThenDiffeo(diffeocal.PlanarChain((1.0, 0.5)), flow="geodesic", sigma=1e-4)
    est.fit(small_bench.x_train, small_bench.y_train)
    good, old = tmp_path / "good.dcal", tmp_path / "old.dcal"
    est.save(good)
    _rewrite_meta(good, old, lambda m: m["config"]["second"].pop("flow"))
    loaded = diffeocal.load_model(old)
    assert loaded.second_.flow == "geodesic" and loaded.options["flow"] == "geodesic"
    np.testing.assert_array_equal(loaded.predict(small_bench.x_test), est.predict(small_bench.x_test))


def test_hybrid_model_file_with_a_bad_stage_config_names_the_field(small_bench, tmp_path):
    from diffeocal.calibrators.hybrid import ParametricThenDiffeoLinear

    est = ParametricThenDiffeoLinear(diffeocal.PlanarChain((1.0, 0.5)), sigma=1e-4)
    est.fit(small_bench.x_train, small_bench.y_train)
    good, bad = tmp_path / "good.dcal", tmp_path / "bad.dcal"
    est.save(good)
    for change, match in [(lambda m: m["config"].update(parametric="x"), "config field 'parametric' must be an object"),
                          (lambda m: m["config"]["parametric"].update(rcond="1e-9"), "rcond must be a number > 0"),
                          (lambda m: m["config"]["parametric"].update(params=3), "params must be a parameter group"),
                          (lambda m: m["config"]["second"].update(noise=[1.0]), r"noise must be a number > 0 \(or None\)")]:
        _rewrite_meta(good, bad, change)
        with pytest.raises(ModelFileError, match=f"{bad}: corrupt model file .*{match}"):
            diffeocal.load_model(bad)


def test_truncated_and_garbage_model_files(fitted, tmp_path):
    good = tmp_path / "good.dcal"
    fitted.save(good)
    cut = tmp_path / "cut.dcal"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    junk = tmp_path / "junk.dcal"
    junk.write_bytes(b"not a model at all")
    for p in (cut, junk):
        with pytest.raises(ModelFileError, match=str(p)):
            diffeocal.load_model(p)
    with pytest.raises(ModelFileError, match="no such model file"):
        diffeocal.load_model(tmp_path / "absent.dcal")


def test_model_file_holds_no_pickles(fitted, tmp_path):
    path = tmp_path / "m.dcal"
    fitted.save(path)
    with zipfile.ZipFile(path) as z:
        for name in z.namelist():
            assert name.endswith(".npy")
    with np.load(path, allow_pickle=False) as z:  # would raise on object arrays
        for k in z.files:
            assert z[k].dtype != object


# --- full poses, column mappings, robots' own joint names -------------------------------------------

from pathlib import Path  # noqa: E402

from diffeocal.io.data import (POSE_COLUMNS, ColumnSpecError, parse_columns,  # noqa: E402
                               write_csv)

TIAGO_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "tiago"
needs_tiago = pytest.mark.skipif(not (TIAGO_DIR / "tiago_nov_30_64.csv").is_file(),
                                 reason=f"TIAGo data not found at {TIAGO_DIR}")
POSE = "q1,q2,q3,x,y,z,qw,qx,qy,qz\n"


def _unit_quats(rng, n):
    v = rng.normal(size=(n, 4))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_pose_round_trip(tmp_path, rng):
    q = rng.uniform(-1, 1, (6, 3))
    y = np.hstack([rng.normal(size=(6, 3)), _unit_quats(rng, 6)])
    write_measurements(tmp_path / "p.csv", q, y)
    assert (tmp_path / "p.csv").read_text().splitlines()[0] == "q1,q2,q3," + ",".join(POSE_COLUMNS)
    m = read_measurements(tmp_path / "p.csv", 3, 3)
    assert m.pose and m.y.shape == (6, 7)
    np.testing.assert_array_equal(m.q, q)
    np.testing.assert_allclose(m.y, y, rtol=0, atol=1e-15)
    # positions only, on request; the orientation columns are then allowed and skipped
    m = read_measurements(tmp_path / "p.csv", 3, 3, orientation="ignore")
    assert not m.pose and m.y.shape == (6, 3)


def test_quaternions_are_normalized_and_sign_is_free(tmp_path):
    s = 1 + 5e-4  # within the tolerance: accepted, normalized
    p = _write(tmp_path, POSE + f"0.1,0.2,0.3,1,2,3,{s},0,0,0\n0.2,0.2,0.3,1,2,3,-0.5,-0.5,-0.5,-0.5\n")
    m = read_measurements(p, 3, 3, units="mm")
    np.testing.assert_allclose(m.y[:, 3:], [[1, 0, 0, 0], [-0.5, -0.5, -0.5, -0.5]], atol=1e-15)
    np.testing.assert_allclose(m.y[0, :3], [1e-3, 2e-3, 3e-3])  # the unit applies to positions only


@pytest.mark.parametrize("text,match", [
    (POSE + "0.1,0.2,0.3,1,2,3,1,0,0,0\n0.2,0.2,0.3,1,2,3,0.9,0,0,0\n",
     r"line 3, columns qw,qx,qy,qz: quaternion norm 0.9 is not 1 \(tolerance 0.001\)"),
    (POSE + "0.1,0.2,0.3,1,2,3,0,0,0,0\n", r"line 2, columns qw,qx,qy,qz: quaternion norm 0 is not 1"),
    (POSE + "0.1,0.2,0.3,1,2,3,1,0,nan,0\n", r"line 2, column qy: value 'nan' is not finite"),
    ("q1,q2,q3,x,y,z,qw,qx\n0.1,0.2,0.3,1,2,3,1,0\n", r"orientation columns must be all of qw,qx,qy,qz"),
    ("q1,q2,q3,x,y,z,rx\n0.1,0.2,0.3,1,2,3,1\n", r"unexpected column\(s\) rx"),
])
def test_bad_pose_files(tmp_path, text, match):
    p = _write(tmp_path, text)
    with pytest.raises(DataFileError, match=match) as e:
        read_measurements(p, 3, 3)
    assert str(p) in str(e.value)


def test_orientation_required_and_planar(tmp_path):
    with pytest.raises(DataFileError, match="full poses need the orientation columns qw,qx,qy,qz"):
        read_measurements(_write(tmp_path, "q1,x,y,z\n0.1,1,2,3\n"), 1, 3, orientation="required")
    with pytest.raises(DataFileError, match=r"unexpected column\(s\) qw, qx, qy, qz"):
        read_measurements(_write(tmp_path, "q1,q2,x,y,qw,qx,qy,qz\n0.1,0.2,1,1,1,0,0,0\n"), 2, 2)


def test_parse_columns():
    assert parse_columns("q=a,b;p=x1,y1,z1", 2, 3) == {"q1": "a", "q2": "b", "x": "x1", "y": "y1", "z": "z1"}
    # ',' separates entries too; single renames; orientation
    assert parse_columns("q2=B, x=X,quat=w,i,j,k", 2, 3) == {"q2": "B", "x": "X", "qw": "w", "qx": "i", "qy": "j",
                                                            "qz": "k"}
    assert parse_columns(None, 2, 3) == {} and parse_columns("", 2, 3) == {}


@pytest.mark.parametrize("spec,match", [
    ("q=a,b,c;p=x1,y1,z1", r"'q=' names 3 column\(s\), but joints need 2 \(q1,q2\)"),
    ("p=x1,y1", r"'p=' names 2 column\(s\), but position need 3"),
    ("quat=a,b,c,d", None),
    ("speed=v", r"unknown key 'speed'"),
    ("x1,y1", r"'x1' comes before any 'key='"),
    ("x=a;p=b,c,d", r"column x is mapped twice"),
    ("q=a,b;x=a", r"header column\(s\) a mapped to more than one quantity"),
])
def test_bad_column_specs(spec, match):
    if match is None:
        assert parse_columns(spec, 2, 3)["qw"] == "a"
        with pytest.raises(ColumnSpecError, match="needs a spatial robot"):
            parse_columns(spec, 2, 2)
        return
    with pytest.raises(ColumnSpecError, match=match) as e:
        parse_columns(spec, 2, 3)
    assert "--columns" in str(e.value)


def test_column_mapping_reads_own_headers_and_ignores_the_rest(tmp_path):
    p = _write(tmp_path, "stamp,J2,J1,px,py,pz,w,i,j,k,note\n7,0.2,0.1,1,2,3,1,0,0,0,5\n8,0.4,0.3,1,2,4,0,1,0,0,6\n")
    m = read_measurements(p, 2, 3, columns="q=J1,J2;p=px,py,pz;quat=w,i,j,k")
    np.testing.assert_array_equal(m.q, [[0.1, 0.2], [0.3, 0.4]])
    np.testing.assert_array_equal(m.y, [[1, 2, 3, 1, 0, 0, 0], [1, 2, 4, 0, 1, 0, 0]])
    assert m.ignored == ("stamp", "note") and m.columns["q1"] == "J1"
    with pytest.raises(DataFileError, match=r"--columns names column\(s\) pq, which the header lacks"):
        read_measurements(p, 2, 3, columns="q=J1,J2;p=px,py,pq")
    with pytest.raises(DataFileError, match=r"line 2, column J2 \(q2\): 'x' is not a number"):
        read_measurements(_write(tmp_path, "J1,J2,x,y,z\n0.1,x,1,2,3\n", "b.csv"), 2, 3, columns="q=J1,J2")


def test_robot_joint_names_stand_for_q_columns(tmp_path):
    p = _write(tmp_path, "lift,shoulder,x,y,z\n0.1,0.2,1,2,3\n")
    m = read_measurements(p, 2, 3, joint_names=("lift", "shoulder"), revolute=(False, True))
    np.testing.assert_array_equal(m.q, [[0.1, 0.2]])
    with pytest.raises(DataFileError, match=r"missing column\(s\) elbow; the robot has 2 joints \(the robot's "
                                            r"joints are lift, elbow\)"):
        read_measurements(p, 2, 3, joint_names=("lift", "elbow"))


def test_exclude_lines_and_row_numbers(tmp_path):
    p = _write(tmp_path, GOOD)
    m = read_measurements(p, 2, 2, exclude_lines=[3])
    assert list(m.lines) == [2, 4] and list(m.rows) == [0, 2]
    with pytest.raises(DataFileError, match=r"cannot exclude line\(s\) 9: no such data line"):
        read_measurements(p, 2, 2, exclude_lines=[9])


def test_unit_checks_spread_and_prismatic(tmp_path):
    p = _write(tmp_path, "q1,x,y,z\n0.1,0.5,0.2,0.1\n0.2,0.6,0.1,0.2\n0.3,0.4,0.3,0.3\n")
    read_measurements(p, 1, 3, reach=1.0)
    with pytest.raises(DataFileError, match=r"positions lie within .* m of their mean.* drop --units mm"):
        read_measurements(p, 1, 3, reach=1.0, units="mm")
    p = _write(tmp_path, "q1,x,y,z\n150,0.5,0.2,0.1\n", "pr.csv")
    with pytest.raises(DataFileError, match=r"line 2, column q1: 150 m for a prismatic joint"):
        read_measurements(p, 1, 3, revolute=(False,))


def test_joints_only_read_takes_other_columns(tmp_path):
    p = _write(tmp_path, "q1,q2,stamp\n0.1,0.2,7\n")
    assert read_measurements(p, 2, 3, positions="ignore").q.shape == (1, 2)


def test_write_with_joint_names(tmp_path):
    write_measurements(tmp_path / "n.csv", np.zeros((1, 2)), np.zeros((1, 3)), joint_names=("a", "b"))
    assert (tmp_path / "n.csv").read_text().splitlines()[0] == "a,b,x,y,z"
    write_csv(tmp_path / "t.csv", {"x": [1.0], "y": [2.0], "z": [3.0], "qw": [1.0], "qx": [0.0], "qy": [0.0],
                                   "qz": [0.0]})
    assert read_targets(tmp_path / "t.csv", 3).shape == (1, 7)
    assert read_targets(tmp_path / "t.csv", 3, orientation="ignore").shape == (1, 3)


@needs_tiago
def test_tiago_file_loads_directly():
    from diffeocal.robots import load_robot

    robot = load_robot(f"{TIAGO_DIR / 'tiago_no_hand_mod.urdf'}#arm_7_link")
    m = read_measurements(TIAGO_DIR / "tiago_nov_30_64.csv", robot.n_joints, robot.dim, revolute=robot.revolute,
                          joint_names=robot.joint_names, columns="p=x1,y1,z1", reach=robot.reach,
                          check_duplicates=True)
    assert m.q.shape == (35, 8) and m.y.shape == (35, 3)
    assert m.columns["q1"] == "torso_lift_joint" and m.columns["z"] == "z1"
    assert m.ignored == ("x2", "y2", "z2", "x3", "y3", "z3", "x4", "y4", "z4")
    assert int(m.lines[9]) == 11  # the README's suspicious row 9 is line 11
    assert 0.01 < m.q[:, 0].min() and m.q[:, 0].max() < 0.36  # the prismatic torso, metres (README: 0.015-0.350)
    table = np.genfromtxt(TIAGO_DIR / "tiago_nov_30_64.csv", delimiter=",", names=True)
    np.testing.assert_array_equal(m.y[:, 0], table["x1"])
    np.testing.assert_array_equal(m.q[:, 3], table["arm_3_joint"])
    # the same with every column named
    spec = "q=" + ",".join(robot.joint_names) + ";p=x1,y1,z1"
    m2 = read_measurements(TIAGO_DIR / "tiago_nov_30_64.csv", robot.n_joints, 3, columns=spec)
    np.testing.assert_array_equal(m2.q, m.q)


def test_suggested_exclude_keeps_the_lines_excluded_already(tmp_path):
    """The flag replaces the earlier one when pasted: the suggestion holds the lines excluded already too."""
    rows = ["0.1,0.2,1,1", "0.3,0.2,1,1", "0.5,0.2,nan,1", "0.7,0.2,1,1", "0.3,0.2,1,1", "0.9,0.2,1,1"]
    p = _write(tmp_path, "q1,q2,x,y\n" + "\n".join(rows) + "\n")
    with pytest.raises(DataFileError, match=r"line 4, column x: .*; leave the line out with --exclude 3,4$"):
        read_measurements(p, 2, 2, exclude_lines=(3,))
    rows[5] = "0.9,0.2,inf,1"
    p = _write(tmp_path, "q1,q2,x,y\n" + "\n".join(rows) + "\n")
    with pytest.raises(DataFileError, match=r"leave them out with --exclude 2,4,7$"):
        read_measurements(p, 2, 2, exclude_lines=(2,))
    with pytest.raises(DataFileError, match=r"lines 3 and 6 hold .* calibrate --exclude 4,6,7\)"):
        read_measurements(p, 2, 2, exclude_lines=(4, 7), check_duplicates=True)
