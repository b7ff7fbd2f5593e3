"""Bad input files: every failure is a DataFileError / ModelFileError / OutputPathError with a one-line message
naming the file (and line where it applies), nothing is read silently wrong, and no file is lost on write."""

import io
import json
import os
import re
import time
import zipfile

import jax
import numpy as np
import pytest

import diffeocal
import diffeocal.io.data as data_mod
import diffeocal.io.modelfile as model_mod
from diffeocal.calibrators import ParametricCalibrator
from diffeocal.io.atomic import OutputPathError, atomic_write, check_output_path
from diffeocal.io.data import DataFileError, read_measurements, read_targets, write_csv, write_measurements
from diffeocal.io.modelfile import ModelFileError, read_model
from diffeocal.robots import PlanarChain


def _write(tmp_path, content, name="data.csv"):
    p = tmp_path / name
    p.write_bytes(content if isinstance(content, bytes) else content.encode())
    return p


def _fails(exc, match, call, path):
    """``call()`` raises ``exc`` matching ``match``; its message is one line naming ``path``."""
    with pytest.raises(exc, match=match) as e:
        call()
    msg = str(e.value)
    assert str(path) in msg and "\n" not in msg, msg
    return msg


def _csv_fails(p, match, *args, **kw):
    return _fails(DataFileError, match, lambda: read_measurements(p, *(args or (2, 2)), **kw), p)


GOOD = "q1,q2,x,y\n0.1,0.2,1.2,0.5\n0.3,-0.4,1.1,0.3\n1.0,2.0,0.1,0.9\n"


# --- measurement files ---------------------------------------------------------------------------

def test_directory_is_not_a_csv(tmp_path):
    (tmp_path / "d.csv").mkdir()
    _csv_fails(tmp_path / "d.csv", "is a directory, not a CSV file")


def test_non_utf8_bytes_name_the_line(tmp_path):
    p = _write(tmp_path, "q1,q2,x,y\n0.1,0.2,1,1\n0.1,0.2,1,\xb0\n".encode("latin-1"))
    msg = _csv_fails(p, r"line 3: byte 0xb0 is not UTF-8 text; measurement files must be UTF-8")
    assert "Latin-1" in msg and "binary" in msg
    # \r\n line ends count once, a lone \r as one line (as csv counts them)
    _csv_fails(_write(tmp_path, b"q1,q2,x,y\r\n0,0,1,1\r\n0,0,1,\xff\r\n", "crlf.csv"), "line 3: byte 0xff")
    _csv_fails(_write(tmp_path, b"q1,q2,x,y\r0,0,1,1\r\xff", "cr.csv"), "line 3: byte 0xff")
    _csv_fails(_write(tmp_path, "q1,q2,x,y\n".encode("utf-16"), "u16.csv"), "UTF-16 text")


def test_byte_order_mark_is_accepted(tmp_path):
    m = read_measurements(_write(tmp_path, "\ufeff" + GOOD), 2, 2)
    assert m.columns["q1"] == "q1"
    np.testing.assert_array_equal(m.q[0], [0.1, 0.2])


def test_huge_field_names_its_line(tmp_path):
    p = _write(tmp_path, "q1,q2,x,y\n0.1,0.2,1,1\n0.1,0.2,1," + "1" * 200_000 + "\n")
    _csv_fails(p, r"line 3: a field longer than \d+ characters")


def test_quotes_never_closed_or_stray(tmp_path):
    _csv_fails(_write(tmp_path, 'q1,q2,x,y\n0.1,"0.2,1,1\n0.1,0.2,1,1\n'),
               r"line 2: a quote \(\"\) in this row is never closed")
    _csv_fails(_write(tmp_path, 'q1,q2,x,y\n0.1,"0.2"x,1,1\n', "s.csv"), r"line 2: .*a quote inside a field")
    # a quote closed too late swallows line breaks into a header name
    _csv_fails(_write(tmp_path, 'q1,"q2\nx",x,y\n0,0,1,1\n', "h.csv"), r"line 1: column name .*runs over several lines")


