"""The litert-arm64 backend: LiteRT's aarch64 build under qemu-user against the x86 build on the same file.

The emulated test runs one tiny TFLite file (blendshapes-tiny fp32, one sample) on both interpreters. It skips
with the reason where the arm64 root is not built (``blendbench setup-runtimes --only arm64``); under CI
(CI=true) the root is promised and a missing one fails.
"""
from __future__ import annotations

import os
import time
from types import SimpleNamespace

import numpy as np
import pytest

from harness.backends import arm64_root
from harness.backends.litert import LiteRTBackend
from harness.backends.litert_arm64 import LiteRTArm64Backend, kernel_diff, measured_on
from harness.timing import arm64
from harness.workers.runner import run_worker

def _arm64_or_skip() -> LiteRTArm64Backend:
    b = LiteRTArm64Backend()
    ok, why = b.available()
    if not ok:
        assert os.environ.get("CI") != "true", f"CI=true: litert-arm64, a promised backend, is missing: {why}"
        pytest.skip(why)
    return b


def tiny_tflite(path, n_in: int = 64, n_out: int = 16, seed: int = 0) -> None:
    """A one-op TFLite file (FULLY_CONNECTED x[1, n_in] -> y[1, n_out], fp32, seeded weights), written with
    LiteRT's flatbuffer schema: no converter run, so the emulated test costs the interpreter's start only."""
    import flatbuffers
    from ai_edge_litert import schema_py_generated as s
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((n_out, n_in)).astype(np.float32)
    b = rng.standard_normal(n_out).astype(np.float32)

    def buffer(a=None):
        x = s.BufferT()
        if a is not None:
            x.data = np.frombuffer(a.tobytes(), np.uint8)
        return x

    def tensor(name, shape, buf):
        t = s.TensorT()
        t.name, t.shape, t.type, t.buffer = name, list(shape), s.TensorType.FLOAT32, buf
        return t
    code = s.OperatorCodeT()
    code.builtinCode = code.deprecatedBuiltinCode = s.BuiltinOperator.FULLY_CONNECTED
    code.version = 1
    op = s.OperatorT()
    op.opcodeIndex, op.inputs, op.outputs = 0, [0, 1, 2], [3]
    op.builtinOptionsType, op.builtinOptions = s.BuiltinOptions.FullyConnectedOptions, s.FullyConnectedOptionsT()
    g = s.SubGraphT()
    g.tensors = [tensor("x", (1, n_in), 0), tensor("w", (n_out, n_in), 1), tensor("b", (n_out,), 2),
                 tensor("y", (1, n_out), 0)]
    g.inputs, g.outputs, g.operators = [0], [3], [op]
    m = s.ModelT()
    m.version, m.operatorCodes, m.subgraphs, m.buffers = 3, [code], [g], [buffer(), buffer(w), buffer(b)]
    fb = flatbuffers.Builder(1024)
    fb.Finish(m.Pack(fb), file_identifier=b"TFL3")
    path.write_bytes(bytes(fb.Output()))


def test_a_tiny_tflite_file_on_the_aarch64_interpreter_matches_x86(tmp_path):
    b = _arm64_or_skip()
    model = tmp_path / "tiny.tflite"
    tiny_tflite(model)
    x = np.random.default_rng(1).standard_normal((1, 64)).astype(np.float32)
    np.savez(tmp_path / "in.npz", x=x)
    outs = {}
    for backend in (b, LiteRTBackend()):
        dst = tmp_path / f"out-{backend.name}.npz"
        res = run_worker(backend, {"artifact": str(model), "threads": 1, "inputs": ["x"], "outputs": ["y"],
                                   "run": [[str(tmp_path / "in.npz"), str(dst)]]}, timeout=240)
        assert res["status"] == "ok", res.get("reason")
        with np.load(dst) as z:
            outs[backend.name] = {"clean": {k: z[k] for k in z.files}}
        if backend is b:      # it ran on the emulated aarch64 interpreter, with the CPU model asked for
            assert res["profile"]["machine"] == "aarch64" and res["profile"]["qemu_cpu"] == b.cpu
            assert res["setup"].startswith("aarch64 XNNPACK kernels")
    diff = kernel_diff(outs["litert"], outs["litert-arm64"])["y"]
    assert diff["n"] == 1 and diff["range"] > 1.0     # the output is not a constant
    assert diff["max_abs"] <= 1e-4 * diff["range"], diff      # fp32: the two builds' kernels agree to rounding


