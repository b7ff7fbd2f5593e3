"""Measurement files: CSV with one header row, joint columns ``q1..qn``, position columns ``x,y[,z]`` and,
for full poses, orientation columns ``qw,qx,qy,qz`` (a unit quaternion, scalar first).

One reader validates everything (columns, numbers, units, quaternions, duplicates) and every error is a
one-line :class:`DataFileError` naming the file, and the line and column where it applies. Files are UTF-8
text (a byte-order mark is fine), at most :data:`MAX_CSV_BYTES`, comma-separated with decimal points; a file
whose header holds no comma but semicolons or tabs (a spreadsheet's export in a locale with decimal commas) is
read with that delimiter, and its numbers with a decimal comma or point. Other encodings, delimiters and
malformed CSV get a message that says so. Internally lengths are metres, angles radians.

Files with their own headers need no preprocessing: a column mapping (``--columns`` on the command line,
:func:`parse_columns`) says which header holds what, e.g. ``q=torso_lift_joint,arm_1_joint,...;p=x1,y1,z1``.
Without a mapping, a file whose header holds the robot's own joint names (a URDF's) is read by those
names.
"""

from __future__ import annotations

import codecs
import csv
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from diffeocal.io.atomic import atomic_write
from diffeocal._files import check_input_file

LENGTH_UNITS = {"m": 1.0, "mm": 1e-3}
POSITION_COLUMNS = {2: ("x", "y"), 3: ("x", "y", "z")}
MAX_POINTS = 64  # measured points per posture (robots.markers): more is a mapping error
QUATERNION_COLUMNS = ("qw", "qx", "qy", "qz")
POSE_COLUMNS = POSITION_COLUMNS[3] + QUATERNION_COLUMNS
QUATERNION_TOL = 1e-3  # how far |q| may be from 1 before a row is rejected (it is normalized either way)
PRISMATIC_MAX = 10.0  # metres: a prismatic joint value beyond this is taken for a unit error
# A measurement file holds thousands of rows (megabytes); a file this large is not one, and reading it would
# only exhaust the memory.
MAX_CSV_BYTES = 1 << 30
# With --degrees, at least this many rows all within +-2 pi "degrees" are taken for radians.
RADIANS_AS_DEGREES_MIN_ROWS = 5
# Delimiters that other tools write, as the messages name them.
_OTHER_DELIMITERS = {";": "';'", "\t": "tabs", "|": "'|'"}
_JOINT_COLUMN = re.compile(r"q[0-9]+")
# What `predict` writes beside the positions (its Jacobian, --std): targets read back from its output ignore them.
# (a Jacobian column's joint as the joints file named it: dx_dq1, dx_dshoulder_pan_joint)
_PREDICT_COLUMN = re.compile(r"d(?:[xyz]|w[xyz])[0-9]*_d.+|std_(?:[xyz]|pos|r[xyz])[0-9]*")
_DECIMAL_COMMA = re.compile(r"[+-]?[0-9]*,[0-9]+([eE][+-]?[0-9]+)?")  # 0,5  -1,25e-3  ,5 (not 1, nor 1,2,3)
_GROUPED = re.compile(r"[+-]?[0-9]{1,3}(\.[0-9]{3})+(,[0-9]*)?")  # 1.200  12.345.678,5: thousands by points
# Group keys of a column mapping: q= joints (in the robot's order), p= position, quat= orientation.
_GROUP_KEYS = {"q": "joints", "p": "position", "quat": "orientation"}
_POINT_KEY = re.compile(r"p([0-9]+)")  # pK= : measured point K of several (robots.markers)

COLUMNS_HELP = ("Column mapping for files with their own headers: 'q=NAME,...' (the joint columns, in the "
                "robot's joint order), 'p=X,Y[,Z]' (position), 'quat=W,X,Y,Z' (orientation, scalar first), or "
                "single renames such as 'x=x1'; entries separated by ';' or ','. Columns it does not name are "
                "ignored. Example: 'q=j1,j2,j3,j4,j5,j6;p=x1,y1,z1'. Several measured points per posture "
                "(markers on the last link, or one per tip of --robot arm.urdf#tip1,tip2; one sensor frame): "
                "'p1=X,Y,Z;p2=X,Y,Z;...' in place of 'p='.")


class DataFileError(ValueError):
    """A measurement file that cannot be used as it is; the message says where and why. ``extra``: the header's
    columns that the reader found no place for (for a caller that knows more of the robot than the reader)."""

    def __init__(self, message: str, extra: tuple[str, ...] = ()):
        super().__init__(message)
        self.extra = tuple(extra)


class ColumnSpecError(ValueError):
    """A column mapping (``--columns``) that cannot be applied; the message says why."""


@dataclass(frozen=True)
class Measurements:
    """Joint positions ``q: (N, n)`` (rad, or m for prismatic joints) and measurements ``y`` (m): positions
    ``(N, m)``, or full poses ``(N, 7) = (x, y, z, qw, qx, qy, qz)`` with unit quaternions."""

    q: np.ndarray
    y: np.ndarray | None
    path: str
    lines: np.ndarray  # the file line number of each row, for messages about rows
    columns: dict = field(default_factory=dict)  # canonical name (q1, x, qw, ...) -> the header it was read from
    ignored: tuple[str, ...] = ()  # header columns that the column mapping left out
    rows: np.ndarray | None = None  # 0-based index of each row among the file's data rows (excluded ones count)
    header: tuple[str, ...] = ()  # the file's header, in its order
    delimiter: str = ","  # the file's (";" or a tab: numbers may have decimal commas)

    def in_file_order(self, canonical) -> list[str]:
        """The canonical columns ``canonical`` ordered as their headers stand in the file (a joint program that
        lists ``r2,torso,r1`` is written back in that order)."""
        where = {h: i for i, h in enumerate(self.header)}
        return sorted(canonical, key=lambda c: where.get(self.columns.get(c, c), len(where)))

    @property
    def pose(self) -> bool:
        """Full poses (orientation columns read), not positions only."""
        return self.y is not None and self.y.shape[1] == 7


def joint_columns(n: int) -> tuple[str, ...]:
    return tuple(f"q{i}" for i in range(1, n + 1))