def test_control_characters_and_odd_numbers(tmp_path):
    _csv_fails(_write(tmp_path, b"q1,q\x002,x,y\n0,0,1,1\n"), r"line 1: column name 'q\\x002'.*control or invisible")
    _csv_fails(_write(tmp_path, b"q1,q2,x,y\n0\x00,0,1,1\n", "n.csv"), r"line 2, column q1: '0\\x00' is not a number")
    _csv_fails(_write(tmp_path, "q1,q2,x,y\n1_000,0,1,1\n", "u.csv"), r"line 2, column q1: '1_000' is not a number")
    _csv_fails(_write(tmp_path, "q1,q2,x,y\n\u0661,0,1,1\n", "a.csv"), r"line 2, column q1: .* is not a number")
    msg = _csv_fails(_write(tmp_path, "q1,q2,x,y\n" + "a" * 5000 + ",0,1,1\n", "l.csv"), r"\(5000 characters\)")
    assert len(msg) < 300


@pytest.mark.parametrize("text,name", [
    ("q1 q2 x y\n0.1 0.2 1.2 0.5\n", "spaces"),
    ("q1,q2,x,y\n0.1;0.2;1.2;0.5\n", "';'"),  # a comma header, rows of another delimiter
    ("q1|q2|x|y\n0.1|0.2|1.2|0.5\n", "'|'"),
])
def test_other_delimiters_get_a_hint(tmp_path, text, name):
    _csv_fails(_write(tmp_path, text), f"the file seems to use {name} as the delimiter; diffeocal reads values "
               r"separated by commas \(with decimal points\), or by semicolons or tabs throughout")


@pytest.mark.parametrize("text,delimiter", [
    ("q1;q2;x;y\n0,1;0,2;1,2;0,5\n-1;3e-1;2,5E-2;,5\n", ";"),  # a spreadsheet's export with decimal commas
    ("q1;q2;x;y\n0.1;0.2;1.2;0.5\n-1;0.3;0.025;0.5\n", ";"),  # ';' and decimal points
    ('# tracker export\nq1\tq2\t"x"\ty\n0.1\t0.2\t1.2\t0.5\n-1\t0.3\t0.025\t0.5\n', "\t"),
])
def test_semicolon_and_tab_files_are_read(tmp_path, text, delimiter):
    """The header's delimiter (the one that splits it into the most fields, quotes respected) is the file's; a
    ';' file's numbers may have decimal commas. The values equal the comma-separated file's."""
    m = read_measurements(_write(tmp_path, text), 2, 2)
    assert m.delimiter == delimiter
    np.testing.assert_array_equal(m.q, [[0.1, 0.2], [-1.0, 0.3]])
    np.testing.assert_array_equal(m.y, [[1.2, 0.5], [0.025, 0.5]])
    assert data_mod.sniff_delimiter('q1;q2;"x, m";y') == ";"  # a quoted comma does not make it comma-separated
    assert data_mod.sniff_delimiter("q1,q2;a,x,y") == "," and data_mod.sniff_delimiter("a;b,c") == ","  # (ties)


@pytest.mark.parametrize("text,match", [
    # one decimal style per file: a point in a file of decimal commas is a thousands separator (1.200 = 1200)
    ("q1;q2;x;y\n0,1;0,2;1.200;500\n", r"mixed decimal styles: line 2 has '0,1' \(a decimal comma\), line 2 "
                                         r"'1.200' \(a point\) \(a thousands separator\?\)"),
    ("q1;q2;x;y\n0.1;0.2;1.2;0.5\n0.3;0,9;1.2;0.5\n", r"mixed decimal styles: line 3 has '0,9' \(a decimal comma\), "
                                                    r"line 2 '0.1' \(a point\); write every number one way"),
    ("q1;q2;x;y\n0,1;0,2;1,2,3;5\n", r"line 2, column x: '1,2,3' is not a number"),
    ("q1;q2;x;y\n0,1;0,2;1,;5\n", r"line 2, column x: '1,' is not a number"),
    # decimal commas only where the delimiter is ';': in a tab file 1,200 may be a thousand
    ("q1\tq2\tx\ty\n0.1\t0.2\t1,200\t500\n", r"'1,200' is not a number \(decimal commas are read in files "
                                                 r"separated by ';' only\)"),
    ("q1;q2;x;y\n0,1,0,2,1,2,0,5\n", r"line 2: 1 fields, but the header has 4; the file seems to use ',' as the "
                                       r"delimiter"),
])
def test_ambiguous_numbers_of_other_delimiters_are_refused(tmp_path, text, match):
    _csv_fails(_write(tmp_path, text), match)


def test_far_too_large_file_is_refused_before_reading(tmp_path, monkeypatch):
    p = _write(tmp_path, GOOD)
    monkeypatch.setattr(data_mod, "MAX_CSV_BYTES", 40)
    monkeypatch.setattr(data_mod, "_parse_rows", None)  # nothing is read: the size comes from stat
    _csv_fails(p, r"\d+ bytes is too large for a CSV file \(at most 40 bytes\)")


