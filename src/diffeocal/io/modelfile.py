"""The ``.dcal`` model file: a NumPy ``.npz`` archive of plain arrays plus one JSON metadata entry.

Layout (format version 1)::

    meta.json   UTF-8 JSON, stored as a uint8 array:
                {"format": "diffeocal-model", "format_version": 1, "diffeocal_version": "...",
                 "method": "diffeo", "robot": {robot spec}, "config": {...}, "report": {...},
                 "arrays": ["x", "P", ...], "units": {"length": "m", "angle": "rad"}}
    <name>      one float64 array per entry of "arrays" (the fitted state of the method)

Reading trusts nothing in the file. The archive's directory is checked against a size budget
(:data:`MAX_MODEL_BYTES`, :data:`MAX_MODEL_ENTRIES`) before anything is inflated; each ``.npy`` entry's
header is parsed and checked (a real numeric dtype, a shape whose size matches the entry) before its data
are read; ``meta.json`` must be a JSON object whose fields have the types above. No pickle is ever loaded
and no code is executed. Every failure is a :class:`ModelFileError` naming the file.
"""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path

import numpy as np

from diffeocal._version import __version__
from diffeocal._files import check_input_file, size_text
from diffeocal.io.atomic import atomic_write
from diffeocal.io.files import one_line

FORMAT = "diffeocal-model"
FORMAT_VERSION = 1
# The budget of a model file, checked from the archive's directory before anything is inflated. Fitted
# states are kilobytes to a few megabytes (a diffeo model: N x n joints and N x m momenta, N the
# measurements); a file beyond these is corrupt or crafted (a "zip bomb"), and reading it would only
# exhaust the memory.
MAX_MODEL_BYTES = 1 << 30  # all entries together, inflated
MAX_MODEL_ENTRIES = 1000
MAX_META_BYTES = 16 << 20  # meta.json, inflated
# Deflate cannot compress real data by much more than 1000:1; a large entry that claims far more than real
# arrays ever compress by is crafted.
MAX_COMPRESSION_RATIO = 100
LARGE_ENTRY_BYTES = 16 << 20  # the ratio is checked for entries above this size


class ModelFileError(ValueError):
    """A model file that is missing, corrupt, of another format or of an unknown version."""


def _json_safe(v):
    """JSON has no NaN or infinity: store them as null (a report's "not available")."""
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def write_model(path: str | Path, method: str, robot: dict, config: dict, report: dict,
                arrays: dict[str, np.ndarray]) -> None:
    """Write a model file. It is replaced atomically (:func:`~diffeocal.io.atomic.atomic_write`): an error
    halfway leaves an existing file as it was. Missing parent folders are created."""
    meta = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "diffeocal_version": __version__,
        "method": method, "robot": robot, "config": config, "report": report,
        "arrays": sorted(arrays), "units": {"length": "m", "angle": "rad"},
    }
    blob = np.frombuffer(json.dumps(_json_safe(meta), allow_nan=False).encode(), dtype=np.uint8)
    payload = {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "wb") as f:  # a file object, so numpy does not append ".npz" to the name
        np.savez_compressed(f, **{"meta.json": blob}, **payload)


def read_model(path: str | Path) -> tuple[dict, dict[str, np.ndarray]]:
    """``(meta, arrays)`` of a model file, after checking format, version and contents.

    Checked, in this order: a regular file; a zip archive within the size budget (from its directory, before
    anything is inflated); a ``meta.json`` entry holding a UTF-8 JSON object whose fields have the right
    types (:func:`_check_meta`) and this format version; every listed array present, of a real numeric dtype
    and finite. Arrays are returned as float64."""
    path = Path(path)
    _check_path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            entries = _entries(path, zf)
            meta = _read_meta(path, zf, entries)
            _check_meta(path, meta, entries)
            arrays = {n: _read_array(path, zf, entries[n], n) for n in meta["arrays"]}
    except ModelFileError:
        raise
    except zipfile.BadZipFile as e:
        raise ModelFileError(_not_a_zip(path, e)) from e
    except Exception as e:  # noqa: BLE001  (whatever a corrupt archive makes zipfile, zlib or numpy raise)
        raise ModelFileError(f"{path}: corrupt or unreadable model file ({type(e).__name__}: {one_line(e)})") from e
    for n, a in arrays.items():
        if not np.all(np.isfinite(a)):
            raise ModelFileError(f"{path}: corrupt model file, array {n!r} holds non-finite values")
    return meta, arrays


