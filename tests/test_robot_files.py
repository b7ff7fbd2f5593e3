"""Robot files given as ``--robot X``: each either loads the model it describes or raises ``RobotSpecError``
(``URDFChainError`` for URDF) with one line naming the file and what is wrong; never another exception type,
never a silently different model."""

import json
import math
import random
import re

import numpy as np
import pytest
from typer.testing import CliRunner

import diffeocal  # noqa: F401  (float64)
from diffeocal.cli import app
from diffeocal.robots import (DHChain, PlanarChain, PoEChain, RobotSpecError, URDFChain, URDFChainError, from_spec,
                              load_robot, poe_from_dh, ur5e, write_ur5e_urdf)
from diffeocal.robots.spec import MAX_JOINTS, MAX_TABLE_BYTES, MAX_URDF_BYTES

DH_TOML = ('convention = "standard"\n[[joints]]\na = 0.3\nalpha = 0.0\nd = 0.1\ntheta = 0.0\ntype = "revolute"\n'
           '[[joints]]\na = 0.2\nalpha = 1.5\nd = 0.0\ntheta = 0.0\n')
DH_ROWS = [{"a": 0.3, "alpha": 0.0, "d": 0.1, "theta": 0.0, "type": "revolute"},
           {"a": 0.2, "alpha": 1.5, "d": 0.0, "theta": 0.0}]


def _write(path, data):
    (path.write_bytes if isinstance(data, bytes) else path.write_text)(data)
    return path


def _fails(robot, match, error=RobotSpecError):
    """``load_robot(robot)`` raises ``error`` with a one-line message matching ``match``; returns the message."""
    with pytest.raises(error, match=match) as info:
        load_robot(str(robot))
    assert type(info.value) in (RobotSpecError, URDFChainError)
    msg = str(info.value)
    assert "\n" not in msg, msg
    return msg


def _dh_json(tmp_path, name="arm.json", **top):
    return _write(tmp_path / name, json.dumps({"joints": DH_ROWS, **top}))


@pytest.fixture(scope="module")
def ur5e_urdf(tmp_path_factory):
    return write_ur5e_urdf(tmp_path_factory.mktemp("urdf") / "ur5e.urdf")


# --- 1. not a file ------------------------------------------------------------------------------------

def test_directory_is_not_a_robot_file(tmp_path):
    _fails(tmp_path, f"{re.escape(str(tmp_path))}: is a directory, not a robot file")
    (tmp_path / "arm.urdf").mkdir()
    _fails(tmp_path / "arm.urdf", r"arm\.urdf: is a directory, not a robot file", URDFChainError)
    (tmp_path / "arm.toml").mkdir()
    _fails(tmp_path / "arm.toml", r"arm\.toml: is a directory")
    _fails("/dev/null", "not a regular file")


def test_empty_name_and_missing_file(tmp_path):
    _fails("", "empty robot name")
    _fails(tmp_path / "absent.toml", "not a built-in name .* no such file")
    _fails(f"{tmp_path / 'absent.urdf'}#tip", "no such file")
    _fails(f"{tmp_path / 'arm.urdf'}#", "no link name after '#'")


# --- 2. text encoding ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name,data,line", [
    ("arm.toml", b'convention = "standard"\n# caf\xe9\n', 2),
    ("arm.yaml", b"joints:\n  - {a: 0.3, alpha: 0, d: 0, theta: 0}\nname: \xff\xfe\n", 3),
    ("arm.json", b'{"joints": [], "x": "\xc3"}', 1),
    ("arm.urdf", b"<robot name='r'>\n<link name='a\xe9'/>\n</robot>", 2),
])
def test_non_utf8_names_file_and_line(tmp_path, name, data, line):
    msg = _fails(_write(tmp_path / name, data), rf"{re.escape(name)}: line {line}, column \d+: .*must be UTF-8 text")
    assert "codec" not in msg


def test_utf16_and_declared_latin1(tmp_path):
    _fails(_write(tmp_path / "w.toml", DH_TOML.encode("utf-16")), "UTF-8")
    latin = b"<?xml version='1.0' encoding='ISO-8859-1'?><robot name='r'><link name='a'/></robot>"
    _fails(_write(tmp_path / "l.urdf", latin), "ISO-8859-1.*UTF-8", URDFChainError)


