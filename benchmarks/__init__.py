"""The benchmarks of diffeocal: one module per benchmark, each writing ``docs/results/<name>.json`` and
``<name>.md`` (``benchmarks._common.write_result``); ``python -m benchmarks run`` regenerates them all.
One-off investigations live in ``benchmarks/studies/``. See docs/benchmarks.md.
"""

import os

# OpenBLAS's worker threads spin when the cores are shared (a 2-core machine running other jobs): there its
# Cholesky factorization ran 33x slower than with one thread. One thread unless the caller chose otherwise;
# it must be set before NumPy loads OpenBLAS, hence here, before any benchmark module imports NumPy.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
