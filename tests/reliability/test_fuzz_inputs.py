"""Input fuzzing (hypothesis, >= 200 examples per loader) of every loader that takes outside data.

Each loader either accepts the input (and then its result is what the caller
expects) or raises ``BadInput`` with one line naming the input; nothing else
(no other exception, so no traceback at the CLI; no hang: hypothesis fails an
example that runs past its deadline). A few examples per category also go
through the CLI in a subprocess: exit code 2, one ``error:`` line on stderr,
no traceback.

Loaders: dataset .npz (``blendbench fit FILE``), landmark arrays
(``models.face.mne.check_landmarks``), the worker's feed checks
(``harness.workers.worker.check_arrays``), thresholds TOML (``--config``), device
profiles TOML, manifests (missing fields, wrong types, wrong sha256, paths
with ``..`` / absolute / control characters, random JSON), model files (zero
bytes, truncated, random bytes, bit flips, a valid file of the other format).
"""
from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from models.errors import BadInput

REPO = Path(__file__).resolve().parents[2]
FUZZ = settings(max_examples=200, deadline=60000, suppress_health_check=list(HealthCheck), derandomize=True)
COUNTS: dict[str, dict[str, int]] = {}


def count(category: str, result: str) -> None:
    c = COUNTS.setdefault(category, {"cases": 0, "clear_error": 0, "accepted": 0})
    c["cases"] += 1
    c[result] += 1


def outcome(category: str, fn, *args, names: str | None = None):
    """Run a loader: its value, or the BadInput it raised (one line, naming ``names``)."""
    try:
        out = fn(*args)
    except BadInput as e:
        msg = str(e)
        assert msg and "\n" not in msg, repr(msg)
        if names is not None:
            assert names in msg, (names, msg)
        count(category, "clear_error")
        return e
    count(category, "accepted")
    return out


# ---------------------------------------------------------------- arrays
dtypes = st.sampled_from([np.float32, np.float64, np.float16, np.int32, np.int64, np.uint8, np.bool_,
                          np.complex64, "U3"])
shapes = st.one_of(hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5),
                   st.tuples(st.integers(0, 3), st.sampled_from([146, 145, 478]), st.sampled_from([2, 3, 1])))
# The huge finite values are written as the float32 numbers they stand for (1e30 itself is not one): these
# elements also fill float32 and complex64 arrays, and newer hypothesis refuses an element such an array
# cannot hold exactly instead of rounding it.
finite_or_not = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                          st.floats(-1e4, 1e4, width=32),
                          st.sampled_from([float(np.float32(1e30)), float(np.float32(-1e38)), 0.0]))


@st.composite
def arrays(draw):
    dt = draw(dtypes)
    shape = draw(shapes)
    if dt == "U3":
        return np.full(shape, "ab", dtype="U3")
    if np.dtype(dt).kind in "iub":
        return draw(hnp.arrays(dt, shape))
    return draw(hnp.arrays(dt, shape, elements=finite_or_not if np.dtype(dt) != np.float16 else None))


@FUZZ
@given(arrays())
def test_fuzz_check_landmarks(a):
    from models.face.mne import check_landmarks
    out = outcome("landmark arrays", check_landmarks, a, "landmarks", 146, names="landmarks")
    if not isinstance(out, BadInput):
        assert out.dtype == np.float32 and out.ndim == 3 and out.shape[1] == 146 and np.isfinite(out).all()


class _Meta:
    """What the worker's NameMap exposes of a loaded [1, 146, 2] float32 model."""
    inp = {"landmarks": "args_0"}
    meta = {"args_0": ((1, 146, 2), "float32")}


@FUZZ
@given(st.one_of(arrays(), st.none()), st.sampled_from(["landmarks", "image"]))
def test_fuzz_worker_feed_checks(a, name):
    from harness.workers.worker import InputError, check_arrays
    feed = {} if a is None else {name: a}
    try:
        check_arrays(feed, _Meta(), "feed.npz")
    except InputError as e:
        assert "feed.npz" in str(e) and "\n" not in str(e)
        count("worker feeds", "clear_error")
        return
    count("worker feeds", "accepted")
    x = feed["landmarks"]
    assert x.dtype == np.float32 and x.shape[1:] == (146, 2) and len(x) and np.isfinite(x).all()