def test_extra_joint_columns_in_a_joints_read(tmp_path):
    p = _write(tmp_path, "q1,q2,q3,stamp\n0.1,0.2,0.3,7\n")
    _csv_fails(p, r"line 1: joint column\(s\) q3 beyond the robot's joints: the robot has 2 joints \(q1,q2\)",
               positions="ignore")
    p7 = _write(tmp_path, ",".join(f"q{i}" for i in range(1, 8)) + "\n" + ",".join(["0.1"] * 7) + "\n", "q7.csv")
    _csv_fails(p7, r"joint column\(s\) q7 beyond .* the robot has 6 joints", 6, 3, positions="ignore")
    # a column mapping picks the joints on purpose: the rest is ignored
    m = read_measurements(p, 2, 2, positions="ignore", columns="q=q1,q2")
    assert m.q.shape == (1, 2) and "q3" in m.ignored
    # other columns (positions, time stamps, orientation) stay allowed
    p2 = _write(tmp_path, "q1,q2,x,y,stamp,qw\n0.1,0.2,1,1,7,1\n", "ok.csv")
    assert read_measurements(p2, 2, 2, positions="ignore").q.shape == (1, 2)


def test_targets_messages_speak_of_targets(tmp_path):
    p = _write(tmp_path, "q1,x\n0.1,1\n")
    msg = _fails(DataFileError, r"missing column\(s\) y, z; targets need columns x,y,z\[,qw,qx,qy,qz\]",
                 lambda: read_targets(p, 3), p)
    assert "joints" not in msg
    p = _write(tmp_path, "q1,q7,x,y,speed\n0.1,0.1,1,1,3\n", "t.csv")
    msg = _fails(DataFileError, r"unexpected column\(s\) speed; targets need columns x,y \(joint columns",
                 lambda: read_targets(p, 2), p)
    assert "0 joints" not in msg
    _fails(DataFileError, r"0 target row\(s\)", lambda: read_targets(_write(tmp_path, "x,y\n", "e.csv"), 2),
           tmp_path / "e.csv")


def test_radians_read_with_degrees(tmp_path, rng):
    q = rng.uniform(-3, 3, (8, 2))
    write_measurements(tmp_path / "r.csv", q, rng.uniform(-1, 1, (8, 2)))
    _csv_fails(tmp_path / "r.csv", r"with --degrees every joint angle is within ±6.28 degrees, the joints' range in "
               r"radians: these look like radians; drop --degrees", degrees=True)
    # real degrees, few rows, all near zero, prismatic joints: left alone
    write_measurements(tmp_path / "d.csv", np.rad2deg(q), rng.uniform(-1, 1, (8, 2)))
    np.testing.assert_allclose(read_measurements(tmp_path / "d.csv", 2, 2, degrees=True).q, q)
    write_measurements(tmp_path / "few.csv", q[:4], np.zeros((4, 2)))
    assert read_measurements(tmp_path / "few.csv", 2, 2, degrees=True).q.shape == (4, 2)
    write_measurements(tmp_path / "home.csv", 0.5 * np.ones((6, 2)), np.zeros((6, 2)))
    assert read_measurements(tmp_path / "home.csv", 2, 2, degrees=True).q.shape == (6, 2)
    write_measurements(tmp_path / "pr.csv", np.column_stack([q[:, 0] / 10, np.rad2deg(q[:, 1])]), np.zeros((8, 2)))
    assert read_measurements(tmp_path / "pr.csv", 2, 2, degrees=True, revolute=(False, True)).q.shape == (8, 2)


def test_line_numbers_count_blank_and_multiline_rows(tmp_path):
    # a row is named by the line it starts on: blank lines and line breaks inside quoted fields count
    p = _write(tmp_path, 'q1,q2,x,y\n\n0,0,1,1\n"0\n",0,1,1\n0,abc,1,1\n')
    _csv_fails(p, r"line 6, column q2: 'abc' is not a number")
    p = _write(tmp_path, 'q1,q2,x,y,note\n0,0,1,1,"two\nlines"\n0,abc,1,1,\n', "n.csv")
    _csv_fails(p, r"line 4, column q2: 'abc'", columns="x=x")


