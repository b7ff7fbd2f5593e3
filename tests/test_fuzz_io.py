"""Fuzzing the readers: whatever the bytes, reading a measurement file returns valid measurements (finite
float64 arrays of the right shapes) or raises DataFileError, and loading a model file returns a working model
or raises ModelFileError, each with a one-line message naming the file. Nothing else, ever.

The default tier runs a few hundred examples; ``pytest -m slow`` runs the same properties on thousands.
Runs are derandomized (reproducible) and keep no example database."""

import io
import json

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import diffeocal
from diffeocal.calibrators import DiffeoLinearCalibrator, ParametricCalibrator
from diffeocal.io.data import DataFileError, read_measurements
from diffeocal.io.modelfile import ModelFileError, read_model
from diffeocal.robots import PlanarChain

# Examples per property in the default tier; the slow tier runs SLOW_FACTOR times as many.
SLOW_FACTOR = 15
TIERS = [pytest.param(1, id="default"), pytest.param(SLOW_FACTOR, id="long", marks=pytest.mark.slow)]


def _settings(examples: int):
    return settings(max_examples=examples, deadline=None, derandomize=True, database=None,
                    suppress_health_check=list(HealthCheck))


def _run(examples, strategy, check):
    """Run ``check`` on ``examples`` draws of ``strategy``."""
    given(strategy)(_settings(examples)(check))()


def _one_in(k: int, draw) -> bool:
    """True about once in ``k`` draws (hypothesis favours the ends of integer ranges: compare with the middle)."""
    return draw(st.integers(0, k - 1)) == k // 2


def _one_line_naming(e: Exception, path) -> None:
    msg = str(e)
    assert str(path) in msg, msg
    assert len(msg.splitlines()) == 1, msg
    # which check caught it (--hypothesis-show-statistics shows how the examples spread over the checks)
    event(type(e).__name__ + ": " + " ".join(msg[len(str(path)) + 1:].split()[:4]))


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


# --- measurement files ---------------------------------------------------------------------------

# The reads the commands do (planar and spatial robots, a prismatic joint, joints-only reads, full poses,
# targets, column mappings, a URDF's joint names), each with a header it accepts: most examples get past the
# header to the rows.
CASES = [
    (("q1", "q2", "x", "y"), dict(n_joints=2, dim=2)),
    (("q1", "q2", "stamp"), dict(n_joints=2, dim=2, positions="ignore", degrees=True)),
    (("q1", "q2", "x", "y"), dict(n_joints=2, dim=2, min_rows=3, reach=5.0, check_duplicates=True)),
    (("q1", "q2", "q3", "x", "y", "z"), dict(n_joints=3, dim=3, revolute=(True, False, True), units="mm")),
    (("q1", "q2", "q3", "stamp", "y", "z"), dict(n_joints=3, dim=3, positions="optional", orientation="ignore",
                                                 columns="x=stamp")),
    (("q1", "q2", "x", "y", "z", "qw", "qx", "qy", "qz"), dict(n_joints=2, dim=3, orientation="required",
                                                               degrees=True, exclude_lines=(3,))),
    (("x", "y", "z", "qw", "qx", "qy", "qz"), dict(n_joints=0, dim=3, ignore_joint_columns=True, reach=2.0)),
    (("a", "b", "x", "y"), dict(n_joints=2, dim=2, joint_names=("a", "b"))),
    (("q1", "q2", "x", "y"), dict(n_joints=2, dim=2, columns="q=q2,q1;p=x,y")),
]
NAMES = ["q1", "q2", "q3", "q0", "q7", "x", "y", "z", "qw", "qx", "qy", "qz", "stamp", "a", "b", "", " x", "Q1",
         "q1 ", "\ufeffq1", "x\ty", "y;z"]
ODD_FIELDS = ["", " ", "nan", "-inf", "1e999", "1_0", "0,5", '"', '""', "\x00", "\xe9", "0x10", "1e-400", "abc",
              "  0.5 ", "+.5", "5.", "\u0661", "1e308", "-1e308", "720", "0.001", "1\n2"]
ODD = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-10**4, 10**4).map(str),
                st.sampled_from(ODD_FIELDS), st.text(max_size=4))


