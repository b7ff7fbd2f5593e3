"""Robots from names and files: ``planar-rr``, ``planar:1.0,0.5``, ``ur5e``, a URDF file (``arm.urdf``,
``arm.urdf#tip_link`` for the chain from the root to ``tip_link``), a saved spec (JSON/TOML/YAML with
``kind = "urdf"`` or ``"poe"``), or a DH table (TOML, YAML, JSON).

A DH file looks like (TOML)::

    convention = "standard"        # or "modified"
    angle_unit = "deg"             # or "rad" (the default), for alpha, theta and tool_rpy
    tool = [0.0, 0.0, 0.1]         # measured point in the last frame, metres (optional)
    tool_rpy = [0.0, 0.0, 90.0]    # measured frame's roll, pitch, yaw there, in angle_unit (optional)
    base = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]   # optional 4x4
    [[joints]]
    a = 0.0
    alpha = 90.0
    d = 0.1625
    theta = 0.0
    type = "revolute"              # or "prismatic"

A file with ``kind = "planar"`` and ``lengths = [...]`` (optional ``offsets``, ``base = [x, y, angle]``) gives a
planar chain.

What a robot file must satisfy (anything else is a ``RobotSpecError`` naming the file and what is wrong):

- a regular file (not a directory), UTF-8 text, at most ``MAX_TABLE_BYTES`` (tables) or ``MAX_URDF_BYTES`` (URDF);
- one table (mapping) at the top level, with only the keys its kind reads: an unknown key (a typo such as
  ``alpah``) is an error, since it would otherwise silently take the default; duplicate keys are errors too;
- at most ``MAX_JOINTS`` joints; numbers finite; lengths in metres, at most ``MAX_LENGTH_M`` in size (a table in
  millimetres is refused, not read as a robot a thousand times too big); angles at most one turn (2 pi rad or
  360 deg: a table in degrees read as radians is refused); ``base``/``home`` rigid transforms (rotation part
  orthonormal to 1e-3, projected onto the nearest rotation, last row ``0 0 0 1``).
"""

from __future__ import annotations

import difflib
import json
import math
import tomllib
from pathlib import Path

import numpy as np

from diffeocal.robots.catalog import SPATIAL
from diffeocal.robots.dh import DHChain
from diffeocal.robots.planar import PlanarChain
from diffeocal.robots.poe import PoEChain
from diffeocal.robots.reading import (MAX_JOINTS, MAX_LENGTH_M, MAX_TABLE_BYTES, MAX_URDF_BYTES,  # noqa: F401
                                      ROTATION_TOL, RobotSpecError, check_robot_file, decode_utf8,
                                      read_robot_bytes)
from diffeocal.robots.urdf import MOVING, URDFChain

BUILTIN = {"planar-rr": (1.0, 0.5)}

# Specs around another chain's (its "chain" field): the model with the elastic stage (robots.gravity) and coupled
# (mimic) joints (robots.coupled) and several measured points (robots.markers), with the kinds of chain each may hold.
WRAPPED = {"elastic": ("dh", "urdf", "poe", "coupled"), "coupled": ("dh", "urdf", "tree"),
           "markers": ("dh", "urdf", "poe", "coupled", "elastic", "tree")}


def _wrapper(kind: str):
    if kind == "elastic":
        from diffeocal.robots.gravity import ElasticChain

        return ElasticChain
    if kind == "markers":
        from diffeocal.robots.markers import MarkerChain

        return MarkerChain
    from diffeocal.robots.coupled import CoupledChain

    return CoupledChain


