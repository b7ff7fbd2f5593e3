"""What the command line guarantees (docs/errors.md): outputs checked before any work, never over an input,
written atomically; options a method does not use refused; Ctrl-C and internal errors as one line; memory
estimated before kernel matrices are built."""

from pathlib import Path

import numpy as np
import pytest

from cli_matrix import invoke, planar_case


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    c = planar_case(tmp_path_factory.mktemp("guarantees"))
    d = c["dir"]
    r = invoke("calibrate", "--robot", "planar-rr", "--data", d / "train.csv", "--out", d / "m.dcal",
               "--method", "parametric")
    assert r.exit_code == 0, r.output
    return c


def _one_line_error(r, code=2):
    assert r.exit_code == code, r.output
    assert "Traceback" not in r.output
    return r.output


@pytest.mark.parametrize("command", ["calibrate", "predict", "evaluate", "ik", "check"])
def test_output_equal_to_an_input_is_refused_and_the_input_kept(case, command, tmp_path):
    d = case["dir"]
    src = d / ("test.csv" if command != "calibrate" and command != "check" else "train.csv")
    copy = tmp_path / "in.csv"
    copy.write_bytes(src.read_bytes())
    before = copy.read_bytes()
    args = {"calibrate": ["calibrate", "--robot", "planar-rr", "--data", copy, "--out", copy],
            "predict": ["predict", "--model", d / "m.dcal", "--joints", copy, "--out", copy],
            "evaluate": ["evaluate", "--model", d / "m.dcal", "--data", copy, "--json", copy],
            "ik": ["ik", "--model", d / "m.dcal", "--targets", copy, "--out", copy],
            "check": ["check", "--robot", "planar-rr", "--data", copy, "--json", copy]}[command]
    out = _one_line_error(invoke(*args))
    assert "same file" in out or "input" in out
    assert copy.read_bytes() == before


def test_model_as_output_of_predict_is_refused(case, tmp_path):
    d = case["dir"]
    before = (d / "m.dcal").read_bytes()
    out = _one_line_error(invoke("predict", "--model", d / "m.dcal", "--joints", d / "test.csv", "--out", d / "m.dcal"))
    assert "m.dcal" in out and (d / "m.dcal").read_bytes() == before


@pytest.mark.parametrize("bad", ["folder", "missing_parent"])
def test_unwritable_out_fails_before_the_fit(case, tmp_path, bad, monkeypatch):
    import diffeocal.calibrators.parametric as parametric

    def no_fit(*a, **k):  # the check must come first: a fit here would be the minutes the issue complains of
        raise AssertionError("fit started before --out was checked")

    monkeypatch.setattr(parametric.ParametricCalibrator, "fit", no_fit)
    out = tmp_path if bad == "folder" else tmp_path / "absent" / "m.dcal"
    msg = _one_line_error(invoke("calibrate", "--robot", "planar-rr", "--data", case["dir"] / "train.csv", "--out", out,
                                 "--method", "parametric"))
    assert "--out" in msg


def test_compare_out_onto_a_file_is_an_error(case, tmp_path):
    f = tmp_path / "cmp"
    f.write_text("mine")
    msg = _one_line_error(invoke("compare", "--robot", "planar-rr", "--data", case["dir"] / "train.csv", "--test",
                                 case["dir"] / "test.csv", "--out", f, "--methods", "nominal"))
    assert "is a file, not a folder" in msg and f.read_text() == "mine"


def test_json_outputs_checked_before_work(case, tmp_path):
    d = case["dir"]
    for args in (["evaluate", "--model", d / "m.dcal", "--data", d / "test.csv"],
                 ["check", "--robot", "planar-rr", "--data", d / "train.csv"]):
        msg = _one_line_error(invoke(*args, "--json", tmp_path / "no" / "e.json"))
        assert "--json" in msg


def test_failed_fit_leaves_the_existing_model_as_it_was(case, tmp_path, monkeypatch):
    import diffeocal.calibrators.parametric as parametric

    model = tmp_path / "m.dcal"
    model.write_bytes((case["dir"] / "m.dcal").read_bytes())
    before = model.read_bytes()

    def broken(*a, **k):
        raise FloatingPointError("the solver diverged")

    monkeypatch.setattr(parametric.ParametricCalibrator, "fit", broken)
    msg = _one_line_error(invoke("calibrate", "--robot", "planar-rr", "--data", case["dir"] / "train.csv", "--out",
                                 model, "--method", "parametric"))
    assert "diverged" in msg and model.read_bytes() == before