@st.composite
def csv_row(draw, header, scale, noisy):
    """Plausible numbers within ``scale`` for the columns (a unit quaternion in qw..qz); ``noisy``: maybe a
    few cells replaced by odd ones, a cell more or less."""
    v = {h: f"{draw(st.floats(-scale, scale)):.4g}" for h in header}
    quat = np.array([draw(st.floats(-1, 1)) for _ in range(4)]) + [1e-3, 0, 0, 0]
    for h, c in zip(("qw", "qx", "qy", "qz"), quat / np.linalg.norm(quat)):
        v[h] = repr(float(c))
    cells = [v[h] for h in header]
    if not noisy:
        return cells
    for _ in range(draw(st.sampled_from([0] * 3 + [1, 2]))):
        if cells:
            cells[draw(st.integers(0, len(cells) - 1))] = draw(ODD)
    extra = draw(st.sampled_from([0] * 6 + [1, -1]))
    return cells + [draw(ODD)] if extra > 0 else cells[:extra] if extra < 0 else cells


@st.composite
def csv_case(draw):
    """A read and a CSV-like file for it: the read's header shuffled (maybe a name added or changed) or names
    from a small alphabet; rows of plausible or odd fields; random delimiter, quoting and line ends; maybe a
    BOM, a blank line or Latin-1 encoding; then maybe a few bytes flipped, inserted, deleted or cut."""
    good, read = draw(st.sampled_from(CASES))
    kind = draw(st.sampled_from(["good"] * 5 + ["edited", "random"]))
    header = list(draw(st.permutations(good))) if kind != "random" else draw(st.lists(st.sampled_from(NAMES),
                                                                                      max_size=9))
    if kind == "edited" and header:
        header[draw(st.integers(0, len(header) - 1))] = draw(st.sampled_from(NAMES))
    scale = draw(st.sampled_from([3.0, 3.0, 200.0]))  # radians, or degrees
    rows = draw(st.lists(csv_row(header, scale, draw(st.booleans())), max_size=8))
    delim = draw(st.sampled_from([","] * 8 + [";", "\t", " "]))
    quote = draw(st.sampled_from(["never"] * 4 + ["always", "some"]))
    eol = draw(st.sampled_from(["\n", "\n", "\r\n", "\r"]))

    def cell(c):
        if quote == "always" or (quote == "some" and draw(st.booleans())):
            return '"' + c.replace('"', '""') + '"'
        return c

    lines = [delim.join(cell(c) for c in r) for r in [header] + rows]
    if _one_in(6, draw):
        lines.insert(draw(st.integers(0, len(lines))), "")
    text = eol.join(lines) + draw(st.sampled_from(["", eol]))
    if _one_in(6, draw):
        text = "\ufeff" + text
    data = bytearray(text.encode(draw(st.sampled_from(["utf-8"] * 8 + ["latin-1"])), errors="replace"))
    edits = draw(st.lists(st.tuples(st.sampled_from("fidt"), st.floats(0, 1), st.integers(0, 255)), min_size=1,
                          max_size=3)) if _one_in(5, draw) else []
    for op, where, byte in edits:  # flip, insert or delete a byte, or truncate
        if not data:
            break
        i = min(int(where * len(data)), len(data) - 1)
        if op == "f":
            data[i] ^= byte or 1
        elif op == "i":
            data.insert(i, byte)
        elif op == "d":
            del data[i]
        else:
            del data[i:]
    return bytes(data), read


def _check_csv(path, read: dict) -> None:
    """Valid measurements or a DataFileError naming the file."""
    kw = dict(read)
    n, dim = kw.pop("n_joints"), kw.pop("dim")
    try:
        m = read_measurements(path, n, dim, **kw)
    except DataFileError as e:
        _one_line_naming(e, path)
        return
    rows = len(m.q)
    assert rows >= kw.get("min_rows", 1)
    assert m.q.dtype == np.float64 and m.q.shape == (rows, n) and np.all(np.isfinite(m.q))
    if kw.get("positions", "required") == "required":
        assert m.y is not None
    if m.y is not None:
        assert m.y.dtype == np.float64 and m.y.shape[0] == rows and np.all(np.isfinite(m.y))
        assert m.y.shape[1] in ((dim, 7) if dim == 3 and kw.get("orientation") != "ignore" else (dim,))
        if m.y.shape[1] == 7:
            np.testing.assert_allclose(np.linalg.norm(m.y[:, 3:], axis=1), 1.0, rtol=1e-12)
    assert len(m.lines) == rows and np.all(np.diff(m.lines) > 0) and (rows == 0 or m.lines[0] >= 2)
    event("read")