def _check_finite(value, where: str = "robot") -> None:
    """Refuse a NaN anywhere in a spec, and an infinity outside joint limits (a model file edited by hand, or one
    written by a buggy tool: its predictions would be NaN without a word)."""
    if isinstance(value, dict):
        for k, v in value.items():
            _check_finite(v, f"{where}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_finite(v, f"{where}[{i}]")
    elif isinstance(value, float) and not math.isfinite(value):
        limit = any(k in where.rsplit(".", 1)[-1] for k in ("lower", "upper", "limit"))
        if math.isnan(value) or not limit:
            raise RobotSpecError(f"{where} = {value!r}: a robot spec holds finite numbers only")


def from_spec(spec: dict):
    """Inverse of ``robot.to_spec()``. Refuses NaN (and infinities outside joint limits) anywhere in it."""
    if not isinstance(spec, dict):
        raise RobotSpecError(f"a robot spec must be a table, got {_type_name(spec)}")
    _check_finite(spec)
    kind = spec.get("kind")
    if kind == "planar":
        cls = PlanarChain
    elif kind == "dh":
        cls = DHChain
    elif kind in ("urdf", "poe"):
        cls = URDFChain if kind == "urdf" else PoEChain
    elif kind == "tree":
        from diffeocal.robots.tree import TreeChain

        cls = TreeChain
    elif kind in WRAPPED:  # a stage or a coupling around a chain: the chain's spec, then its own fields
        inner_kinds = WRAPPED[kind]
        if not isinstance(spec.get("chain"), dict) or spec["chain"].get("kind") not in inner_kinds:
            raise RobotSpecError(f"a {kind} robot spec needs 'chain', the spec of a chain of kind "
                                 f"{', '.join(map(repr, inner_kinds))}")
        chain = from_spec(spec["chain"])
        try:
            return _wrapper(kind).from_spec(spec, chain)
        except (KeyError, TypeError, ValueError) as e:
            raise RobotSpecError(f"invalid {kind!r} robot spec: {type(e).__name__}: {e}") from e
    else:
        raise RobotSpecError(f"unknown robot kind {kind!r} (expected 'planar', 'dh', 'urdf', 'poe', 'tree', "
                             "'elastic', 'coupled' or 'markers')")
    try:
        return cls.from_spec(spec)
    except RobotSpecError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
        raise RobotSpecError(f"invalid {kind!r} robot spec: {type(e).__name__}: {e}") from e


# --- reading files ----------------------------------------------------------------------------------

def _type_name(value) -> str:
    """What a parsed value is, in the words of the file formats."""
    if value is None:
        return "nothing (an empty document)"
    for t, name in ((dict, "a table"), (list, "a list"), (str, "a string"), (bool, "a boolean"),
                    ((int, float), "a number")):
        if isinstance(value, t):
            return f"{name} ({value!r})" if name in ("a string", "a number", "a boolean") else name
    return f"a {type(value).__name__}"


class _Unparsable(ValueError):
    """A parser's error, as one line that says where."""


def _json_pairs(pairs):
    """JSON objects with unique keys: ``json`` keeps the last of two equal keys, silently."""
    out = {}
    for k, v in pairs:
        if k in out:
            raise _Unparsable(f"duplicate key {k!r}")
        out[k] = v
    return out


def _yaml_message(e) -> str:
    """One line from a PyYAML error: its problem and where (PyYAML's own text spans several lines)."""
    mark = getattr(e, "problem_mark", None)
    problem = getattr(e, "problem", None)
    if mark is not None and problem:
        context = getattr(e, "context", None)
        return f"{problem} (line {mark.line + 1}, column {mark.column + 1})" + (f", {context}" if context else "")
    return " ".join(str(e).split())


def _yaml_load(text: str):
    """``yaml.safe_load`` that refuses duplicate keys (PyYAML keeps the last, silently)."""
    import yaml

    class UniqueKeyLoader(yaml.SafeLoader):
        def construct_mapping(self, node, deep=False):
            seen = set()
            for key_node, _ in node.value:
                if isinstance(key_node, yaml.ScalarNode) and key_node.tag != "tag:yaml.org,2002:merge":
                    key = (key_node.tag, key_node.value)
                    if key in seen:
                        raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key_node.value!r}",
                                                                key_node.start_mark)
                    seen.add(key)
            return super().construct_mapping(node, deep=deep)

    try:
        return yaml.load(text, Loader=UniqueKeyLoader)  # a SafeLoader subclass: no arbitrary objects
    except yaml.YAMLError as e:
        raise _Unparsable(_yaml_message(e)) from None


TABLE_SUFFIXES = {".toml": "TOML", ".yaml": "YAML", ".yml": "YAML", ".json": "JSON"}