def test_comment_lines_and_trailing_commas_as_spreadsheets_and_trackers_write(tmp_path):
    """``#`` lines before the header are comments (line numbers still count them), a ``#N/A`` after it is a bad
    value; a trailing comma on every line is no column; an empty column name elsewhere, and an upper-case header,
    get a message that says what is wrong."""
    m = read_measurements(_write(tmp_path, "# tracker export\n# 2026-12-01\n" + GOOD), 2, 2)
    np.testing.assert_allclose(m.q[:, 0], [0.1, 0.3, 1.0])
    assert m.lines.tolist() == [4, 5, 6]
    _csv_fails(_write(tmp_path, GOOD.replace("1.0,2.0", "#N/A,2.0"), "na.csv"), r"line 4, column q1: '#N/A' is not a")
    trailing = "".join(line + ",\n" for line in GOOD.splitlines())
    m = read_measurements(_write(tmp_path, trailing, "t.csv"), 2, 2)
    np.testing.assert_allclose(m.y, read_measurements(_write(tmp_path, GOOD, "g.csv"), 2, 2).y)
    rows_only = GOOD.splitlines()[0] + "\n" + "".join(line + ",\n" for line in GOOD.splitlines()[1:])
    np.testing.assert_allclose(read_measurements(_write(tmp_path, rows_only, "r.csv"), 2, 2).q,
                               read_measurements(tmp_path / "g.csv", 2, 2).q)
    # a trailing column that holds a value somewhere is no trailing comma
    held = trailing.replace("0.3,-0.4,1.1,0.3,", "0.3,-0.4,1.1,0.3,7")
    _csv_fails(_write(tmp_path, held, "h.csv"), r"line 1: column 5 of the header has no name")
    _csv_fails(_write(tmp_path, "q1,,q2,x,y\n0,1,0,1,1\n", "e.csv"), r"line 1: column 2 of the header has no name")
    _csv_fails(_write(tmp_path, GOOD.replace("q1,q2,x,y", "Q1,Q2,X,Y"), "u.csv"),
               r"missing column\(s\) q1, q2, x, y.*case-sensitive \(the header has Q1 for q1, Q2 for q2, X for x")


def test_joint_columns_of_other_names_get_a_columns_suggestion(tmp_path):
    p = _write(tmp_path, "shoulder,elbow\n0.1,0.2\n0.3,0.4\n")
    msg = _csv_fails(p, r"missing column\(s\) q1, q2", positions="ignore")
    assert "header must be q1,q2[,...]" in msg and "--columns 'q=shoulder,elbow'" in msg
    m = read_measurements(p, 2, 2, positions="ignore", columns="q=shoulder,elbow")
    np.testing.assert_allclose(m.q, [[0.1, 0.2], [0.3, 0.4]])


def test_angles_within_wide_joint_limits_are_radians(tmp_path):
    """A joint with limits of +-7.85 rad (450 deg): 7.7 rad is read as radians, 8.5 rad is refused as beyond
    them, and --degrees refuses the radians file (it once read one value past 2 pi as permission)."""
    rows = "".join(f"{a},{b},1,0.5\n" for a, b in [(0.1, 7.7), (-2.0, 3.0), (1.0, -6.5), (2.5, 0.4), (-1.2, 1.9)])
    p = _write(tmp_path, "q1,q2,x,y\n" + rows)
    m = read_measurements(p, 2, 2, angle_limit=[np.pi, 7.85])
    assert m.q[0, 1] == 7.7
    _csv_fails(p, r"line 2, column q2: 7.7 rad is more than a full turn")
    _csv_fails(p, r"with --degrees every joint angle is within ±7.85 degrees", degrees=True, angle_limit=[np.pi, 7.85])
    p = _write(tmp_path, "q1,q2,x,y\n" + rows.replace("7.7", "8.5"), "far.csv")
    _csv_fails(p, r"8.5 rad is beyond the joint's limits \(±7.85 rad\)", angle_limit=[np.pi, 7.85])
    # limits of +-170 are degrees written as radians: a joint takes one turn, and a degrees file is read as one
    deg = "".join(f"{a},{b},1,0.5\n" for a, b in [(10, 160), (-120, 30), (45, -150), (90, 5), (-60, 100)])
    p = _write(tmp_path, "q1,q2,x,y\n" + deg, "deg.csv")
    _csv_fails(p, r"160 rad is more than a full turn; are the joint angles in degrees", angle_limit=[170.0, 170.0])
    m = read_measurements(p, 2, 2, degrees=True, angle_limit=[170.0, 170.0])
    np.testing.assert_allclose(m.q[0], np.radians([10, 160]))