@pytest.mark.parametrize("tier", TIERS)
def test_csv_arbitrary_bytes(tier, workdir):
    """Random bytes, alone or after a header line that the read accepts."""
    path = workdir / "bytes.csv"

    def check(args):
        (header, read), with_header, data = args
        path.write_bytes((",".join(header).encode() + b"\n" if with_header else b"") + data)
        _check_csv(path, read)

    _run(60 * tier, st.tuples(st.sampled_from(CASES), st.booleans(), st.binary(max_size=200)), check)


@pytest.mark.parametrize("tier", TIERS)
def test_csv_mutated_text(tier, workdir):
    path = workdir / "text.csv"

    def check(args):
        data, read = args
        path.write_bytes(data)
        _check_csv(path, read)

    _run(200 * tier, csv_case(), check)


# --- model files ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Valid model files of a planar arm, as ``{method: bytes}``: a parametric model and a linearized diffeo
    model (one has parameter arrays, the other control points and momenta)."""
    rng = np.random.default_rng(7)
    q = rng.uniform(-np.pi, np.pi, (20, 2))
    y = np.asarray(jax.vmap(PlanarChain((1.02, 0.49)).fk)(q))
    d = tmp_path_factory.mktemp("models")
    out = {}
    for cls in (ParametricCalibrator, DiffeoLinearCalibrator):
        cls(PlanarChain((1.0, 0.5))).fit(q, y).save(d / f"{cls.method}.dcal")
        out[cls.method] = (d / f"{cls.method}.dcal").read_bytes()
    return out


def _check_model(path) -> None:
    """``read_model`` gives a dict and finite float64 arrays, ``load_model(verify=True)`` a model that predicts,
    or each raises ModelFileError naming the file. (Without ``verify``, see test_values_the_readers_let_through_are_refused_on_load.)"""
    try:
        meta, arrays = read_model(path)
    except ModelFileError as e:
        _one_line_naming(e, path)
        meta = None
    if meta is not None:
        assert isinstance(meta, dict) and isinstance(meta["method"], str) and isinstance(meta["config"], dict)
        assert set(arrays) == set(meta["arrays"])
        assert all(a.dtype == np.float64 and np.all(np.isfinite(a)) for a in arrays.values())
    try:
        cal = diffeocal.load_model(path, verify=True)
    except ModelFileError as e:
        _one_line_naming(e, path)
        return
    assert meta is not None
    y = np.asarray(cal.predict(np.zeros((1, cal.robot.n_joints))))
    assert y.shape == (1, cal.output_dim)
    event("loaded")


def _entries(raw: bytes) -> dict:
    with np.load(io.BytesIO(raw), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _archive(entries: dict, compressed: bool) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **entries)
    return buf.getvalue()


JSON = st.recursive(st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=False)
                    | st.text(max_size=8),
                    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
                    max_leaves=12)


def _key_paths(obj, prefix=()):
    """Every key path into nested dicts and lists of ``obj``."""
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, list):
        items = enumerate(obj)
    else:
        return []
    out = []
    for k, v in items:
        out.append(prefix + (k,))
        out += _key_paths(v, prefix + (k,))
    return out


@st.composite
def mutated_meta(draw, raw: bytes):
    """A valid model's meta.json with one to three values (anywhere in it) replaced by random JSON, deleted,
    or the whole replaced by a random JSON value or random bytes."""
    entries = _entries(raw)
    kind = draw(st.sampled_from(["edit"] * 6 + ["json", "bytes"]))
    if kind == "bytes":
        blob = draw(st.binary(max_size=60))
    elif kind == "json":
        blob = json.dumps(draw(JSON)).encode()
    else:
        meta = json.loads(entries["meta.json"].tobytes())
        rnd = draw(st.randoms(use_true_random=False))  # uniform choices (sampled_from favours the first)
        for _ in range(draw(st.integers(1, 3))):
            section = rnd.choice(sorted(meta))  # a field, then a place in it: the report's long lists
            where = rnd.choice([(section,)] + [(section,) + k for k in _key_paths(meta[section])])  # don't dominate
            parent = meta
            for k in where[:-1]:
                parent = parent[k]
            if _one_in(5, draw) and isinstance(parent, dict):
                del parent[where[-1]]
            else:
                parent[where[-1]] = draw(JSON | st.sampled_from([-1, 0, 1e300, 2, "", [], {}, [1.0, 2.0]]))
        blob = json.dumps(meta).encode()
    entries["meta.json"] = np.frombuffer(blob, dtype=np.uint8)
    return _archive(entries, draw(st.booleans()))


DTYPES = ["<f8", ">f8", "<f4", "<f2", "<i8", ">i4", "u1", "?", "<c16", "<U3", "S2", "O", "<M8[s]", "V8"]


@st.composite
def mutated_arrays(draw, raw: bytes):
    """A valid model with one or two arrays replaced by random dtypes, shapes and values (or removed)."""
    entries = _entries(raw)
    names = [k for k in entries if k != "meta.json"]
    for name in draw(st.lists(st.sampled_from(names), min_size=1, max_size=2, unique=True)):
        if _one_in(12, draw):
            del entries[name]
            continue
        shape = entries[name].shape if draw(st.booleans()) else tuple(draw(st.lists(st.integers(0, 25), max_size=3)))
        dtype = np.dtype(draw(st.sampled_from(DTYPES)))
        a = np.full(shape, draw(st.sampled_from([0.0, 1.0, -1.0, 1e300, np.nan, np.inf, 0.25])))
        if draw(st.booleans()) and a.size:
            a = a + np.random.default_rng(draw(st.integers(0, 2**31))).normal(size=shape)
        if draw(st.booleans()) and entries[name].shape == shape:
            a = entries[name] + 1e-3 * a  # near the fitted values
        with np.errstate(all="ignore"):  # 1e300 or NaN cast to small floats and integers
            entries[name] = np.array(a.tolist(), dtype=object) if dtype.kind == "O" else (
                np.zeros(shape, dtype) if dtype.kind in "MVUS" else a.astype(dtype))
    return _archive(entries, draw(st.booleans()))


@st.composite
def mutated_bytes(draw, raw: bytes):
    """A valid model file with a few bytes flipped, and maybe truncated."""
    data = bytearray(raw)
    for where, byte in draw(st.lists(st.tuples(st.integers(0, len(raw) - 1), st.integers(1, 255)), min_size=1,
                                     max_size=4)):
        data[where] ^= byte
    if draw(st.booleans()):
        del data[draw(st.integers(0, len(data))):]
    return bytes(data)


def _model_run(examples, workdir, strategy):
    path = workdir / "fuzz.dcal"

    def check(data):
        path.write_bytes(data)
        _check_model(path)

    _run(examples, strategy, check)


@pytest.mark.parametrize("tier", TIERS)
def test_model_arbitrary_bytes(tier, workdir):
    prefixes = st.sampled_from([b"", b"PK\x03\x04", b"\x93NUMPY\x01\x00"])
    _model_run(40 * tier, workdir, st.tuples(prefixes, st.binary(max_size=300)).map(lambda t: t[0] + t[1]))


@pytest.mark.parametrize("tier", TIERS)
@pytest.mark.parametrize("mutation", [mutated_bytes, mutated_meta, mutated_arrays])
def test_model_mutated(tier, mutation, workdir, models):
    strategy = st.sampled_from(sorted(models)).flatmap(lambda method: mutation(models[method]))
    _model_run(40 * tier, workdir, strategy)


@pytest.mark.parametrize("change", [
    pytest.param(lambda m: m["robot"].update(base=0), id="planar-base-scalar"),
    pytest.param(lambda m: m["config"].update(task_width=[1.0, 2.0]), id="diffeo-task-width-list"),
])
def test_values_the_readers_let_through_are_refused_on_load(change, workdir, models):
    """Found by fuzzing: values of the right JSON types that the model-file reader cannot judge (a scalar planar
    base, a list task width) loaded and then failed in predict. The robot's and the method's own checks refuse
    them now, so that load_model needs no probe."""
    entries = _entries(models["diffeo-linear"])
    meta = json.loads(entries["meta.json"].tobytes())
    change(meta)
    entries["meta.json"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    path = workdir / "gap.dcal"
    path.write_bytes(_archive(entries, False))
    with pytest.raises(ModelFileError):
        diffeocal.load_model(path, verify=True)
    with pytest.raises(ModelFileError):
        diffeocal.load_model(path)
