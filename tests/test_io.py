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
    ("q1,q2,x,y\n0.1,0.2,1,1\n0.5,0.5,1,1\n0.1,0.2,1.1,1\n", r"lines 2 and 4 hold the same joint configuration"),
])
def test_bad_files_name_the_problem(tmp_path, text, match):
    p = _write(tmp_path, text)
    with pytest.raises(DataFileError, match=match) as e:
        read_measurements(p, 2, 2, min_rows=3, reach=1.5, check_duplicates=True)
    assert str(p) in str(e.value)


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
    assert set(arrays) == {"x", "P"}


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
])
def test_bad_model_files(fitted, tmp_path, change, match):
    good, bad = tmp_path / "good.dcal", tmp_path / "bad.dcal"
    fitted.save(good)
    _rewrite_meta(good, bad, change)
    with pytest.raises(ModelFileError, match=match):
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
