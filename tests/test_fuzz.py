"""Property-based fuzzing of the readers (issue 10): a corrupted CSV, campaign.json, ocv.csv or model
file either loads, or raises the package's error type (``LpvjaxError``) naming the file; harmless
variations of a file (BOM, CRLF, trailing separators or blank lines, a cp1252 header in an ignored
column, quoted header names) load to an equal campaign.  Nothing else may escape: no traceback of
another type, no raw dump of the file in the message."""

import itertools
import json
import os
import warnings

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from lpvjax.campaign import load_campaign  # noqa: E402
from lpvjax.errors import LpvjaxError  # noqa: E402
from lpvjax.model import LPVModel  # noqa: E402
from lpvjax.serialization import load_model, save_model  # noqa: E402

#: LPVJAX_FUZZ_EXAMPLES=2000 runs a long, random (not derandomised) search; the default is a fast, fixed one.
_LONG = os.environ.get("LPVJAX_FUZZ_EXAMPLES")
FUZZ = settings(max_examples=int(_LONG or 60), deadline=None, derandomize=_LONG is None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

#: Longest message an error may carry (it quotes at most a short excerpt of a line).
MAX_MESSAGE = 1500

_counter = itertools.count()


def _csv(n=120):
    t = np.arange(n, dtype=float)
    i = np.where((np.arange(n) // 10) % 2 == 0, 1.0, -0.5)
    v = 3.3 - 0.01 * i
    return "time_s,current_a,voltage_v\n" + "".join(f"{float(a)!r},{float(b)!r},{c:.4f}\n" for a, b, c in zip(t, i, v))


def _ocv():
    z = np.linspace(0, 1, 11)
    return "soc,temperature_c,ocv_v\n" + "".join(
        f"{a:g},{temp:g},{3.0 + 0.6 * a + 0.001 * temp:.6g}\n" for temp in (10.0, 30.0) for a in z)


MANIFEST = {
    "cell": "fuzz cell", "capacity_ah": 2.0, "coulombic_efficiency": 0.99, "ocv": "ocv.csv",
    "datasets": [
        {"file": "a.csv", "temperature_c": 10.0, "initial_soc": 0.5, "role": "fit"},
        {"file": "b.csv", "temperature_c": 30.0, "initial_soc": 0.6, "role": "validate", "capacity_ah": 2.1},
    ],
}


def _folder(root, files: dict[str, bytes]):
    folder = root / f"c{next(_counter)}"
    folder.mkdir()
    base = {"campaign.json": json.dumps(MANIFEST).encode(), "ocv.csv": _ocv().encode(), "a.csv": _csv().encode(),
            "b.csv": _csv(90).encode()}
    for name, data in {**base, **files}.items():
        (folder / name).write_bytes(data)
    return folder


def _load(folder):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_campaign(folder)


def _loads_or_names(folder, named=None):
    """Load, or an LpvjaxError that names a file of the folder (``named``, when given) in a short message."""
    try:
        return _load(folder)
    except LpvjaxError as e:
        msg = str(e)
        assert str(folder) in msg, msg
        if named is not None:
            assert named in msg, msg
        assert len(msg) < MAX_MESSAGE, msg
        return None


# --------------------------------------------------------------------------
# byte-level corruption of a text file

_edit = st.one_of(
    st.tuples(st.just("insert"), st.floats(0, 1), st.binary(min_size=1, max_size=80)),
    st.tuples(st.just("insert"), st.floats(0, 1), st.sampled_from([b",", b";", b"\n", b"\r", b"\x00", b"\xff",
                                                                     b"nan", b"-", b"e999", b"\xef\xbb\xbf", b" "])),
    st.tuples(st.just("delete"), st.floats(0, 1), st.integers(1, 40)),
    st.tuples(st.just("replace"), st.floats(0, 1), st.integers(0, 255)),
    st.tuples(st.just("truncate"), st.floats(0, 1), st.just(0)),
    st.tuples(st.just("dup_line"), st.floats(0, 1), st.just(0)),
    st.tuples(st.just("drop_line"), st.floats(0, 1), st.just(0)),
)


def _corrupt(data: bytes, edits) -> bytes:
    for kind, where, arg in edits:
        k = int(where * len(data)) if data else 0
        if kind == "insert":
            data = data[:k] + arg + data[k:]
        elif kind == "delete":
            data = data[:k] + data[k + arg:]
        elif kind == "replace" and data:
            k = min(k, len(data) - 1)
            data = data[:k] + bytes([arg]) + data[k + 1:]
        elif kind == "truncate":
            data = data[:k]
        else:
            lines = data.split(b"\n")
            j = min(int(where * len(lines)), len(lines) - 1)
            lines = lines[:j] + ([lines[j]] * 2 if kind == "dup_line" else []) + lines[j + 1:]
            data = b"\n".join(lines)
    return data


@FUZZ
@given(edits=st.lists(_edit, min_size=1, max_size=4))
def test_fuzz_test_csv(tmp_path, edits):
    _loads_or_names(_folder(tmp_path, {"a.csv": _corrupt(_csv().encode(), edits)}))


@FUZZ
@given(edits=st.lists(_edit, min_size=1, max_size=4))
def test_fuzz_ocv_csv_bytes(tmp_path, edits):
    _loads_or_names(_folder(tmp_path, {"ocv.csv": _corrupt(_ocv().encode(), edits)}))


@FUZZ
@given(edits=st.lists(_edit, min_size=1, max_size=3))
def test_fuzz_manifest_bytes(tmp_path, edits):
    _loads_or_names(_folder(tmp_path, {"campaign.json": _corrupt(json.dumps(MANIFEST, indent=1).encode(), edits)}))


# --------------------------------------------------------------------------
# value-level corruption

_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**30, 10**30) | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=30) | st.sampled_from(["../a.csv", "/etc/hostname", "a.csv", "ocv.csv", "", "fit", "ocv-test"]),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
    max_leaves=6,
)

