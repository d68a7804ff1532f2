"""`blendbench import`: any ONNX/TFLite file of a task, checked against its contract, with an adapter
for other layouts; validate and bench run imported entries like exported ones and name their reference."""
from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from harness.backends.adapters import AdaptedBackend, detect
from harness.timing.bench import run_bench
from harness.cli import main
from harness.imports.importer import import_file
from harness.gate.validate import validate_dir
from models.errors import BadInput
from quantization.manifest import load_manifest

MODEL = "blendshapes-tiny"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from quantization.export import export_all
    out = tmp_path_factory.mktemp("exp")
    export_all(out, [MODEL], calib_n=16, progress=False, variants="onnx.fp32,onnx.int8-dynamic,tflite.fp32,tflite.fp16")
    return out


def mediapipe_like(path, seed=0, n_out=52):
    """An ONNX file laid out like MediaPipe's blendshape model: input_points (1,146,2) -> 52 scores, no rotation."""
    w = np.random.default_rng(seed).normal(0, 0.01, (292, n_out)).astype(np.float32)
    g = helper.make_graph(
        [helper.make_node("Reshape", ["input_points", "flat_shape"], ["flat"]),
         helper.make_node("MatMul", ["flat", "w"], ["logits"]),
         helper.make_node("Sigmoid", ["logits"], ["s"]),
         helper.make_node("Reshape", ["s", "out_shape"], ["scores"])],
        "mp", [helper.make_tensor_value_info("input_points", TensorProto.FLOAT, [1, 146, 2])],
        [helper.make_tensor_value_info("scores", TensorProto.FLOAT, [n_out])],
        [numpy_helper.from_array(np.array([1, 292], np.int64), "flat_shape"), numpy_helper.from_array(w, "w"),
         numpy_helper.from_array(np.array([n_out], np.int64), "out_shape")])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, path)
    return path


def test_detect_maps_mediapipe_layouts():
    a = detect("landmarks", [("image", (1, 256, 256, 3))], [("landmarks", (1, 478, 3))], "landmarks",
               [("input_12", (1, 256, 256, 3))], [("Identity", (1, 1, 1, 1434)), ("Identity_1", (1, 1, 1, 1)),
                                                  ("Identity_2", (1, 1))])
    assert a["name"] == "mediapipe-landmarks" and a["outputs"][0]["file"] == "Identity"
    assert [d["file"] for d in a["dropped"]] == ["Identity_1", "Identity_2"] and not a["missing"]
    b = detect("blendshapes", [("landmarks", (1, 146, 2))], [("blendshapes", (1, 52)), ("rotation6d", (1, 6))],
               "blendshapes", [("input_points", (1, 146, 2))], [("out", (52,))])
    assert b["name"] == "mediapipe-blendshapes" and b["missing"] == ["rotation6d"]
    same = detect("blendshapes", [("landmarks", (1, 146, 2))], [("blendshapes", (1, 52))], "blendshapes",
                  [("landmarks", (1, 146, 2))], [("blendshapes", (1, 52))])
    assert same["name"] == "none"
    with pytest.raises(ValueError, match="no output with 52 values"):
        detect("blendshapes", [("landmarks", (1, 146, 2))], [("blendshapes", (1, 52))], "blendshapes",
               [("x", (1, 146, 2))], [("y", (1, 10))])


def test_adapted_backend_reshapes_and_scales():
    class Fake:
        name = "fake"

        def input_meta(self):
            return [("in", (1, 4), "float32")]

        def run(self, feed):
            return {"out": feed["in"].reshape(4) * 2}

        def profile(self):
            return None

    a = {"name": "reshape", "inputs": [{"task": "x", "file": "in", "shape": [1, 4], "task_shape": [1, 2, 2],
                                        "scale": 2.0, "offset": -1.0}],
         "outputs": [{"task": "y", "file": "out", "shape": [1, 4]}]}
    b = AdaptedBackend(Fake(), a)
    assert b.input_meta() == [("x", (1, 2, 2), "float32")] and b.output_names() == ["y"]
    y = b.run({"x": np.ones((1, 2, 2), np.float32)})["y"]
    assert y.shape == (1, 4) and np.allclose(y, 2.0)