def test_kernel_diff_is_the_largest_difference_per_output_over_all_sets():
    x86 = {"clean": {"a": np.array([[0.0, 1.0]]), "b": np.array([[5.0]])},
           "noisy": {"a": np.array([[2.0, 3.0]]), "b": np.array([[7.0]])}}
    arm = {"clean": {"a": np.array([[0.0, 1.5]]), "b": np.array([[5.0]])},
           "noisy": {"a": np.array([[2.25, 3.0]]), "b": np.array([[6.0]])}}
    d = kernel_diff(x86, arm)
    assert d["a"] == {"max_abs": 0.5, "range": 3.0, "n": 2} and d["b"] == {"max_abs": 1.0, "range": 2.0, "n": 2}
    with pytest.raises(ValueError, match="a: x86"):
        kernel_diff({"clean": {"a": np.zeros((1, 2))}}, {"clean": {"a": np.zeros((1, 3))}})


def test_cpuinfo_of_a_profile_carries_its_midr_fields():
    text = arm64_root.cpuinfo_text(0x414FD0B1, 2)          # qemu's cortex-a76
    assert text.count("processor\t:") == 2
    assert "CPU implementer\t: 0x41\n" in text and "CPU part\t: 0xd0b\n" in text
    assert "CPU variant\t: 0x4\n" in text and "CPU revision\t: 1\n" in text
    assert "CPU part\t: 0xd03\n" in arm64_root.cpuinfo_text(0x410FD034, 1)    # cortex-a53


def test_emulated_time_is_no_latency():
    row = {"p50_ms": 900.0, "p90_ms": 950.0, "p99_ms": 990.0, "mean_ms": 910.0, "std_ms": 5.0, "min_ms": 890.0,
           "bare_p50_ms": 880.0, "overhead_pct": 2.0, "repeat_p50_ms": [900.0], "repeat_p10_ms": [890.0],
           "timing_protocol": 3}
    arm64.emulated_time(row, "emulated")
    assert all(row[k] is None for k in arm64.LATENCY_KEYS)
    assert "repeat_p10_ms" not in row and "timing_protocol" not in row
    assert row["emulated_ms"]["p50"] == 900.0 and row["latency_label"] == "emulated"
    assert measured_on({"backend": "litert-arm64", "qemu_cpu": "cortex-a53"}) == "aarch64 kernels (qemu cortex-a53)"
    assert measured_on({"backend": "litert"}, "avx2") == "x86 kernels (avx2)"


def test_the_nightly_rotation_runs_every_tflite_file_once_in_its_cycle():
    from harness.backends.litert_gpu import LiteRTGPUBackend
    from harness.backends.opencl_opencv import OpenCLOpenCVBackend
    from harness.timing import rotating_rows as rr
    files = [SimpleNamespace(name=f"m.tflite.v{i}", format="tflite", sha256=f"s{i}") for i in range(17)]
    onnx = SimpleNamespace(name="m.onnx.fp32", format="onnx", sha256="o")
    assert rr.every(LiteRTArm64Backend) == 7 and rr.every(LiteRTBackend) is None
    assert rr.every(LiteRTGPUBackend) and rr.every(OpenCLOpenCVBackend)        # every emulated device rotates
    seen = []
    for slot in range(rr.every(LiteRTArm64Backend)):
        run = SimpleNamespace(variants=[*files, onnx], full_slot=slot, threads=[1, 2], seen={})
        night = rr.tonight(run, LiteRTArm64Backend)
        assert 2 <= len(night) <= 3                # 17 files over 7 nights
        assert all((rr.planned(run, v, LiteRTArm64Backend, 1) is True) == (v.name in night) for v in files)
        out = [v for v in files if v.name not in night]
        assert all(rr.planned(run, v, LiteRTArm64Backend, 1).startswith("rotated: ") for v in out)
        assert not any(rr.planned(run, v, LiteRTArm64Backend, 2) for v in files)     # one thread count
        assert rr.planned(run, onnx, LiteRTBackend, 2) is True                         # other backends: all
        seen += night
    assert sorted(seen) == sorted(f.name for f in files)
    bench = SimpleNamespace(variants=files, full_slot=None, threads=[1], seen={})     # a plain bench: all
    assert len(rr.tonight(bench, LiteRTArm64Backend)) == 17