def _show(v, limit: int = 40) -> str:
    """A value from the file as messages quote it: its repr (one line), cut to ``limit`` characters."""
    text = repr(v)
    return text if len(text) <= limit else text[:limit] + "..."


def _check_path(path: Path) -> None:
    """An existing regular file (a folder or a device is not a model file)."""
    check_input_file(path, kind="model file", error=ModelFileError, missing="no such model file")


def _not_a_zip(path: Path, e: Exception) -> str:
    """The message for a file that zipfile cannot open: another kind of file, or a damaged model file."""
    try:
        with open(path, "rb") as f:
            start = f.read(6)
    except OSError:
        start = b""
    if not start:
        return f"{path}: not a diffeocal model file (the file is empty)"
    if start == b"\x93NUMPY":
        return f"{path}: not a diffeocal model file (a single NumPy .npy array, not a .dcal archive)"
    if start.startswith(b"PK"):  # a zip archive, damaged (a truncated download or copy)
        return f"{path}: corrupt or truncated model file ({type(e).__name__}: {one_line(e)})"
    return f"{path}: not a diffeocal model file (not a .dcal archive)"


def _entries(path: Path, zf: zipfile.ZipFile) -> dict[str, zipfile.ZipInfo]:
    """The archive's ``.npy`` entries by array name, after checking its directory against the budget: at most
    :data:`MAX_MODEL_ENTRIES` entries, :data:`MAX_MODEL_BYTES` inflated in all, no large entry compressed more
    than :data:`MAX_COMPRESSION_RATIO`, no name twice, and a ``meta.json`` entry. Nothing is inflated here
    (and zipfile never inflates an entry beyond the size its directory states)."""
    infos = zf.infolist()
    if len(infos) > MAX_MODEL_ENTRIES:
        raise ModelFileError(f"{path}: the archive has {len(infos)} entries, more than a model file holds (at most "
                             f"{MAX_MODEL_ENTRIES}); not reading it")
    total = sum(i.file_size for i in infos)
    if total > MAX_MODEL_BYTES:
        raise ModelFileError(f"{path}: the archive would inflate to {size_text(total)}, more than a model file holds "
                             f"(at most {size_text(MAX_MODEL_BYTES)}); not reading it")
    for i in infos:
        if i.file_size > LARGE_ENTRY_BYTES and i.file_size > MAX_COMPRESSION_RATIO * max(i.compress_size, 1):
            raise ModelFileError(f"{path}: entry {_show(i.filename)} would inflate {size_text(i.compress_size)} to "
                                 f"{size_text(i.file_size)}, far more than arrays compress by; not reading it")
    entries: dict[str, zipfile.ZipInfo] = {}
    for i in infos:
        if not i.filename.endswith(".npy"):
            continue  # not an array; a .dcal writer writes none, a reader has no use for them
        name = i.filename[:-len(".npy")]
        if name in entries:
            raise ModelFileError(f"{path}: corrupt model file, entry {_show(i.filename)} appears twice")
        entries[name] = i
    if "meta.json" not in entries:
        raise ModelFileError(f"{path}: not a diffeocal model file (no meta.json entry)")
    return entries


def _read_npy(path: Path, zf: zipfile.ZipFile, info: zipfile.ZipInfo, name: str) -> np.ndarray:
    """One ``.npy`` entry as an array, read only once its header checks out: format version 1 or 2, a real
    numeric dtype (float, integer or bool: strings, objects, complex numbers, records are refused, so no
    pickle is ever involved), a shape whose data fill the entry exactly."""
    with zf.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ModelFileError(f"{path}: corrupt model file, array {name!r}: .npy format version {version}")
        if dtype.kind not in "fiub":
            raise ModelFileError(f"{path}: corrupt model file, array {name!r} holds {one_line(dtype, 40)} values, "
                                 f"not real numbers")
        count = math.prod(shape)  # Python integers: no overflow, whatever the header claims
        nbytes = count * dtype.itemsize
        held = info.file_size - f.tell()
        if nbytes != held:
            raise ModelFileError(f"{path}: corrupt model file, array {name!r}: its header says shape "
                                 f"{_show(shape)} of {dtype} ({size_text(nbytes)}), but the entry holds {size_text(held)}")
        data = f.read(nbytes)
    if len(data) != nbytes:
        raise ModelFileError(f"{path}: corrupt model file, array {name!r} is truncated")
    a = np.frombuffer(data, dtype=dtype, count=count)
    return a.reshape(shape[::-1]).T if fortran else a.reshape(shape)