# ---------------------------------------------------------------- dataset .npz (blendbench fit FILE)
def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@st.composite
def npz_files(draw):
    kind = draw(st.sampled_from(["arrays", "arrays", "arrays", "random", "truncated", "empty", "zip-junk"]))
    if kind == "random":
        return draw(st.binary(max_size=300))
    if kind == "empty":
        return b""
    if kind == "zip-junk":
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            z.writestr("landmarks146.npy", draw(st.binary(max_size=100)))
        return buf.getvalue()
    n = draw(st.integers(0, 3))
    content = {}
    if draw(st.booleans()):
        content["landmarks146"] = draw(st.one_of(arrays(), hnp.arrays(np.float32, (n, 146, 2),
                                                                      elements=finite_or_not)))
    if draw(st.booleans()):
        content["identity"] = draw(st.one_of(arrays(), hnp.arrays(np.float32, (n, 100))))
    if draw(st.booleans()):
        content["coeffs"] = draw(st.one_of(arrays(), hnp.arrays(np.float64, (n, 52))))
    data = _npz_bytes(content)
    if kind == "truncated":
        data = data[:draw(st.integers(0, max(0, len(data) - 1)))]
    return data


@FUZZ
@given(npz_files())
def test_fuzz_dataset_npz(data):
    from harness.commands.fit import _load
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "set.npz"
        path.write_bytes(data)
        out = outcome("dataset .npz", _load, path, names=str(path))
    if not isinstance(out, BadInput):
        lm, ident, coeffs = out
        assert lm.dtype == np.float32 and lm.shape[1:] in ((146, 2), (146, 3)) and len(lm) >= 1
        assert ident is None or (ident.shape == (len(lm), 100) and np.isfinite(ident).all())
        assert coeffs is None or (coeffs.shape == (len(lm), 52) and np.isfinite(coeffs).all())


# ---------------------------------------------------------------- TOML configs
toml_scalars = st.one_of(st.integers(-2**70, 2**70), st.floats(allow_nan=True, allow_infinity=True),
                         st.booleans(), st.text(max_size=8), st.lists(st.integers(), max_size=3))
keys = st.one_of(st.sampled_from(["max_abs", "mean_abs", "dmne", "dmne_clean", "dmne_noisy", "cosine_min",
                                  "budget_ms", "fps_target", "description", "default", "profiles", "pipelines",
                                  "fp32", "fp16", "int8-dynamic", "int8-static", "this-machine"]),
                 st.from_regex(r"[a-z_][a-z0-9_-]{0,8}", fullmatch=True))
tables = st.recursive(st.dictionaries(keys, toml_scalars, max_size=4),
                      lambda inner: st.dictionaries(keys, st.one_of(toml_scalars, inner), max_size=4), max_leaves=12)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(repr(v), repr(v))
    if isinstance(v, (int, str)):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f'"{k}" = {_toml_value(x)}' for k, x in v.items()) + "}"


def to_toml(doc: dict) -> str:
    flat = [f'"{k}" = {_toml_value(v)}' for k, v in doc.items() if not isinstance(v, dict)]
    subs = [f'["{k}"]\n' + "\n".join(f'"{kk}" = {_toml_value(vv)}' for kk, vv in v.items())
            for k, v in doc.items() if isinstance(v, dict)]
    return "\n".join(flat + subs) + "\n"


toml_texts = st.one_of(tables.map(to_toml), tables.map(to_toml), st.text(max_size=80),
                       st.just("[fp32]\nmax_abs = 1e-4\n"), st.just("[fp64]\nmax_abs = 1\n"),
                       st.just("[fp16]\ndmne = 99999999999999999999999999999999999999999\n"))


@FUZZ
@given(toml_texts)
def test_fuzz_thresholds_toml(text):
    from harness.gate.bounds import load_thresholds
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "t.toml"
        path.write_text(text)
        out = outcome("config/threshold TOML", load_thresholds, path, names=str(path))
    if not isinstance(out, BadInput):
        assert all(isinstance(b, float) and np.isfinite(b) for t in out.values() for b in t.values())


@FUZZ
@given(st.one_of(tables.map(lambda t: to_toml({"profiles": {"p": t}, "default": "p"})), toml_texts))
def test_fuzz_device_profiles_toml(text):
    from harness.timing.budget import device_profile, pipelines
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "devices.toml"
        path.write_text(text)
        out = outcome("config/threshold TOML", device_profile, None, path, names=str(path))
        if not isinstance(out, BadInput):
            assert out.budget_ms > 0 and np.isfinite(out.budget_ms) and out.fps_target > 0
            assert isinstance(outcome("config/threshold TOML", pipelines, path), dict)