_manifest_keys = ["cell", "capacity_ah", "coulombic_efficiency", "ocv", "datasets", "source", "license"]
_dataset_keys = ["file", "temperature_c", "initial_soc", "role", "capacity_ah", "coulombic_efficiency"]


@FUZZ
@given(
    where=st.sampled_from(["top", "d0", "d1"]),
    key_top=st.sampled_from(_manifest_keys),
    key_ds=st.sampled_from(_dataset_keys),
    delete=st.booleans(),
    value=_json_values,
)
def test_fuzz_manifest_values(tmp_path, where, key_top, key_ds, delete, value):
    meta = json.loads(json.dumps(MANIFEST))
    target, key = (meta, key_top) if where == "top" else (meta["datasets"][int(where[1])], key_ds)
    if delete:
        target.pop(key, None)
    else:
        target[key] = value
    _loads_or_names(_folder(tmp_path, {"campaign.json": json.dumps(meta).encode()}))


@FUZZ
@given(row=st.integers(0, 21), col=st.integers(0, 2),
       value=st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([0.0, -1.0, 1e3, 3300.0, 0.5, 1.0]))
def test_fuzz_ocv_values(tmp_path, row, col, value):
    lines = _ocv().splitlines()
    cells = lines[row + 1].split(",")
    cells[col] = repr(float(value))
    lines[row + 1] = ",".join(cells)
    _loads_or_names(_folder(tmp_path, {"ocv.csv": ("\n".join(lines) + "\n").encode()}), named="ocv.csv")


# --------------------------------------------------------------------------
# harmless variations load to an equal campaign


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return _load(_folder(tmp_path_factory.mktemp("ref"), {}))


def _variant(text: str, bom: bool, crlf: bool, trailing_sep: bool, blank_lines: int, spaces: bool,
             latin1_col: bool, quoted: bool) -> bytes:
    lines = text.rstrip("\n").split("\n")
    if latin1_col:
        lines = [ln + (",T/\xb0C" if k == 0 else ",21.5") for k, ln in enumerate(lines)]
    if quoted:
        head = lines[0].split(",")
        lines[0] = ",".join(f'"{h}"' for h in head)
    if spaces:
        lines = [", ".join(ln.split(",")) for ln in lines]
    if trailing_sep:
        lines = [ln + "," for ln in lines]
    out = ("\r\n" if crlf else "\n").join(lines) + "\n" * (1 + blank_lines)
    data = out.encode("cp1252" if latin1_col else "utf-8")
    return (b"\xef\xbb\xbf" + data) if bom else data