def test_ctrl_c_is_one_line_exit_130_and_writes_nothing(case, tmp_path, monkeypatch):
    import diffeocal.calibrators.parametric as parametric

    model = tmp_path / "m.dcal"
    model.write_bytes(b"old model")

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(parametric.ParametricCalibrator, "fit", interrupted)
    r = invoke("calibrate", "--robot", "planar-rr", "--data", case["dir"] / "train.csv", "--out", model,
               "--method", "parametric")
    assert _one_line_error(r, 130).count("\n") <= 2 and "interrupted" in r.output
    assert model.read_bytes() == b"old model"


def test_a_swallowed_ctrl_c_still_stops_before_writing(case, tmp_path, monkeypatch):
    """JAX once swallowed the KeyboardInterrupt in a callback and the run went on to overwrite the model: the
    flag the handler sets stops it before any write."""
    import diffeocal.calibrators.parametric as parametric
    from diffeocal import cli

    model = tmp_path / "m.dcal"
    model.write_bytes(b"old model")
    fit = parametric.ParametricCalibrator.fit

    def swallowed(self, *a, **k):
        try:
            cli._Interrupt.handler(2, None)
        except KeyboardInterrupt:
            pass  # what the callback did
        return fit(self, *a, **k)

    monkeypatch.setattr(parametric.ParametricCalibrator, "fit", swallowed)
    r = invoke("calibrate", "--robot", "planar-rr", "--data", case["dir"] / "train.csv", "--out", model,
               "--method", "parametric")
    _one_line_error(r, 130)
    assert model.read_bytes() == b"old model"


def test_internal_error_is_one_line(case, tmp_path, monkeypatch):
    import diffeocal.calibrators.parametric as parametric

    def bug(*a, **k):
        raise AttributeError("'FitReport' object has no attribute 'get'")

    monkeypatch.setattr(parametric.ParametricCalibrator, "fit", bug)
    monkeypatch.delenv("DIFFEOCAL_DEBUG", raising=False)
    msg = _one_line_error(invoke("calibrate", "--robot", "planar-rr", "--data", case["dir"] / "train.csv", "--out",
                                 tmp_path / "m.dcal", "--method", "parametric"))
    assert "internal error (AttributeError" in msg and "DIFFEOCAL_DEBUG" in msg
    assert not (tmp_path / "m.dcal").exists()


@pytest.mark.parametrize("method,option,match", [
    ("parametric", ["--sigma", "1e-3"], "--sigma is not used by method parametric"),
    ("gp", ["--joint-width", "1.0"], "--joint-width is not used by method gp"),
    ("diffeo-linear", ["--steps", "7"], "--steps is not used by method diffeo-linear"),
    ("parametric+diffeo-linear", ["--flow", "geodesic"], "--flow is not used"),
    ("parametric", ["--auto"], "--auto is not used by method parametric"),
    ("gp", ["--params", "lengths"], "has none"),
    ("diffeo", ["--auto", "--sigma", "1e-3"], "cannot keep the given --sigma"),
])
def test_options_the_method_does_not_use_are_refused(case, tmp_path, method, option, match):
    msg = _one_line_error(invoke("calibrate", "--robot", "planar-rr", "--data", case["dir"] / "train.csv", "--out",
                                 tmp_path / "m.dcal", "--method", method, *option))
    assert match in msg
    assert not (tmp_path / "m.dcal").exists()


def test_explicit_values_without_auto_are_used(case, tmp_path):
    r = invoke("calibrate", "--robot", "planar-rr", "--data", case["dir"] / "train.csv", "--out", tmp_path / "m.dcal",
               "--method", "diffeo-linear", "--sigma", "2e-3")
    assert r.exit_code == 0, r.output
    from diffeocal.io.modelfile import read_model

    meta, _ = read_model(tmp_path / "m.dcal")
    assert meta["config"]["sigma"] == pytest.approx(2e-3) and meta["config"]["auto"] is False


def test_memory_estimate_refuses_what_cannot_fit(case, tmp_path, monkeypatch):
    import diffeocal.resources as resources

    monkeypatch.setattr(resources, "available_memory_bytes", lambda: 700 * 2**20)
    msg = _one_line_error(invoke("calibrate", "--robot", "planar-rr", "--data", case["dir"] / "train.csv", "--out",
                                 tmp_path / "m.dcal", "--method", "diffeo"))
    assert "20 measurements of 2 coordinates need about" in msg and "would fit" in msg
    # a method without kernel matrices goes ahead on the same machine
    r = invoke("calibrate", "--robot", "planar-rr", "--data", case["dir"] / "train.csv", "--out", tmp_path / "p.dcal",
               "--method", "parametric")
    assert r.exit_code == 0, r.output