# ---------------------------------------------------------------- manifests and model files
@pytest.fixture(scope="module")
def good(tiny_artifacts):
    return tiny_artifacts, json.loads((tiny_artifacts / "manifest.json").read_text())


def _field_values():
    return st.one_of(st.none(), st.integers(-5, 10**6), st.text(max_size=6), st.lists(st.integers(), max_size=2),
                     st.dictionaries(st.text(max_size=3), st.integers(), max_size=2), st.booleans(),
                     st.sampled_from(["../x.onnx", "/etc/passwd", "a/../../b", "C:\\x", "\\\\srv\\x", "x\n.onnx",
                                      "a\x00b", "", ".", "tiny/../..", "x" * 300, "sub/" * 80 + "f"]))


mutations = st.one_of(
    st.tuples(st.just("drop"), st.sampled_from(["name", "model", "format", "precision", "path", "sha256", "bytes",
                                                "op_counts", "converter", "inputs", "outputs", "calibration"])),
    st.tuples(st.just("set"), st.sampled_from(["name", "model", "format", "precision", "path", "sha256", "bytes",
                                               "inputs", "outputs", "op_counts"]), _field_values()),
    st.tuples(st.just("top"), st.sampled_from(["schema", "variants"]), _field_values()),
    st.tuples(st.just("json"), st.one_of(st.text(max_size=40), st.just("[" * 100000), st.just("{}"))),
    st.tuples(st.just("dup"),),
)


@settings(parent=FUZZ, deadline=120000)
@given(mutations, st.integers(0, 1))
def test_fuzz_manifest(good, mutation, which):
    src, manifest = good
    m = json.loads(json.dumps(manifest))
    e = m["variants"][which]
    text = None
    if mutation[0] == "drop":
        e.pop(mutation[1], None)
    elif mutation[0] == "set":
        e[mutation[1]] = mutation[2]
    elif mutation[0] == "top":
        m[mutation[1]] = mutation[2]
    elif mutation[0] == "json":
        text = mutation[1]
    else:
        m["variants"].append(dict(e))
    with tempfile.TemporaryDirectory() as d:
        root = Path(d) / "art"
        shutil.copytree(src, root)
        (root / "manifest.json").write_text(text if text is not None else json.dumps(m))
        from quantization.manifest import load_manifest
        out = outcome("manifests", load_manifest, root, names=str(root))
    if not isinstance(out, BadInput):
        assert out == m or mutation[0] == "set"       # accepted: a harmless value (e.g. another model name)


def _replace_artifact(root: Path, manifest: dict, which: int, data: bytes, fix_manifest: bool) -> Path:
    e = manifest["variants"][which]
    (root / e["path"]).write_bytes(data)
    if fix_manifest:          # a regenerated manifest: size and sha256 match the bad file
        import hashlib
        e.update(bytes=len(data), sha256=hashlib.sha256(data).hexdigest())
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root / e["path"]


@st.composite
def model_bytes(draw, original: bytes, other: bytes):
    kind = draw(st.sampled_from(["zero", "truncated", "truncated", "random", "other-format", "bitflip",
                                 "header-only", "bitflip"]))
    if kind == "zero":
        return kind, b""
    if kind == "truncated":
        return kind, original[:draw(st.integers(1, len(original) - 1))]
    if kind == "random":
        return kind, draw(st.binary(min_size=1, max_size=2000))
    if kind == "other-format":
        return kind, other
    if kind == "header-only":
        return kind, original[:8] + draw(st.binary(max_size=64))
    data = bytearray(original)
    for _ in range(draw(st.integers(1, 8))):
        i = draw(st.integers(0, len(data) - 1))
        data[i] ^= 1 << draw(st.integers(0, 7))
    return kind, bytes(data)