def test_targets_ignore_the_robots_own_joint_columns(tmp_path):
    """ik reads predict's output of a URDF robot, whose joint columns carry the URDF's joint names."""
    p = _write(tmp_path, "shoulder,elbow,x,y,z\n0.1,0.2,0.5,0.1,0.3\n")
    t = read_measurements(p, 0, 3, ignore_joint_columns=True, joint_names=("shoulder", "elbow"))
    np.testing.assert_allclose(t.y, [[0.5, 0.1, 0.3]])
    _csv_fails(p, r"unexpected column\(s\) shoulder, elbow", 0, 3, ignore_joint_columns=True)


def test_a_huge_finite_position_is_named_by_its_value(tmp_path):
    p = _write(tmp_path, GOOD.replace("1.1,0.3", "1e308,0.3"))
    _csv_fails(p, r"line 3: position 1e\+308 m from the base", reach=1.5)


# --- writing files: atomic, and output paths checked ------------------------------------------------

def _no_temp_files(folder):
    return [f.name for f in folder.iterdir() if f.name.endswith(".tmp")] == []


def test_atomic_write_keeps_the_old_file_when_the_write_fails(tmp_path):
    target = tmp_path / "out.csv"
    target.write_text("precious\n")
    for exc in (RuntimeError, KeyboardInterrupt):
        with pytest.raises(exc):
            with atomic_write(target, newline="") as f:
                f.write("half a file")
                raise exc("interrupted")
        assert target.read_text() == "precious\n" and _no_temp_files(tmp_path)
    with atomic_write(target, "wb") as f:
        f.write(b"new")
    assert target.read_bytes() == b"new" and _no_temp_files(tmp_path)


def test_write_csv_and_write_model_failing_midway_leave_the_old_file(tmp_path, monkeypatch):
    out = tmp_path / "y.csv"
    out.write_text("old\n")

    class Writer:
        def __init__(self, f):
            self.f, self.rows = f, 0

        def writerow(self, row):
            self.rows += 1
            if self.rows > 2:
                raise OSError(28, "No space left on device")
            self.f.write(",".join(row) + "\n")

    monkeypatch.setattr(data_mod.csv, "writer", Writer)
    with pytest.raises(OSError, match="No space"):
        write_csv(out, {"x": np.arange(5.0)})
    assert out.read_text() == "old\n" and _no_temp_files(tmp_path)
    monkeypatch.undo()
    model = tmp_path / "m.dcal"
    model.write_bytes(b"old model")

    def savez(f, **arrays):
        f.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(model_mod.np, "savez_compressed", savez)
    with pytest.raises(KeyboardInterrupt):
        model_mod.write_model(model, "parametric", {}, {}, {}, {"delta": np.zeros(2)})
    assert model.read_bytes() == b"old model" and _no_temp_files(tmp_path)


def test_atomic_write_mode_and_links(tmp_path):
    new = tmp_path / "new.csv"
    write_csv(new, {"x": [1.0]})
    mask = os.umask(0o022)
    os.umask(mask)
    assert new.stat().st_mode & 0o777 == 0o666 & ~mask
    real = tmp_path / "real.csv"
    real.write_text("old\n")
    link = tmp_path / "link.csv"
    link.symlink_to(real)
    write_csv(link, {"x": [2.0]})  # written through the link, as open() would
    assert link.is_symlink() and real.read_text() == "x\n2.0\n"


def test_check_output_path(tmp_path):
    inp = _write(tmp_path, GOOD, "in.csv")
    assert check_output_path(tmp_path / "out.csv", inputs=(inp, None)) == tmp_path / "out.csv"
    cases = [
        (tmp_path, r"--out .*: is a folder"),
        (tmp_path / "nope" / "out.csv", r"the folder .*nope does not exist"),
        (inp / "out.csv", r"the folder .*in.csv is not a folder"),
        (inp, r"is the same file as the input"),
        (tmp_path / "." / "in.csv", r"is the same file as the input"),
    ]
    os.link(inp, tmp_path / "hard.csv")
    cases.append((tmp_path / "hard.csv", r"is the same file as the input"))
    for path, match in cases:
        _fails(OutputPathError, match, lambda: check_output_path(path, inputs=[inp]), path)
    # neither exists yet: compared by resolved path
    _fails(OutputPathError, "same file as the input", lambda: check_output_path(
        tmp_path / "a.csv", inputs=[tmp_path / "x" / ".." / "a.csv"], what="--json"), tmp_path / "a.csv")
    assert not (tmp_path / "nope").exists()  # no folder was created
    assert issubclass(OutputPathError, ValueError)
    if os.geteuid() != 0:  # root may write anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        (ro / "f.csv").write_text("x")
        (tmp_path / "rofile.csv").write_text("x")
        (tmp_path / "rofile.csv").chmod(0o444)
        ro.chmod(0o555)
        try:
            _fails(OutputPathError, "is not writable", lambda: check_output_path(ro / "g.csv"), ro / "g.csv")
            _fails(OutputPathError, "read-only", lambda: check_output_path(tmp_path / "rofile.csv"),
                   tmp_path / "rofile.csv")
        finally:
            ro.chmod(0o755)


