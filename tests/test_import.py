"""`blendbench import`: any ONNX/TFLite file of a task, checked against its contract by shape, with an adapter
for other layouts (an NCHW image transposed; anything else refused in one line); validate and bench run
imported entries like exported ones and name their reference, or say there is none."""
from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from harness.backends.adapters import NO_REFERENCE, AdaptedBackend, detect
from harness.timing.bench import run_bench
from harness.cli import main
from harness.imports.importer import import_file
from harness.gate.validate import format_table, validate_dir, verdict
from models.errors import BadInput
from quantization.manifest import load_manifest

MODEL = "blendshapes-tiny"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from quantization.export import export_all
    out = tmp_path_factory.mktemp("exp")
    export_all(out, [MODEL], calib_n=16, progress=False, variants="onnx.fp32,onnx.int8-dynamic,tflite.fp32,tflite.fp16")
    return out


def mediapipe_like(path, seed=0, n_out=52, in_shape=(1, 146, 2), out_shape=None):
    """An ONNX file laid out like MediaPipe's blendshape model: input_points (1,146,2) -> 52 scores, no rotation."""
    out_shape = list(out_shape or [n_out])
    w = np.random.default_rng(seed).normal(0, 0.01, (292, n_out)).astype(np.float32)
    g = helper.make_graph(
        [helper.make_node("Reshape", ["input_points", "flat_shape"], ["flat"]),
         helper.make_node("MatMul", ["flat", "w"], ["logits"]),
         helper.make_node("Sigmoid", ["logits"], ["s"]),
         helper.make_node("Reshape", ["s", "out_shape"], ["scores"])],
        "mp", [helper.make_tensor_value_info("input_points", TensorProto.FLOAT, list(in_shape))],
        [helper.make_tensor_value_info("scores", TensorProto.FLOAT, out_shape)],
        [numpy_helper.from_array(np.array([1, 292], np.int64), "flat_shape"), numpy_helper.from_array(w, "w"),
         numpy_helper.from_array(np.array(out_shape, np.int64), "out_shape")])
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
    with pytest.raises(ValueError, match=r"no output of shape \[1, 52\].*'y' \[1, 10\]"):
        detect("blendshapes", [("landmarks", (1, 146, 2))], [("blendshapes", (1, 52))], "blendshapes",
               [("x", (1, 146, 2))], [("y", (1, 10))])


def test_detect_matches_by_shape_and_transposes_an_nchw_image():
    task_in, task_out = [("image", (1, 256, 256, 3))], [("landmarks", (1, 478, 3))]
    a = detect("landmarks", task_in, task_out, "landmarks", [("x", (1, 3, 256, 256))], [("y", (478, 3))])
    assert a["name"] == "transpose" and a["inputs"][0]["transpose"] == [0, 3, 1, 2]
    assert "NCHW" in a["notes"][0] and a["outputs"][0]["file_shape"] == [478, 3]
    # the same element counts in other shapes are not the task's tensors
    with pytest.raises(ValueError, match=r"input 'x' has shape \[1, 256, 3, 256\], the task's 'image' is "
                                         r"\[1, 256, 256, 3\]"):
        detect("landmarks", task_in, task_out, "landmarks", [("x", (1, 256, 3, 256))], [("y", (1, 478, 3))])
    with pytest.raises(ValueError, match=r"no output of shape \[1, 478, 3\].*'y' \[1, 1434\]"):
        detect("landmarks", task_in, task_out, "landmarks", [("x", (1, 256, 256, 3))], [("y", (1, 1434))])
    with pytest.raises(ValueError, match=r"output 'rotation6d' has shape \[1, 2, 3\], the task's is \[1, 6\]"):
        detect("blendshapes", [("landmarks", (1, 146, 2))], [("blendshapes", (1, 52)), ("rotation6d", (1, 6))],
               "blendshapes", [("landmarks", (1, 146, 2))], [("blendshapes", (1, 52)), ("rotation6d", (1, 2, 3))])


def test_adapted_backend_transposes_and_scales():
    class Fake:
        name = "fake"

        def input_meta(self):
            return [("in", (1, 3, 2, 2), "float32")]

        def run(self, feed):
            return {"out": feed["in"].reshape(12) * 2}

        def profile(self):
            return None

    a = {"name": "transpose", "inputs": [{"task": "x", "file": "in", "shape": [1, 3, 2, 2], "task_shape": [1, 2, 2, 3],
                                          "scale": 2.0, "offset": -1.0, "transpose": [0, 3, 1, 2]}],
         "outputs": [{"task": "y", "file": "out", "shape": [1, 12]}]}
    b = AdaptedBackend(Fake(), a)
    assert b.input_meta() == [("x", (1, 2, 2, 3), "float32")] and b.output_names() == ["y"]
    x = np.arange(12, dtype=np.float32).reshape(1, 2, 2, 3)
    y = b.run({"x": x})["y"]
    assert y.shape == (1, 12) and np.array_equal(y, ((x * 2 - 1).transpose(0, 3, 1, 2) * 2).reshape(1, 12))
    # an adapter of an older import that reshapes by element count is refused, not run scrambled
    old = {**a, "inputs": [{**a["inputs"][0], "transpose": None}]}
    with pytest.raises(ValueError, match="re-import"):
        AdaptedBackend(Fake(), old)