def position_columns(dim: int) -> tuple[str, ...] | None:
    """The position columns of a ``dim``-D measurement: ``x,y``, ``x,y,z``, or ``x1,y1,z1,...,xP,yP,zP`` for
    ``P = dim / 3 >= 2`` measured points (robots.markers); None for another ``dim``."""
    if dim in POSITION_COLUMNS:
        return POSITION_COLUMNS[dim]
    if dim % 3 == 0 and 2 <= dim // 3 <= MAX_POINTS:
        return tuple(f"{c}{j}" for j in range(1, dim // 3 + 1) for c in "xyz")
    return None


def _entries(text: str, where: str) -> list[tuple[str, list[str]]]:
    """``key=a,b,...`` entries of a column mapping's text, in order."""
    entries = []
    for part in text.replace(";", ",").split(","):
        part = part.strip()
        if not part:
            continue
        if "=" in part:
            key, _, first = part.partition("=")
            entries.append((key.strip(), [first.strip()] if first.strip() else []))
        elif entries:
            entries[-1][1].append(part)
        else:
            raise ColumnSpecError(f"{where}: {part!r} comes before any 'key=' (expected e.g. "
                                  f"'q=j1,j2;p=x1,y1,z1')")
    return entries


def mapped_points(text: str | dict | None) -> int:
    """How many measured points per posture a column mapping names: ``P`` for ``p1=..;...;pP=..`` (numbered from
    1 without gaps), else 1."""
    if not text or isinstance(text, dict):
        return 1
    where = f"--columns {text!r}"
    keys = [k for k, _ in _entries(text, where)]
    numbers = sorted(int(m.group(1)) for k in keys if (m := _POINT_KEY.fullmatch(k)))
    if not numbers:
        return 1
    if "p" in keys:
        raise ColumnSpecError(f"{where}: give one measured point as 'p=' or several as 'p1=', 'p2=', ...; not both")
    if numbers != list(range(1, len(numbers) + 1)):
        raise ColumnSpecError(f"{where}: measured points must be numbered p1, p2, ... without gaps or repeats, got "
                              f"{', '.join(f'p{k}' for k in numbers)}")
    if len(numbers) > MAX_POINTS:
        raise ColumnSpecError(f"{where}: {len(numbers)} measured points; at most {MAX_POINTS} are supported")
    return len(numbers)


def parse_columns(text: str | dict | None, n_joints: int, dim: int) -> dict[str, str]:
    """A column mapping ``canonical name -> header name`` from its text form (:data:`COLUMNS_HELP`).

    ``q=a,b,c`` maps ``q1=a, q2=b, q3=c`` (exactly ``n_joints`` names); ``p=`` maps ``x, y[, z]``; ``quat=``
    maps ``qw, qx, qy, qz``; ``NAME=header`` maps one canonical column. A dict is checked and returned."""
    if text is None or text == "":
        return {}
    canonical = set(joint_columns(n_joints)) | set(position_columns(dim) or ()) | (
        set(QUATERNION_COLUMNS) if dim == 3 else set())
    if isinstance(text, dict):
        entries = [(k, [v]) for k, v in text.items()]
        where = f"column mapping {text!r}"
    else:
        where = f"--columns {text!r}"
        entries = _entries(text, where)
    out: dict[str, str] = {}
    for key, names in entries:
        if key in _GROUP_KEYS:
            if key == "q":
                if n_joints == 0:
                    raise ColumnSpecError(f"{where}: 'q=' is for measurement files; targets have no joint columns")
                targets = joint_columns(n_joints)
            elif key == "p":
                if dim not in POSITION_COLUMNS:
                    raise ColumnSpecError(f"{where}: this model measures {dim // 3} points per posture: name them "
                                          f"p1=X,Y,Z;...;p{dim // 3}=X,Y,Z, not p=" if position_columns(dim)
                                          else f"{where}: positions of dimension {dim} are not supported")
                targets = POSITION_COLUMNS[dim]
            else:
                if dim != 3:
                    raise ColumnSpecError(f"{where}: orientation ('quat=') needs a spatial robot measured at one "
                                          f"point; this one measures " + (f"{dim // 3} points per posture"
                                          if position_columns(dim) and dim > 3 else f"{dim}-D positions"))
                targets = QUATERNION_COLUMNS
            if len(names) != len(targets):
                raise ColumnSpecError(f"{where}: '{key}=' names {len(names)} column(s), but {_GROUP_KEYS[key]} "
                                      f"need {len(targets)} ({','.join(targets)})")
        elif _POINT_KEY.fullmatch(key) and key != "p0":
            k, points = int(key[1:]), dim // 3 if position_columns(dim) and dim not in POSITION_COLUMNS else 0
            if not 1 <= k <= points:
                raise ColumnSpecError(f"{where}: {key!r} names measured point {k}, but this model measures "
                                      + (f"{points} points per posture (p1..p{points})" if points else
                                         "one point per posture: name it p=X,Y,Z"))
            targets = tuple(f"{c}{k}" for c in "xyz")
            if len(names) != 3:
                raise ColumnSpecError(f"{where}: '{key}=' names {len(names)} column(s), but a measured point needs "
                                      f"3 (x,y,z)")
        elif key in canonical:
            if len(names) != 1:
                raise ColumnSpecError(f"{where}: '{key}=' must name exactly one column, got {len(names)}")
            targets = (key,)
        else:
            raise ColumnSpecError(f"{where}: unknown key {key!r}; use q=, p=, quat= or one of "
                                  f"{', '.join(sorted(canonical, key=_canonical_order))}")
        for c, h in zip(targets, names):
            if c in out:
                raise ColumnSpecError(f"{where}: column {c} is mapped twice")
            out[c] = h
    used = list(out.values())
    dup = sorted({h for h in used if used.count(h) > 1})
    if dup:
        raise ColumnSpecError(f"{where}: header column(s) {', '.join(dup)} mapped to more than one quantity")
    return out


def _canonical_order(c: str):
    if c.startswith("q") and c[1:].isdigit():
        return (0, int(c[1:]), "")
    return (1, POSE_COLUMNS.index(c) if c in POSE_COLUMNS else 99, c)


def _label(c: str, src: dict) -> str:
    """A column as the user knows it: its header name, with the canonical name where they differ."""
    h = src.get(c, c)
    return h if h == c else f"{h} ({c})"


def read_measurements(path: str | Path, n_joints: int, dim: int, *, revolute: tuple[bool, ...] | None = None,
                      degrees: bool = False, units: str = "m", positions: str = "required",
                      min_rows: int = 1, reach: float | None = None, check_duplicates: bool = False,
                      ignore_joint_columns: bool = False, columns: str | dict | None = None,
                      joint_names: tuple[str, ...] | None = None, orientation: str = "auto",
                      exclude_lines=(), angle_limit=None, excludable: bool = True) -> Measurements:
    """Read and validate a measurement CSV.

    ``positions``: "required" (calibration, evaluation), "optional" (present columns are read) or
    "ignore". ``orientation`` (spatial robots): "auto" (read ``qw,qx,qy,qz`` where the file has them:
    then ``y`` is ``(N, 7)``), "ignore" (positions only, orientation columns allowed and skipped) or
    "required". ``reach`` (metres) lets the reader catch positions given in the wrong unit;
    ``degrees`` converts revolute joint columns (prismatic ones are metres); ``check_duplicates``
    rejects repeated configurations. ``columns``: a column mapping (:func:`parse_columns`); columns it
    leaves out are ignored. ``joint_names``: the robot's joint names, read as joint columns when the
    file has them and no ``q1..qn`` (a URDF robot's CSV). ``exclude_lines``: file line numbers (the header
    is line 1) to leave out, as ``diffeocal check`` lists them. ``angle_limit: (n,)``: each joint's largest
    ``|angle|`` in radians from its limits (infinite or absent: one turn); a revolute angle beyond both a turn
    and it is taken for degrees, and ``degrees`` refuses a file whose every angle lies within them (radians).
    """
    path = Path(path)
    if units not in LENGTH_UNITS:
        raise DataFileError(f"unknown length unit {units!r}; use one of {', '.join(LENGTH_UNITS)}")
    if orientation not in ("auto", "ignore", "required"):
        raise ValueError(f"orientation must be 'auto', 'ignore' or 'required', got {orientation!r}")
    _check_file(path)
    revolute = tuple(revolute) if revolute is not None else (True,) * n_joints
    qcols = joint_columns(n_joints)
    pcols = position_columns(dim)
    if pcols is None:
        raise DataFileError(f"positions of dimension {dim} are not supported in CSV files")
    ocols = QUATERNION_COLUMNS if dim == 3 else ()
    src = parse_columns(columns, n_joints, dim)
    mapped = bool(src)
    rows, delimiter = _read_rows(path)
    if not rows:
        raise DataFileError(f"{path}: the file is empty; expected a header row {','.join(qcols + pcols)}")
    header_line, header = rows[0]
    header = [h.strip() for h in header]
    rows = [rows[0], *_without_trailing_empty(header, rows[1:])]
    _check_header(path, header_line, header)
    absent = [h for h in src.values() if h not in header]
    if absent:
        raise DataFileError(f"{path}: line {header_line}: --columns names column(s) {', '.join(absent)}, which "
                            f"the header lacks (it has {','.join(header)})")
    if (n_joints and not any(c in src for c in qcols) and not all(c in header for c in qcols)
            and joint_names is not None and len(joint_names) == n_joints and all(j in header for j in joint_names)):
        src.update(zip(qcols, joint_names))  # the robot's own joint names (a URDF's) as column names
    name = lambda c: src.get(c, c)  # noqa: E731  (canonical column -> header column)
    missing = [c for c in qcols if name(c) not in header]
    if positions == "required":
        missing += [c for c in pcols if name(c) not in header]
    orient = f"[,{','.join(QUATERNION_COLUMNS)}]" if dim == 3 else ""
    if missing:
        if len(header) == 1 and len(header[0].split()) > 1:  # one header field of several words
            raise DataFileError(f"{path}: line {header_line}: {_delimiter_hint('spaces')}")
        what = ", ".join(_label(c, src) for c in missing)
        if (joint_names is not None and len(joint_names) == n_joints and not any(c in src for c in qcols)
                and any(j in header for j in joint_names)):  # the header names the robot's joints but some
            what = ", ".join([j for j in joint_names if j not in header]
                             + [_label(c, src) for c in missing if c not in qcols])
        if not n_joints:  # targets (IK): no joint columns are read
            raise DataFileError(f"{path}: line {header_line}: missing column(s) {what}; targets need columns "
                                f"{','.join(name(c) for c in pcols)}{orient}, or pass --columns to say which "
                                f"columns hold what")
        names = f" (the robot's joints are {', '.join(joint_names)})" if joint_names and any(
            c in qcols for c in missing) else ""
        several = [j for j in range(1, MAX_POINTS + 1) if all(f"{c}{j}" in header for c in "xyz")]
        if dim == 3 and len(several) > 1 and any(c in pcols for c in missing):
            names += (f"; the file has {len(several)} measured points per row: fit them together with --columns "
                      f"'{';'.join(f'p{j}=x{j},y{j},z{j}' for j in several)}', or "
                      f"one with --columns 'p=x1,y1,z1'")
        lower = {h.lower(): h for h in header}
        cased = [f"{lower[name(c).lower()]} for {name(c)}" for c in missing if name(c).lower() in lower]
        if cased:
            names += f"; column names are case-sensitive (the header has {', '.join(cased)})"
        need = qcols + (pcols if positions == "required" else ())
        others = [h for h in header if h not in {name(c) for c in pcols + ocols}]
        suggest = (f" (--columns 'q={','.join(others)}' if those are the joints, in the robot's order)"
                   if any(c in qcols for c in missing) and len(others) == n_joints and not mapped else "")
        raise DataFileError(f"{path}: line {header_line}: missing column(s) {what}"
                            f"; the robot has {n_joints} joints{names}, so the header must be "
                            f"{','.join(name(c) for c in need)}{'' if positions == 'required' else '[,...]'}, or "
                            f"pass --columns to say which columns hold what{suggest}")
    if not mapped and positions != "ignore":
        allowed = {name(c) for c in qcols + pcols + ocols}
        extra = [c for c in header if c not in allowed
                 and not (orientation == "ignore" and c in QUATERNION_COLUMNS)  # (--ignore-orientation: any robot)
                 and not (ignore_joint_columns and (_JOINT_COLUMN.fullmatch(c) or _PREDICT_COLUMN.fullmatch(c)
                                                    or c in (joint_names or ())))]
        if extra and not n_joints:
            raise DataFileError(f"{path}: line {header_line}: unexpected column(s) {', '.join(extra)}; targets need "
                                f"columns {','.join(name(c) for c in pcols)}{orient} (joint columns q1..qn and predict's "
                                f"Jacobian and std columns are ignored; or pass --columns to pick columns and ignore "
                                f"the rest)", extra)
        if extra:
            what = f"{dim}-D positions" if dim in POSITION_COLUMNS else f"{dim // 3} measured points (3-D positions)"
            skip = (" (--ignore-orientation reads the positions alone)" if not ocols
                    and any(c in QUATERNION_COLUMNS for c in extra) else "")
            raise DataFileError(f"{path}: line {header_line}: unexpected column(s) {', '.join(extra)}{skip}; the robot "
                                f"has {n_joints} joints and {what}, so the header must be "
                                f"{','.join(name(c) for c in qcols + pcols)}{orient} (or pass --columns to pick "
                                f"columns and ignore the rest)", extra)
    elif not mapped and not ignore_joint_columns:
        # A joints-only read (predict) takes any other columns, but not joint columns beyond the robot's: a
        # q7 in a file for a 6-joint robot means a file (or a robot) mixed up, and dropping it silently
        # would predict for another configuration than the file holds.
        _check_no_extra_joints(path, header_line, header, {name(c) for c in qcols}, n_joints)
    read_pos = positions != "ignore" and all(name(c) in header for c in pcols)
    if positions == "optional" and any(name(c) in header for c in pcols) and not read_pos:
        raise DataFileError(f"{path}: line {header_line}: position columns must be all of "
                            f"{','.join(name(c) for c in pcols)}")
    have_o = [c for c in ocols if name(c) in header]
    read_o = read_pos and orientation != "ignore" and bool(ocols) and len(have_o) == len(ocols)
    if read_pos and orientation != "ignore" and have_o and not read_o:
        raise DataFileError(f"{path}: line {header_line}: orientation columns must be all of "
                            f"{','.join(name(c) for c in ocols)} (a unit quaternion, scalar first); the file has "
                            f"only {','.join(name(c) for c in have_o)}")
    if orientation == "required" and positions != "ignore" and not read_o:
        raise DataFileError(f"{path}: line {header_line}: full poses need the orientation columns "
                            f"{','.join(name(c) for c in ocols or QUATERNION_COLUMNS)} (a unit quaternion, scalar "
                            f"first)")
    wanted = list(qcols) + (list(pcols) if read_pos else []) + (list(ocols) if read_o else [])
    idx = [header.index(name(c)) for c in wanted]
    used = {name(c) for c in wanted}
    ignored = tuple(h for h in header if h not in used) if mapped or src else ()
    exclude = {int(v) for v in exclude_lines}
    data_lines = {line for line, _ in rows[1:]}
    unknown = sorted(exclude - data_lines)
    if unknown:
        raise DataFileError(f"{path}: cannot exclude line(s) {', '.join(map(str, unknown))}: no such data line "
                            f"(data lines are {min(data_lines, default=0)}..{max(data_lines, default=0)})")
    data, lines, index = [], [], []
    # A ';' file writes its numbers with decimal commas or with points; which, is decided once for the file:
    # field by field, '1.200' (a thousand, in a comma file) would read as 1.2 and '1,200' (a thousand, in a point
    # file) as 1.2, silently.
    comma = None
    if delimiter == ";":
        fields = [(line, r[j].strip()) for line, r in rows[1:] if line not in exclude and len(r) == len(header)
                  for j in idx]
        comma = next(((line, t) for line, t in fields if _DECIMAL_COMMA.fullmatch(t)), None)
        point = next(((line, t) for line, t in fields if "." in t), None)
        if comma and point:
            grouped = " (a thousands separator?)" if _GROUPED.fullmatch(point[1]) else ""
            raise DataFileError(f"{path}: mixed decimal styles: line {comma[0]} has {_show(comma[1])} (a decimal "
                                f"comma), line {point[0]} {_show(point[1])} (a point){grouped}; write every number "
                                f"one way")
    nonfinite = []  # (line, column, text): every such line is named at once (a tracker's dropouts come in runs)
    for k, (line, r) in enumerate(rows[1:]):
        if line in exclude:
            continue
        index.append(k)
        if len(r) != len(header):
            other = _other_delimiter(r[0]) if len(r) == 1 else None
            if other is None and delimiter != "," and len(r) == 1 and "," in r[0]:
                other = "','"  # rows separated by commas under a header that is not
            hint = f"; {_delimiter_hint(other)}" if other else ""
            if r and r[0].lstrip().startswith("#"):
                hint += ("; a line starting with # is a comment only before the header (remove it or move it "
                         "there, or --exclude it)")
            raise DataFileError(f"{path}: line {line}: {len(r)} fields, but the header has {len(header)}{hint}")
        vals = []
        for c, j in zip(wanted, idx):
            text = r[j].strip()
            if comma is not None and _DECIMAL_COMMA.fullmatch(text):
                text = text.replace(",", ".")
            if text == "":  # a tracker's dropout, written blank: named with the other lines that have no value
                v = math.nan
            else:
                try:
                    v = float(text)
                except ValueError:
                    v = None
            # float() also takes '1_000' and non-ASCII digits: not what a CSV writer means by a number
            if v is None or not text.isascii() or "_" in text:
                hint = (" (decimal commas are read in files separated by ';' only)" if "," in text and comma is None
                        else "")
                raise DataFileError(f"{path}: line {line}, column {_label(c, src)}: {_show(text)} is not a "
                                    f"number{hint}") from None
            if not math.isfinite(v) and not (nonfinite and nonfinite[-1][0] == line):
                nonfinite.append((line, _label(c, src), text))
            vals.append(v)
        data.append(vals)
        lines.append(line)
    if nonfinite:
        raise DataFileError(_nonfinite_message(path, nonfinite, exclude if excludable else None))
    if len(data) < min_rows:
        raise DataFileError(f"{path}: {len(data)} {'measurement' if n_joints else 'target'} row(s); at least "
                            f"{min_rows} are needed")
    arr = np.asarray(data, dtype=np.float64).reshape(len(data), len(wanted))
    lines = np.asarray(lines)
    q = arr[:, :n_joints].copy()
    rev = np.asarray(revolute, dtype=bool).reshape(n_joints)
    turn = angle_turns(angle_limit, n_joints)  # the widest radians each joint takes
    if degrees:
        _check_not_radians(path, q[:, rev], turn[rev])
        q[:, rev] = np.deg2rad(q[:, rev])
    elif rev.any() and q.size and np.any(np.abs(q[:, rev]) > turn[rev] + 1e-6):
        i, j = np.unravel_index(np.argmax(np.abs(q[:, rev]) - turn[rev]), q[:, rev].shape)
        col = np.flatnonzero(rev)[j]
        beyond = (f"beyond the joint's limits (±{turn[col]:.4g} rad)" if turn[col] > 2 * np.pi
                  else "more than a full turn")
        raise DataFileError(f"{path}: line {lines[i]}, column {_label(qcols[col], src)}: {q[i, col]:g} rad is "
                            f"{beyond}; are the joint angles in degrees? Then pass --degrees")
    if (~rev).any() and q.size and np.max(np.abs(q[:, ~rev])) > PRISMATIC_MAX:
        i, j = np.unravel_index(np.argmax(np.abs(q[:, ~rev])), q[:, ~rev].shape)
        col = np.flatnonzero(~rev)[j]
        raise DataFileError(f"{path}: line {lines[i]}, column {_label(qcols[col], src)}: {q[i, col]:g} m for a "
                            f"prismatic joint; prismatic joint columns must be in metres (millimetres?)")
    y = None
    if read_pos:
        y = arr[:, n_joints:].copy()
        y[:, :dim] *= LENGTH_UNITS[units]
        k = dim // 3 if dim not in POSITION_COLUMNS else 1  # measured points per row
        if k > 1:
            _check_distinct_points(path, y[:, :dim], k, [name(c) for c in pcols])
        if reach is not None and y.size:
            far = point_lengths(y[:, :dim].reshape(len(y) * k, -1)).reshape(len(y), k).max(axis=1)
            i = int(np.argmax(far))
            if far[i] > 10 * reach + 1.0:
                hint = " Are the positions in millimetres? Then pass --units mm." if units == "m" else ""
                raise DataFileError(f"{path}: line {lines[i]}: position {far[i]:g} m from the base, but the robot "
                                    f"reaches about {reach:g} m.{hint}")
            # Measurements (not IK targets, which may cluster) span a good part of the workspace: all of
            # them within 1% of the reach of each other means a unit or column mix-up.
            # The point that moves most: on a tree a marker may sit on the base (a reference) and never move.
            pts = y[:, :dim].reshape(len(y), k, -1)
            spread = (float(np.max(np.linalg.norm(pts - pts.mean(axis=0), axis=2))) if n_joints and len(pts) >= 3
                      else np.inf)
            if not n_joints and units == "mm" and len(pts) >= 3 and far.max() < 0.01 * reach:
                # Targets may cluster, but not all within 1% of the reach of the frame's origin: metres read as mm.
                raise DataFileError(f"{path}: every position lies within {far.max():.3g} m of the origin read in "
                                    f"millimetres, but the robot reaches about {reach:g} m. Are the positions in "
                                    "metres? Then drop --units mm.")
            if spread < 0.01 * reach:
                hint = " Are the positions in metres? Then drop --units mm." if units == "mm" else ""
                raise DataFileError(f"{path}: the positions lie within {spread:.3g} m of their mean, but the robot "
                                    f"reaches about {reach:g} m: wrong unit or wrong columns?{hint}")
        if read_o:
            y[:, dim:] = _unit_quaternions(path, y[:, dim:], lines, [name(c) for c in ocols])
    if check_duplicates:
        _check_duplicates(path, q, rev, lines, already=exclude)
    return Measurements(q, y, str(path), lines, {c: name(c) for c in wanted}, ignored, np.asarray(index, dtype=int),
                        tuple(header), delimiter)


def point_lengths(v: np.ndarray) -> np.ndarray:
    """Row norms of ``v: (N, d)`` without overflow (a value of 1e308 is finite, its square is not)."""
    big = np.max(np.abs(v), axis=1, keepdims=True) if v.size else np.zeros((len(v), 1))
    return big[:, 0] * np.linalg.norm(v / np.where(big > 0, big, 1.0), axis=1)


def _check_distinct_points(path: Path, y: np.ndarray, k: int, names: list[str]) -> None:
    """Two measured points that coincide in every row (a copied column group) are one point counted twice."""
    pts = y.reshape(len(y), k, 3)
    for a in range(k):
        for b in range(a + 1, k):
            if np.allclose(pts[:, a], pts[:, b], rtol=0.0, atol=1e-12):
                raise DataFileError(f"{path}: columns {','.join(names[3 * b:3 * b + 3])} repeat "
                                    f"{','.join(names[3 * a:3 * a + 3])} in every row: the same point twice; "
                                    f"map one of them (--columns)")


def _check_file(path: Path) -> None:
    """``path`` is a regular file no larger than :data:`MAX_CSV_BYTES` (checked before anything is read)."""
    check_input_file(path, kind="CSV file", error=DataFileError, max_bytes=MAX_CSV_BYTES)


def _read_rows(path: Path) -> tuple[list[tuple[int, list[str]]], str]:
    """The file's non-blank CSV rows as ``(line, fields)``, ``line`` the file line a row starts on, and the
    delimiter (:func:`sniff_delimiter`); rows before the header whose first field starts with ``#`` are comments
    (a tracker's export often opens with some). After the header such a row is data: a spreadsheet's ``#N/A``
    must be reported, not dropped.

    Checks that the file is UTF-8 text (a UTF-8 byte-order mark, as spreadsheets write, is skipped) and
    well-formed CSV (quotes closed, fields within the csv module's size limit); each failure names the line
    where it applies."""
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:
            return _parse_rows(path, f)
    except UnicodeDecodeError:
        raise DataFileError(_not_utf8(path)) from None
    except OSError as e:
        raise DataFileError(f"{path}: cannot read the file ({e.strerror or e})") from None


def sniff_delimiter(header: str) -> str:
    """The delimiter of a ``header`` line: of ``","``, ``";"`` and a tab, the one that splits it (as CSV, quotes
    respected) into the most fields, a tie to ``","``. Numbers with decimal commas are read in ``";"`` files
    (:func:`read_measurements`)."""
    def fields(d):
        try:
            return len(next(csv.reader([header], delimiter=d)))
        except (csv.Error, StopIteration):
            return 0

    return max((",", ";", "\t"), key=lambda d: (fields(d), d == ","))


def _header_line(f, limit: int = 10000) -> str:
    """The first line of ``f`` that is neither blank nor a ``#`` comment (among the first ``limit``); ``f`` is
    left where it was."""
    start = f.tell()
    try:
        for _ in range(limit):
            line = f.readline()
            if not line:
                break
            if line.strip() and not line.lstrip().startswith("#"):
                return line
        return ""
    finally:
        f.seek(start)


def _parse_rows(path: Path, f) -> tuple[list[tuple[int, list[str]]], str]:
    """Rows of an open text file and its delimiter (:func:`sniff_delimiter` of its header); a CSV syntax error
    becomes a :class:`DataFileError` naming its line."""
    delimiter = sniff_delimiter(_header_line(f))
    # strict: a stray quote is an error, not a silently merged field
    reader = csv.reader(f, delimiter=delimiter, strict=True)
    rows, end = [], 0  # end: the line the last row ended on (a quoted field may hold line breaks)
    try:
        for r in reader:
            start, end = end + 1, reader.line_num
            if r and any(c.strip() for c in r) and (rows or not r[0].lstrip().startswith("#")):
                rows.append((start, r))
    except csv.Error as e:
        raise DataFileError(_csv_error(path, end + 1, reader.line_num, e)) from None
    return rows, delimiter


def _csv_error(path: Path, start: int, line: int, e: csv.Error) -> str:
    """The message for a csv syntax error in the row that starts on line ``start`` (found on ``line``)."""
    text = str(e)
    if "field limit" in text:
        return (f"{path}: line {start}: a field longer than {csv.field_size_limit()} characters: not a measurement "
                f"file, or a quote (\") that is never closed")
    if "end of data" in text:
        return f"{path}: line {start}: a quote (\") in this row is never closed"
    if "expected after" in text:
        return (f"{path}: line {line}: {text} (a quote inside a field must be doubled, \"\", and the field "
                f"quoted)")
    return f"{path}: line {line}: not valid CSV ({text})"


def _not_utf8(path: Path) -> str:
    """The message for a file that is not UTF-8 text, with the line of its first bad byte. Only read on this
    error path (the whole file: its size was checked)."""
    try:
        data = path.read_bytes()
    except OSError:
        data = b""
    if data.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        return f"{path}: line 1: the file is UTF-16 text; measurement files must be UTF-8: save it as UTF-8 CSV"
    body = data[len(codecs.BOM_UTF8):] if data.startswith(codecs.BOM_UTF8) else data
    try:
        body.decode("utf-8")
        where = ""
    except UnicodeDecodeError as e:
        before = body[:e.start]
        # csv counts \r\n, \n and a lone \r as one line break each
        line = before.count(b"\n") + before.count(b"\r") - before.count(b"\r\n") + 1
        where = f" line {line}: byte 0x{body[e.start]:02x} is not UTF-8 text;"
    return (f"{path}:{where} measurement files must be UTF-8 (or ASCII) text; is it a binary file, or text saved as "
            f"Latin-1 / Windows-1252? Then save it as UTF-8 CSV")


EXCLUDE_LISTED = 50  # beyond this many lines an --exclude list is no help to a reader


def exclude_flag(lines, already=()) -> str:
    """``--exclude a,b,...``: ``lines`` and those excluded already (the flag replaces the earlier one when pasted)."""
    return "--exclude " + ",".join(map(str, sorted(set(map(int, lines)) | set(map(int, already)))))


def _nonfinite_message(path, bad: list[tuple[int, str, str]], already=()) -> str:
    """The lines holding NaN or infinite values (the first one's column and text), with the ``--exclude`` that
    leaves them out (with the lines ``already`` excluded; ``already=None``: the command has no ``--exclude``, so
    the rows are to be removed): a tracker writes NaN where it lost the target, often on many rows."""
    line, col, text = bad[0]
    first = f"line {line}, column {col}: " + ("empty" if text == "" else
                                              f"value {_show(text)} is not finite (NaN or infinite)")
    if already is None:
        rows = f"line {line}" if len(bad) == 1 else f"{len(bad)} lines (" + ", ".join(
            str(b[0]) for b in bad[:10]) + (f" and {len(bad) - 10} more" if len(bad) > 10 else "") + ")"
        return f"{path}: {first}; remove {'that row' if len(bad) == 1 else 'the rows of ' + rows} from the file"
    if len(bad) == 1:
        return f"{path}: {first}; leave the line out with {exclude_flag([line], already)}"
    shown = ", ".join(str(b[0]) for b in bad[:10]) + (f" and {len(bad) - 10} more" if len(bad) > 10 else "")
    how = (f"leave them out with {exclude_flag([b[0] for b in bad], already)}" if len(bad) <= EXCLUDE_LISTED
           else "remove those rows from the file")
    return f"{path}: {first}; {len(bad)} lines hold empty, NaN or infinite values ({shown}); {how}"


def _show(text: str, limit: int = 40) -> str:
    """A field as messages quote it: escaped (one line, whatever it holds) and cut to ``limit`` characters."""
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text)} characters)"


