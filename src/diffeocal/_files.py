"""Input files are checked before anything is read from them: one rule for measurements, robots and models.

A leaf below every layer (it imports nothing of diffeocal): the robot files (:mod:`diffeocal.robots.spec`)
and the measurement and model files (:mod:`diffeocal.io`) pass the same check.
"""

from __future__ import annotations

import stat
from pathlib import Path


def size_text(n: int) -> str:
    """``n`` bytes for a message: ``1.5 GiB``, ``40 bytes``; a crafted header's size beyond a float, as a power of 2."""
    if n >= 1 << 70:
        return f"about 2^{n.bit_length() - 1} bytes"
    for unit, k in (("GiB", 30), ("MiB", 20), ("KiB", 10)):
        if n >= 1 << k:
            return f"{n / (1 << k):.1f} {unit}"
    return f"{n} bytes"


def check_input_file(path: Path, *, kind: str, error: type[Exception], max_bytes: int | None = None,
                     missing: str = "no such file") -> int:
    """Raise ``error`` unless ``path`` is an existing regular file of at most ``max_bytes``: a folder, a device
    or a pipe (a read could block or never end) and an oversized file are refused before any read. ``kind``
    names what the file should be ("CSV file", "robot file", "model file"). Returns the size in bytes."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise error(f"{path}: {missing}") from None
    except OSError as e:
        raise error(f"{path}: cannot read the file ({e.strerror or e})") from None
    if stat.S_ISDIR(st.st_mode):
        raise error(f"{path}: is a directory, not a {kind}")
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{path}: is not a regular file (a device, pipe or socket?), not a {kind}")
    if max_bytes is not None and st.st_size > max_bytes:
        raise error(f"{path}: {size_text(st.st_size)} is too large for a {kind} (at most {size_text(max_bytes)}); "
                    f"is it the right file?")
    return st.st_size
