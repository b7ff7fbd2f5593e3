"""Numerical core: pure JAX functions, no I/O. Each states the equation of method.md it implements."""