def _other_delimiter(text: str) -> str | None:
    """The name of a delimiter other than ',' that ``text`` (one field) holds, if any."""
    return next((name for d, name in _OTHER_DELIMITERS.items() if d in text), None)


def _delimiter_hint(name: str) -> str:
    return (f"the file seems to use {name} as the delimiter; diffeocal reads values separated by commas (with "
            f"decimal points), or by semicolons or tabs throughout (decimal commas allowed) where the header holds "
            f"no comma")


def _without_trailing_empty(header: list[str], rows: list[tuple[int, list[str]]]):
    """The data rows without the trailing columns that have no name and no value in any row (a trailing comma
    on every line, as spreadsheets write; or on the data rows only): such a column holds nothing, and reading it
    as one misled."""
    k = len(header)
    while k > 1 and header[k - 1] == "" and all(len(r) < k or not r[k - 1].strip() for _, r in rows):
        k -= 1
    del header[k:]
    return [(line, r[:k] if len(r) > k and not any(c.strip() for c in r[k:]) else r) for line, r in rows]


def _check_header(path: Path, line: int, header: list[str]) -> None:
    """The header (names stripped): not one field holding another delimiter's columns, printable names
    (an invisible character would make a column look right and not match), none empty, none repeated."""
    if len(header) == 1 and _other_delimiter(header[0]):
        raise DataFileError(f"{path}: line {line}: {_delimiter_hint(_other_delimiter(header[0]))}")
    empty = [i + 1 for i, h in enumerate(header) if not h]
    if empty:
        raise DataFileError(f"{path}: line {line}: column {', '.join(map(str, empty))} of the header has no name "
                            f"(two commas in a row, or a trailing comma where the rows hold values there?)")
    for h in header:
        if not h.isprintable():
            why = ("a quoted field runs over several lines (a quote that is closed too late?)" if "\n" in h
                   or "\r" in h else "it holds a control or invisible character")
            raise DataFileError(f"{path}: line {line}: column name {_show(h)}: {why}")
    if len(set(header)) != len(header):
        dup = sorted({h for h in header if header.count(h) > 1})
        raise DataFileError(f"{path}: line {line}: repeated column(s) {', '.join(dup)}")