def test_import_records_format_precision_and_adapter(exported, tmp_path):
    into = tmp_path / "imp"
    for rel, want in (("onnx_fp32.onnx", "fp32"), ("onnx_int8_dynamic.onnx", "int8-dynamic"),
                      ("tflite_fp32.tflite", "fp32"), ("tflite_fp16.tflite", "fp16")):
        e = import_file(exported / MODEL / rel, MODEL, f"cand.{rel.split('.')[0]}", into)
        assert e["detected_precision"] == want and e["adapter"]["name"] == "none"
        assert (e["reference"]["name"], e["reference"]["parity"]) == (NO_REFERENCE, False)
        assert e["compare_outputs"] == ["blendshapes", "rotation6d"] and "no reference given" in e["notes"][0]
    m = load_manifest(into)
    assert len(m["variants"]) == 4 and all(v["path"].startswith("imported/") for v in m["variants"])


def test_imported_entries_validate_like_exported_ones(exported, tmp_path):
    into = tmp_path / "imp"
    import_file(exported / MODEL / "tflite_fp32.tflite", MODEL, "cand.tflite.fp32", into, reference="task")
    ckpt = tmp_path / "same.pt"
    from models.registry import get_model
    torch.save({"model": get_model(MODEL).build().state_dict()}, ckpt)
    import_file(exported / MODEL / "onnx_fp32.onnx", MODEL, "cand.onnx.fp32", into, reference=str(ckpt))
    res = validate_dir(into, n=8, backends=["onnxruntime", "litert"])
    assert res["passed"], [e["reason"] for e in res["variants"]]
    refs = {e["name"]: e["reference"] for e in res["variants"]}
    assert refs["cand.tflite.fp32"].startswith(f"{MODEL}.torch.fp32 (blendbench's own model")
    assert "same.pt" in refs["cand.onnx.fp32"]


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