def _parse_table(path: Path, text: str, fmt: str):
    """The parsed document; a syntax error names the file and the parser's line and column."""
    try:
        if fmt == "TOML":
            return tomllib.loads(text)
        if fmt == "YAML":
            return _yaml_load(text)
        return json.loads(text, object_pairs_hook=_json_pairs)
    except json.JSONDecodeError as e:
        raise RobotSpecError(f"{path}: invalid JSON: {e.msg} (line {e.lineno}, column {e.colno})") from None
    except RecursionError:
        raise RobotSpecError(f"{path}: invalid {fmt}: nested too deeply for a robot file") from None
    except ValueError as e:  # tomllib.TOMLDecodeError, _Unparsable, an integer of too many digits
        raise RobotSpecError(f"{path}: invalid {fmt}: {' '.join(str(e).split())}") from None


def _read_table(path: Path) -> dict:
    """A TOML, YAML or JSON robot file as a table: the file and its suffix are checked before it is read, the text
    must be UTF-8 and parse, and its top level must be a table (mapping)."""
    check_robot_file(path, MAX_TABLE_BYTES)  # a directory or a device is named as such, whatever its suffix
    suffix = path.suffix.lower()
    fmt = TABLE_SUFFIXES.get(suffix)
    if fmt is None:
        hint = {".xacro": "; expand it to URDF first (xacro file.urdf.xacro > file.urdf)",
                ".sdf": "; only URDF robot descriptions are read", ".dcal": "; that is a model file (use --model)"}
        raise RobotSpecError(f"{path}: unknown robot file type {suffix!r} (use .urdf, .toml, .yaml or .json)"
                             + hint.get(suffix, ""))
    text = decode_utf8(path, read_robot_bytes(path, MAX_TABLE_BYTES))
    table = _parse_table(path, text, fmt)
    if not isinstance(table, dict):
        raise RobotSpecError(f"{path}: expected a table of robot fields at the top level, found {_type_name(table)}")
    return table


# --- values -----------------------------------------------------------------------------------------

