"""The ``.dcal`` model file: a NumPy ``.npz`` archive of plain arrays plus one JSON metadata entry.

Layout (format version 1)::

    meta.json   UTF-8 JSON, stored as a uint8 array:
                {"format": "diffeocal-model", "format_version": 1, "diffeocal_version": "...",
                 "method": "diffeo", "robot": {robot spec}, "config": {...}, "report": {...},
                 "arrays": ["x", "P", ...], "units": {"length": "m", "angle": "rad"}}
    <name>      one float64 array per entry of "arrays" (the fitted state of the method)

It loads with ``numpy.load(allow_pickle=False)``: no code is executed, ever.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from diffeocal import __version__

FORMAT = "diffeocal-model"
FORMAT_VERSION = 1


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
    meta = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "diffeocal_version": __version__,
        "method": method, "robot": robot, "config": config, "report": report,
        "arrays": sorted(arrays), "units": {"length": "m", "angle": "rad"},
    }
    blob = np.frombuffer(json.dumps(_json_safe(meta), allow_nan=False).encode(), dtype=np.uint8)
    payload = {k: np.asarray(v, dtype=np.float64) for k, v in arrays.items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:  # a file object, so numpy does not append ".npz" to the name
        np.savez_compressed(f, **{"meta.json": blob}, **payload)


def read_model(path: str | Path) -> tuple[dict, dict[str, np.ndarray]]:
    """``(meta, arrays)`` of a model file, after checking format, version and contents."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: no such model file")
    try:
        with np.load(path, allow_pickle=False) as z:
            if "meta.json" not in z.files:
                raise ModelFileError(f"{path}: not a diffeocal model file (no meta.json entry)")
            meta = json.loads(z["meta.json"].tobytes().decode())
            if not isinstance(meta, dict) or meta.get("format") != FORMAT:
                raise ModelFileError(f"{path}: not a diffeocal model file (format {meta.get('format')!r})")
            version = meta.get("format_version")
            if version != FORMAT_VERSION:
                raise ModelFileError(
                    f"{path}: model file format version {version!r} is not supported by diffeocal {__version__} "
                    f"(it reads version {FORMAT_VERSION}); refit the model or use the diffeocal that wrote it "
                    f"({meta.get('diffeocal_version', 'unknown')})")
            names = meta.get("arrays", [])
            missing = [n for n in names if n not in z.files]
            if missing:
                raise ModelFileError(f"{path}: corrupt model file, arrays missing: {', '.join(missing)}")
            arrays = {n: np.array(z[n]) for n in names}
    except ModelFileError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, UnicodeDecodeError) as e:
        raise ModelFileError(f"{path}: corrupt or unreadable model file ({type(e).__name__}: {e})") from e
    for n, a in arrays.items():
        if not np.all(np.isfinite(a)):
            raise ModelFileError(f"{path}: corrupt model file, array {n!r} holds non-finite values")
    return meta, arrays