def _read_array(path: Path, zf: zipfile.ZipFile, info: zipfile.ZipInfo, name: str) -> np.ndarray:
    """A listed array as a float64 array of its own (writable, native byte order)."""
    return np.array(_read_npy(path, zf, info, name), dtype=np.float64)


def _read_meta(path: Path, zf: zipfile.ZipFile, entries: dict[str, zipfile.ZipInfo]) -> dict:
    """``meta.json``: bytes (a uint8 array of at most :data:`MAX_META_BYTES`) holding a UTF-8 JSON object."""
    info = entries["meta.json"]
    if info.file_size > MAX_META_BYTES:
        raise ModelFileError(f"{path}: corrupt model file, meta.json would inflate to {size_text(info.file_size)} (at "
                             f"most {size_text(MAX_META_BYTES)})")
    blob = _read_npy(path, zf, info, "meta.json")
    if blob.dtype != np.uint8 or blob.ndim != 1:
        raise ModelFileError(f"{path}: not a diffeocal model file (meta.json is not a byte string)")
    try:
        meta = json.loads(blob.tobytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise ModelFileError(f"{path}: corrupt model file, meta.json is not UTF-8 text") from None
    except (ValueError, RecursionError) as e:  # RecursionError: JSON nested thousands deep
        raise ModelFileError(f"{path}: corrupt model file, meta.json is not valid JSON ({one_line(e)})") from None
    if not isinstance(meta, dict):
        raise ModelFileError(f"{path}: not a diffeocal model file (meta.json holds a {type(meta).__name__}, not a "
                             f"JSON object)")
    return meta


# The fields of meta.json that reading relies on, and their JSON types (report is optional).
_META_TYPES = {"method": str, "robot": dict, "config": dict, "report": dict, "arrays": list}


def _check_meta(path: Path, meta: dict, entries: dict[str, zipfile.ZipInfo]) -> None:
    """``format`` is this format; ``format_version`` an integer, this version (a file of another version
    gets a message saying which diffeocal wrote it); ``method`` a string, ``robot``, ``config`` and
    ``report`` (optional) objects; ``arrays`` a list of distinct names, each an entry of the archive."""
    if meta.get("format") != FORMAT:
        raise ModelFileError(f"{path}: not a diffeocal model file (format {_show(meta.get('format'))})")
    version = meta.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ModelFileError(f"{path}: corrupt model file, format_version {_show(version)} is not an integer")
    if version != FORMAT_VERSION:
        wrote = meta.get("diffeocal_version", "unknown")
        wrote = wrote if isinstance(wrote, str) and wrote.isprintable() and len(wrote) <= 40 else _show(wrote)
        raise ModelFileError(
            f"{path}: model file format version {_show(version)} is not supported by diffeocal {__version__} "
            f"(it reads version {FORMAT_VERSION}); refit the model or use the diffeocal that wrote it ({wrote})")
    for key, kind in _META_TYPES.items():
        if key == "report" and key not in meta:
            continue
        if not isinstance(meta.get(key), kind):
            raise ModelFileError(f"{path}: corrupt model file, meta.json field {key!r} must be a JSON "
                                 f"{'string' if kind is str else 'object' if kind is dict else 'list'}, got "
                                 f"{_show(meta.get(key))}")
    names = meta["arrays"]
    bad = [n for n in names if not isinstance(n, str)]
    if bad:
        raise ModelFileError(f"{path}: corrupt model file, meta.json 'arrays' holds {_show(bad[0])}, not a name")
    if len(set(names)) != len(names):
        raise ModelFileError(f"{path}: corrupt model file, meta.json 'arrays' names an array twice")
    missing = [n for n in names if n not in entries]
    if missing:
        raise ModelFileError(f"{path}: corrupt model file, arrays missing: {one_line(', '.join(missing))}")
