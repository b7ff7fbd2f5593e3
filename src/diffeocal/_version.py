"""The package version, in a module of its own: the model files record it, and :mod:`diffeocal.io` must not
import the package's ``__init__`` (docs/architecture.md)."""

__version__ = "0.1.0"
