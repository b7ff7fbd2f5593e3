import os
import shutil
import tempfile
from pathlib import Path

import jax
import numpy as np
import pytest

# The command line's persistent compilation cache stays out of the tests (hermetic runs); tests that check it
# set DIFFEOCAL_CACHE_DIR for a subprocess of their own.
os.environ.setdefault("DIFFEOCAL_NO_CACHE", "1")

import diffeocal  # noqa: F401  (enables float64)
from diffeocal.datasets import rr_paper
from diffeocal.robots import PlanarChain

jax.config.update("jax_enable_x64", True)


def _run_cache_dir() -> Path:
    """One folder per test run, shared by its xdist workers (xdist gives them one run id)."""
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
    return Path(tempfile.gettempdir()) / f"diffeocal-tests-jax-{run}"


# JAX's persistent compilation cache, for this run only (hermetic: a fresh folder, removed at the end). It keys
# programs by their HLO, so the many tests that build the same program through their own jax.jit, and the two
# workers, compile it once: a pose-flow test took 43 s with a cold cache and 18 s with its programs cached.
if not os.environ.get("DIFFEOCAL_TEST_NO_JAX_CACHE"):
    jax.config.update("jax_compilation_cache_dir", str(_run_cache_dir()))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_sessionfinish(session):
    if not hasattr(session.config, "workerinput"):  # the controller (or a run without xdist): after every worker
        shutil.rmtree(_run_cache_dir(), ignore_errors=True)


@pytest.fixture(scope="session")
def rr():
    return PlanarChain((1.0, 0.5))


@pytest.fixture(scope="session")
def small_bench():
    """The paper's arm on an 8x8 grid: small enough to fit in a few seconds."""
    return rr_paper(n_grid=8, n_test=300, seed=1)


@pytest.fixture(scope="session", params=["stationary", "geodesic"])
def fitted(rr, small_bench, request):
    """The default fit, with either flow: every test of a fitted model runs for both."""
    return diffeocal.DiffeoCalibrator(rr, flow=request.param).fit(small_bench.x_train, small_bench.y_train)


@pytest.fixture(scope="session", params=["stationary", "geodesic"])
def fitted_rk4(rr, small_bench, request):
    return diffeocal.DiffeoCalibrator(rr, integrator="rk4", steps=10, flow=request.param).fit(small_bench.x_train,
                                                                                              small_bench.y_train)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True)
def _keep_clear_of_the_mapping_limit():
    """A worker runs hundreds of tests in one process, and every compiled XLA program keeps memory mappings (a
    CLI-matrix file adds about 3,300): past Linux's ``vm.max_map_count`` (65530) LLVM cannot allocate and the
    worker dies with a segmentation fault (CI's fast tier lost a worker so at 86%). Between tests, drop the
    compiled programs past half the limit, as ``compare`` and ``fleet`` do between fits; the run's persistent
    compilation cache makes the recompilation cheap."""
    yield
    from diffeocal.resources import relieve_mappings

    relieve_mappings()