def _check_no_extra_joints(path: Path, line: int, header: list[str], joints: set[str], n_joints: int) -> None:
    """No joint column ``qK`` in ``header`` beyond the robot's ``joints`` (a joints-only read)."""
    extra = [h for h in header if _JOINT_COLUMN.fullmatch(h) and h not in joints]
    if extra:
        raise DataFileError(f"{path}: line {line}: joint column(s) {', '.join(extra)} beyond the robot's joints: "
                            f"the robot has {n_joints} joints ({','.join(sorted(joints, key=_canonical_order))}); "
                            f"is the file for another robot? Remove the column(s), or pass --columns to say which "
                            f"columns are the joints")


MAX_TURN = 4 * np.pi  # limits wider than two turns each way are no joint's: degrees written as radians


def angle_turns(angle_limit, n: int) -> np.ndarray:
    """``(n,)``: the largest ``|angle|`` (radians) a joint's values may take: a full turn, or its limit
    (:func:`angle_limit`) where that is wider and at most :data:`MAX_TURN` (a joint of +-450 deg). Limits wider
    still (+-170, degrees written as radians) count as one turn: trusting them let degrees through as radians,
    and refused ``--degrees``."""
    lim = np.full(n, np.inf) if angle_limit is None else np.abs(np.asarray(angle_limit, dtype=float))
    return np.where(np.isfinite(lim) & (lim <= MAX_TURN), np.maximum(2 * np.pi, lim), 2 * np.pi)