@pytest.mark.parametrize("fmt", ["onnx", "tflite"])
def test_fuzz_model_files(good, fmt):
    """Each example replaces one artifact; load_manifest must say which file and what is wrong:
    with the old manifest (sha256 mismatch) and with a regenerated one (the file's own checks)."""
    src, manifest = good
    which = next(i for i, e in enumerate(manifest["variants"]) if e["format"] == fmt)
    other = next(e for e in manifest["variants"] if e["format"] != fmt)
    original = (src / manifest["variants"][which]["path"]).read_bytes()
    other_bytes = (src / other["path"]).read_bytes()
    from quantization.manifest import load_manifest

    @settings(parent=FUZZ, deadline=120000)
    @given(model_bytes(original, other_bytes), st.booleans())
    def run(case, fix_manifest):
        kind, data = case
        with tempfile.TemporaryDirectory() as d:
            root = Path(d) / "art"
            shutil.copytree(src, root)
            path = _replace_artifact(root, json.loads(json.dumps(manifest)), which, data, fix_manifest)
            out = outcome("model files", load_manifest, root, names=str(path) if data != original else None)
        if kind in ("zero", "truncated", "random", "other-format", "header-only") and data != original:
            assert isinstance(out, BadInput), (kind, len(data), fix_manifest)
        if not fix_manifest and data != original:
            assert isinstance(out, BadInput)
    run()


# ---------------------------------------------------------------- the same through the CLI
def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([sys.executable, "-m", "harness.cli", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_cli_bad_inputs_are_one_line_exit_2(good, tmp_path):
    src, manifest = good
    cases = []
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not really")
    np.savez(tmp_path / "nan.npz", landmarks146=np.full((2, 146, 2), np.nan, np.float32))
    np.savez(tmp_path / "shape.npz", landmarks146=np.zeros((2, 145, 2), np.float32))
    np.savez(tmp_path / "empty.npz", landmarks146=np.zeros((0, 146, 2), np.float32))
    np.savez(tmp_path / "huge.npz", landmarks146=np.full((1, 146, 2), 1e30, np.float32))
    np.savez(tmp_path / "ident.npz", landmarks146=np.zeros((1, 146, 2), np.float32), identity=np.array(["x"]))
    for f in ("junk", "nan", "shape", "empty", "huge", "ident"):
        cases.append((str(tmp_path / f"{f}.npz"), ("fit", str(tmp_path / f"{f}.npz"), "--iters", "1")))
    (tmp_path / "t.toml").write_text("[fp32]\nmax_abs = 'small'\n")
    cases.append((str(tmp_path / "t.toml"), ("validate", str(src), "--config", str(tmp_path / "t.toml"))))
    cases.append((str(tmp_path), ("validate", str(src), "--config", str(tmp_path))))
    bad = tmp_path / "esc"
    shutil.copytree(src, bad)
    m = json.loads(json.dumps(manifest))
    m["variants"][0]["path"] = "../../etc/passwd"
    (bad / "manifest.json").write_text(json.dumps(m))
    cases.append((str(bad), ("validate", str(bad))))
    trunc = tmp_path / "trunc"
    shutil.copytree(src, trunc)
    _replace_artifact(trunc, json.loads(json.dumps(manifest)), 1, (src / manifest["variants"][1]["path"])
                      .read_bytes()[:5000], fix_manifest=True)
    cases.append((str(trunc), ("validate", str(trunc))))
    for named, args in cases:
        p = _cli(*args)
        err = p.stderr.strip().splitlines()
        assert p.returncode == 2, (args, p.returncode, p.stderr[-600:])
        assert "Traceback" not in p.stderr, (args, p.stderr[-600:])
        assert err and err[-1].startswith("error: ") and len([ln for ln in err if ln.startswith("error")]) == 1
        assert named in err[-1], (args, err[-1])
        count("CLI (subprocess, exit 2)", "clear_error")
    # bench goes on past a corrupt artifact: a failed row naming the file (exit 3, a gate failure), no traceback
    p = _cli("bench", str(trunc), "--quick", "--backend", "onnxruntime,litert", "--threads", "1")
    assert p.returncode == 3 and "Traceback" not in p.stderr and "corrupt TFLite flatbuffer" in p.stdout, p.stdout


def test_zz_report_counts(record_property):
    """Not a check: writes how many examples each category ran (docs/reliability.md uses it)."""
    out = Path(os.environ.get("BLENDBENCH_FUZZ_COUNTS", tempfile.gettempdir())) / "bb-fuzz-counts.json"
    out.write_text(json.dumps(COUNTS, indent=1))
    record_property("fuzz_counts", COUNTS)
