"""Export of a tiny Mixer to every variant, numerics against torch, manifest checks."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from models.errors import BadInput
from models.registry import ModelSpec, get_model, load_model
from quantization import export_tflite
from quantization.export import export_all
from quantization.manifest import MANIFEST, load_manifest
from quantization.variants import MIXED, VARIANTS, select

MODEL = "blendshapes-tiny"
# max abs diff to torch fp32 per precision, on (blendshapes in [0, 1], rotation6d)
TOL = {"fp32": (1e-4, 1e-4), "fp16": (5e-3, 1e-2), "int8-dynamic": (0.05, 0.1), "int8-static": (0.1, 0.3)}


@pytest.fixture(scope="module")
def spec() -> ModelSpec:
    return get_model(MODEL)


@pytest.fixture(scope="module")
def exported(spec, tmp_path_factory):
    out = tmp_path_factory.mktemp("artifacts")
    manifest = export_all(out, [spec], calib_n=32, calib_seed=0, method="minmax", progress=False)
    return out, manifest


def _run(entry: dict, path, x: np.ndarray) -> dict[str, np.ndarray]:
    if entry["format"] == "onnx":
        import onnxruntime as ort
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        names = [o.name for o in sess.get_outputs()]
        outs = [dict(zip(names, sess.run(None, {"landmarks": x[i:i + 1]}))) for i in range(len(x))]
    else:
        from ai_edge_litert import interpreter as tfl
        runner = tfl.Interpreter(model_path=str(path)).get_signature_runner("serving_default")
        outs = [runner(landmarks=x[i:i + 1]) for i in range(len(x))]
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


@pytest.mark.parametrize("key", [v.key for v in VARIANTS if v.precision not in MIXED])
def test_variant_matches_torch(exported, spec, key):
    out, manifest = exported
    entry = next(e for e in manifest["variants"] if e["name"] == f"{MODEL}.{key}")
    x = spec.calibration(8, 12345)["landmarks"]
    with torch.no_grad():
        ref = [t.numpy() for t in load_model(MODEL)(torch.from_numpy(x))]
    got = _run(entry, out / entry["path"], x)
    assert sorted(got) == ["blendshapes", "rotation6d"]
    for name, want, tol in zip(("blendshapes", "rotation6d"), ref, TOL[entry["precision"]]):
        assert got[name].dtype == np.float32
        diff = np.abs(got[name] - want).max()
        assert diff <= tol, f"{entry['name']} {name}: max abs diff {diff:.3g} > {tol}"


def test_quantized_files_are_small_and_quantized(exported):
    _, manifest = exported
    by = {(e["format"], e["precision"]): e for e in manifest["variants"]}
    # the 35 % / 55 % budgets hold for the default Mixer (docs/quantization.md); the tiny
    # graph's fixed overhead only allows the ordering
    for fmt in ("onnx", "tflite"):
        fp32, fp16 = by[fmt, "fp32"]["bytes"], by[fmt, "fp16"]["bytes"]
        assert fp16 < fp32 and by[fmt, "int8-dynamic"]["bytes"] < fp32 and by[fmt, "int8-static"]["bytes"] < fp32
    ops = {k: set(by[k]["op_counts"]) for k in by}
    assert "ConvInteger" in ops["onnx", "int8-dynamic"]
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops["onnx", "int8-static"]
    assert "CONV_2D[float32,int8]" in ops["tflite", "int8-dynamic"]
    assert {"CONV_2D[int8]", "QUANTIZE", "DEQUANTIZE[int8]"} <= ops["tflite", "int8-static"]
    # the two output heads keep float activations (int8 weights): an int8 head output is a coarse grid
    assert by["tflite", "int8-static"]["op_counts"]["CONV_2D[float32,int8]"] == 2
    assert by["onnx", "int8-static"]["calibration"] == {"n": 32, "seed": 0, "method": "minmax"}


@pytest.mark.parametrize("precision", ["fp32", "fp16"])
def test_tflite_float_uses_classic_ops_only(exported, precision):
    out, manifest = exported
    entry = next(e for e in manifest["variants"] if e["name"] == f"{MODEL}.tflite.{precision}")
    codes = export_tflite.op_codes((out / entry["path"]).read_bytes())
    assert max(codes.values()) < export_tflite.CLASSIC_OP_LIMIT, codes
    assert "GELU" not in codes


def test_manifest_round_trip(exported):
    out, manifest = exported
    assert load_manifest(out) == json.loads(json.dumps(manifest))
    assert all(not e["path"].startswith("/") for e in manifest["variants"])


def test_reexport_is_byte_identical_and_merges(exported, spec, tmp_path):
    out, manifest = exported
    shutil.copytree(out, tmp_path, dirs_exist_ok=True)
    again = export_all(tmp_path, [spec], calib_n=32, calib_seed=0, variants="onnx.fp32,tflite.int8-static",
                       progress=False)
    old = {e["name"]: e["sha256"] for e in manifest["variants"]}
    assert {e["name"]: e["sha256"] for e in again["variants"]} == old


def _broken_copy(exported, tmp_path):
    out, _ = exported
    shutil.copytree(out, tmp_path, dirs_exist_ok=True)
    return tmp_path, json.loads((tmp_path / MANIFEST).read_text())


def _save(d, m):
    (d / MANIFEST).write_text(json.dumps(m))


def test_truncated_artifact(exported, tmp_path):
    d, m = _broken_copy(exported, tmp_path)
    f = d / m["variants"][0]["path"]
    f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(BadInput, match=r"onnx_fp32\.onnx: 100 bytes, manifest says"):
        load_manifest(d)


def test_sha256_mismatch(exported, tmp_path):
    d, m = _broken_copy(exported, tmp_path)
    m["variants"][4]["sha256"] = "0" * 64
    _save(d, m)
    with pytest.raises(BadInput, match=r"tflite_fp32\.tflite: sha256 .* does not match"):
        load_manifest(d)


@pytest.mark.parametrize("index,garbage,problem", [(0, b"\x08garbage" * 64, "not a readable ONNX model"),
                                                   (4, b"\x00" * 512, "not a TFLite flatbuffer")])
def test_corrupt_artifact_with_matching_hash(exported, tmp_path, index, garbage, problem):
    import hashlib
    d, m = _broken_copy(exported, tmp_path)
    e = m["variants"][index]
    (d / e["path"]).write_bytes(garbage)
    e["bytes"], e["sha256"] = len(garbage), hashlib.sha256(garbage).hexdigest()
    _save(d, m)
    with pytest.raises(BadInput, match=problem):
        load_manifest(d)


@pytest.mark.parametrize("path,problem", [("../outside.onnx", "leaves"), ("blendshapes-tiny/../../x.onnx", "leaves"),
                                          ("/etc/passwd", "absolute")])
def test_path_outside_dir(exported, tmp_path, path, problem):
    d, m = _broken_copy(exported, tmp_path)
    m["variants"][0]["path"] = path
    _save(d, m)
    with pytest.raises(BadInput, match=f"variant 'blendshapes-tiny.onnx.fp32': path .* {problem}"):
        load_manifest(d)


def test_bad_fields_and_json(exported, tmp_path):
    d, m = _broken_copy(exported, tmp_path)
    del m["variants"][1]["sha256"]
    _save(d, m)
    with pytest.raises(BadInput, match="variant 'blendshapes-tiny.onnx.fp16': missing field 'sha256'"):
        load_manifest(d)
    (d / MANIFEST).write_text("{not json")
    with pytest.raises(BadInput, match="manifest.json: not valid JSON"):
        load_manifest(d)
    with pytest.raises(BadInput, match="manifest not found"):
        load_manifest(d / "nowhere")


def test_bad_export_arguments(spec, tmp_path):
    with pytest.raises(BadInput, match="calibration method 'kl'"):
        export_all(tmp_path, [spec], method="kl", progress=False)
    with pytest.raises(BadInput, match="matches none"):
        export_all(tmp_path, [spec], variants="coreml.*", progress=False)
    assert len(select("onnx.*")) == 5 and len(select("*.int8-*")) == 6     # int8-dynamic, int8-static, int8-static-mixed


def test_export_by_registered_name(exported, tmp_path):
    _, manifest = exported
    m = export_all(tmp_path, [MODEL], variants="onnx.fp32", progress=False)
    assert [e["name"] for e in m["variants"]] == [f"{MODEL}.onnx.fp32"]
    assert m["variants"][0]["sha256"] == manifest["variants"][0]["sha256"]
    with pytest.raises(BadInput, match="unknown model 'nope'"):
        export_all(tmp_path, ["nope"], progress=False)


def test_onnx_static_weights_fit_seven_bits(exported):
    """ONNX Runtime's u8 x s8 kernel on x86 without VNNI sums pairs of products in int16: with weights in
    [-64, 64] those sums cannot saturate (255 x 64 x 2 = 32,640; docs/quantization.md), so the file is as accurate
    on any CPU. The output heads' int8 weights (``int8_weights``, names ``*_int8``) feed float convolutions."""
    import onnx
    from onnx import numpy_helper
    out, manifest = exported
    entry = next(e for e in manifest["variants"] if e["name"] == f"{MODEL}.onnx.int8-static")
    model = onnx.load(str(out / entry["path"]))
    inits = {t.name: t for t in model.graph.initializer}
    weights = [numpy_helper.to_array(inits[n.input[0]]) for n in model.graph.node
               if n.op_type == "DequantizeLinear" and n.input[0] in inits
               and inits[n.input[0]].data_type == onnx.TensorProto.INT8 and inits[n.input[0]].dims
               and not n.input[0].endswith("_int8")]
    assert weights
    assert all(np.abs(w.astype(int)).max() <= 64 for w in weights)
    assert max(int(np.abs(w).max()) for w in weights) > 32          # and they use those 7 bits


def test_a_mixed_file_only_where_a_recipe_keeps_layers_float(exported, spec, tmp_path):
    from quantization import float_layers
    _, manifest = exported
    assert not any(e["precision"] == "int8-static-mixed" for e in manifest["variants"])   # no recipe: no file
    with float_layers.overridden(MODEL, "int8-static-mixed", 1):
        m = export_all(tmp_path, [spec], calib_n=32, calib_seed=0, method="minmax", progress=False,
                       variants="tflite.int8-static,tflite.int8-static-mixed")
    by = {e["precision"]: e for e in m["variants"]}
    full, mixed = by["int8-static"]["op_counts"], by["int8-static-mixed"]["op_counts"]
    assert mixed.get("CONV_2D", 0) == full.get("CONV_2D", 0) + 1       # one more convolution left in float
