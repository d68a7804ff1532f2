"""LiteRT's GPU delegate as a backend (litert-gpu, litert-gpu-f32): outputs against the CPU interpreter, the
op the delegate refuses named, the rows' proof of device, the gate rule, the budget and the report table.

The engine runs in a worker subprocess, as in the harness. A user's machine without a Vulkan adapter that
Dawn accepts skips the tests that need one (with the reason); CI (CI=true) must have one.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from harness.backends import BACKENDS
from harness.backends import gpu_graph
from harness.backends.litert_gpu import NO_ADAPTER, LiteRTGPUBackend, LiteRTGPUF32Backend, probe, tiny_add_model
from harness.workers.runner import run_worker
from models.errors import BadInput

ROOT = Path(__file__).resolve().parents[1]
MEDIAPIPE_BLENDSHAPES = ROOT / ".cache" / "baselines" / "mediapipe" / "face_blendshapes.tflite"
CI = os.environ.get("CI") == "true"
_OK, _WHY = LiteRTGPUBackend().available()
needs_gpu = pytest.mark.skipif(not _OK and not CI, reason=f"skipped: {_WHY}")
MODEL = "blendshapes-tiny"


def test_ci_has_a_vulkan_adapter():
    if not CI and not _OK:
        pytest.skip(f"{_WHY} (a user's machine; CI must have one)")
    assert _OK, f"CI=true: the GPU rows must run: {_WHY}"


def _strided_slice_model() -> bytes:
    """y = (x + x)[:, :, 0] for x of shape [1, 4, 2]: an ADD the delegate takes and a STRIDED_SLICE with
    shrink_axis_mask that it refuses ("Slice does not support shrink_axis_mask parameter")."""
    import flatbuffers
    from ai_edge_litert import schema_py_generated as s
    m = s.ModelT()
    m.version = 3
    codes = []
    for op in (s.BuiltinOperator.ADD, s.BuiltinOperator.STRIDED_SLICE):
        c = s.OperatorCodeT()
        c.builtinCode = c.deprecatedBuiltinCode = op
        c.version = 1
        codes.append(c)
    m.operatorCodes = codes
    bufs = [s.BufferT()]
    for vals in ([0, 0, 0], [1, 4, 1], [1, 1, 1]):
        b = s.BufferT()
        b.data = list(np.asarray(vals, np.int32).tobytes())
        bufs.append(b)
    m.buffers = bufs

    def tensor(name, shape, kind=s.TensorType.FLOAT32, buf=0):
        t = s.TensorT()
        t.name, t.shape, t.type, t.buffer = name, shape, kind, buf
        return t
    g = s.SubGraphT()
    g.tensors = [tensor("x", [1, 4, 2]), tensor("a", [1, 4, 2]), tensor("begin", [3], s.TensorType.INT32, 1),
                 tensor("end", [3], s.TensorType.INT32, 2), tensor("strides", [3], s.TensorType.INT32, 3),
                 tensor("y", [1, 4])]
    add, cut = s.OperatorT(), s.OperatorT()
    add.opcodeIndex, add.inputs, add.outputs = 0, [0, 0], [1]
    add.builtinOptionsType, add.builtinOptions = s.BuiltinOptions.AddOptions, s.AddOptionsT()
    opts = s.StridedSliceOptionsT()
    opts.shrinkAxisMask = 4
    cut.opcodeIndex, cut.inputs, cut.outputs = 1, [1, 2, 3, 4], [5]
    cut.builtinOptionsType, cut.builtinOptions = s.BuiltinOptions.StridedSliceOptions, opts
    g.operators, g.inputs, g.outputs = [add, cut], [0], [5]
    m.subgraphs = [g]
    b = flatbuffers.Builder(1024)
    b.Finish(m.Pack(b), file_identifier=b"TFL3")
    return bytes(b.Output())


def _on(backend, path: Path, inputs: dict, tmp_path: Path) -> dict:
    """The worker's result for one file on one backend, with its outputs on ``inputs`` under ``"out"``."""
    src, dst = tmp_path / f"in-{backend.name}.npz", tmp_path / f"out-{backend.name}.npz"
    np.savez(src, **inputs)
    res = run_worker(backend, {"artifact": str(path), "threads": 1, "run": [[str(src), str(dst)]]}, timeout=180)
    assert res["status"] == "ok", res.get("reason")
    with np.load(dst) as z:
        res["out"] = {k: z[k] for k in z.files}
    return res


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from quantization.export import export_all
    from quantization.manifest import load_manifest
    out = tmp_path_factory.mktemp("gpu-art")
    export_all(out, [MODEL], calib_n=8, variants="tflite.fp32", progress=False)
    entry = next(e for e in load_manifest(out)["variants"] if e["format"] == "tflite")
    return out, out / entry["path"]