def test_byte_order_mark_is_accepted(tmp_path):
    assert load_robot(str(_write(tmp_path / "bom.toml", b"\xef\xbb\xbf" + DH_TOML.encode()))).n_joints == 2


# --- 3. syntax, shape and field errors ----------------------------------------------------------------

@pytest.mark.parametrize("name,text,match", [
    ("a.toml", "a = \n", r"invalid TOML: .*line 1, column 5"),
    ("a.toml", "[[joints]]\na = 1\na = 2\n", r"invalid TOML: .*line 3"),
    ("a.yaml", "joints:\n  - a: [1\n", r"invalid YAML: .*\(line \d+, column \d+\)"),
    ("a.yaml", "joints: []\nconvention: standard\nconvention: modified\n",
     r"invalid YAML: duplicate key 'convention' \(line 3"),
    ("a.json", '{"joints": [1,]}', r"invalid JSON: .*\(line 1, column 15\)"),
    ("a.json", '{"convention": "standard", "convention": "modified", "joints": []}',
     "invalid JSON: duplicate key 'convention'"),
])
def test_syntax_errors_name_the_place(tmp_path, name, text, match):
    _fails(_write(tmp_path / name, text), re.escape(name) + ": " + match)


@pytest.mark.parametrize("name,text", [("a.json", "[" * 5000), ("a.yaml", "[" * 5000),
                                       ("a.toml", "a = " + "[" * 5000)])
def test_deep_nesting_is_an_error(tmp_path, name, text):
    _fails(_write(tmp_path / name, text), "nested too deeply")


@pytest.mark.parametrize("name,text,found", [
    ("a.yaml", "- 1\n- 2\n", "a list"), ("a.yaml", "hello\n", "a string"), ("a.yaml", "", "nothing"),
    ("a.json", "[1, 2]", "a list"), ("a.json", "3.5", "a number"),
])
def test_top_level_must_be_a_table(tmp_path, name, text, found):
    _fails(_write(tmp_path / name, text), f"expected a table of robot fields at the top level, found {found}")


@pytest.mark.parametrize("change,match", [
    ({"joints": 3}, "non-empty list 'joints'"),
    ({"joints": []}, "non-empty list 'joints'"),
    ({"joints": ["a"]}, "joint 1 must be a table"),
    ({"row": {"a": "one"}}, r"joint 1 a must be a finite number, got 'one'"),
    ({"row": {"a": True}}, "joint 1 a must be a finite number"),
    ({"row": {"d": None}}, "joint 1 d must be a finite number"),
    ({"row": {"alpah": 1.5}}, r"joint 1: unknown key 'alpah' \(did you mean 'alpha'\?\)"),
    ({"row": {"name": "shoulder"}}, "joint 1: unknown key 'name'"),
    ({"row": {"type": "continuous"}}, "joint 1 type must be 'revolute' or 'prismatic'"),
    ({"drop": "theta"}, "joint 1 lacks theta"),
    ({"convension": "modified"}, r"top level: unknown key 'convension' \(did you mean 'convention'\?\)"),
    ({"convention": "craig"}, "convention must be 'standard' or 'modified'"),
    ({"angle_unit": "grad"}, "angle_unit must be"),
    ({"kind": "scara"}, "unknown robot kind 'scara'"),
    ({"tool": [0, 0]}, "tool must be a list of 3"),
    ({"tool": "0 0 0.1"}, "tool must be a list of 3"),
    ({"base": "eye"}, "base must be a 4x4 matrix"),
    ({"base": [[1, 0], [0, 1]]}, "base must be a 4x4 matrix"),
    ({"base": np.eye(4).tolist()[:3] + [[0.5, 0, 0, 1]]}, r"last row \[0, 0, 0, 1\].*transposed"),
    ({"base": (2 * np.eye(4)).tolist()[:3] + [[0, 0, 0, 1]]}, "not a rotation"),
    ({"base": np.diag([1.0, 1.0, -1.0, 1.0]).tolist()}, "not a rotation"),
])
def test_dh_field_errors(tmp_path, change, match):
    change = dict(change)
    rows = [dict(r) for r in DH_ROWS]
    rows[0].update(change.pop("row", {}))
    if "drop" in change:
        del rows[0][change.pop("drop")]
    path = _write(tmp_path / "arm.json", json.dumps({"joints": rows, **change}))
    _fails(path, r"arm\.json: .*" + match)


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_values(tmp_path, value):
    _fails(_write(tmp_path / "arm.toml", DH_TOML.replace("d = 0.1", f"d = {value}")), "joint 1 d must be a finite")
    _fails(_write(tmp_path / "arm.json", json.dumps({"joints": DH_ROWS, "tool": [0, 0, float(value)]})),
           r"tool\[2\] must be a finite number")
    big = json.dumps({"joints": DH_ROWS}).replace('"a": 0.3', '"a": ' + "9" * 400)
    _fails(_write(tmp_path / "big.json", big), "joint 1 a must be a finite number")