def test_a_dask_workers_fits_check_its_memory_limit(monkeypatch):
    """N fits in N workers start together, each seeing the machine's memory free: each checks its worker's share."""
    import types

    import diffeocal.resources as resources

    machine = resources.available_memory_bytes()
    worker = types.SimpleNamespace(memory_manager=types.SimpleNamespace(memory_limit=2**30))
    fake = types.SimpleNamespace(get_worker=lambda: worker)
    monkeypatch.setitem(__import__("sys").modules, "distributed", fake)
    assert resources.available_memory_bytes() == min(machine, 2**30)
    n = resources.max_measurements("diffeo", 3, resources.USABLE_FRACTION * 2**30)
    with pytest.raises(resources.ResourceError, match=r"but 1.1 GB of memory is available"):
        resources.check_fit_memory("diffeo", 2 * n, 3)

    def outside():
        raise ValueError("No worker found")

    monkeypatch.setitem(__import__("sys").modules, "distributed", types.SimpleNamespace(get_worker=outside))
    assert resources.worker_memory_limit() is None


def test_memory_estimate_of_a_large_file():
    from diffeocal.resources import ResourceError, check_fit_memory, fit_memory_bytes, max_measurements

    with pytest.raises(ResourceError, match="150000 measurements"):
        check_fit_memory("diffeo", 150_000, 2, available=24 * 2**30)
    n = max_measurements("diffeo", 3, 0.8 * 24 * 2**30)
    assert fit_memory_bytes("diffeo", n, 3) <= 0.8 * 24 * 2**30 < fit_memory_bytes("diffeo", int(1.05 * n), 3)
    assert check_fit_memory("parametric", 10**7, 3, available=2**30) == fit_memory_bytes("parametric", 10**7, 3)
    from diffeocal.compare import ALL_METHODS
    from diffeocal.resources import kernel_stage

    for m in ALL_METHODS:  # every method with a kernel stage is checked (rigid+diffeo once slipped through)
        assert (kernel_stage(m) is not None) == ("diffeo" in m or "gp" in m or m == "auto"), m


def test_three_exact_rows_flag_nothing(tmp_path):
    from diffeocal.core.robust import flag

    assert flag(np.array([1e-3, 1e-9, 2e-9]), 2)["outliers"] == []
    e = np.concatenate([np.full(20, 1e-4), [1e-2]])  # with enough rows a gross error is flagged
    assert flag(e, 2)["outliers"] == [20]


def test_demo_out_onto_a_file_is_an_error(tmp_path):
    f = tmp_path / "demo"
    f.write_text("x")
    assert "is a file, not a folder" in _one_line_error(invoke("demo", "--out", f))


def test_library_fit_refuses_before_building_kernels(rr, monkeypatch):
    """The Python API checks too: a fit too large for the machine is a ResourceError, not an XLA abort."""
    import diffeocal.resources as resources
    from diffeocal.resources import ResourceError

    monkeypatch.setattr(resources, "available_memory_bytes", lambda: 700 * 2**20)
    q = np.random.default_rng(0).uniform(-3, 3, (400, 2))
    y = np.zeros((400, 2))  # refused on its size, before the values matter
    from diffeocal.calibrators import DiffeoCalibrator, DiffeoLinearCalibrator, GPResidualCalibrator

    for est in (DiffeoCalibrator(rr), DiffeoLinearCalibrator(rr), GPResidualCalibrator(rr)):
        with pytest.raises(ResourceError, match="400 measurements"):
            est.fit(q, y)


