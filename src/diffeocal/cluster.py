"""Tasks on a Dask cluster (``dask.distributed``): the client (given, at a scheduler's address, or a local cluster
of worker processes started here), what a task sets up in its worker, and a loop that collects every task's
outcome as it finishes, a failed task included. Used by :mod:`diffeocal.fleet` (one robot per task) and
:func:`diffeocal.compare.compare_methods` (one method per task)."""

from __future__ import annotations

import contextlib
import logging
import os
from typing import Callable, Iterator, Sequence

import diffeocal._x64  # noqa: F401  (float64, here and in every worker: unpickling a task imports this module)
from diffeocal.io.files import one_line


class ClusterError(ValueError):
    """No cluster to run on (cannot connect, cannot start one, options that contradict each other)."""


def worker_address() -> str | None:
    """The address of the worker running the calling task (None outside a worker)."""
    with contextlib.suppress(Exception):  # not in a worker (a direct call)
        from distributed import get_worker

        return get_worker().address
    return None


@contextlib.contextmanager
def single_threaded_blas():
    """One BLAS thread for the task: the workers are one per core already, and a multithreaded Cholesky
    factorization was measured 33x slower on a shared 2-core machine (the command line's setting, README). A
    local cluster's worker processes start with ``OPENBLAS_NUM_THREADS=1`` (dask's ``pre-spawn-environ``); on
    another cluster the libraries already loaded are limited here, for the task's duration."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover  (scikit-learn depends on it)
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def worker_state() -> dict:
    """What a task sees in its worker: float64 on, the BLAS thread limits, the worker's address (tests)."""
    import jax

    with single_threaded_blas():
        from threadpoolctl import threadpool_info

        blas = [i["num_threads"] for i in threadpool_info() if i.get("user_api") == "blas"]
        return {"x64": bool(jax.config.jax_enable_x64), "dtype": str(jax.numpy.ones(1).dtype), "blas_threads": blas,
                "openblas_env": os.environ.get("OPENBLAS_NUM_THREADS"), "worker": worker_address(),
                "cache_dir": jax.config.jax_compilation_cache_dir}


_CACHE_OPTIONS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                  "jax_persistent_cache_min_entry_size_bytes", "jax_compilation_cache_max_size")


def worker_env() -> dict[str, str]:
    """The environment of a local cluster's worker processes beyond dask's own (which limits BLAS to one
    thread): this process's JAX compilation cache, where one is set (the command line's, unless --no-cache),
    so that the workers compile each program once across runs instead of once per worker per run (JAX reads
    its options from ``JAX_...`` variables when it loads)."""
    import jax

    if not jax.config.jax_compilation_cache_dir:
        return {}
    return {k.upper(): str(getattr(jax.config, k)) for k in _CACHE_OPTIONS}


@contextlib.contextmanager
def client(scheduler, n_workers: int | None, threads_per_worker: int, n_tasks: int,
           error: type[Exception] = ClusterError):
    """``(client, description, workers)``: a given ``distributed.Client`` as it is, a client of the scheduler
    at an address, or of a new local cluster of ``n_workers`` processes (default one per core, at most
    ``n_tasks``; closed at the end). Raises ``error`` where there is no cluster to run on."""
    from distributed import Client, LocalCluster

    if isinstance(scheduler, Client):
        yield scheduler, str(scheduler.scheduler.address), len(scheduler.scheduler_info()["workers"])
        return
    if scheduler is not None:
        if n_workers is not None:
            raise error("--workers sets the size of the local cluster; the cluster at --scheduler has its own")
        try:
            c = Client(scheduler, timeout=30)
        except (OSError, TimeoutError, ValueError) as e:
            raise error(f"--scheduler {scheduler}: cannot connect ({one_line(e)})") from None
        with c:
            yield c, scheduler, len(c.scheduler_info()["workers"])
        return
    if n_workers is not None and n_workers < 1:
        raise error(f"--workers must be at least 1, got {n_workers}")
    n = n_workers or max(1, min(os.cpu_count() or 1, n_tasks))
    # processes: JAX holds the GIL in parts of tracing and compilation, so threads would serialize the fits.
    # (dashboard_address=None does not turn the scheduler's dashboard off where bokeh is installed: a second run on
    # the machine gets a free port and a warning.)
    try:
        cluster = LocalCluster(n_workers=n, threads_per_worker=threads_per_worker, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR, env=worker_env())
    except Exception as e:  # e.g. a worker process that cannot start (spawn re-runs a __main__ it cannot find)
        raise error(f"could not start a local Dask cluster of {n} workers ({type(e).__name__}: "
                    f"{one_line(e)})") from None
    with cluster, Client(cluster) as c:
        yield c, f"local cluster ({n} worker processes, {threads_per_worker} thread(s) each)", n


def outcomes(c, fn: Callable, calls: Sequence[tuple[tuple, dict]]) -> Iterator[tuple[int, object, Exception | None]]:
    """``fn(*args, **kwargs)`` for each of ``calls`` on the cluster of client ``c``, yielded as each finishes:
    ``(index, result, None)``, or ``(index, None, exception)`` for a task that raised or never returned (its
    worker died: ``KilledWorker``; its arguments could not be unpickled). Never ``pure``: a rerun of the same
    call computes again instead of returning the scheduler's remembered result."""
    from distributed import as_completed

    futures = {c.submit(fn, *args, pure=False, **kwargs): i for i, (args, kwargs) in enumerate(calls)}
    for fut in as_completed(futures):
        try:
            result = fut.result()
        except Exception as e:
            yield futures[fut], None, e
            continue
        yield futures[fut], result, None