@needs_gpu
def test_a_tiny_file_on_the_gpu_matches_the_cpu_interpreter(tiny, tmp_path):
    from models.registry import get_model
    _art, path = tiny
    spec = get_model(MODEL)
    es = spec.eval_set(4, 3, False)
    inputs = {t.name: np.ascontiguousarray(es.inputs[t.name], np.float32) for t in spec.inputs}
    cpu = _on(BACKENDS["litert"](), path, inputs, tmp_path)["out"]
    for cls, tol in ((LiteRTGPUF32Backend, 1e-4), (LiteRTGPUBackend, 5e-2)):
        res = _on(cls(), path, inputs, tmp_path)
        for name, y in cpu.items():
            assert res["out"][name].shape == y.shape
            assert float(np.abs(res["out"][name] - y).max()) < tol, (cls.name, name)
        d = res["profile"]["gpu_delegate"]
        assert d["fully_delegated"] and d["compiled_for"] == "GPU" and d["cpu_ops"] == 0 and d["ops"] > 0
        assert d["partitions"] == {"gpu": 1, "cpu": 0} and d["adapter"] and d["graphics_api"] == "Vulkan"
        assert d["arithmetic"] == ("fp32" if cls.enforce_f32 else "fp16")
        if "llvmpipe" in d["adapter"]:
            assert d["emulated"] and d["driver"].startswith("Mesa ") and d["icd"].endswith("lvp_icd.json")


@needs_gpu
def test_an_op_the_delegate_refuses_is_named_and_the_row_is_partial(tmp_path):
    from harness.gate.row_checks import gpu_proof
    path = tmp_path / "strided_slice.tflite"
    path.write_bytes(_strided_slice_model())
    x = np.arange(8, dtype=np.float32).reshape(1, 4, 2)        # one sample
    res = _on(LiteRTGPUBackend(), path, {"x": x}, tmp_path)
    np.testing.assert_array_equal(res["out"]["y"], (2 * x)[:, :, 0])
    d = res["profile"]["gpu_delegate"]
    assert not d["fully_delegated"] and d["compiled_for"] == "GPU+CPU" and "not accelerated" in d["gpu_only_error"]
    assert "shrink_axis_mask" in d["refused_op_types"]["STRIDED_SLICE"]
    assert d["counts_match"] and d["cpu_op_types"] == {"STRIDED_SLICE": 1} and d["gpu_ops"] == 1
    row = {"status": "ok", "model": MODEL, "release": "ours"}
    gpu_proof(row, res["profile"], rules={})
    assert row["status"] == "partial" and row["reason"] == "partial: 1 of 2 ops on the CPU (STRIDED_SLICE x1)"
    strict = {"status": "ok", "model": MODEL, "release": "ours"}
    gpu_proof(strict, res["profile"], rules={MODEL: {"fully_delegated": True, "imports": False}})
    assert strict["status"] == "failed" and "STRIDED_SLICE x1" in strict["reason"] and "fully_delegated" in \
        strict["reason"]


@needs_gpu
def test_mediapipes_blendshape_file_is_partly_delegated():
    if not MEDIAPIPE_BLENDSHAPES.is_file():
        if CI:
            pytest.fail(f"CI=true: {MEDIAPIPE_BLENDSHAPES} missing (blendbench fetch-baselines)")
        pytest.skip(f"{MEDIAPIPE_BLENDSHAPES} absent (blendbench fetch-baselines)")
    b = LiteRTGPUBackend()
    res = run_worker(b, {"artifact": str(MEDIAPIPE_BLENDSHAPES), "threads": 1}, timeout=180)
    assert res["status"] == "ok", res.get("reason")
    d = res["profile"]["gpu_delegate"]
    assert not d["fully_delegated"] and set(d["refused_op_types"]) == {"DEQUANTIZE", "STRIDED_SLICE"}
    assert d["counts_match"] and (d["gpu_ops"], d["cpu_ops"], d["ops"]) == (123, 59, 182)
    assert d["refused_ops"] == {"DEQUANTIZE": 49, "STRIDED_SLICE": 1} and d["partitions"] == {"gpu": 1, "cpu": 2}
    # with enforce_f32 this graph gets a shader Dawn cannot build (LiteRT 2.3): unsupported, never stale zeros
    f32 = run_worker(LiteRTGPUF32Backend(), {"artifact": str(MEDIAPIPE_BLENDSHAPES), "threads": 1}, timeout=180)
    if f32["status"] != "ok":
        assert "invalid WebGPU shader" in f32.get("unsupported", ""), f32.get("reason")