def angle_limit(robot) -> np.ndarray | None:
    """``(n,)``: each joint's largest ``|angle|`` from the robot's limits (``lower``/``upper``; infinite where it
    has none), for :func:`read_measurements`; None for a robot without limits."""
    lo, hi = getattr(robot, "lower", None), getattr(robot, "upper", None)
    if lo is None or hi is None:
        return None
    return np.maximum(np.abs(np.asarray(lo, dtype=float)), np.abs(np.asarray(hi, dtype=float)))


def _check_not_radians(path: Path, angles: np.ndarray, turn: np.ndarray) -> None:
    """With ``--degrees``: not every revolute angle within its joint's radians, ``turn: (k,)`` (+-2 pi, or its
    limits where wider: radians read as degrees would make every configuration lie within a few degrees of
    zero, which no calibration data does). At least :data:`RADIANS_AS_DEGREES_MIN_ROWS` rows, and some angle
    beyond 1 (a file of postures all within a degree of zero is left alone: it says nothing about the unit)."""
    if len(angles) < RADIANS_AS_DEGREES_MIN_ROWS or not angles.size:
        return
    top = float(np.max(np.abs(angles)))
    if top > 1.0 and np.all(np.abs(angles) <= turn + 1e-6):
        raise DataFileError(f"{path}: with --degrees every joint angle is within ±{float(np.max(turn)):.3g} "
                            f"degrees, the joints' range in radians: these look like radians; drop --degrees")