def _keys(path, where: str, table: dict, allowed) -> None:
    """No key outside ``allowed``: a misspelt key would otherwise be ignored and its field take the default."""
    for k in table:
        if k not in allowed:
            close = difflib.get_close_matches(str(k), list(allowed), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise RobotSpecError(f"{path}: {where}: unknown key {k!r}{hint}; allowed keys: {', '.join(allowed)}")


def _number(path, where, value) -> float:
    """A finite int or float (not a boolean, not a string)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    try:
        ok = ok and math.isfinite(value)
    except OverflowError:  # an integer beyond float range
        ok = False
    if not ok:
        raise RobotSpecError(f"{path}: {where} must be a finite number, got {value!r}")
    return float(value)


def _length(path, where, value) -> float:
    """A finite number of metres, at most ``MAX_LENGTH_M`` in size."""
    x = _number(path, where, value)
    if abs(x) > MAX_LENGTH_M:
        raise RobotSpecError(f"{path}: {where} = {x:g} m is more than {MAX_LENGTH_M:g} m; lengths are in metres "
                             "(is the table in millimetres?)")
    return x


def _angle(path, where, value, unit: str = "rad") -> float:
    """A finite angle of at most one turn in ``unit``, returned in radians: more than 2 pi radians is almost
    surely a value in degrees."""
    x = _number(path, where, value)
    if unit == "deg":
        if abs(x) > 360.0:
            raise RobotSpecError(f"{path}: {where} = {x:g} deg is more than one turn (360 deg)")
        return math.radians(x)
    if abs(x) > 2 * math.pi + 1e-9:
        raise RobotSpecError(f"{path}: {where} = {x:g} rad is more than one turn (2 pi); if it is in degrees, "
                             'set angle_unit = "deg"')
    return x


def _list(path, where, value, n: int | None = None, what: str = "numbers") -> list:
    """``value`` as a list (of ``n`` items when given)."""
    if not isinstance(value, (list, tuple)) or (n is not None and len(value) != n):
        size = f"{n} " if n is not None else ""
        raise RobotSpecError(f"{path}: {where} must be a list of {size}{what}, got {value!r}"[:300])
    return list(value)


def _lengths(path, where, value, n: int) -> np.ndarray:
    return np.array([_length(path, f"{where}[{i}]", v) for i, v in enumerate(_list(path, where, value, n))])


def _angles(path, where, value, n: int, unit: str = "rad") -> np.ndarray:
    return np.array([_angle(path, f"{where}[{i}]", v, unit) for i, v in enumerate(_list(path, where, value, n))])


def _rigid(path, where, value) -> np.ndarray:
    """A 4x4 rigid transform: finite entries, last row ``0 0 0 1``, a translation of at most ``MAX_LENGTH_M``
    and a proper rotation to ``ROTATION_TOL``, which is projected onto the nearest rotation (so that a rotation
    typed to four digits moves no point off its sphere). A transposed matrix (translation in the last row)
    or one with a scale fails."""
    if not (isinstance(value, (list, tuple)) and len(value) == 4
            and all(isinstance(r, (list, tuple)) and len(r) == 4 for r in value)):
        raise RobotSpecError(f"{path}: {where} must be a 4x4 matrix (a list of 4 rows of 4 numbers), got "
                             f"{value!r}"[:300])
    M = np.array([[_number(path, f"{where}[{i}][{k}]", v) for k, v in enumerate(r)] for i, r in enumerate(value)])
    if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0], rtol=0, atol=1e-9):
        raise RobotSpecError(f"{path}: {where} must be a rigid transform with last row [0, 0, 0, 1], got "
                             f"{M[3].tolist()} (is it transposed?)")
    for i, v in enumerate(M[:3, 3]):
        _length(path, f"{where}[{i}][3]", v)
    R = M[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > ROTATION_TOL or np.linalg.det(R) <= 0:
        raise RobotSpecError(f"{path}: {where}'s rotation part is not a rotation (|R^T R - I| = {err:.2g}, "
                             f"det = {np.linalg.det(R):.3g}); a rigid transform has no scale or mirror")
    U, _, Vt = np.linalg.svd(R)
    M[:3, :3] = U @ Vt
    return M


def _rows(path, table: dict, what: str) -> list[dict]:
    """The non-empty list ``joints`` of at most ``MAX_JOINTS`` tables."""
    joints = table.get("joints")
    if not isinstance(joints, list) or not joints:
        raise RobotSpecError(f"{path}: needs a non-empty list 'joints' of {what}")
    if len(joints) > MAX_JOINTS:
        raise RobotSpecError(f"{path}: {len(joints)} joints; at most {MAX_JOINTS} are supported")
    for i, j in enumerate(joints, start=1):
        if not isinstance(j, dict):
            raise RobotSpecError(f"{path}: joint {i} must be a table of {what}, got {_type_name(j)}")
    return joints


def _choice(path, where, value, options) -> str:
    if not isinstance(value, str) or value not in options:
        raise RobotSpecError(f"{path}: {where} must be {' or '.join(map(repr, options))}, got {value!r}")
    return value


def _string(path, where, value) -> str:
    if not isinstance(value, str):
        raise RobotSpecError(f"{path}: {where} must be a string, got {value!r}")
    return value


# --- models from tables -----------------------------------------------------------------------------

DH_KEYS = ("kind", "convention", "angle_unit", "tool", "tool_rpy", "base", "joints")
DH_ROW_KEYS = ("a", "alpha", "d", "theta", "type", "mass", "com", "coupling", "coupling_offset")
MAX_MASS_KG = 1e4


def _masses(path, rows: list[dict], frame: str) -> dict:
    """``masses``/``coms`` keyword arguments from rows with optional ``mass`` (kg, >= 0) and ``com`` (3 lengths,
    in ``frame``); a row without them weighs nothing. ``{}`` where no row has either."""
    if not any("mass" in j or "com" in j for j in rows):
        return {}
    masses, coms = [], []
    for i, j in enumerate(rows, start=1):
        m = _number(path, f"joint {i} mass", j.get("mass", 0.0))
        if not 0 <= m <= MAX_MASS_KG:
            raise RobotSpecError(f"{path}: joint {i} mass = {m:g} kg; a link's mass must be in [0, {MAX_MASS_KG:g}] kg")
        masses.append(m)
        coms.append(_lengths(path, f"joint {i} com ({frame})", j.get("com", [0.0, 0.0, 0.0]), 3))
    return {"masses": np.array(masses), "coms": np.array(coms)}


def _dh_from_table(path: Path, table: dict) -> DHChain:
    """A DH table: known keys only; ``a``, ``d`` lengths and ``alpha``, ``theta`` angles in every row (see
    ``_length``, ``_angle``); ``type`` revolute (default) or prismatic; optional tool, tool_rpy and base."""
    _keys(path, "top level", table, DH_KEYS)
    convention = _choice(path, "convention", table.get("convention", "standard"), ("standard", "modified"))
    unit = _choice(path, "angle_unit", table.get("angle_unit", "rad"), ("rad", "deg"))
    rows = []
    for i, j in enumerate(_rows(path, table, "DH rows (a, alpha, d, theta, type)"), start=1):
        _keys(path, f"joint {i}", j, DH_ROW_KEYS)
        missing = [k for k in ("a", "alpha", "d", "theta") if k not in j]
        if missing:
            raise RobotSpecError(f"{path}: joint {i} lacks {', '.join(missing)}")
        kind = _choice(path, f"joint {i} type", j.get("type", "revolute"), ("revolute", "prismatic"))
        rows.append((_length(path, f"joint {i} a", j["a"]), _angle(path, f"joint {i} alpha", j["alpha"], unit),
                     _length(path, f"joint {i} d", j["d"]), _angle(path, f"joint {i} theta", j["theta"], unit),
                     kind == "revolute"))
    couplings = [_dh_coupling(path, i, j, len(table["joints"]), unit) for i, j in enumerate(table["joints"], start=1)]
    base = None if table.get("base") is None else _rigid(path, "base", table["base"])
    tool = table.get("tool")
    if tool is not None:
        tool = _lengths(path, "tool", tool, 3)
    tool_rpy = table.get("tool_rpy")
    if tool_rpy is not None:
        if not (isinstance(tool_rpy, list) and len(tool_rpy) == 3):
            raise RobotSpecError(f"{path}: tool_rpy must be a list of 3 finite numbers (roll, pitch, yaw, in "
                                 f"angle_unit {unit!r})")
        tool_rpy = _angles(path, "tool_rpy", tool_rpy, 3, unit)
    a, alpha, d, theta, rev = zip(*rows)
    chain = DHChain(a=a, alpha=alpha, d=d, theta=theta, revolute=rev, modified=convention == "modified",
                    base=base, tool=tool, tool_rpy=tool_rpy, **_masses(path, table["joints"], "the link's DH frame"))
    from diffeocal.robots.coupled import CouplingError, coupled

    try:
        return coupled(chain, couplings)
    except CouplingError as e:
        raise RobotSpecError(f"{path}: {e}") from None


def _dh_coupling(path, i: int, row: dict, n: int, unit: str) -> dict | None:
    """Row ``i``'s ``coupling`` (``{row: coefficient}``, rows numbered from 1, as TOML/JSON strings or YAML
    integers) and ``coupling_offset`` (in ``angle_unit`` for a revolute row, metres for a prismatic one) as
    :func:`diffeocal.robots.coupled.resolve` takes them, rows from 0; None for an independent row."""
    if "coupling" not in row:
        if "coupling_offset" in row:
            raise RobotSpecError(f"{path}: joint {i} has coupling_offset but no coupling")
        return None
    table = row["coupling"]
    if not isinstance(table, dict) or not table:
        raise RobotSpecError(f"{path}: joint {i} coupling must be a table {{row = coefficient}} (rows numbered from "
                             f"1), got {_type_name(table)}")
    joints = {}
    for key, coef in table.items():
        try:
            leader = int(key)
        except (TypeError, ValueError):
            leader = 0
        if str(key).strip() != str(leader) or not 1 <= leader <= n:
            raise RobotSpecError(f"{path}: joint {i} coupling names row {key!r}; rows are numbered 1 to {n}")
        joints[leader - 1] = _number(path, f"joint {i} coupling[{key}]", coef)
    prismatic = row.get("type", "revolute") == "prismatic"
    where = f"joint {i} coupling_offset"
    offset = row.get("coupling_offset", 0.0)
    offset = _length(path, where, offset) if prismatic else _angle(path, where, offset, unit)
    return {"joints": joints, "offset": offset}


PLANAR_KEYS = ("kind", "lengths", "offsets", "base")


def _planar_from_table(path: Path, table: dict) -> PlanarChain:
    """``lengths``: 1 to ``MAX_JOINTS`` positive lengths; ``offsets`` (radians, one per link) and ``base``
    (``[x, y, angle]``) optional, as ``PlanarChain.to_spec`` writes them."""
    _keys(path, "top level", table, PLANAR_KEYS)
    lengths = table.get("lengths")
    if not isinstance(lengths, list) or not lengths:
        raise RobotSpecError(f"{path}: a planar robot needs 'lengths = [...]'")
    if len(lengths) > MAX_JOINTS:
        raise RobotSpecError(f"{path}: {len(lengths)} links; at most {MAX_JOINTS} are supported")
    lengths = [_length(path, f"lengths[{i}]", v) for i, v in enumerate(lengths)]
    bad = [i for i, v in enumerate(lengths) if v <= 0]
    if bad:
        raise RobotSpecError(f"{path}: lengths[{bad[0]}] = {lengths[bad[0]]:g}; link lengths must be positive")
    n = len(lengths)
    offsets = _angles(path, "offsets", table["offsets"], n) if "offsets" in table else np.zeros(n)
    base = table.get("base", [0.0, 0.0, 0.0])
    base = np.array([*_lengths(path, "base", _list(path, "base", base, 3)[:2], 2), _angle(path, "base[2]", base[2])])
    return PlanarChain(np.array(lengths), offsets, base)


POE_KEYS = ("kind", "joints", "home", "tool")
POE_ROW_KEYS = ("screw", "type", "mass", "com")


def _poe_from_table(path: Path, table: dict):
    """Screws ``(w, v)``: finite; a revolute joint's ``w`` nonzero, its axis at most ``MAX_LENGTH_M`` from the
    origin and no pitch (``w . v = 0``), a prismatic joint's ``w`` zero (``PoEChain`` ignores it) and ``v``
    nonzero; each scaled to a unit ``w`` (revolute) or ``v`` (prismatic); ``home`` rigid."""
    _keys(path, "top level", table, POE_KEYS)
    screws, revolute = [], []
    for i, j in enumerate(_rows(path, table, "PoE joints (screw, type)"), start=1):
        _keys(path, f"joint {i}", j, POE_ROW_KEYS)
        if "screw" not in j:
            raise RobotSpecError(f"{path}: joint {i} lacks screw")
        s = np.array([_number(path, f"joint {i} screw[{k}]", v)
                      for k, v in enumerate(_list(path, f"joint {i} screw", j["screw"], 6))])
        rev = _choice(path, f"joint {i} type", j.get("type", "revolute"), ("revolute", "prismatic")) == "revolute"
        nw, nv = np.linalg.norm(s[:3]), np.linalg.norm(s[3:])
        if rev and nw == 0:
            raise RobotSpecError(f"{path}: joint {i} is revolute with a zero rotation axis (screw[0:3] = 0)")
        if rev and nv / nw > MAX_LENGTH_M:
            raise RobotSpecError(f"{path}: joint {i}'s axis is {nv / nw:g} m from the origin, more than "
                                 f"{MAX_LENGTH_M:g} m; lengths are in metres")
        if not rev and (nw != 0 or nv == 0):
            raise RobotSpecError(f"{path}: joint {i} is prismatic: its screw needs w = screw[0:3] = 0 and a nonzero "
                                 f"direction v = screw[3:6], got {s.tolist()}")
        # A unit axis (direction), as a URDF's axis is normalized: [0, 2, 0, ...] turned the joint by 2 q.
        s = s / (nw if rev else nv)
        if rev and abs(float(s[:3] @ s[3:])) > 1e-6 * max(1.0, float(np.linalg.norm(s[3:]))):
            raise RobotSpecError(f"{path}: joint {i} is revolute, but its screw has a pitch (w . v = "
                                 f"{float(s[:3] @ s[3:]):.3g} m for a unit w): v = -w x r for a point r on the axis")
        screws.append(s)
        revolute.append(rev)
    home = None if table.get("home") is None else _rigid(path, "home", table["home"])
    tool = None if table.get("tool") is None else _lengths(path, "tool", table["tool"], 3)
    return PoEChain(screws=np.array(screws), revolute=tuple(revolute), home=home, tool=tool,
                    **_masses(path, table["joints"], "the base frame at q = 0"))


URDF_SPEC_KEYS = ("kind", "source", "base_link", "tip_link", "joints", "tip", "base", "tool")
URDF_ROW_KEYS = ("name", "type", "xyz", "rpy", "axis", "lower", "upper", "offset", "mass", "com")


def _urdf_row(path, i: int, j: dict) -> None:
    """One joint of a saved URDF chain: known keys, a moving type, finite xyz (metres) and rpy (radians), a
    nonzero axis, limits lower <= upper (None: unbounded, not for prismatic joints) and a finite offset."""
    _keys(path, f"joint {i}", j, URDF_ROW_KEYS)
    missing = [k for k in ("type", "xyz", "rpy", "axis") if k not in j]
    if missing:
        raise RobotSpecError(f"{path}: joint {i} lacks {', '.join(missing)}")
    kind = _choice(path, f"joint {i} type", j["type"], MOVING)
    _lengths(path, f"joint {i} xyz", j["xyz"], 3)
    _angles(path, f"joint {i} rpy", j["rpy"], 3)
    axis = np.array([_number(path, f"joint {i} axis[{k}]", v)
                     for k, v in enumerate(_list(path, f"joint {i} axis", j["axis"], 3))])
    if not np.any(axis):
        raise RobotSpecError(f"{path}: joint {i} has a zero axis vector")
    lo, hi = (None if j.get(k) is None else _number(path, f"joint {i} {k}", j[k]) for k in ("lower", "upper"))
    if kind == "prismatic" and (lo is None or hi is None):
        raise RobotSpecError(f"{path}: joint {i} is prismatic and needs finite lower and upper limits")
    if lo is not None and hi is not None and lo > hi:
        raise RobotSpecError(f"{path}: joint {i} has lower limit {lo:g} above upper limit {hi:g}")
    _number(path, f"joint {i} offset", j.get("offset", 0.0))


def _urdf_spec_from_table(path: Path, table: dict):
    """A saved ``URDFChain`` (``kind = "urdf"``, as ``to_spec`` writes it), every field checked first."""
    _keys(path, "top level", table, URDF_SPEC_KEYS)
    rows = _rows(path, table, "URDF joints (name, type, xyz, rpy, axis, lower, upper, offset)")
    names = []
    for i, j in enumerate(rows, start=1):
        _urdf_row(path, i, j)
        names.append(_string(path, f"joint {i} name", j.get("name", f"joint_{i}")))
    _masses(path, rows, "the frame after the joint")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise RobotSpecError(f"{path}: duplicate joint name {dup[0]!r}")
    for k in ("source", "base_link", "tip_link"):
        if k in table:
            _string(path, k, table[k])
    tip = table.get("tip", {})
    if not isinstance(tip, dict):
        raise RobotSpecError(f"{path}: tip must be a table with xyz and rpy, got {_type_name(tip)}")
    _keys(path, "tip", tip, ("xyz", "rpy"))
    for k, check in (("xyz", _lengths), ("rpy", _angles)):
        if tip.get(k) is not None:
            check(path, f"tip {k}", tip[k], 3)
    if table.get("base") is not None:
        table = {**table, "base": _rigid(path, "base", table["base"])}
    if table.get("tool") is not None:
        _lengths(path, "tool", table["tool"], 3)
    return from_spec(table)


def _coupled_from_table(path: Path, table: dict):
    """A saved ``CoupledChain`` (``kind = "coupled"``, as ``to_spec`` writes it): its chain read and checked as a
    file of its own kind (DH or URDF), then the coupling (``robots.coupled``)."""
    _keys(path, "top level", table, ("kind", "chain", "coordinates", "matrix", "offset"))
    chain = table.get("chain")
    if not isinstance(chain, dict) or chain.get("kind") not in ("dh", "urdf"):
        raise RobotSpecError(f"{path}: a coupled robot needs 'chain', a DH or URDF chain (kind = 'dh' or 'urdf')")
    chain = _model_from_table(path, chain)
    from diffeocal.robots.coupled import CoupledChain, CouplingError

    missing = [k for k in ("coordinates", "matrix", "offset") if k not in table]
    if missing:
        raise RobotSpecError(f"{path}: a coupled robot lacks {', '.join(missing)}")
    try:
        coords = _list(path, "coordinates", table["coordinates"], what="moving-joint indices")
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in coords):
            raise RobotSpecError(f"{path}: coordinates must be integers (moving-joint indices), got {coords!r}"[:300])
        matrix = np.array([[_number(path, "matrix", v) for v in _list(path, "matrix", r)]
                           for r in _list(path, "matrix", table["matrix"], what="rows")])
        offset = np.array([_number(path, "offset", v) for v in _list(path, "offset", table["offset"])])
        return CoupledChain(chain, matrix, offset, tuple(coords))
    except (CouplingError, ValueError, TypeError) as e:
        raise RobotSpecError(f"{path}: {e}") from None


TABLE_KINDS = {"dh": _dh_from_table, "planar": _planar_from_table, "poe": _poe_from_table,
               "urdf": _urdf_spec_from_table, "coupled": _coupled_from_table}


def _model_from_table(path: Path, table: dict):
    """The model of a parsed robot file, by its ``kind`` (default ``"dh"``)."""
    kind = table.get("kind", "dh")
    build = TABLE_KINDS.get(kind) if isinstance(kind, str) else None
    if build is None:
        raise RobotSpecError(f"{path}: unknown robot kind {kind!r} (expected {', '.join(map(repr, TABLE_KINDS))})")
    try:
        return build(path, table)
    except RobotSpecError as e:
        msg = str(e)
        raise RobotSpecError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from e


# --- names ------------------------------------------------------------------------------------------

def _builtin_names() -> list[str]:
    return [*BUILTIN, *SPATIAL]


def _planar_from_name(robot: str) -> PlanarChain:
    """``planar:l1,l2,...``: 1 to ``MAX_JOINTS`` positive finite link lengths (metres)."""
    try:
        lengths = [float(v) for v in robot[len("planar:"):].split(",")]
    except ValueError:
        raise RobotSpecError(f"robot {robot!r}: expected planar:l1,l2,... with link lengths in metres") from None
    if not all(math.isfinite(v) and v > 0 for v in lengths):
        raise RobotSpecError(f"robot {robot!r}: link lengths must be positive finite numbers")
    if len(lengths) > MAX_JOINTS:
        raise RobotSpecError(f"robot {robot!r}: {len(lengths)} links; at most {MAX_JOINTS} are supported")
    return PlanarChain(lengths)


def _split_tip(robot: str) -> tuple[Path, str | None]:
    """``file`` or ``file.urdf#tip_link`` (a file whose own name holds ``#`` is taken whole)."""
    path = Path(robot)
    if path.exists() or "#" not in robot:
        return path, None
    name, _, tip = robot.rpartition("#")
    path = Path(name)
    if path.suffix.lower() != ".urdf":
        raise RobotSpecError(f"robot {robot!r}: '#tip_link' is for URDF files only")
    if not tip:
        raise RobotSpecError(f"robot {robot!r}: no link name after '#' (file.urdf#tip_link)")
    return path, tip