# --- model files ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    """A small fitted parametric model of a planar arm (fits in a fraction of a second)."""
    rng = np.random.default_rng(3)
    q = rng.uniform(-np.pi, np.pi, (20, 2))
    y = np.asarray(jax.vmap(PlanarChain((1.02, 0.49)).fk)(q))
    path = tmp_path_factory.mktemp("model") / "good.dcal"
    ParametricCalibrator(PlanarChain((1.0, 0.5))).fit(q, y).save(path)
    return path


def _entries(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _save(path, entries, compressed=False):
    with open(path, "wb") as f:
        (np.savez_compressed if compressed else np.savez)(f, **entries)
    return path


def _meta_bytes(obj):
    return np.frombuffer(json.dumps(obj).encode(), dtype=np.uint8)


def _model_fails(path, match):
    return _fails(ModelFileError, match, lambda: diffeocal.load_model(path), path)


def test_model_file_round_trip_still_loads(model_file):
    cal = diffeocal.load_model(model_file, verify=True)
    assert cal.method == "parametric" and cal.predict(np.zeros((3, 2))).shape == (3, 2)


def test_npy_empty_and_foreign_files(tmp_path):
    np.save(tmp_path / "a.npy", np.zeros(3))
    _model_fails(tmp_path / "a.npy", r"not a diffeocal model file \(a single NumPy .npy array")
    _model_fails(_write(tmp_path, b"", "e.dcal"), r"not a diffeocal model file \(the file is empty\)")
    _model_fails(_write(tmp_path, b"hello", "h.dcal"), r"not a diffeocal model file \(not a .dcal archive\)")
    with zipfile.ZipFile(tmp_path / "z.dcal", "w") as z:
        z.writestr("readme.txt", "hi")
    _model_fails(tmp_path / "z.dcal", r"not a diffeocal model file \(no meta.json entry\)")
    _save(tmp_path / "n.dcal", {"x": np.zeros(2)})
    _model_fails(tmp_path / "n.dcal", r"not a diffeocal model file \(no meta.json entry\)")
    (tmp_path / "dir.dcal").mkdir()
    _model_fails(tmp_path / "dir.dcal", "is a directory, not a model file")


@pytest.mark.parametrize("meta,match", [
    ([1, 2], r"not a diffeocal model file \(meta.json holds a list, not a JSON object\)"),
    (3.5, r"meta.json holds a float"),
    (b"{not json", r"meta.json is not valid JSON"),
    (b"\xff\xfe{}", r"meta.json is not UTF-8 text"),
    (b"[" * 100_000 + b"]" * 100_000, r"meta.json is not valid JSON"),
    (np.zeros(3), r"meta.json is not a byte string"),
])
def test_meta_json_not_an_object(model_file, tmp_path, meta, match):
    e = _entries(model_file)
    e["meta.json"] = np.frombuffer(meta, dtype=np.uint8) if isinstance(meta, bytes) else (
        meta if isinstance(meta, np.ndarray) else _meta_bytes(meta))
    _model_fails(_save(tmp_path / "bad.dcal", e), match)


@pytest.mark.parametrize("change,match", [
    ({"format_version": 2}, r"model file format version 2 is not supported by diffeocal .* \(it reads version 1\)"),
    ({"format_version": "1"}, r"format_version '1' is not an integer"),
    ({"format_version": True}, r"format_version True is not an integer"),
    ({"method": 7}, r"field 'method' must be a JSON string, got 7"),
    ({"robot": ["planar"]}, r"field 'robot' must be a JSON object"),
    ({"config": None}, r"field 'config' must be a JSON object"),
    ({"report": []}, r"field 'report' must be a JSON object"),
    ({"arrays": "delta"}, r"field 'arrays' must be a JSON list"),
    ({"arrays": ["delta", 3]}, r"'arrays' holds 3, not a name"),
    ({"arrays": ["delta", "delta", "std"]}, r"names an array twice"),
    ({"method": "x" * 1000}, r"unknown calibration method 'xxx"),
    ({"config": {"params": 12}}, r"corrupt model file \(ValueError: params must be a parameter group's name or a list of them, got 12\)"),
    ({"config": {"max_nfev": "many"}}, r"corrupt model file \("),
])
def test_meta_json_field_types(model_file, tmp_path, change, match):
    e = _entries(model_file)
    meta = json.loads(e["meta.json"].tobytes())
    meta.update(change)
    e["meta.json"] = _meta_bytes(meta)
    msg = _model_fails(_save(tmp_path / "bad.dcal", e), match)
    assert len(msg) < 400


@pytest.mark.parametrize("array,match", [
    (np.array(["0.1", "0.2", "0.3"]), r"array 'delta' holds <U3 values, not real numbers"),
    (np.array([b"a", b"b"]), r"array 'delta' holds \|S1 values"),
    (np.zeros(3, dtype=complex), r"array 'delta' holds complex128 values"),
    (np.zeros(2, dtype=[("a", "f8"), ("b", "f8")]), r"array 'delta' holds .* values, not real numbers"),
    (np.array([1.0, None], dtype=object), r"array 'delta' holds object values"),
    (np.zeros(5), r"corrupt model file \(ValueError: arrays delta \(5,\) and std"),
    (np.zeros((7, 1)), r"corrupt model file \(ValueError"),
    (np.array([np.nan] * 7), r"array 'delta' holds non-finite values"),
])
def test_bad_arrays(model_file, tmp_path, array, match):
    e = _entries(model_file)
    e["delta"] = array
    _model_fails(_save(tmp_path / "bad.dcal", e), match)  # np.savez pickles the object array: it is never loaded


def test_arrays_of_other_real_dtypes_load_as_float64(model_file, tmp_path):
    e = _entries(model_file)
    e["delta"] = e["delta"].astype(">f4")
    cal_arrays = read_model(_save(tmp_path / "f4.dcal", e))[1]
    assert cal_arrays["delta"].dtype == np.float64 and cal_arrays["delta"].flags.writeable


def _patch_sizes(path, name, size):
    """Set the inflated size that the archive's central directory and local header state for entry ``name``
    (a crafted archive: zipfile then never inflates more than that)."""
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo(name)
    start = raw.find(b"PK\x01\x02")
    while start >= 0:  # the central directory entry of `name`
        n = int.from_bytes(raw[start + 28:start + 30], "little")
        if raw[start + 46:start + 46 + n] == name.encode():
            raw[start + 24:start + 28] = size.to_bytes(4, "little")
        start = raw.find(b"PK\x01\x02", start + 4)
    raw[info.header_offset + 22:info.header_offset + 26] = size.to_bytes(4, "little")
    path.write_bytes(bytes(raw))


def test_zip_bomb_is_refused_from_the_directory(model_file, tmp_path):
    bomb = _save(tmp_path / "bomb.dcal", {**_entries(model_file), "delta": np.zeros(1 << 18)}, compressed=True)
    _patch_sizes(bomb, "delta.npy", (1 << 32) - 16)  # claims 4 GiB
    t = time.perf_counter()
    msg = _model_fails(bomb, r"the archive would inflate to 4.0 GiB, more than a model file holds \(at most 1.0 GiB\)")
    assert time.perf_counter() - t < 0.5, msg
    # an entry claiming far more than arrays compress by: 200 MiB from a few kilobytes
    _patch_sizes(bomb, "delta.npy", 200 << 20)
    _model_fails(bomb, r"entry 'delta.npy' would inflate .* to 200.0 MiB, far more than arrays compress by")


def test_model_budget_checked_before_inflating(model_file, tmp_path, monkeypatch):
    big = _save(tmp_path / "big.dcal", {**_entries(model_file), "extra": np.zeros(1 << 19)}, compressed=True)  # 4 MiB
    monkeypatch.setattr(model_mod, "MAX_MODEL_BYTES", 1 << 20)
    monkeypatch.setattr(zipfile.ZipFile, "open", None)  # nothing is inflated
    _model_fails(big, r"would inflate to 4.0 MiB, more than a model file holds \(at most 1.0 MiB\)")
    monkeypatch.undo()
    n = len(_entries(model_file)) + 1  # the model's entries and "extra"
    monkeypatch.setattr(model_mod, "MAX_MODEL_ENTRIES", n - 1)
    _model_fails(big, rf"the archive has {n} entries, more than a model file holds \(at most {n - 1}\)")


def _npy(array, header=None):
    """The bytes of a ``.npy`` file of ``array``, optionally with another header (a dict as numpy writes)."""
    buf = io.BytesIO()
    if header is None:
        np.save(buf, array, allow_pickle=False)
    else:
        np.lib.format.write_array_header_1_0(buf, header)
        buf.write(np.ascontiguousarray(array).tobytes())
    return buf.getvalue()


@pytest.mark.parametrize("shape", [(7_000_000,), (2**40, 2**40), (0,), (10**10,) * 40],
                         ids=["7e6", "2^80", "0", "1e400"])
def test_array_header_must_match_its_entry(model_file, tmp_path, shape):
    e = _entries(model_file)
    with zipfile.ZipFile(tmp_path / "h.dcal", "w") as z:
        for k, v in e.items():
            header = {"descr": "<f8", "fortran_order": False, "shape": shape} if k == "delta" else None
            z.writestr(k + ".npy", _npy(v, header))
    _model_fails(tmp_path / "h.dcal", rf"array 'delta': its header says shape {re.escape(str(shape)[:30])}.* of "
                                      r"float64 \(.*\), but the entry holds 56 bytes")


def test_truncated_and_bit_flipped_model_files(model_file, tmp_path):
    raw = model_file.read_bytes()
    for k, cut in enumerate((10, len(raw) // 3, len(raw) - 5)):
        _model_fails(_write(tmp_path, raw[:cut], f"cut{k}.dcal"), r"(corrupt|not a diffeocal model file)")
    # One byte flipped in the middle of every entry's stored data (a header's extra field is not data): the
    # CRC, the inflater or the array check refuses it.
    with zipfile.ZipFile(model_file) as z:
        infos = z.infolist()
    for info in infos:
        o = info.header_offset
        name_len, extra_len = (int.from_bytes(raw[o + k:o + k + 2], "little") for k in (26, 28))
        flipped = bytearray(raw)
        flipped[o + 30 + name_len + extra_len + info.compress_size // 2] ^= 0xFF
        _model_fails(_write(tmp_path, bytes(flipped), f"flip_{info.filename}.dcal"), r"corrupt")


def test_any_restore_failure_is_a_model_file_error(model_file, monkeypatch):
    for exc in (IndexError("index 3"), AttributeError("no attribute"), KeyError("delta"), ZeroDivisionError()):
        def restore(*a, exc=exc, **k):
            raise exc
        monkeypatch.setattr(ParametricCalibrator, "_restore", classmethod(restore))
        _model_fails(model_file, rf"corrupt model file \({type(exc).__name__}")


def test_verify_predicts_one_configuration(model_file, monkeypatch):
    assert diffeocal.load_model(model_file, verify=True).method == "parametric"
    monkeypatch.setattr(ParametricCalibrator, "predict", lambda self, q: np.zeros((1, 3)))
    diffeocal.load_model(model_file)  # not checked by default
    _fails(ModelFileError, r"predicts shape \(1, 3\) for one configuration, not \(1, 2\)",
           lambda: diffeocal.load_model(model_file, verify=True), model_file)
    monkeypatch.setattr(ParametricCalibrator, "predict", lambda self, q: np.full((1, 2), np.nan))
    _fails(ModelFileError, r"non-finite", lambda: diffeocal.load_model(model_file, verify=True), model_file)


def test_only_what_predict_writes_counts_as_its_columns(tmp_path):
    """A targets read ignores predict's Jacobian and std columns (named by joint: dx_dshoulder), and nothing
    else: a program's dwell_duration stays a column of its own (unexpected unless mapped, then passed through)."""
    from diffeocal.io.data import joint_or_prediction_column

    assert all(joint_or_prediction_column(h) for h in ("dx_dq1", "dwz_dshoulder_pan", "dz3_dj6", "std_pos", "std_rx"))
    assert not any(joint_or_prediction_column(h) for h in ("dwell_duration", "delay_dx", "done_date", "std_dev"))
    p = _write(tmp_path, "x,y,z,dwell_duration\n0.1,0.2,0.3,2\n")
    _fails(DataFileError, r"unexpected column\(s\) dwell_duration",
           lambda: read_measurements(p, 0, 3, ignore_joint_columns=True), p)
