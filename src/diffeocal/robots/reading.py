"""What every robot file must pass before it is parsed (tables here, URDF in :mod:`diffeocal.robots.urdf`):
the bounds, the error that names the file, and its bytes as UTF-8 text."""

from __future__ import annotations

import re
from pathlib import Path

from diffeocal._files import check_input_file

# Bounds on what a robot file may hold. A serial arm has a handful of joints and a DH table is a few kB; the
# bounds refuse a wrong file (a mesh, a log, a generated table gone wrong) before it is parsed or compiled.
MAX_JOINTS = 64
MAX_TABLE_BYTES = 1 << 20  # TOML, YAML, JSON
MAX_URDF_BYTES = 50 << 20  # URDF: some embed long comments or many links besides the arm
MAX_LENGTH_M = 100.0  # any one length or offset, metres
ROTATION_TOL = 1e-3  # |R^T R - I| for a base or home rotation typed to a few digits


class RobotSpecError(ValueError):
    """A robot name or file that cannot be turned into a model. The message is one line: the parsers' own
    messages (lxml's, PyYAML's) may hold line breaks, and the command line prints it as one."""

    def __init__(self, message: str = ""):
        super().__init__(re.sub(r"\s*[\r\n]+\s*", " ", str(message)).strip())


def check_robot_file(path: Path, max_bytes: int, error=RobotSpecError, missing: str = "no such file") -> int:
    """:func:`~diffeocal._files.check_input_file` for a robot file: returns its size."""
    return check_input_file(path, kind="robot file", error=error, max_bytes=max_bytes, missing=missing)


def read_robot_bytes(path: Path, max_bytes: int, error=RobotSpecError, missing: str = "no such file") -> bytes:
    """The bytes of a robot file that passes ``check_robot_file``."""
    check_robot_file(path, max_bytes, error, missing)
    try:
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1)  # + 1: a file that grew since the check is still caught
    except OSError as e:
        raise error(f"{path}: cannot read: {e.strerror or e}") from None
    if len(data) > max_bytes:
        raise error(f"{path}: too large for a robot file (at most {max_bytes / 2**20:g} MB are read)")
    return data


def decode_utf8(path: Path, data: bytes, error=RobotSpecError) -> str:
    """``data`` as UTF-8 text (a leading byte-order mark is dropped), or an error at the first bad byte's
    line: the parsers' own messages give a byte offset and no file name."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        col = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
        raise error(f"{path}: line {line}, column {col}: byte 0x{data[e.start]:02x} is not UTF-8; a robot file must "
                    "be UTF-8 text (re-save it as UTF-8)") from None