def load_robot(robot: str):
    """A nominal model from a built-in name, ``planar:l1,l2,...``, a URDF file (``file.urdf[#tip_link]``; several
    tips ``file.urdf#a,b`` measure one point on each, :func:`diffeocal.robots.tree.load_tree`),
    a saved spec or a DH table file. Anything that does not give a model raises ``RobotSpecError`` (or
    ``URDFChainError``) naming the file and what is wrong; see the module docstring for what is checked."""
    robot = str(robot)
    if not robot.strip():
        raise RobotSpecError(f"empty robot name (built-in names: {', '.join(_builtin_names())}, planar:l1,l2,..., "
                             "or a robot file)")
    if robot in BUILTIN:
        return PlanarChain(BUILTIN[robot])
    if robot in SPATIAL:
        return SPATIAL[robot]()
    if robot.startswith("planar:"):
        return _planar_from_name(robot)
    path, tip = _split_tip(robot)
    if not path.exists() and not path.is_symlink():
        raise RobotSpecError(f"robot {robot!r}: not a built-in name ({', '.join(_builtin_names())}, "
                             "planar:l1,l2,...) and no such file")
    if path.suffix.lower() == ".urdf":
        from diffeocal.robots.tree import load_tree, split_tips

        tips = split_tips(tip)
        return URDFChain.from_urdf(path, tip=tip) if tips is None else load_tree(path, tips)
    return _model_from_table(path, _read_table(path))