@FUZZ
@given(bom=st.booleans(), crlf=st.booleans(), trailing_sep=st.booleans(), blank_lines=st.integers(0, 3),
       spaces=st.booleans(), latin1_col=st.booleans(), quoted=st.booleans(), which=st.sampled_from(["a.csv", "ocv.csv"]))
def test_harmless_variations_load_equal(tmp_path, reference, bom, crlf, trailing_sep, blank_lines, spaces,
                                        latin1_col, quoted, which):
    text = _csv() if which == "a.csv" else _ocv()
    if which == "ocv.csv":
        latin1_col = False  # an extra column in ocv.csv is fine too, but keep its grid check simple
    c = _load(_folder(tmp_path, {which: _variant(text, bom, crlf, trailing_sep, blank_lines, spaces, latin1_col,
                                                 quoted)}))
    for a, b in zip(c.tests, reference.tests):
        for f in ("time_s", "current_a", "voltage_v"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    np.testing.assert_array_equal(np.asarray(c.ocv.ocv_v), np.asarray(reference.ocv.ocv_v))


# --------------------------------------------------------------------------
# model files


def _model_doc(tmp_path):
    knots = np.array([0.3, 0.6])
    r0 = np.zeros((2, 2, 3))
    r0[..., 0] = [[0.02], [0.012]]
    rc = np.zeros((2, 1, 2, 3))
    rc[..., 0] = 0.01
    m = LPVModel(np.array([10.0, 30.0]), knots, np.full((2, 1), 4.6), rc, r0, "arrhenius", (0.1, 0.9))
    return json.loads(save_model(m, tmp_path / "base.json", {"kind": "subspace"}).read_text())


@pytest.fixture(scope="module")
def model_doc(tmp_path_factory):
    return _model_doc(tmp_path_factory.mktemp("model"))


_model_fields = ["temperatures_c", "knots", "log_tau", "r_coef", "r0_coef", "temperature_interpolation",
                 "soc_range", "effects"]


def _load_model_or_names(path):
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            load_model(path)
    except LpvjaxError as e:
        assert str(path) in str(e) and len(str(e)) < MAX_MESSAGE, str(e)


@FUZZ
@given(field=st.sampled_from(_model_fields + ["<top:version>", "<top:metadata>", "<top:model>"]), value=_json_values)
def test_fuzz_model_values(tmp_path, model_doc, field, value):
    doc = json.loads(json.dumps(model_doc))
    if field.startswith("<top:"):
        doc[field[5:-1]] = value
    else:
        doc["model"][field] = value
    path = tmp_path / f"m{next(_counter)}.json"
    path.write_text(json.dumps(doc))
    _load_model_or_names(path)


@FUZZ
@given(field=st.sampled_from(["temperatures_c", "knots", "log_tau", "r_coef", "r0_coef", "soc_range"]),
       index=st.integers(0, 100), value=st.floats(allow_nan=True, allow_infinity=True))
def test_fuzz_model_numbers(tmp_path, model_doc, field, index, value):
    doc = json.loads(json.dumps(model_doc))
    flat = np.asarray(doc["model"][field], float)
    shape = flat.shape
    flat = flat.ravel()
    flat[index % flat.size] = value
    doc["model"][field] = flat.reshape(shape).tolist()
    path = tmp_path / f"m{next(_counter)}.json"
    path.write_text(json.dumps(doc))
    _load_model_or_names(path)


@FUZZ
@given(edits=st.lists(_edit, min_size=1, max_size=3))
def test_fuzz_model_bytes(tmp_path, model_doc, edits):
    path = tmp_path / f"m{next(_counter)}.json"
    path.write_bytes(_corrupt(json.dumps(model_doc).encode(), edits))
    _load_model_or_names(path)