def test_a_shape_that_cannot_be_mapped_is_one_error_line(tmp_path, capsys):
    """The same element counts in another shape are refused, naming the expected and the found shapes."""
    flat_in = mediapipe_like(tmp_path / "flat.onnx", in_shape=(1, 292))
    two_d = mediapipe_like(tmp_path / "two_d.onnx", out_shape=(2, 26))
    for f, want, found in ((flat_in, "[1, 146, 2]", "[1, 292]"), (two_d, "[1, 52]", "[2, 26]")):
        assert main(["import", str(f), "--task", "blendshapes", "--name", "x", "--into", str(tmp_path / "imp")]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {f}: does not fit the blendshapes task: ") and err.count("\n") == 1, err
        assert want in err and found in err
    with pytest.raises(BadInput, match="does not fit the blendshapes-tiny task"):
        import_file(mediapipe_like(tmp_path / "bad.onnx", n_out=10), MODEL, "bad", tmp_path / "imp")
    assert not (tmp_path / "imp" / "manifest.json").exists()
    assert main(["import", str(tmp_path / "nope.tflite"), "--task", "blendshapes", "--name", "x",
                 "--into", str(tmp_path / "imp")]) == 2
    assert capsys.readouterr().err.startswith("error: ")
    assert main(["import", str(flat_in), "--task", "blendshapes", "--name", "bad name", "--into",
                 str(tmp_path / "imp")]) == 2


@pytest.fixture(scope="module")
def landmark_onnx(tmp_path_factory):
    from quantization.export import export_all
    out = tmp_path_factory.mktemp("lm")
    export_all(out, ["landmarks-tiny"], calib_n=4, progress=False, variants="onnx.fp32")
    return out / "landmarks-tiny" / "onnx_fp32.onnx"


def nchw_copy(src, dst):
    """``src`` (NHWC image input (1, 256, 256, 3)) taking an NCHW (1, 3, 256, 256) input: a Transpose in front."""
    m = onnx.load(src)
    (old,) = m.graph.input
    m.graph.input.remove(old)
    m.graph.input.append(helper.make_tensor_value_info("pixels_nchw", TensorProto.FLOAT, [1, 3, 256, 256]))
    m.graph.node.insert(0, helper.make_node("Transpose", ["pixels_nchw"], [old.name], perm=[0, 2, 3, 1]))
    onnx.checker.check_model(m)
    onnx.save(m, dst)
    return dst


def test_an_nchw_landmark_file_is_transposed_and_matches_its_original(landmark_onnx, tmp_path, capsys):
    import argparse
    from harness.backends.onnxruntime_backend import OnnxRuntimeBackend
    from harness.commands import import_model
    nchw, into = nchw_copy(landmark_onnx, tmp_path / "nchw.onnx"), tmp_path / "imp"
    args = argparse.Namespace(file=str(nchw), task="landmarks-tiny", name="lm.nchw", into=str(into),
                              reference=str(landmark_onnx), release=None, precision=None, input_range="0,1",
                              licence=None, json=False)
    assert import_model.run(args) == 0
    printed = capsys.readouterr().out
    assert "adapter transpose" in printed and "is transposed (axes [0, 3, 1, 2])" in printed
    (e,) = load_manifest(into)["variants"]
    a = e["adapter"]
    assert a["name"] == "transpose" and a["inputs"][0]["transpose"] == [0, 3, 1, 2]
    assert any("NCHW" in n for n in e["notes"]) and e["reference"]["kind"] == "file"
    # the adapted file gives the NHWC model's outputs on the same image (not a scrambled one)
    x = np.random.default_rng(0).random((1, 256, 256, 3), dtype=np.float32)
    plain, adapted = OnnxRuntimeBackend(), OnnxRuntimeBackend()
    plain.load(landmark_onnx, 1)
    adapted.load(nchw, 1)
    want = plain.run({"image": x})["landmarks"]
    got = AdaptedBackend(adapted, a).run({"image": x})["landmarks"]
    assert got.shape == want.shape == (1, 478, 3) and np.allclose(got, want, atol=1e-5)
    res = validate_dir(into, n=4, backends=["onnxruntime"])
    (v,) = res["variants"]
    assert res["passed"] and v["passed"] and v["max_abs"] < 1e-4 and v["reference"] == "onnx_fp32.onnx (onnx)"


def test_without_a_reference_rows_carry_task_metrics_only(tmp_path):
    into = tmp_path / "imp"
    mp = mediapipe_like(tmp_path / "mp.onnx")
    e = import_file(mp, MODEL, "mp.none", into, release="mediapipe")
    assert e["reference"] == {"kind": "self", "parity": False, "name": NO_REFERENCE, "note": e["notes"][-1]}
    assert import_file(mp, MODEL, "mp.task", into, reference="task")["reference"]["kind"] == "task"
    res = validate_dir(into, n=8, backends=["onnxruntime"])
    by = {v["name"]: v for v in res["variants"]}
    none = by["mp.none"]
    assert none["reference"] == NO_REFERENCE and none["reference_kind"] == "none"
    assert verdict(none) == "task metrics only" and none["passed"] is None and not none["gating"]
    assert not none["checks"] and none["max_abs"] is None and none["coef_p99"] is None and none["dmne_clean"] is None
    assert np.isfinite(none["mne_clean"]) and np.isfinite(none["mne_noisy"])
    assert by["mp.task"]["passed"] is False        # the explicit choice: compared with blendbench's own model
    table = format_table(res)
    assert f"| {NO_REFERENCE} (blendshapes) | task metrics only |" in table
    assert "- mp.none on onnxruntime: MNE clean" in table
    bench = run_bench(into, backends=["onnxruntime"], threads=(1,), quick=True, progress=False, n_eval=8)
    row = next(r for r in bench["rows"] if r["variant"] == "mp.none")
    assert row["status"] == "ok" and row["reference"] == NO_REFERENCE and row["reference_kind"] == "none"
    assert np.isfinite(row["mne_avg"]) and np.isfinite(row["mne_avg_noisy"]) and row["p50_ms"] > 0
    assert row.get("dmne") is None and row.get("coef_p99") is None and row.get("max_abs") is None


def test_mediapipe_files_import_with_their_adapters(tmp_path):
    from harness.imports.baselines import locate
    found = locate()
    if not found.ok:
        pytest.skip(found.reason)
    lm = import_file(found.path("landmarks"), "landmarks", "mp.lm", tmp_path, reference="self")
    bs = import_file(found.path("blendshapes"), "blendshapes", "mp.bs", tmp_path)
    assert (lm["adapter"]["name"], lm["precision"]) == ("mediapipe-landmarks", "fp16")
    assert lm["adapter"]["outputs"] == [{"task": "landmarks", "file": lm["adapter"]["file_outputs"][0],
                                         "shape": [1, 478, 3], "file_shape": [1, 1, 1, 1434]}]
    assert "transpose" not in lm["adapter"]["inputs"][0] and lm["reference"]["kind"] == "self"
    assert (bs["adapter"]["name"], bs["adapter"]["missing"]) == ("mediapipe-blendshapes", ["rotation6d"])
    assert bs["reference"]["name"] == NO_REFERENCE
    assert json.loads((tmp_path / "manifest.json").read_text())["variants"][1]["name"] == "mp.bs"