def test_a_new_build_runs_on_a_rotating_backend_tonight_and_a_first_night_is_not_every_file():
    from harness.timing import rotating_rows as rr
    files = [SimpleNamespace(name=f"m.tflite.v{i}", format="tflite", sha256=f"s{i}") for i in range(14)]
    first = SimpleNamespace(variants=files, full_slot=3, threads=[1], seen={})
    assert rr.tonight(first, LiteRTArm64Backend) == ["m.tflite.v11", "m.tflite.v6"]     # sorted: indices 3, 10
    known = {f"m.tflite.v{i}": {"sha256": f"s{i}", "when": time.time(), "status": "ok"} for i in (1, 2, 5)}
    known["m.tflite.v5"]["sha256"] = "an older build"
    run = SimpleNamespace(variants=files, full_slot=3, threads=[1], seen={"litert-arm64": known}, timeout=60.0)
    assert rr.tonight(run, LiteRTArm64Backend) == ["m.tflite.v11", "m.tflite.v5", "m.tflite.v6"]   # v5: rebuilt
    assert "last ran on it" in rr.planned(run, files[1], LiteRTArm64Backend, 1)
    assert "not yet measured" in rr.planned(run, files[7], LiteRTArm64Backend, 1)     # waits for its slot
    assert rr.last_run(run, files[1], LiteRTArm64Backend)["status"] == "ok"
    assert rr.last_run(run, files[5], LiteRTArm64Backend) is None                     # another build's run
    tiny = SimpleNamespace(name="opencl-tinygrad", cold_timeout=300.0)
    run.seen["opencl-tinygrad"] = {"m.tflite.v1": {"sha256": "s1", "when": time.time(), "status": "ok"}}
    assert rr.timeout_for(run, files[1], tiny) == 60.0 and rr.timeout_for(run, files[2], tiny) == 300.0
    assert rr.timeout_for(run, files[2], SimpleNamespace(name="litert")) == 60.0


def test_tflite_runtime_rows_at_two_threads_rotate_and_its_one_thread_rows_run_every_night():
    from harness.backends.tflite_runtime import TFLiteRuntimeBackend
    from harness.timing import rotating_rows as rr
    files = [SimpleNamespace(name=f"m.tflite.v{i}", format="tflite", sha256=f"s{i}") for i in range(9)]
    two = []
    for slot in range(3):
        run = SimpleNamespace(variants=files, full_slot=slot, threads=[1, 2], seen={})
        assert all(rr.planned(run, v, TFLiteRuntimeBackend, 1) is True for v in files)
        tonight = [v.name for v in files if rr.planned(run, v, TFLiteRuntimeBackend, 2) is True]
        assert len(tonight) == 3
        two += tonight
    assert sorted(two) == sorted(v.name for v in files)
    plain = SimpleNamespace(variants=files, full_slot=None, threads=[1, 2], seen={})       # a plain bench: all
    assert all(rr.planned(plain, v, TFLiteRuntimeBackend, 2) is True for v in files)


def test_a_rotated_row_is_no_status_change_and_a_measured_one_compares_with_its_last_run():
    from harness.history.findings import status_findings
    key = ("m", "m.tflite.fp32", "litert-gpu", 1)
    row = dict(zip(("model", "variant", "backend", "threads"), key))
    rotated = {**row, "status": "skipped", "rotated": True, "reason": "rotated: ..."}
    assert status_findings([rotated], {key: {**row, "status": "ok"}}) == []               # ok -> rotated out
    assert status_findings([{**row, "status": "ok"}], {key: rotated}) == []               # rotated -> ok: no "fixed"
    failed = {**row, "status": "failed", "reason": "accuracy", "rotation_last": {"when": 1.0, "status": "ok"}}
    assert [f["verdict"] for f in status_findings([failed], {key: rotated})] == ["regression"]   # its last run: ok
    two = ("m", "m.tflite.fp32", "litert-gpu", 2)                  # a thread count a rotating backend no longer runs
    assert status_findings([], {two: {**dict(zip(("model", "variant", "backend", "threads"), two)), "status": "ok"}}) == []
    cpu = ("m", "m.tflite.fp32", "litert", 2)
    gone = status_findings([], {cpu: {**dict(zip(("model", "variant", "backend", "threads"), cpu)), "status": "ok"}})
    assert [f["current"] for f in gone] == ["missing"]             # a CPU runtime's row gone is still a regression