@needs_gpu
def test_bench_rows_carry_the_proof_and_stay_out_of_the_budget(tiny):
    from harness.report.gate_tables import gpu_table
    from harness.timing.bench import run_bench
    from harness.timing.budget import DeviceProfile, budget_entries
    art, _path = tiny
    result = run_bench(art, backends=["litert-gpu", "litert-gpu-f32"], threads=(1,), quick=True, progress=False,
                       n_eval=8, config=ROOT / "tests" / "tiny_thresholds.toml")
    rows = {r["backend"]: r for r in result["rows"]}
    assert set(rows) == {"litert-gpu", "litert-gpu-f32"}
    assert rows["litert-gpu-f32"]["status"] == "ok", rows["litert-gpu-f32"]["reason"]
    # fp16 arithmetic on an fp32 file: judged by the file's fp32 bounds, which it may miss
    assert rows["litert-gpu"]["status"] == "ok" or rows["litert-gpu"]["reason"].startswith("accuracy (")
    for r in rows.values():
        assert r["gpu"]["fully_delegated"] and r["accuracy_n"] == 8 and r["max_abs"] is not None
        assert r["p50_ms"] is not None and r["repeats"] == 1
        if r["gpu"]["emulated"]:
            assert r["latency_label"] == "CPU-emulated GPU device (llvmpipe)"
    assert rows["litert-gpu"]["max_abs"] > rows["litert-gpu-f32"]["max_abs"]
    if all(r["gpu"]["emulated"] for r in rows.values()):
        assert budget_entries(result["rows"], DeviceProfile("x", 33.3, 30.0)) == []
        counted = budget_entries(result["rows"], DeviceProfile("x", 33.3, 30.0, count_emulated=True))
        assert {e["backend"] for e in counted} == {b for b, r in rows.items() if r["status"] == "ok"}
    title, cols, table, _note = gpu_table(result["rows"])
    assert title == "GPU delegate" and table[0][:4] == [f"{MODEL}.tflite.fp32", "yes", "none", "1 GPU / 0 CPU"]


def test_no_vulkan_adapter_is_a_clear_reason(monkeypatch):
    monkeypatch.setenv("VK_ICD_FILENAMES", "/nonexistent/icd.json")
    monkeypatch.delenv("VK_DRIVER_FILES", raising=False)
    ok, why, _info = probe()
    assert not ok and why == NO_ADAPTER
    assert LiteRTGPUBackend().available() == (False, NO_ADAPTER)


def test_the_probe_model_and_the_delegate_log_are_read():
    from ai_edge_litert.interpreter import Interpreter
    it = Interpreter(model_content=tiny_add_model())
    it.allocate_tensors()
    it.set_tensor(0, np.ones((1, 4), np.float32))
    it.invoke()
    assert it.get_tensor(1).tolist() == [[2.0] * 4]
    log = ("I0000 environment.cc:532] Selected adapter: llvmpipe (LLVM 15.0.6, 256 bits), arch=software, "
           "vendor=mesa, backend=Vulkan, adapterType=CPU / Software\n"
           "ERROR: Following operations are not supported by GPU delegate:\nDEQUANTIZE: \n"
           "STRIDED_SLICE: Slice does not support shrink_axis_mask parameter. \n"
           "123 operations will run on the GPU, and the remaining 59 operations will run on the CPU.\n"
           "I0000 delegate_kernel.cc:984] Initializing WebGPU-based API from graph.\n")
    got = gpu_graph.parse_delegate_log(log)
    assert got["refused"] == {"DEQUANTIZE": "", "STRIDED_SLICE": "Slice does not support shrink_axis_mask parameter."}
    assert (got["gpu_ops"], got["cpu_ops"], got["no_adapter"]) == (123, 59, False) and len(got["lines"]) == 5
    assert gpu_graph.adapter_fields(got["adapter"]) == {"name": "llvmpipe (LLVM 15.0.6, 256 bits)", "arch": "software",
                                                        "vendor": "mesa", "backend": "Vulkan",
                                                        "adapter_type": "CPU / Software"}
    assert gpu_graph.parse_delegate_log("ERROR: ... INTERNAL: No adapters found")["no_adapter"]


