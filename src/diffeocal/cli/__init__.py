"""The ``diffeocal`` command line: demo, calibrate, compare, check, predict, evaluate, ik.

``_runtime`` loads first: it sets up Ctrl-C handling and single-threaded BLAS before NumPy loads.
"""

from diffeocal.cli._runtime import THREAD_VARS, _Interrupt, compilation_cache_dir, single_threaded_blas  # noqa: I001
from diffeocal.cli.commands import app, main

__all__ = ["THREAD_VARS", "app", "compilation_cache_dir", "main", "single_threaded_blas", "_Interrupt"]
