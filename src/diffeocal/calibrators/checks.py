"""Checks of estimators' options: each names the option and says what it must be.

Constructors call them, so a bad option fails at once (not after a long first stage) and a model file whose
``config`` holds a wrong value or type fails to load with the field's name, not a NumPy or JAX message."""

from __future__ import annotations

import math
import numbers


def number(name: str, value, *, low: float | None = 0.0, inclusive: bool = False, high: float | None = None,
           integer: bool = False, none: bool = False):
    """``value`` as a finite ``float`` (``int`` with ``integer``) above ``low`` (at or above, ``inclusive``) and at
    most ``high``; ``None`` passes where ``none``. Booleans, strings and arrays other than 0-d ones are refused
    (NumPy and JAX scalars are numbers)."""
    if value is None and none:
        return None
    what = "a whole number" if integer else "a number"
    if low is not None:
        what += f" {'>=' if inclusive else '>'} {low:g}"
    if high is not None:
        what += f" and <= {high:g}"
    what += " (or None)" if none else ""
    v = getattr(value, "item", lambda: value)() if getattr(value, "ndim", 0) == 0 else value
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise ValueError(f"{name} must be {what}, got {value!r}")
    v = float(v)
    if (not math.isfinite(v) or (integer and v != int(v)) or (low is not None and (v < low or (v == low and not inclusive)))
            or (high is not None and v > high)):
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return int(v) if integer else v


def vector(name: str, value) -> list[float]:
    """``value`` (a number or a nested sequence of them) as a flat list of finite floats."""
    import numpy as np

    try:
        flat = np.asarray(value, dtype=float).ravel()
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numbers, got {value!r:.80}") from None
    if not np.all(np.isfinite(flat)):
        raise ValueError(f"{name} must be finite numbers, got {value!r:.80}")
    return [float(v) for v in flat]


def flag(name: str, value) -> bool:
    """``value`` as a ``bool`` (``True``/``False``, NumPy's too: a 0/1 or a string is refused)."""
    import numpy as np

    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def choice(name: str, value, allowed) -> str:
    """``value`` if it is one of the strings ``allowed``."""
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
    return value


def stage_config(config: dict, key: str) -> dict:
    """``config[key]`` where it is the options of one stage (a JSON object in a model file)."""
    v = config.get(key)
    if not isinstance(v, dict):
        raise ValueError(f"config field {key!r} must be an object of the stage's options, got {v!r:.60}")
    return v
