"""Numerical core: pure JAX functions, no I/O. Each states the equation of docs/method.md it implements."""

import diffeocal._x64  # noqa: F401  (float64 before any array is made)