def _unit_quaternions(path: Path, quat: np.ndarray, lines: np.ndarray, names) -> np.ndarray:
    """Normalized quaternions; a row whose norm is more than :data:`QUATERNION_TOL` away from 1 is an error
    (a wrong column, a scalar-last file, degrees instead of a quaternion). ``q`` and ``-q`` are both fine."""
    norm = np.linalg.norm(quat, axis=1)
    bad = np.flatnonzero(~(np.abs(norm - 1.0) <= QUATERNION_TOL))
    if bad.size:
        i = int(bad[0])
        more = f" ({bad.size - 1} more row(s) like it)" if bad.size > 1 else ""
        raise DataFileError(f"{path}: line {lines[i]}, columns {','.join(names)}: quaternion norm {norm[i]:.6g} is "
                            f"not 1 (tolerance {QUATERNION_TOL:g}){more}; orientations must be unit quaternions, "
                            f"scalar first (qw,qx,qy,qz)")
    return quat / norm[:, None]


def read_targets(path: str | Path, dim: int, *, units: str = "m", reach: float | None = None,
                 columns: str | dict | None = None, orientation: str = "auto") -> np.ndarray:
    """Task-space targets in metres from a CSV with columns ``x,y[,z]`` (joint columns ignored): ``(M, dim)``,
    or ``(M, 7)`` full poses where the file has ``qw,qx,qy,qz`` (and ``orientation`` is not "ignore")."""
    return read_measurements(path, 0, dim, units=units, reach=reach, ignore_joint_columns=True, columns=columns,
                             orientation=orientation).y


