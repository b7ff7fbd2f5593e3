"""Writing output files so that no user file is ever lost.

:func:`atomic_write` writes to a temporary file next to the target and renames it over the target only once
the whole file is written and on disk: an error (or Ctrl-C) halfway leaves an existing file exactly as it was,
and no half-written file behind. :func:`check_output_path` catches, before any work is done, an output path
that cannot be written or that would overwrite one of the command's own input files.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Optional


class OutputPathError(ValueError):
    """An output path that cannot (or must not) be written; the message names the option and the path."""


def _umask() -> int:
    """The process umask. Linux shows it in /proc (reading it there does not change it, unlike ``os.umask``,
    which briefly sets another one: a race with other threads creating files)."""
    with contextlib.suppress(OSError, ValueError):
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w", *, newline: str | None = None, encoding: str = "utf-8"):
    """A file object to write ``path`` with: text (``mode="w"``, ``newline`` and ``encoding`` as for
    :func:`open`) or bytes (``"wb"``).

    The data go to a temporary file ``.NAME.XXXX.tmp`` in the same folder (so the final rename stays on one
    file system and is atomic), are flushed and fsynced, and the temporary file replaces ``path`` only when the
    block completes. On any exception, KeyboardInterrupt included, the temporary file is removed and an
    existing ``path`` is left untouched. The new file gets the mode a plain :func:`open` would give it
    (``0o666`` less the umask; the temporary file is created ``0o600``). A symbolic link at ``path`` is written
    through, as :func:`open` does, rather than replaced by a file.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    target = Path(os.path.realpath(path))
    text = {} if mode == "wb" else {"newline": newline, "encoding": encoding}
    tmp = tempfile.NamedTemporaryFile(mode, dir=target.parent, prefix=f".{target.name}.", suffix=".tmp",
                                      delete=False, **text)
    try:
        with tmp as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp.name, 0o666 & ~_umask())
        os.replace(tmp.name, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp.name)
        raise
    _fsync_folder(target.parent)


def _fsync_folder(folder: Path) -> None:
    """Make the rename itself durable (POSIX); where a folder cannot be opened or synced, nothing is lost."""
    with contextlib.suppress(OSError, AttributeError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _same_file(a: Path, b: Path) -> bool:
    """The same file: by device and inode where both exist (hard links, symbolic links, other spellings of
    the path), else by the resolved absolute paths."""
    if a.exists() and b.exists():
        with contextlib.suppress(OSError):
            return os.path.samefile(a, b)
    return a.resolve() == b.resolve()


def check_output_path(path: str | Path, *, inputs=(), what: str = "--out") -> Path:
    """``path`` as a :class:`~pathlib.Path` once it is known to be writable as an output file.

    Raises :class:`OutputPathError` (naming ``what``, the option, and the path) when ``path`` is an existing
    folder; when its folder does not exist (folders are not created: a typo in a path should not make a tree
    of folders) or is not writable; when it is an existing file that is read-only; or when it is the same file
    as one of ``inputs`` (writing it would destroy the input while it is still needed). ``None`` entries of
    ``inputs`` are skipped.
    """
    p = Path(path)
    if str(path) == "":
        raise OutputPathError(f"{what}: the output path is empty")
    if p.is_dir():
        raise OutputPathError(f"{what} {p}: is a folder; give the name of the file to write")
    parent = p.parent
    if not parent.is_dir():
        what_is = "is not a folder" if parent.exists() else "does not exist"
        raise OutputPathError(f"{what} {p}: the folder {parent} {what_is}; create it first or write elsewhere")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputPathError(f"{what} {p}: the folder {parent} is not writable")
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputPathError(f"{what} {p}: the file exists and is read-only; it is left as it is")
    for inp in inputs:
        if inp is not None and _same_file(p, Path(inp)):
            raise OutputPathError(f"{what} {p}: is the same file as the input {inp}; writing it would destroy the "
                                  f"input, so write to another file")
    return p


def check_outputs(outputs: dict[str, Optional[Path]], inputs=(), folders: dict[str, Optional[Path]] | None = None):
    """Before any work: each output file (``{option: path}``) can be written (its folder exists and is writable,
    it is not a folder) and is none of the ``inputs``; two outputs are never one file. ``folders`` (``{option:
    folder}``, e.g. ``--out`` of compare and demo) may be created, but no part of their path may be a file."""
    ins = [Path(p) for p in inputs if p is not None]
    seen: dict[str, str] = {}
    for opt, folder in (folders or {}).items():
        if folder is None:
            continue
        top = Path(os.path.abspath(folder))
        while not top.exists() and top != top.parent:
            top = top.parent
        if not top.is_dir():
            raise OutputPathError(f"{opt} {folder}: {top} is a file, not a folder")
        if not os.access(top, os.W_OK):
            raise OutputPathError(f"{opt} {folder}: the folder {top} is not writable")
    for opt, path in outputs.items():
        if path is None:
            continue
        key = os.path.abspath(path)
        if key in seen:
            raise OutputPathError(f"{opt} and {seen[key]} name the same file {path}")
        seen[key] = opt
        if Path(key).parent.exists() or not any(key.startswith(os.path.abspath(f) + os.sep)
                                                for f in (folders or {}).values() if f is not None):
            check_output_path(path, inputs=ins, what=opt)
