"""The ``diffeocal`` command line: each command parses its options, calls the library, and renders what it
returns. ``common`` holds the application and what the commands share; ``fitting`` (demo, calibrate, compare,
check, plan), ``applying`` (predict, evaluate, ik, compensate, export) and ``monitoring`` (drift, validate, fleet)
register the commands, in that order (the order of ``diffeocal --help``).

``_runtime`` loads first: it sets up Ctrl-C handling and single-threaded BLAS before NumPy loads.
"""

from diffeocal.cli._runtime import THREAD_VARS, _Interrupt, compilation_cache_dir, single_threaded_blas  # noqa: I001
from diffeocal.cli.common import app, main
from diffeocal.cli import fitting, applying, monitoring  # noqa: F401  (register the commands)

__all__ = ["THREAD_VARS", "app", "compilation_cache_dir", "main", "single_threaded_blas", "_Interrupt"]