@pytest.mark.parametrize("after", [0.5, 4.0])
def test_real_sigint_is_exit_130_one_line_and_the_model_kept(case, tmp_path, after):
    """A real Ctrl-C (SIGINT) to the program while JAX loads and while it fits: exit status 130, one line, no
    traceback, the existing model byte for byte as it was."""
    import signal
    import subprocess
    import sys
    import time

    from diffeocal.io.data import write_measurements
    from diffeocal.robots.simulated import ElastoGeometricRR

    rng = np.random.default_rng(0)
    q = rng.uniform(-np.pi, np.pi, (600, 2))
    write_measurements(tmp_path / "big.csv", q, ElastoGeometricRR()(q) + rng.normal(0, 1e-4, (600, 2)))
    model = tmp_path / "m.dcal"
    model.write_bytes(b"old model")
    # Python's own SIGINT handling first, as in a terminal (a test runner's worker may ignore SIGINT, and a
    # child inherits that)
    start = "import signal; signal.signal(signal.SIGINT, signal.default_int_handler); from diffeocal.cli import main; main()"
    p = subprocess.Popen([sys.executable, "-c", start, "calibrate", "--robot", "planar-rr", "--data",
                          str(tmp_path / "big.csv"), "--out", str(model), "--method", "diffeo"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    time.sleep(after)
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 130, out
    assert "Traceback" not in out and "Exception ignored" not in out, out
    assert out.strip().splitlines()[-1].startswith("interrupted: stopped before writing"), out
    assert model.read_bytes() == b"old model"


def test_compilation_cache_is_kept_between_runs_and_can_be_turned_off(case, tmp_path):
    """predict in fresh processes: the first fills the per-user cache folder, the second reads it and gives the
    same numbers; --no-cache writes nothing."""
    import os
    import subprocess
    import sys

    def predict(cache_dir, *options):
        env = {k: v for k, v in os.environ.items() if k != "DIFFEOCAL_NO_CACHE"} | {"DIFFEOCAL_CACHE_DIR": str(cache_dir)}
        out = tmp_path / f"y{len(list(tmp_path.iterdir()))}.csv"
        r = subprocess.run([sys.executable, "-c", "from diffeocal.cli import main; main()", *options, "predict",
                            "--model", str(case["dir"] / "m.dcal"), "--joints", str(case["dir"] / "test.csv"),
                            "--out", str(out)], env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "Error reading persistent compilation cache" not in r.stderr, r.stderr
        return out.read_text()

    cache = tmp_path / "cache"
    first = predict(cache)
    assert any(cache.iterdir())
    assert predict(cache) == first
    off = tmp_path / "off"
    assert predict(off, "--no-cache") == first and not off.exists()


def test_compilation_cache_folder():
    from pathlib import Path

    from diffeocal.cli import compilation_cache_dir

    assert compilation_cache_dir({"DIFFEOCAL_NO_CACHE": "1", "DIFFEOCAL_CACHE_DIR": "/x"}) is None
    assert compilation_cache_dir({"DIFFEOCAL_CACHE_DIR": "/x"}) == Path("/x")
    assert compilation_cache_dir({"XDG_CACHE_HOME": "/c"}) == Path("/c/diffeocal/jax")


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="the mapping count is read from Linux's /proc")
def test_compiled_programs_are_dropped_near_the_mapping_limit(monkeypatch):
    """Each compiled XLA program holds memory mappings; a process that fits many models (compare, a fleet worker,
    a benchmark) would reach the kernel's limit and crash in LLVM. ``relieve_mappings`` drops the programs past
    the headroom, and compare calls it before every method, the default (auto) before every candidate."""
    import jax
    import jax.numpy as jnp

    import diffeocal.compare as compare
    from diffeocal import resources
    from diffeocal.robots import PlanarChain

    jax.jit(lambda x: jnp.sin(x) * 3)(jnp.ones(3)).block_until_ready()
    used, limit = resources.mapping_use()
    assert 0 < used < limit
    cleared = []  # the shared test process keeps its compiled programs: the call is recorded, not made
    monkeypatch.setattr(jax, "clear_caches", lambda: cleared.append(1))
    assert not resources.relieve_mappings(headroom=1.0) and not cleared  # far from the limit: nothing dropped
    assert resources.relieve_mappings(headroom=0.0) and cleared == [1]
    monkeypatch.setattr(resources, "SELF_MAPS", Path("/nonexistent/maps"))
    assert resources.mapping_use() is None and not resources.relieve_mappings(headroom=0.0)  # not Linux: no-op
    calls = []
    monkeypatch.setattr(compare, "relieve_mappings", lambda: calls.append(1) or False)
    rng = np.random.default_rng(0)
    q = rng.uniform(-3, 3, (12, 2))
    robot = PlanarChain([1.0, 0.5])
    y = np.asarray(jax.vmap(PlanarChain([1.01, 0.5]).fk)(jnp.asarray(q)))
    compare.compare_methods(robot, q[:8], y[:8], q[8:], y[8:], methods=("nominal", "parametric"))
    assert len(calls) == 2
    import diffeocal.calibrators.auto as auto  # the default fits its candidates one after another too

    monkeypatch.setattr(auto, "relieve_mappings", lambda: calls.append(2) or False)
    cal = auto.AutoCalibrator(robot).fit(q, y)
    assert calls[2:] == [2] * len(cal.choice_["candidates"]) and len(calls) > 3, (calls, cal.choice_)
