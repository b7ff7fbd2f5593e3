"""Value equality for the robot dataclasses, whose fields hold arrays.

A dataclass's generated ``__eq__`` compares its fields as a tuple, which for JAX or NumPy arrays of more than
one element raises "the truth value of an array ... is ambiguous": ``robot == other`` must answer."""

from __future__ import annotations

import dataclasses

import numpy as np


def same(a, b) -> bool:
    """Whether two field values are equal: arrays by shape and values, sequences and mappings item by item,
    anything else by ``==``."""
    if a is b:
        return True
    if hasattr(a, "shape") or hasattr(b, "shape"):
        try:
            return bool(np.array_equal(np.asarray(a), np.asarray(b)))
        except (TypeError, ValueError):
            return False
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return bool(a == b)


def value_equality(cls):
    """Give the dataclass ``cls`` an ``__eq__`` comparing its fields with :func:`same` (and no hash, as the
    generated one would fail on an array field)."""

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        return all(same(getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self))

    cls.__eq__ = __eq__
    cls.__hash__ = None
    return cls