def test_partitions_are_cut_as_tflite_cuts_them():
    N = gpu_graph.Node
    # t0 -> a -> t1 -> b(refused) -> t2 -> c -> t3; d reads t1 too -> t4
    nodes = [N("ADD", (0,), (1,)), N("STRIDED_SLICE", (1,), (2,), shrink_axis_mask=1), N("MUL", (2,), (3,)),
             N("STRIDED_SLICE", (1,), (4,), shrink_axis_mask=0), N("DEQUANTIZE", (9,), (5,))]
    refused = {"STRIDED_SLICE": "Slice does not support shrink_axis_mask parameter.", "DEQUANTIZE": ""}
    assert gpu_graph.refused_nodes(nodes, refused) == [False, True, False, False, True]
    assert gpu_graph.node_subsets(nodes, [True, False, True, True, False]) == [(True, [0, 3]), (False, [1, 4]),
                                                                              (True, [2])]
    p = gpu_graph.placement(nodes, refused, 2, 3)
    assert p["counts_match"] and p["cpu_op_types"] == {"STRIDED_SLICE": 1, "DEQUANTIZE": 1, "MUL": 1}
    assert p["partitions"] == {"gpu": 1, "cpu": 1} and p["gpu_capable_partitions"] == 2
    assert gpu_graph.cpu_summary(p) == "STRIDED_SLICE x1, MUL x1, DEQUANTIZE x1"
    wrong = gpu_graph.placement(nodes, refused, 3, 2)       # the reconstruction disagrees: totals only
    assert not wrong["counts_match"] and wrong["cpu_op_types"] == {} and wrong["cpu_ops"] == 2
    assert gpu_graph.cpu_summary({**wrong, "refused_op_types": refused}) == \
        "STRIDED_SLICE (Slice does not support shrink_axis_mask parameter.), DEQUANTIZE"


def test_gpu_proof_statuses_and_labels():
    from harness.gate.row_checks import gpu_proof
    prof = {"gpu_delegate": {"fully_delegated": False, "ops": 10, "cpu_ops": 3, "cpu_op_types": {"DEQUANTIZE": 3},
                             "emulated": True, "device": "llvmpipe (LLVM 15.0.6, 256 bits)"}}
    imported = {"status": "ok", "model": "m", "release": "mediapipe"}
    gpu_proof(imported, prof, rules={"m": {"fully_delegated": True, "imports": False}})
    assert imported["status"] == "partial" and imported["reason"] == "partial: 3 of 10 ops on the CPU (DEQUANTIZE x3)"
    assert imported["latency_label"] == "CPU-emulated GPU device (llvmpipe)" and imported["gpu"]["cpu_ops"] == 3
    ours = {"status": "ok", "model": "m", "release": "ours"}
    gpu_proof(ours, prof, rules={"m": {"fully_delegated": True, "imports": False}})
    assert ours["status"] == "failed" and ours["reason"] == ("gpu: not fully delegated (gpu_rules.toml [m] "
                                                             "fully_delegated): 3 of 10 ops on the CPU (DEQUANTIZE x3)")
    done = {"status": "failed", "reason": "crashed", "model": "m"}
    gpu_proof(done, prof, rules={})
    assert done["status"] == "failed" and done["reason"] == "crashed"
    other = {"status": "ok"}
    gpu_proof(other, {"ran_on_opencl": True})
    assert other == {"status": "ok"}


def test_gpu_rules_file(tmp_path):
    from harness.gate.gpu_rules import load_gpu_rules
    assert load_gpu_rules() == {}        # the shipped file: every rule off
    f = tmp_path / "rules.toml"
    f.write_text(f"[{MODEL}]\nfully_delegated = true\n")
    assert load_gpu_rules(f) == {MODEL: {"fully_delegated": True, "imports": False}}
    for text, match in ((f"[{MODEL}]\nfully = true\n", "unknown key 'fully'"),
                        (f"[{MODEL}]\nfully_delegated = 1\n", "must be true or false"),
                        ("[no-such-model]\nfully_delegated = true\n", r"\[no-such-model\] is not a table"),
                        ("[x\n", "not valid TOML")):
        f.write_text(text)
        with pytest.raises(BadInput, match=match) as e:
            load_gpu_rules(f)
        assert "\n" not in str(e.value)


def test_device_profile_counts_emulated_only_when_it_says_so(tmp_path):
    from harness.timing.budget import budget_entries, device_profile
    f = tmp_path / "devices.toml"
    f.write_text('default = "a"\n[profiles.a]\nbudget_ms = 30.0\n'
                 '[profiles.b]\nbudget_ms = 30.0\ncount_emulated = true\n'
                 '[profiles.c]\nbudget_ms = 30.0\ncount_emulated = "yes"\n')
    assert not device_profile("a", f).count_emulated and device_profile("b", f).count_emulated
    with pytest.raises(BadInput, match="count_emulated must be true or false"):
        device_profile("c", f)
    row = {"status": "ok", "p90_ms": 5.0, "model": MODEL, "backend": "litert-gpu", "format": "tflite",
           "precision": "fp32", "threads": 1, "variant": f"{MODEL}.tflite.fp32"}
    pipes = {"one": [MODEL]}
    assert budget_entries([row], device_profile("a", f), pipeline_defs=pipes) == []
    assert [e["backend"] for e in budget_entries([row], device_profile("b", f), pipeline_defs=pipes)] == ["litert-gpu"]
    assert len(budget_entries([{**row, "backend": "litert"}], device_profile("a", f), pipeline_defs=pipes)) == 1
