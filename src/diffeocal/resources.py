"""What a fit will need before it starts: the memory of its dense kernel matrices, against what the machine has.

Every kernel method here (the diffeomorphic fits, their linearization and the GP residual) builds dense
matrices over all measurement coordinates: the Gram ``G`` of ``N m x N m`` float64 entries (``m`` = 2 or 3
coordinates, 6 for full poses), its Cholesky factor and, in the Newton-Krylov solve of the flows, Krylov
bases and Jacobian-vector products of the same order. Without a check, a large file goes straight to XLA,
which aborts the whole process with a C++ stack trace when an allocation fails. The copy counts below come
from the peak resident memory of ``diffeocal calibrate`` (``benchmarks/memory.py``: a fresh process per size).
The linearized model on control points (:mod:`diffeocal.core.sparse`) forms no N x N matrix:
:func:`control_point_estimate` gives its memory and time.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from diffeocal.methods import REGISTRY

# Peak resident bytes ~ BASE + COPIES[stage] * 8 * S^2, where S = N m for the diffeomorphic stages (one Gram over
# all coordinates) and S = N for the GP residual (scikit-learn fits one N x N GP per coordinate, with a gradient
# matrix per hyperparameter). Measured on a 2-core x86-64 VM, planar arm, N = 1000 and 2000: 5.8 copies
# (diffeo-linear), 3.5 to 6 (diffeo), 17 (gp); rounded up.
BASE_BYTES = 600 * 2**20  # JAX, XLA and SciPy loaded, compiled code
GRAM_COPIES = {"diffeo-linear": 6.0, "diffeo": 6.0, "gp": 18.0}
USABLE_FRACTION = 0.8  # of the memory available now: leave room for the rest of the machine


class ResourceError(ValueError):
    """A problem too large for this machine; the message says what it needs and what would fit."""


def kernel_stage(method: str) -> str | None:
    """The kernel stage a method builds (its memory class: ``diffeocal.methods``), or None for methods without
    kernel matrices."""
    found = REGISTRY.get(method)
    return found.kernel if found else None


def fit_memory_bytes(method: str, n: int, coords: int) -> int:
    """Estimated peak resident bytes of fitting ``method`` to ``n`` measurements of ``coords`` coordinates."""
    stage = kernel_stage(method)
    if stage is None:
        return BASE_BYTES
    return int(BASE_BYTES + GRAM_COPIES[stage] * 8.0 * float(n * _per_row(stage, coords)) ** 2)


def _per_row(stage: str, coords: int) -> int:
    return 1 if stage == "gp" else coords


def available_memory_bytes() -> int | None:
    """Memory available to a new allocation now (Linux ``MemAvailable``; else free physical pages), or None;
    in a Dask worker, at most its memory limit (:func:`worker_memory_limit`)."""
    limit = worker_memory_limit()
    avail = _machine_available()
    if limit is None or avail is None:
        return avail if limit is None else limit
    return min(avail, limit)


def worker_memory_limit() -> int | None:
    """The memory limit of the Dask worker this runs in (``fleet``, ``compare --workers``: a local cluster
    gives each of its ``N`` workers about ``1 / N`` of the machine), or None outside one. The ``N`` fits start
    together, each seeing the machine's memory free, so each checks against its own share: ``N`` fits that
    each fit the machine did not fit it together. (Only where ``distributed`` is loaded already: a worker has
    it; importing it costs every other run half a second.)"""
    dist = sys.modules.get("distributed")
    if dist is None:
        return None
    try:
        worker = dist.get_worker()
    except (ValueError, AttributeError):
        return None
    limit = getattr(getattr(worker, "memory_manager", None), "memory_limit", None)
    return int(limit) if limit else None


def _machine_available() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def max_measurements(method: str, coords: int, budget: float) -> int:
    """The largest ``N`` whose estimated fit stays within ``budget`` bytes."""
    stage = kernel_stage(method)
    if stage is None:
        return 2**62
    room = max(budget - BASE_BYTES, 0.0)
    return int((room / (GRAM_COPIES[stage] * 8.0)) ** 0.5 / _per_row(stage, coords))


def check_fit_memory(method: str, n: int, coords: int, available: int | None = None) -> int:
    """Raise :class:`ResourceError` when fitting ``method`` to ``n`` measurements would need more than
    :data:`USABLE_FRACTION` of the available memory; return the estimate (bytes) otherwise."""
    need = fit_memory_bytes(method, n, coords)
    avail = available_memory_bytes() if available is None else available
    if avail is None or kernel_stage(method) is None:
        return need
    budget = USABLE_FRACTION * avail
    if need > budget:
        fits = max_measurements(method, coords, budget)
        raise ResourceError(
            f"{n} measurements of {coords} coordinates need about {_gb(need)} for the dense kernel matrices of "
            f"method {method}, but {_gb(avail)} of memory is available: about {fits} measurements would fit. Use "
            f"a subset of the measurements, a method without kernel matrices (parametric), or the linearized "
            f"model on control points (--method diffeo-linear, which uses them above 2000 measurements; "
            f"--control-points M sets their number: memory grows as M^2, not N^2)")
    return need


def _gb(b: float) -> str:
    return f"{b / 1e9:.1f} GB" if b >= 1e8 else f"{b / 1e6:.0f} MB"


# --- the control-point fit (diffeocal.core.sparse) ---------------------------------------------------------
# Peak resident bytes ~ BASE + 8 * (NORMAL_COPIES (M m)^2 + FOLDS_COPIES K (M m)^2 + CHUNK_COPIES B m M m)
# + the data (N rows of joints, points and residuals, a few copies). The k-fold selection holds K normal
# matrices and their factors, the final fit one; each chunk's kernel block and its weighted copy, twice more in
# the backward pass. Time ~ the accumulation's flops: the final fit's N m (M m)^2 (BLAS's symmetric rank-k
# update, core.sparse.normal_equations) at FIT_FLOP_RATE, and the selection's 2 N m (M m)^2 per evaluation
# (XLA's scan, ``evaluations`` of it on at most ``selection_points`` measurements, each with its gradient:
# about 3x) at FLOP_RATE, plus the k-means. The constants are rounded up from benchmarks/scale.py
# (docs/results/scale.md).
NORMAL_COPIES = 4.0
# What the control-point fit's process holds beyond BASE_BYTES whatever M: scikit-learn, the dense leave-one-out
# start on 250 measurements, the compiled scan and its gradient. benchmarks/scale.py measured 300 to 410 MB above
# the (M m)^2 terms (N = 1e3 to 1e4, M = 184 to 320); rounded up.
CONTROL_POINT_EXTRA_BYTES = 450 * 2**20
CHUNK_COPIES = 6.0
FLOP_RATE = 4e9  # effective float64 flop/s of the selection's accumulation (XLA) on the shared 2-core VM
# The final fit's syrk updates and kernel blocks: 26e9 flop/s measured on the quiet 2-core VM (0.26 s per chunk of
# 256 measurements, M = 1000, m = 3); the shared VM under load gets about half of it.
FIT_FLOP_RATE = 1e10
# The leave-one-out start of the selection (250 measurements, dense, two starts; and a second selection where a
# width ends on its floor): measured 50 to 80 s on the shared 2-core VM (benchmarks/scale.py), independent of N.
LOO_START_SECONDS = 60.0
SELECTION_EVALUATIONS = 18  # L-BFGS-B's 15 iterations (core.sparse.select_kfold) and line-search steps
# The predictive uncertainty after the fit (calibrators.linear._fit_sparse_uncertainty): the Nystrom factor and
# G_cc it comes from, the model file's packed factor and its index arrays: (M m)^2 doubles each, about; and two
# triangular solves of m (M m)^2 flops per measurement of its leave-one-out subset.
UNCERTAINTY_COPIES = 3.0
UNCERTAINTY_POINTS = 1000  # core.sparse.MAX_UNCERTAINTY_POINTS (not imported here: JAX)


def control_point_estimate(n: int, coords: int, count: int, *, folds: int = 5, chunk: int = 256,
                           selection_points: int | None = 1000, select: bool = True,
                           selection_count: int | None = None) -> tuple[int, float]:
    """Estimated ``(peak resident bytes, seconds)`` of a control-point fit of ``n`` measurements of ``coords``
    coordinates with ``count`` control points (``select``: with the k-fold selection on at most
    ``selection_points`` measurements and ``selection_count`` control points, default ``count``)."""
    mm = float(count * coords)
    ms = mm if selection_count is None else float(min(selection_count, count) * coords)
    mem = BASE_BYTES + CONTROL_POINT_EXTRA_BYTES + 8.0 * (NORMAL_COPIES * (mm**2 + folds * ms**2)
                                                          + UNCERTAINTY_COPIES * mm**2
                                                          + CHUNK_COPIES * chunk * coords * mm + 10.0 * n * max(coords, 6))
    # The normal equations, the leave-one-out check of every measurement (one triangular solve each, measured
    # 1.6x a chunk's share of the normal equations: 0.127 against 0.08 s, M m = 3000) and the uncertainty's
    # subset (two each), all m (M m)^2 flops per measurement.
    seconds = (2.6 * n + 3.2 * min(n, UNCERTAINTY_POINTS)) * coords * mm**2 / FIT_FLOP_RATE
    if select:
        ns = n if selection_points is None else min(n, selection_points)
        seconds += SELECTION_EVALUATIONS * 3.0 * 2.0 * ns * coords * ms**2 / FLOP_RATE + LOO_START_SECONDS
    return int(mem), seconds


def check_control_point_memory(n: int, coords: int, count: int, available: int | None = None, **kw
                               ) -> tuple[int, float]:
    """:func:`control_point_estimate`, raising :class:`ResourceError` when it exceeds :data:`USABLE_FRACTION` of
    the available memory (the message says how many control points would fit)."""
    need, seconds = control_point_estimate(n, coords, count, **kw)
    avail = available_memory_bytes() if available is None else available
    if avail is not None and need > USABLE_FRACTION * avail:
        fits = count
        while fits > 1 and control_point_estimate(n, coords, fits, **kw)[0] > USABLE_FRACTION * avail:
            fits = fits * 3 // 4
        raise ResourceError(f"{n} measurements with {count} control points need about {_gb(need)}, but {_gb(avail)} "
                            f"of memory is available: about {fits} control points would fit (--control-points)")
    return need, seconds


# --- the parametric stage (calibrators.parametric) ---------------------------------------------------------------
# Peak resident bytes ~ BASE + PARAMETRIC_COPIES * 8 N m p: most of it is XLA's while it forms the identification
# Jacobian (N m rows, p parameters; reverse mode keeps every posture's intermediate transforms), then the Jacobian
# itself, MINPACK's copy in the identified basis and the thin SVD's U of the leave-one-out flags. Time ~
# PARAMETRIC_SECONDS_PER_ENTRY per Jacobian entry (about 25 Levenberg-Marquardt steps, a Jacobian and a QR each, and
# 35 residuals) plus compiling. benchmarks/studies/parametric_scale.py on the 6-axis arm (p = 33), quiet 2-core VM:
# 20 s and 0.64 GB at N = 1e4, 104 s and 2.0 GB at 1e5 (18.8 copies); rounded up. Rerun with the settling refit
# (2026-12-25, another 2-core VM): 12 s and 0.59 GB at 1e4, 44 s and 1.95 GB at 1e5, inside the estimate.
PARAMETRIC_COPIES = 19.0
PARAMETRIC_SECONDS_PER_ENTRY = 1e-5
PARAMETRIC_START_SECONDS = 12.0


def parametric_estimate(n: int, coords: int, n_params: int) -> tuple[int, float]:
    """Estimated ``(peak resident bytes, seconds)`` of the parametric stage on ``n`` measurements of ``coords``
    coordinates identifying ``n_params`` parameters."""
    entries = float(n) * coords * n_params
    need = BASE_BYTES + PARAMETRIC_COPIES * 8.0 * entries
    return int(need), PARAMETRIC_START_SECONDS + PARAMETRIC_SECONDS_PER_ENTRY * entries


def describe_estimate(need: int, seconds: float) -> str:
    """``"about 1.2 GB and 40 s"``."""
    return f"about {_gb(need)} and {seconds:.0f} s" if seconds >= 1 else f"about {_gb(need)} and under 1 s"


# --- compiled programs in long-running processes ----------------------------------------------------

MAP_HEADROOM = 0.5  # of the kernel's limit on memory mappings: drop JAX's compiled programs past it
MAPS_LIMIT = Path("/proc/sys/vm/max_map_count")
SELF_MAPS = Path("/proc/self/maps")


def mapping_use() -> tuple[int, int] | None:
    """``(mappings this process holds, the kernel's limit)`` on Linux (``/proc``), else None."""
    try:
        limit = int(MAPS_LIMIT.read_text())
        with open(SELF_MAPS, "rb") as f:
            used = sum(1 for _ in f)
    except (OSError, ValueError):
        return None
    return used, limit


def relieve_mappings(headroom: float = MAP_HEADROOM) -> bool:
    """Drop JAX's compiled programs (``jax.clear_caches``) when this process holds more than ``headroom`` of the
    kernel's limit on memory mappings (Linux ``vm.max_map_count``, 65530 by default); returns whether it did.

    Each XLA CPU executable keeps its own mappings: one fit of ``parametric+diffeo`` on a 9-joint arm adds about
    5,500, so a process that fits a dozen models of new shapes (``compare``, a ``fleet`` worker, a benchmark) runs
    out, LLVM "cannot allocate memory" and the process dies with a segmentation fault. Called between fits, where
    dropping the programs costs only their recompilation."""
    use = mapping_use()
    if use is None or use[0] < headroom * use[1]:
        return False
    import gc

    import jax

    jax.clear_caches()
    gc.collect()
    return True