def test_units_mix_ups_are_refused(tmp_path):
    """A table in millimetres or in degrees read as radians would give a robot 1000x too large or twisted
    wrongly, silently: lengths over 100 m and angles over one turn are refused."""
    _fails(_write(tmp_path / "mm.toml", DH_TOML.replace("a = 0.3", "a = 300")), r"joint 1 a = 300 m .*millimetres")
    _fails(_write(tmp_path / "deg.toml", DH_TOML.replace("alpha = 1.5", "alpha = 90.0")),
           r"joint 2 alpha = 90 rad .*angle_unit = \"deg\"")
    deg = load_robot(str(_write(tmp_path / "ok.toml", 'angle_unit = "deg"\n' +
                                DH_TOML.replace("alpha = 1.5", "alpha = 90.0"))))
    assert math.isclose(float(deg.alpha[1]), math.pi / 2)
    _fails(_write(tmp_path / "t.toml", 'angle_unit = "deg"\n' + DH_TOML.replace("theta = 0.0", "theta = 720.0", 1)),
           "more than one turn")


def test_dh_in_three_formats_is_the_same_model(tmp_path):
    import yaml

    base = [[0.7071, -0.7071, 0, 0.1], [0.7071, 0.7071, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]  # typed to 4 digits
    table = {"convention": "modified", "joints": DH_ROWS, "tool": [0, 0, 0.05], "base": base}
    models = [load_robot(str(_write(tmp_path / "a.json", json.dumps(table)))),
              load_robot(str(_write(tmp_path / "a.yaml", yaml.safe_dump(table)))),
              load_robot(str(_write(tmp_path / "a.toml", 'convention = "modified"\ntool = [0, 0, 0.05]\nbase = '
                                    + json.dumps(base) + "\n" + DH_TOML.split("\n", 1)[1])))]
    for m in models:
        assert isinstance(m, DHChain) and m.modified and m.n_joints == 2
        R = np.asarray(m.base)[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)  # projected onto a rotation
        q = np.array([0.3, -0.2])
        np.testing.assert_allclose(np.asarray(m.fk(q)), np.asarray(models[0].fk(q)))


def test_saved_specs_load_back_exactly(tmp_path, ur5e_urdf):
    """What ``to_spec`` writes passes the checks and loads the same model."""
    planar = PlanarChain(np.array([1.0, 0.5]), np.array([0.01, -0.02]), np.array([0.1, 0.2, 0.3]))
    models = [ur5e(tool=(0.0, 0.01, 0.1)), poe_from_dh(ur5e()), URDFChain.from_urdf(ur5e_urdf), planar]
    q = np.array([0.1, -0.5, 0.3, 0.2, -0.1, 0.4])
    for i, m in enumerate(models):
        back = load_robot(str(_write(tmp_path / f"m{i}.json", json.dumps(m.to_spec()))))
        assert type(back) is type(m)
        assert from_spec(m.to_spec()) == m and not from_spec(m.to_spec()) != m  # value equality (arrays compared)
        np.testing.assert_allclose(np.asarray(back.fk(q[:m.n_joints])), np.asarray(m.fk(q[:m.n_joints])), atol=1e-12)
    assert models[3] != PlanarChain(np.array([1.0, 0.5])) and models[0] != models[1] and models[3] != "planar"
    back = load_robot(str(tmp_path / "m3.json"))
    np.testing.assert_array_equal(np.asarray(back.offsets), [0.01, -0.02])  # a planar file keeps its offsets
    np.testing.assert_array_equal(np.asarray(back.base), [0.1, 0.2, 0.3])


@pytest.mark.parametrize("spec,match", [
    ({"kind": "planar", "lengths": [1.0, 0.0]}, r"lengths\[1\] = 0; link lengths must be positive"),
    ({"kind": "planar", "lengths": [1.0, -0.5]}, "must be positive"),
    ({"kind": "planar", "lengths": [1.0], "offset": [0.0]}, "unknown key 'offset'"),
    ({"kind": "planar", "lengths": [1.0], "offsets": [0.0, 0.0]}, "offsets must be a list of 1"),
    ({"kind": "planar", "lengths": "1 0.5"}, "needs 'lengths"),
    ({"kind": "poe", "joints": [{"screw": [0, 0, 0, 0, 0, 0]}]}, "zero rotation axis"),
    ({"kind": "poe", "joints": [{"screw": [0, 0, 1, 0, 0, 0], "type": "prismatic"}]}, "prismatic: its screw needs w"),
    ({"kind": "poe", "joints": [{"screw": [0, 0, 1, 0, 0]}]}, "screw must be a list of 6"),
    ({"kind": "poe", "joints": [{"screw": [0, 0, 1, 0, 0, 0], "typ": "revolute"}]}, "unknown key 'typ'"),
    ({"kind": "poe", "joints": [{"screw": [0, 0, 1, 0, 0, 0]}], "home": [[1, 0, 0, 0]]}, "home must be a 4x4"),
    ({"kind": "poe", "joints": [{"screw": [0, 0, 1, 0, 0, 0.5]}]}, r"revolute, but its screw has a pitch"),
    ({"kind": "urdf", "joints": [{"type": "revolute", "xyz": [0, 0, 0], "rpy": [0, 0, 0], "axis": [0, 0, 0]}]},
     "joint 1 has a zero axis vector"),
    ({"kind": "urdf", "joints": [{"type": "fixed", "xyz": [0, 0, 0], "rpy": [0, 0, 0], "axis": [0, 0, 1]}]},
     "joint 1 type must be"),
    ({"kind": "urdf", "joints": [{"type": "prismatic", "xyz": [0, 0, 0], "rpy": [0, 0, 0], "axis": [1, 0, 0]}]},
     "prismatic and needs finite lower and upper"),
    ({"kind": "urdf", "joints": [{"type": "revolute", "xyz": [0, 0, 0], "rpy": [0, 0, 0], "axis": [1, 0, 0],
                                  "lower": 1, "upper": -1}]}, "lower limit 1 above upper limit -1"),
    ({"kind": "urdf", "joints": [{"type": "revolute", "xyz": [0, 0], "rpy": [0, 0, 0], "axis": [1, 0, 0]}]},
     "joint 1 xyz must be a list of 3"),
    ({"kind": "urdf", "joints": [{"type": "revolute", "xyz": [0, 0, 0], "rpy": [0, 0, 0], "axis": [1, 0, 0],
                                  "name": "j"}] * 2}, "duplicate joint name 'j'"),
    ({"kind": "urdf", "joints": [{"type": "revolute", "xyz": [0, 0, 0], "rpy": [0, 0, 0], "axis": [1, 0, 0]}],
      "tip": {"xyz": [0, 0, 0], "rpy": [0, 0, 0], "xzy": 1}}, "tip: unknown key 'xzy'"),
    ({"kind": "urdf"}, "non-empty list 'joints'"),
])
def test_other_kinds_field_errors(tmp_path, spec, match):
    _fails(_write(tmp_path / "spec.json", json.dumps(spec)), r"spec\.json: .*" + match)


def test_poe_screws_are_scaled_to_a_unit_axis(tmp_path):
    """[0, 2, 0, -0.6, 0, 0] turned its joint by 2 q; a prismatic [0, 0, 0, 0, 0, 2] moved 2 m per metre."""
    spec = {"kind": "poe", "home": [[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0.3], [0, 0, 0, 1]],
            "joints": [{"screw": [0, 0, 1, 0, 0, 0]}, {"screw": [0, 2, 0, -0.6, 0, 0]},
                       {"screw": [0, 0, 0, 0, 0, 2], "type": "prismatic"}]}
    r = load_robot(_write(tmp_path / "poe.json", json.dumps(spec)))
    np.testing.assert_allclose(np.asarray(r.screws)[1:], [[0, 1, 0, -0.3, 0, 0], [0, 0, 0, 0, 0, 1]])
    np.testing.assert_allclose(np.asarray(r.fk(np.array([0.0, 0.0, 0.25]))), [0.5, 0.0, 0.55], atol=1e-12)


# --- 4. URDF structure --------------------------------------------------------------------------------

def _urdf(joints: str, links=("a", "b", "c")) -> str:
    return "<robot name='t'>\n" + "".join(f"<link name='{n}'/>\n" for n in links) + joints + "</robot>\n"


def _joint(name, parent, child, kind="revolute", axis="0 0 1", extra="", origin=""):
    return (f"<joint name='{name}' type='{kind}'>{origin}<parent link='{parent}'/><child link='{child}'/>"
            f"<axis xyz='{axis}'/><limit lower='-1' upper='1' effort='1' velocity='1'/>{extra}</joint>\n")


@pytest.mark.parametrize("body,links,match", [
    (_joint("j1", "a", "b") + _joint("j2", "zz", "c"), "abc", r"line 6: joint 'j2' has parent link 'zz', which is not"),
    (_joint("j1", "a", "b") + _joint("j2", "b", "zz"), "abc", r"joint 'j2' has child link 'zz'"),
    (_joint("j1", "a", "b") + _joint("j1", "b", "c"), "abc", r"duplicate joint name 'j1' \(lines 5 and 6\)"),
    (_joint("j1", "a", "b"), "abb", r"duplicate link name 'b' \(lines 3 and 4\)"),
    (_joint("j1", "a", "b") + _joint("j2", "b", "a"), "ab", "closed loop through links a, b"),
    (_joint("j1", "a", "b") + _joint("j2", "b", "c") + _joint("j3", "c", "b"), "abc", "child of two joints"),
    (_joint("j1", "a", "b", axis="0 0 0"), "ab", r"joint 'j1' has a zero \(or invalid\) axis vector"),
    (_joint("j1", "a", "b", axis="0 x 1"), "ab", r"line 4: <axis xyz='0 x 1'> must be 3 finite numbers"),
    (_joint("j1", "a", "b", axis="0 1"), "ab", r"<axis xyz='0 1'> must be 3"),
    (_joint("j1", "a", "b", origin="<origin xyz='0 0 nan'/>"), "ab", "<origin xyz='0 0 nan'> must be 3 finite"),
    (_joint("j1", "a", "b", origin="<origin rpy='0 0 90'/>"), "ab", "more than one turn: URDF angles are in radians"),
    (_joint("j1", "a", "b", origin="<origin xyz='0 0 ${d}'/>"), "ab", r"must be 3 finite numbers"),
    (_joint("j1", "a", "b", origin="<origin xyz='0 0 250'/>"), "ab", "250 m from the previous moving joint"),
    (_joint("j1", "a", "b") + _joint("t", "b", "c", kind="fixed", origin="<origin xyz='300 0 0'/>"), "abc",
     "link 'c' is 300 m from the last moving joint"),  # a tip in millimetres
    (_joint("j1", "a", "b", kind="hinge"), "ab", "joint 'j1' has type 'hinge'"),
    (_joint("j1", "a", "b").replace("<parent link='a'/>", ""), "ab", r"joint 'j1' has no <parent link=\.\.\.>"),
    (_joint("j1", "a", "b").replace(" name='j1'", ""), "ab", "<joint> has no name attribute"),
    (_joint("j1", "a", "b").replace("lower='-1'", "lower='low'"), "ab", "<limit lower='low'> must be a finite"),
    (_joint("j1", "a", "b") + _joint("j2", "b", "c", extra="<mimic joint='jx'/>"), "abc",
     "joint 'j2' mimics 'jx', which is not a joint of the file"),
    (_joint("j1", "a", "b", kind="fixed"), "ab", "has no moving joint"),
])
def test_urdf_structure_errors(tmp_path, body, links, match):
    _fails(_write(tmp_path / "arm.urdf", _urdf(body, links)), r"arm\.urdf: .*" + match, URDFChainError)


def test_mimic_outside_the_chain_is_fine(tmp_path):
    """A gripper finger that mimics another, past the chosen tip, does not touch the chain."""
    path = _write(tmp_path / "g.urdf", _urdf(_joint("j1", "a", "b") + _joint("f1", "b", "c") +
                                             _joint("f2", "b", "d", extra="<mimic joint='f1'/>"), "abcd"))
    assert load_robot(f"{path}#b").joint_names == ("j1",)
    _fails(f"{path}#d", "mimics 'f1', which is not on the chain 'a' -> 'd'", URDFChainError)
    # On the chain, a mimic joint is no coordinate (tests/test_coupled.py has the rest).
    path.write_text(_urdf(_joint("j1", "a", "b") + _joint("j2", "b", "c", extra="<mimic joint='j1' multiplier='2'/>")))
    assert load_robot(str(path)).joint_names == ("j1",)


@pytest.mark.parametrize("text,match", [
    ("", "the file is empty"),
    ("   \n", "the file is empty"),
    ("<sdf version='1.6'><model name='m'/></sdf>", "this is an SDF file"),
    ("<foo name='x'><link name='a'/></foo>", r"the root element is <foo>, not <robot>"),
    ("<robot><link name='a'/></robot>", "<robot> has no name attribute"),
    ("<robot name='r'/>", r"no <link> in <robot>"),
    ("<robot name='r'><link/></robot>", "<link> has no name attribute"),
    ("<robot name='r'><link name='a'>", r"not well-formed XML: .*line 1"),
    ("<robot name='r'><link name='a'/></robot><x/>", r"not well-formed XML: Extra content"),
    ("<!DOCTYPE robot [<!ENTITY n 'a'>]><robot name='&n;'><link name='a'/></robot>", "declares XML entities"),
    ("<robot name='r' xmlns:xacro='http://ros.org/wiki/xacro'><xacro:property name='p' value='1'/><link name='a'/>"
     + "</robot>", "xacro macro; expand the file"),
    ("just text", "not well-formed XML"),
])
def test_not_a_urdf(tmp_path, text, match):
    _fails(_write(tmp_path / "x.urdf", text), r"x\.urdf: .*" + match, URDFChainError)


def test_unknown_tip_and_other_suffixes(tmp_path, ur5e_urdf):
    _fails(f"{ur5e_urdf}#nolink", r"ur5e\.urdf: no link named 'nolink'", URDFChainError)
    _fails(_write(tmp_path / "arm.urdf.xacro", "<robot/>"), r"unknown robot file type '\.xacro'.*expand it")
    _fails(_write(tmp_path / "arm.sdf", "<sdf/>"), r"unknown robot file type '\.sdf'")
    _fails(_write(tmp_path / "arm.txt", DH_TOML), r"unknown robot file type '\.txt'")
    _fails(f"{_write(tmp_path / 'arm.toml', DH_TOML)}#x", "'#tip_link' is for URDF files only")


def test_truncated_urdf_never_loads_a_shorter_chain(ur5e_urdf, tmp_path):
    """yourdfpy's recovering parser would keep the joints before a cut; every cut must be an error instead."""
    data = ur5e_urdf.read_bytes().rstrip()
    for cut in range(len(data) // 2, len(data) - 1, 37):
        path = _write(tmp_path / "cut.urdf", data[:cut])
        _fails(path, r"cut\.urdf: ", URDFChainError)


# --- 5, 6. sizes and counts ---------------------------------------------------------------------------

@pytest.mark.parametrize("name,limit", [("big.toml", MAX_TABLE_BYTES), ("big.urdf", MAX_URDF_BYTES)])
def test_huge_files_are_refused_before_reading(tmp_path, name, limit):
    path = tmp_path / name
    with open(path, "wb") as f:  # sparse: the size is what counts, nothing is written
        f.truncate(max(limit + 1, 50 * 2**20 + 1))
    _fails(path, r"too large for a robot file \(at most [\d.]+ [KM]iB\)")


def test_joint_counts_are_bounded(tmp_path):
    rows = "".join("[[joints]]\na = 0.01\nalpha = 0.0\nd = 0.0\ntheta = 0.0\n" for _ in range(10_000))
    _fails(_write(tmp_path / "many.toml", rows), f"10000 joints; at most {MAX_JOINTS} are supported")
    ok = "".join("[[joints]]\na = 0.01\nalpha = 0.0\nd = 0.0\ntheta = 0.0\n" for _ in range(MAX_JOINTS))
    assert load_robot(str(_write(tmp_path / "ok.toml", ok))).n_joints == MAX_JOINTS
    _fails("planar:" + ",".join(["0.1"] * (MAX_JOINTS + 1)), f"at most {MAX_JOINTS}")
    _fails(_write(tmp_path / "p.json", json.dumps({"kind": "planar", "lengths": [0.1] * 1000})), "1000 links")
    n = 2 * MAX_JOINTS
    links = [f"l{i}" for i in range(n + 1)]
    snake = _write(tmp_path / "snake.urdf", _urdf("".join(_joint(f"j{i}", links[i], links[i + 1]) for i in range(n)),
                                                 links))
    _fails(snake, f"more than {MAX_JOINTS} moving joints", URDFChainError)
    _fails(f"{snake}#{links[-1]}", f"has {n} moving joints; at most {MAX_JOINTS}", URDFChainError)
    assert load_robot(f"{snake}#l{MAX_JOINTS}").n_joints == MAX_JOINTS


# --- never another exception type ---------------------------------------------------------------------

def _mutations(data: bytes, rng: random.Random, count: int):
    """Byte flips, deletions, insertions and cuts of ``data``."""
    for _ in range(count):
        b = bytearray(data)
        for _ in range(rng.randint(1, 3)):
            if not b:
                break
            i = rng.randrange(len(b))
            op = rng.randrange(4)
            if op == 0:
                b[i] = rng.randrange(256)
            elif op == 1:
                del b[i:i + rng.randint(1, 8)]
            elif op == 2:
                b[i:i] = rng.choice([b"[", b"]", b"{", b'"', b"<", b">", b"'", b"=", b"\n", b"-", b"e9", b"\x00"])
            else:
                b = b[:i]
        yield bytes(b)


@pytest.mark.parametrize("name", ["arm.toml", "arm.yaml", "arm.json", "arm.urdf"])
def test_mutated_files_load_or_raise_robot_spec_error(tmp_path, ur5e_urdf, name):
    import yaml

    table = {"convention": "standard", "joints": DH_ROWS, "tool": [0.0, 0.0, 0.1]}
    data = {"arm.toml": DH_TOML.encode(), "arm.yaml": yaml.safe_dump(table).encode(),
            "arm.json": json.dumps(table).encode(), "arm.urdf": ur5e_urdf.read_bytes()}[name]
    rng = random.Random(name)
    for mutated in _mutations(data, rng, 60):
        path = _write(tmp_path / name, mutated)
        try:
            model = load_robot(str(path))
        except RobotSpecError as e:
            assert "\n" not in str(e) and str(path) in str(e), str(e)
        else:
            assert isinstance(model, (DHChain, URDFChain, PoEChain, PlanarChain))
            assert np.all(np.isfinite(np.asarray(model.fk(np.zeros(model.n_joints)))))


# --- the command line ---------------------------------------------------------------------------------

def test_cli_reports_a_bad_robot_file_in_one_line(tmp_path):
    bad = _write(tmp_path / "arm.toml", DH_TOML.replace("alpha = 0.0", "alpah = 0.0"))
    for robot, match in ((tmp_path, "is a directory, not a robot file"), (bad, "unknown key 'alpah'")):
        r = CliRunner().invoke(app, ["calibrate", "--robot", str(robot), "--data", "x.csv", "--out", "m.dcal"])
        assert r.exit_code == 2, r.output
        assert match in r.output and "Traceback" not in r.output
