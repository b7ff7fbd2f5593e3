"""Measurement files: CSV with one header row, joint columns ``q1..qn``, position columns ``x,y[,z]``.

One reader validates everything (columns, numbers, units, duplicates) and every error names the
file, and the line and column where it applies. Internally lengths are metres, angles radians.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

LENGTH_UNITS = {"m": 1.0, "mm": 1e-3}
POSITION_COLUMNS = {2: ("x", "y"), 3: ("x", "y", "z")}


class DataFileError(ValueError):
    """A measurement file that cannot be used as it is; the message says where and why."""


@dataclass(frozen=True)
class Measurements:
    """Joint positions ``q: (N, n)`` (rad, or m for prismatic joints) and positions ``y: (N, m)`` (m)."""

    q: np.ndarray
    y: np.ndarray | None
    path: str
    lines: np.ndarray  # the file line number of each row, for messages about rows


def joint_columns(n: int) -> tuple[str, ...]:
    return tuple(f"q{i}" for i in range(1, n + 1))


def read_measurements(path: str | Path, n_joints: int, dim: int, *, revolute: tuple[bool, ...] | None = None,
                      degrees: bool = False, units: str = "m", positions: str = "required",
                      min_rows: int = 1, reach: float | None = None, check_duplicates: bool = False,
                      ignore_joint_columns: bool = False) -> Measurements:
    """Read and validate a measurement CSV.

    ``positions``: "required" (calibration, evaluation), "optional" (present columns are read) or
    "ignore". ``reach`` (metres) lets the reader catch positions given in the wrong unit;
    ``degrees`` converts revolute joint columns; ``check_duplicates`` rejects repeated configurations.
    """
    path = Path(path)
    if units not in LENGTH_UNITS:
        raise DataFileError(f"unknown length unit {units!r}; use one of {', '.join(LENGTH_UNITS)}")
    if not path.is_file():
        raise DataFileError(f"{path}: no such file")
    revolute = tuple(revolute) if revolute is not None else (True,) * n_joints
    qcols = joint_columns(n_joints)
    pcols = POSITION_COLUMNS.get(dim)
    if pcols is None:
        raise DataFileError(f"positions of dimension {dim} are not supported in CSV files")
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    rows = [(i + 1, r) for i, r in enumerate(rows) if r and any(c.strip() for c in r)]
    if not rows:
        raise DataFileError(f"{path}: the file is empty; expected a header row {','.join(qcols + pcols)}")
    header_line, header = rows[0]
    header = [h.strip() for h in header]
    if len(set(header)) != len(header):
        dup = sorted({h for h in header if header.count(h) > 1})
        raise DataFileError(f"{path}: line {header_line}: repeated column(s) {', '.join(dup)}")
    missing = [c for c in qcols if c not in header]
    if positions == "required":
        missing += [c for c in pcols if c not in header]
    if missing:
        raise DataFileError(f"{path}: line {header_line}: missing column(s) {', '.join(missing)}; the robot has "
                            f"{n_joints} joints, so the header must be {','.join(qcols + pcols)}")
    allowed = set(qcols) | set(pcols)
    extra = [c for c in header if c not in allowed
             and not (ignore_joint_columns and c.startswith("q") and c[1:].isdigit())]
    if extra:
        raise DataFileError(f"{path}: line {header_line}: unexpected column(s) {', '.join(extra)}; the robot has "
                            f"{n_joints} joints and {dim}-D positions, so the header must be "
                            f"{','.join(qcols + pcols)}")
    read_pos = positions != "ignore" and all(c in header for c in pcols)
    if positions == "optional" and any(c in header for c in pcols) and not read_pos:
        raise DataFileError(f"{path}: line {header_line}: position columns must be all of {','.join(pcols)}")
    wanted = list(qcols) + (list(pcols) if read_pos else [])
    idx = [header.index(c) for c in wanted]
    data, lines = [], []
    for line, r in rows[1:]:
        if len(r) != len(header):
            raise DataFileError(f"{path}: line {line}: {len(r)} fields, but the header has {len(header)}")
        vals = []
        for c, j in zip(wanted, idx):
            text = r[j].strip()
            try:
                v = float(text)
            except ValueError:
                raise DataFileError(f"{path}: line {line}, column {c}: {text!r} is not a number") from None
            if not math.isfinite(v):
                raise DataFileError(f"{path}: line {line}, column {c}: value {text!r} is not finite (NaN or infinite)")
            vals.append(v)
        data.append(vals)
        lines.append(line)
    if len(data) < min_rows:
        raise DataFileError(f"{path}: {len(data)} measurement row(s); at least {min_rows} are needed")
    arr = np.asarray(data, dtype=np.float64).reshape(len(data), len(wanted))
    lines = np.asarray(lines)
    q = arr[:, :n_joints].copy()
    rev = np.asarray(revolute)
    if degrees:
        q[:, rev] = np.deg2rad(q[:, rev])
    elif rev.any() and q.size and np.max(np.abs(q[:, rev])) > 2 * np.pi + 1e-6:
        i, j = np.unravel_index(np.argmax(np.abs(q[:, rev])), q[:, rev].shape)
        col = np.flatnonzero(rev)[j]
        raise DataFileError(f"{path}: line {lines[i]}, column q{col + 1}: {q[i, col]:g} rad is more than a full turn; "
                            f"are the joint angles in degrees? Then pass --degrees")
    y = None
    if read_pos:
        y = arr[:, n_joints:] * LENGTH_UNITS[units]
        if reach is not None and y.size:
            far = np.linalg.norm(y, axis=1)
            i = int(np.argmax(far))
            if far[i] > 10 * reach + 1.0:
                hint = " Are the positions in millimetres? Then pass --units mm." if units == "m" else ""
                raise DataFileError(f"{path}: line {lines[i]}: position {far[i]:g} m from the base, but the robot "
                                    f"reaches about {reach:g} m.{hint}")
    if check_duplicates:
        _check_duplicates(path, q, rev, lines)
    return Measurements(q, y, str(path), lines)


def read_targets(path: str | Path, dim: int, *, units: str = "m", reach: float | None = None) -> np.ndarray:
    """Task-space targets ``(M, dim)`` in metres from a CSV with columns ``x,y[,z]`` (joint columns ignored)."""
    return read_measurements(path, 0, dim, units=units, reach=reach, ignore_joint_columns=True).y


def _check_duplicates(path: Path, q: np.ndarray, revolute: np.ndarray, lines: np.ndarray, tol: float = 1e-9):
    """Repeated configurations (angles compared modulo 2 pi) make the kernel Gram singular."""
    key = q.copy()
    key[:, revolute] = np.mod(key[:, revolute] + np.pi, 2 * np.pi) - np.pi
    order = np.lexsort(key.T[::-1])
    s = key[order]
    close = np.all(np.abs(np.diff(s, axis=0)) <= tol, axis=1)
    # lexsort neighbours find exact repeats; the wrap at +-pi is handled by the modulo above
    if close.any():
        k = int(np.flatnonzero(close)[0])
        a, b = sorted((lines[order[k]], lines[order[k + 1]]))
        raise DataFileError(f"{path}: lines {a} and {b} hold the same joint configuration; remove or average "
                            f"repeated measurements before calibrating")


def write_csv(path: str | Path, columns: dict[str, np.ndarray]) -> None:
    """Write equal-length columns with a header, full float64 precision (``repr`` round-trips)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(columns)
    cols = [np.asarray(columns[n], dtype=np.float64).reshape(-1) for n in names]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for row in zip(*cols):
            w.writerow([repr(float(v)) for v in row])


def write_measurements(path: str | Path, q: np.ndarray, y: np.ndarray | None = None) -> None:
    cols = {c: q[:, i] for i, c in enumerate(joint_columns(q.shape[1]))}
    if y is not None:
        cols.update({c: y[:, i] for i, c in enumerate(POSITION_COLUMNS[y.shape[1]])})
    write_csv(path, cols)
