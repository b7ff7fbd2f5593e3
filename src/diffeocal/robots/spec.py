"""Robots from names and files: ``planar-rr``, ``planar:1.0,0.5``, ``ur5e``, a URDF file (``arm.urdf``,
``arm.urdf#tip_link`` for the chain from the root to ``tip_link``), a saved spec (JSON/TOML/YAML with
``kind = "urdf"`` or ``"poe"``), or a DH table (TOML, YAML, JSON).

A DH file looks like (TOML)::

    convention = "standard"        # or "modified"
    angle_unit = "rad"             # or "deg", for alpha, theta and tool_rpy
    tool = [0.0, 0.0, 0.1]         # measured point in the last frame, metres (optional)
    tool_rpy = [0.0, 0.0, 90.0]    # measured frame's roll, pitch, yaw there, in angle_unit (optional)
    base = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]   # optional 4x4
    [[joints]]
    a = 0.0
    alpha = 90.0
    d = 0.1625
    theta = 0.0
    type = "revolute"              # or "prismatic"

A file with ``kind = "planar"`` and ``lengths = [...]`` gives a planar chain.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np

from diffeocal.robots.dh import DHChain
from diffeocal.robots.planar import PlanarChain

BUILTIN = {"planar-rr": (1.0, 0.5)}


class RobotSpecError(ValueError):
    """A robot name or file that cannot be turned into a model."""


def from_spec(spec: dict):
    """Inverse of ``robot.to_spec()``."""
    kind = spec.get("kind")
    if kind == "planar":
        return PlanarChain.from_spec(spec)
    if kind == "dh":
        return DHChain.from_spec(spec)
    if kind in ("urdf", "poe"):
        # Imported here: urdf.py imports this module for RobotSpecError.
        from diffeocal.robots.poe import PoEChain
        from diffeocal.robots.urdf import URDFChain

        cls = URDFChain if kind == "urdf" else PoEChain
        try:
            return cls.from_spec(spec)
        except RobotSpecError:
            raise
        except (KeyError, TypeError, ValueError) as e:
            raise RobotSpecError(f"invalid {kind!r} robot spec: {type(e).__name__}: {e}") from e
    raise RobotSpecError(f"unknown robot kind {kind!r} (expected 'planar', 'dh', 'urdf' or 'poe')")


def _read_table(path: Path) -> dict:
    text = path.read_text()
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            return tomllib.loads(text)
        if suffix in (".yaml", ".yml"):
            import yaml

            return yaml.safe_load(text)
        if suffix == ".json":
            return json.loads(text)
    except Exception as e:  # the parsers' own messages say where
        raise RobotSpecError(f"{path}: cannot parse {suffix[1:].upper()}: {e}") from e
    raise RobotSpecError(f"{path}: unknown robot file type {suffix!r} (use .toml, .yaml or .json)")


def _number(path, where, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise RobotSpecError(f"{path}: {where} must be a finite number, got {value!r}")
    return float(value)


def _dh_from_table(path: Path, table: dict) -> DHChain:
    if not isinstance(table, dict):
        raise RobotSpecError(f"{path}: expected a table at the top level")
    convention = table.get("convention", "standard")
    if convention not in ("standard", "modified"):
        raise RobotSpecError(f"{path}: convention must be 'standard' or 'modified', got {convention!r}")
    unit = table.get("angle_unit", "rad")
    if unit not in ("rad", "deg"):
        raise RobotSpecError(f"{path}: angle_unit must be 'rad' or 'deg', got {unit!r}")
    scale = math.pi / 180 if unit == "deg" else 1.0
    joints = table.get("joints")
    if not isinstance(joints, list) or not joints:
        raise RobotSpecError(f"{path}: needs a non-empty list 'joints' of DH rows")
    rows = []
    for i, j in enumerate(joints, start=1):
        if not isinstance(j, dict):
            raise RobotSpecError(f"{path}: joint {i} must be a table with a, alpha, d, theta, type")
        missing = [k for k in ("a", "alpha", "d", "theta") if k not in j]
        if missing:
            raise RobotSpecError(f"{path}: joint {i} lacks {', '.join(missing)}")
        kind = j.get("type", "revolute")
        if kind not in ("revolute", "prismatic"):
            raise RobotSpecError(f"{path}: joint {i} type must be 'revolute' or 'prismatic', got {kind!r}")
        rows.append((_number(path, f"joint {i} a", j["a"]), _number(path, f"joint {i} alpha", j["alpha"]) * scale,
                     _number(path, f"joint {i} d", j["d"]), _number(path, f"joint {i} theta", j["theta"]) * scale,
                     kind == "revolute"))
    base = table.get("base")
    if base is not None:
        base = np.asarray(base, dtype=float)
        if base.shape != (4, 4) or not np.all(np.isfinite(base)):
            raise RobotSpecError(f"{path}: base must be a finite 4x4 matrix")
    tool = table.get("tool")
    if tool is not None:
        tool = np.asarray(tool, dtype=float)
        if tool.shape != (3,) or not np.all(np.isfinite(tool)):
            raise RobotSpecError(f"{path}: tool must be a list of 3 finite numbers (metres)")
    tool_rpy = table.get("tool_rpy")
    if tool_rpy is not None:
        try:
            tool_rpy = np.asarray(tool_rpy, dtype=float)
        except (TypeError, ValueError):
            tool_rpy = None
        if tool_rpy is None or tool_rpy.shape != (3,) or not np.all(np.isfinite(tool_rpy)):
            raise RobotSpecError(f"{path}: tool_rpy must be a list of 3 finite numbers (roll, pitch, yaw, in "
                                 f"angle_unit {unit!r})")
        tool_rpy = tool_rpy * scale
    a, alpha, d, theta, rev = zip(*rows)
    return DHChain(a=a, alpha=alpha, d=d, theta=theta, revolute=rev, modified=convention == "modified",
                   base=base, tool=tool, tool_rpy=tool_rpy)


def _builtin_names() -> list[str]:
    from diffeocal.robots.catalog import SPATIAL

    return [*BUILTIN, *SPATIAL]


def load_robot(robot: str):
    """A nominal model from a built-in name, ``planar:l1,l2,...``, a URDF file (``file.urdf[#tip_link]``),
    a saved spec or a DH table file."""
    from diffeocal.robots.catalog import SPATIAL

    if robot in BUILTIN:
        return PlanarChain(BUILTIN[robot])
    if robot in SPATIAL:
        return SPATIAL[robot]()
    if robot.startswith("planar:"):
        try:
            lengths = [float(v) for v in robot[len("planar:"):].split(",")]
        except ValueError:
            raise RobotSpecError(f"robot {robot!r}: expected planar:l1,l2,... with link lengths in metres") from None
        if not lengths or not all(math.isfinite(v) and v > 0 for v in lengths):
            raise RobotSpecError(f"robot {robot!r}: link lengths must be positive finite numbers")
        return PlanarChain(lengths)
    path, tip = Path(robot), None
    if not path.exists() and "#" in robot:
        name, _, tip = robot.rpartition("#")
        path = Path(name)
        if path.suffix.lower() != ".urdf":
            raise RobotSpecError(f"robot {robot!r}: '#tip_link' is for URDF files only")
    if not path.exists():
        raise RobotSpecError(f"robot {robot!r}: not a built-in name ({', '.join(_builtin_names())}, "
                             "planar:l1,l2,...) and no such file")
    if path.suffix.lower() == ".urdf":
        from diffeocal.robots.urdf import URDFChain

        return URDFChain.from_urdf(path, tip=tip or None)
    table = _read_table(path)
    if isinstance(table, dict) and table.get("kind") in ("urdf", "poe"):
        try:
            return from_spec(table)
        except RobotSpecError as e:
            raise RobotSpecError(f"{path}: {e}") from e
    if isinstance(table, dict) and table.get("kind") == "planar":
        lengths = table.get("lengths")
        if not isinstance(lengths, list) or not lengths:
            raise RobotSpecError(f"{path}: a planar robot needs 'lengths = [...]'")
        return PlanarChain([_number(path, f"lengths[{i}]", v) for i, v in enumerate(lengths)])
    return _dh_from_table(path, table)