def test_import_records_format_precision_and_adapter(exported, tmp_path):
    into = tmp_path / "imp"
    for rel, want in (("onnx_fp32.onnx", "fp32"), ("onnx_int8_dynamic.onnx", "int8-dynamic"),
                      ("tflite_fp32.tflite", "fp32"), ("tflite_fp16.tflite", "fp16")):
        e = import_file(exported / MODEL / rel, MODEL, f"cand.{rel.split('.')[0]}", into)
        assert e["detected_precision"] == want and e["adapter"]["name"] == "none"
        assert e["reference"]["kind"] == "task" and e["compare_outputs"] == ["blendshapes", "rotation6d"]
    m = load_manifest(into)
    assert len(m["variants"]) == 4 and all(v["path"].startswith("imported/") for v in m["variants"])


def test_imported_entries_validate_like_exported_ones(exported, tmp_path):
    into = tmp_path / "imp"
    import_file(exported / MODEL / "tflite_fp32.tflite", MODEL, "cand.tflite.fp32", into)
    ckpt = tmp_path / "same.pt"
    from models.registry import get_model
    torch.save({"model": get_model(MODEL).build().state_dict()}, ckpt)
    import_file(exported / MODEL / "onnx_fp32.onnx", MODEL, "cand.onnx.fp32", into, reference=str(ckpt))
    res = validate_dir(into, n=8, backends=["onnxruntime", "litert"])
    assert res["passed"], [e["reason"] for e in res["variants"]]
    refs = {e["name"]: e["reference"] for e in res["variants"]}
    assert refs["cand.tflite.fp32"] == f"{MODEL}.torch.fp32" and "same.pt" in refs["cand.onnx.fp32"]


def test_a_mediapipe_layout_is_compared_on_its_outputs_only(tmp_path):
    into = tmp_path / "imp"
    e = import_file(mediapipe_like(tmp_path / "mp.onnx"), MODEL, "mp.onnx.fp32", into, reference="self",
                    release="mediapipe")
    assert e["adapter"]["name"] == "mediapipe-blendshapes" and e["compare_outputs"] == ["blendshapes"]
    other = mediapipe_like(tmp_path / "mp2.onnx", seed=1)
    import_file(other, MODEL, "mp2.onnx.fp32", into, reference=str(tmp_path / "mp.onnx"), release="mediapipe")
    res = validate_dir(into, n=8, backends=["onnxruntime"])
    by = {e["name"]: e for e in res["variants"]}
    assert by["mp.onnx.fp32"]["passed"] and by["mp.onnx.fp32"]["max_abs"] == 0
    assert by["mp.onnx.fp32"]["compared_outputs"] == ["blendshapes"]
    assert by["mp2.onnx.fp32"]["max_abs"] > 0 and by["mp2.onnx.fp32"]["reference"] == "mp.onnx (onnx)"
    bench = run_bench(into, backends=["onnxruntime"], threads=(1,), quick=True, progress=False, n_eval=8)
    rows = {r["variant"]: r for r in bench["rows"]}
    assert rows["mp.onnx.fp32"]["status"] == "ok" and rows["mp.onnx.fp32"]["p50_ms"] > 0
    assert rows["mp.onnx.fp32"]["release"] == "mediapipe" and rows["mp.onnx.fp32"]["adapter"] == "mediapipe-blendshapes"


def test_a_file_that_does_not_fit_is_one_error_line(tmp_path, capsys):
    bad = mediapipe_like(tmp_path / "bad.onnx", n_out=10)
    with pytest.raises(BadInput, match="does not fit the blendshapes-tiny task"):
        import_file(bad, MODEL, "bad", tmp_path / "imp")
    assert main(["import", str(tmp_path / "nope.tflite"), "--task", "blendshapes", "--name", "x",
                 "--into", str(tmp_path / "imp")]) == 2
    assert capsys.readouterr().err.startswith("error: ")
    assert main(["import", str(bad), "--task", "blendshapes", "--name", "bad name", "--into",
                 str(tmp_path / "imp")]) == 2


def test_mediapipe_files_import_with_their_adapters(tmp_path):
    from harness.imports.baselines import locate
    found = locate()
    if not found.ok:
        pytest.skip(found.reason)
    lm = import_file(found.path("landmarks"), "landmarks", "mp.lm", tmp_path, reference="self")
    bs = import_file(found.path("blendshapes"), "blendshapes", "mp.bs", tmp_path, reference="self")
    assert (lm["adapter"]["name"], lm["precision"]) == ("mediapipe-landmarks", "fp16")
    assert (bs["adapter"]["name"], bs["adapter"]["missing"]) == ("mediapipe-blendshapes", ["rotation6d"])
    assert json.loads((tmp_path / "manifest.json").read_text())["variants"][1]["name"] == "mp.bs"