def measurement_columns(m: int) -> tuple[str, ...]:
    """Column names of measurements with ``m`` coordinates: ``x,y``, ``x,y,z`` or ``x,y,z,qw,qx,qy,qz``."""
    if m == 7:
        return POSE_COLUMNS
    if position_columns(m) is None:
        raise ValueError(f"measurements must have 2, 3 or 7 coordinates (or 3 per point), got {m}")
    return position_columns(m)


def repeated_configurations(q: np.ndarray, revolute, tol: float = 1e-9) -> list[list[int]]:
    """Groups of rows of ``q: (N, n)`` that repeat a joint configuration (revolute angles modulo a turn), each
    sorted, the groups by their first row: repeats as a file or a script holds them, rows equal to ``tol`` that
    are neighbours in lexicographic order (not a search for near-repeats: ``diffeocal check`` does that)."""
    key = np.asarray(q, dtype=float).copy()
    rev = np.asarray(revolute, dtype=bool)
    key[:, rev] = np.mod(key[:, rev] + np.pi, 2 * np.pi) - np.pi
    order = np.lexsort(key.T[::-1])
    close = np.all(np.abs(np.diff(key[order], axis=0)) <= tol, axis=1)
    # lexsort neighbours find exact repeats; the wrap at +-pi is handled by the modulo above
    groups, start = [], 0
    for k in range(1, len(order) + 1):
        if k == len(order) or not close[k - 1]:
            if k - start > 1:
                groups.append(sorted(int(i) for i in order[start:k]))
            start = k
    return sorted(groups)


def _check_duplicates(path: Path, q: np.ndarray, revolute: np.ndarray, lines: np.ndarray, tol: float = 1e-9,
                      already=()):
    """Repeated configurations (angles compared modulo 2 pi) make the kernel Gram singular; ``already``: the
    lines excluded, kept in the suggested ``--exclude``."""
    groups = [[int(lines[i]) for i in g] for g in repeated_configurations(q, revolute, tol)]
    if groups:
        # Every group of repeats in one message (one pair at a time took a rerun per pair), by first line.
        shown = "; ".join(" and ".join(map(str, g)) if len(g) == 2 else ", ".join(map(str, g)) for g in groups[:10])
        more = f" (and {len(groups) - 10} more)" if len(groups) > 10 else ""
        later = [v for g in groups for v in g[1:]]
        what = ("lines " + shown + " hold the same joint configuration" if len(groups) == 1 else
                f"{len(groups)} joint configurations repeat: lines {shown}{more}")
        # (the flag's value whole, so that it can be pasted: only where it is short)
        leave = (f" (or leave the repeats out, e.g. calibrate {exclude_flag(later, already)})"
                 if len(later) <= 20 else f" ({len(later)} repeated lines)")
        raise DataFileError(f"{path}: {what}; remove or average repeated measurements before calibrating{leave}")


def joint_or_prediction_column(name: str, joint_names=()) -> bool:
    """Whether a header ``name`` is a joint column (``qK``, or one of ``joint_names``) or one of ``predict``'s
    Jacobian and std columns: the columns a targets read ignores."""
    return bool(_JOINT_COLUMN.fullmatch(name) or _PREDICT_COLUMN.fullmatch(name) or name in tuple(joint_names or ()))


def other_columns(meas: Measurements) -> dict[str, list[str]]:
    """The columns of ``meas``'s file that the read did not take (a program's point names, speeds), as the text
    of each row read, in the file's order: for a command that writes the rows back corrected."""
    used = set(meas.columns.values())
    names = [h for h in meas.header if h not in used]
    if not names:
        return {}
    rows, _ = _read_rows(Path(meas.path))
    header = [h.strip() for h in rows[0][1]]
    body = _without_trailing_empty(header, rows[1:])
    where = [header.index(h) for h in names]
    taken = [body[int(i)][1] for i in meas.rows]
    return {h: [r[j] if j < len(r) else "" for r in taken] for h, j in zip(names, where)}


def write_csv(path: str | Path, columns: dict[str, np.ndarray | list[str]]) -> None:
    """Write equal-length columns with a header, full float64 precision (``repr`` round-trips), as UTF-8; a
    column of strings (:func:`other_columns`) is written as it is.

    The file is replaced atomically (:func:`~diffeocal.io.atomic.atomic_write`): it is either the old file or
    the complete new one, never half written. Missing parent folders are created (the command line checks its
    output paths first, with :func:`~diffeocal.io.atomic.check_output_path`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(columns)

    def text(values):
        if isinstance(values, list) and all(isinstance(v, str) for v in values):
            return values
        return [repr(float(v)) for v in np.asarray(values, dtype=np.float64).reshape(-1)]

    cols = [text(columns[n]) for n in names]
    with atomic_write(path, "w", newline="") as f:  # an error halfway leaves an existing file as it was
        w = csv.writer(f)
        w.writerow(names)
        for row in zip(*cols):
            w.writerow(row)


def write_measurements(path: str | Path, q: np.ndarray, y: np.ndarray | None = None,
                       joint_names: tuple[str, ...] | None = None) -> None:
    """``q1..qn`` (or ``joint_names``) and, with ``y``, ``x,y[,z]`` or, for ``(N, 7)`` poses,
    ``x,y,z,qw,qx,qy,qz``."""
    q = np.asarray(q, dtype=np.float64)
    names = joint_columns(q.shape[1]) if joint_names is None else tuple(joint_names)
    if len(names) != q.shape[1]:
        raise ValueError(f"{len(names)} joint names for {q.shape[1]} joint columns")
    cols = {c: q[:, i] for i, c in enumerate(names)}
    if y is not None:
        y = np.asarray(y, dtype=np.float64)
        cols.update({c: y[:, i] for i, c in enumerate(measurement_columns(y.shape[1]))})
    write_csv(path, cols)
