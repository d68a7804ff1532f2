"""OpenCL backends (opencl-opencv, opencl-tinygrad) on PoCL vs ONNX Runtime / LiteRT.

Every engine runs in a child process, as in the harness: the OpenCL env
(device, caches, thread count) must be set before cv2 / tinygrad touch OpenCL,
and an engine crash must not take pytest down. Kernel binaries are cached in
.cache/opencl/, so only the first run on a machine pays the full compile.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from harness.backends import opencl_device as cld

ROOT = Path(__file__).resolve().parents[1]
_DEVICES, _REASON = cld.list_devices()
# a user's machine without PoCL skips these; CI (CI=true) must have it (test_ci_has_an_opencl_device)
needs_opencl = pytest.mark.skipif(not _DEVICES and os.environ.get("CI") != "true",
                                  reason=f"skipped: {_REASON} (apt-get install pocl-opencl-icd)")


def test_ci_has_an_opencl_device():
    if os.environ.get("CI") != "true" and not _DEVICES:
        pytest.skip(f"{_REASON} (a user's machine; CI must have PoCL)")
    assert _DEVICES, f"CI=true: PoCL, a promised backend, is missing: {_REASON}"

_CHILD = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    import numpy as np
    from harness.backends.opencl_opencv import OpenCLOpenCVBackend
    from harness.backends.opencl_tinygrad import OpenCLTinygradBackend
    BACKENDS = {"opencl-opencv": OpenCLOpenCVBackend, "opencl-tinygrad": OpenCLTinygradBackend}
    backend, jobs = sys.argv[1], json.loads(sys.argv[2])
    results = {}
    for job in jobs:
        b = BACKENDS[backend]()
        try:
            b.load(Path(job["model"]), 2)
        except RuntimeError as e:
            results[job["model"]] = {"error": str(e)}
            continue
        data = np.load(job["inputs"])
        out = b.run({k: data[k] for k in data.files})
        np.savez(job["outputs"], **out)
        prof = b.profile()
        prof["evidence"].pop("per_layer_ms_first_run", None)
        prof["evidence"].pop("per_layer_ms_last_run", None)
        results[job["model"]] = {"profile": prof, "output_names": b.output_names()}
    print("RESULT " + json.dumps(results))
""")


def _run_child(backend: str, jobs: list[dict], env: dict | None = None, timeout: float = 240) -> dict:
    proc = subprocess.run([sys.executable, "-c", _CHILD, backend, json.dumps(jobs)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, **(env or {})})
    assert proc.returncode == 0, f"{backend} child exited {proc.returncode}:\n{proc.stderr[-3000:]}"
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(line[-1][len("RESULT "):])


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """Tiny Mixer and a small conv net as ONNX (opset 20), a conv net as NHWC TFLite, inputs, references."""
    import onnxruntime as ort
    import torch

    from models.blendshapes.mixer import BlendshapeMixer, MixerConfig

    d = tmp_path_factory.mktemp("opencl")
    torch.manual_seed(0)
    mixer = BlendshapeMixer(MixerConfig(tokens=16, channels=16, blocks=1, token_hidden=32, channel_hidden=32,
                                        head_channels=4)).eval()
    conv = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, padding=1), torch.nn.ReLU(),
                               torch.nn.Conv2d(8, 8, 3, stride=2, padding=1), torch.nn.Sigmoid(),
                               torch.nn.AdaptiveAvgPool2d(1), torch.nn.Flatten(), torch.nn.Linear(8, 4)).eval()
    rng = np.random.default_rng(1)
    cases = {
        "mixer": (mixer, {"landmarks": (rng.random((1, 146, 2)) * 200).astype(np.float32)},
                  ["blendshapes", "rotation6d"]),
        "conv": (conv, {"image": rng.random((1, 3, 32, 32)).astype(np.float32)}, ["logits"]),
    }
    out = {}
    for name, (module, feeds, outs) in cases.items():
        path = d / f"{name}.onnx"
        args = tuple(torch.from_numpy(v) for v in feeds.values())
        torch.onnx.export(module, args, str(path), input_names=list(feeds), output_names=outs, opset_version=20,
                          dynamo=False)
        np.savez(d / f"{name}_in.npz", **feeds)
        ref = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(outs, feeds)
        out[name] = {"model": str(path), "inputs": str(d / f"{name}_in.npz"), "outputs": str(d / f"{name}_out.npz"),
                     "ref": dict(zip(outs, ref))}
    return out


def _tflite_conv(d: Path) -> dict:
    """An NHWC conv net as TFLite (litert-torch), its input and LiteRT's output."""
    import torch
    litert_torch = pytest.importorskip("litert_torch")
    from ai_edge_litert.interpreter import Interpreter

    class NHWC(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 8, 3, padding=1)

        def forward(self, x):
            return torch.relu(self.conv(x.permute(0, 3, 1, 2))).permute(0, 2, 3, 1)

    torch.manual_seed(0)
    path = d / "conv.tflite"
    litert_torch.convert(NHWC().eval(), (torch.rand(1, 16, 16, 3),)).export(str(path))
    it = Interpreter(model_path=str(path))
    it.allocate_tensors()
    x = np.random.default_rng(2).random((1, 16, 16, 3)).astype(np.float32)
    inp = it.get_input_details()[0]
    it.set_tensor(inp["index"], x)
    it.invoke()
    ref = {o["name"]: it.get_tensor(o["index"]) for o in it.get_output_details()}
    np.savez(d / "conv_tfl_in.npz", **{inp["name"]: x})
    return {"model": str(path), "inputs": str(d / "conv_tfl_in.npz"), "outputs": str(d / "conv_tfl_out.npz"),
            "ref": ref}


def _check_matches(case: dict, result: dict, tol: float = 1e-4) -> None:
    assert "error" not in result, result
    got = np.load(case["outputs"])
    for name, ref in case["ref"].items():
        assert got[name].shape == ref.shape, (name, got[name].shape, ref.shape)
        diff = float(np.abs(got[name] - ref).max())
        assert diff <= tol, f"{case['model']} {name}: max |diff| {diff:.3g} > {tol}"


def _check_device_evidence(prof: dict) -> None:
    dev = _DEVICES[0] if not os.environ.get(cld.ENV_DEVICE) else cld.pick_device(devices=_DEVICES)[0]
    assert prof["ran_on_opencl"] is True, prof["evidence"]
    assert prof["platform"] == dev.platform and prof["device"] == dev.device
    assert prof["opencl_version"].startswith("OpenCL")
    assert prof["compile_ms"] > 0
    assert Path(prof["kernel_cache"]["POCL_CACHE_DIR"]).is_relative_to(cld.kernel_cache_dir())


def test_no_opencl_platform_is_a_reason_not_a_crash(tmp_path):
    """OCL_ICD_VENDORS -> empty dir: the ICD loader finds no platform; both backends say so."""
    code = ("import json; from harness.backends.opencl_opencv import OpenCLOpenCVBackend as A; "
            "from harness.backends.opencl_tinygrad import OpenCLTinygradBackend as B; "
            "print(json.dumps({b.name: b().available() for b in (A, B)}))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "OCL_ICD_VENDORS": str(tmp_path)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got == {"opencl-opencv": [False, "no OpenCL platform"], "opencl-tinygrad": [False, "no OpenCL platform"]}


@pytest.mark.opencl
@needs_opencl
def test_device_enumeration_and_choice():
    dev, reason = cld.pick_device("")
    assert dev is not None, reason
    assert dev.platform and dev.device and dev.opencl_version.startswith("OpenCL")
    assert isinstance(dev.fp16, bool) and dev.fp16 == ("cl_khr_fp16" in dev.extensions)
    same, _ = cld.pick_device(f"{dev.platform_index}:{dev.device_index}")
    assert same == dev
    none, why = cld.pick_device("no-such-device-xyz")
    assert none is None and "no OpenCL device matches" in why


@pytest.mark.opencl
@needs_opencl
def test_opencv_opencl_matches_reference(models, tmp_path):
    cases = [models["mixer"], models["conv"], _tflite_conv(tmp_path)]
    res = _run_child("opencl-opencv", [{k: c[k] for k in ("model", "inputs", "outputs")} for c in cases])
    for case in cases:
        r = res[case["model"]]
        _check_matches(case, r)
        prof = r["profile"]
        _check_device_evidence(prof)
        ev = prof["evidence"]
        assert ev["cv2_ocl_useOpenCL"] is True and ev["opencv_opened_device"] == prof["device"]
        assert set(ev["layer_targets"]) == {"OCV/OCL"}
        # layers whose OpenCL program failed to build are counted, never hidden
        assert ev["cpu_fallback_layers"] == sum(ev["cpu_fallback_layer_types"].values())
        assert ev["cpu_fallback_layers"] == 0 or ev["failed_opencl_programs"]


@pytest.mark.opencl
@needs_opencl
def test_tinygrad_opencl_matches_reference(models):
    cases = [models["mixer"], models["conv"]]
    res = _run_child("opencl-tinygrad", [{k: c[k] for k in ("model", "inputs", "outputs")} for c in cases])
    for case in cases:
        r = res[case["model"]]
        _check_matches(case, r)
        prof = r["profile"]
        _check_device_evidence(prof)
        ev = prof["evidence"]
        assert all(d.startswith("CL") for d in ev["output_devices"])
        assert ev["kernels_first_run"] > 0 and ev["jit_captured_kernels"] > 0
        assert set(ev["jit_kernel_devices"]) == {"CL"}


@pytest.mark.opencl
@needs_opencl
def test_opencv_silent_cpu_run_is_not_reported_as_opencl(models):
    """OpenCV with its OpenCL runtime disabled still computes (on the CPU): the row must say so."""
    case = models["mixer"]
    res = _run_child("opencl-opencv", [{k: case[k] for k in ("model", "inputs", "outputs")}],
                     env={"OPENCV_OPENCL_RUNTIME": "disabled"})
    r = res[case["model"]]
    _check_matches(case, r)
    assert r["profile"]["ran_on_opencl"] is False
    assert r["profile"]["evidence"]["cv2_ocl_useOpenCL"] is False


@pytest.mark.opencl
@needs_opencl
def test_int8_graph_opencv_cannot_import_is_unsupported(models, tmp_path):
    """ORT's dynamic int8 (ConvInteger/MatMulInteger) -> load() raises 'unsupported: <OpenCV's reason>'."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    q = tmp_path / "mixer_int8_dynamic.onnx"
    quantize_dynamic(models["mixer"]["model"], str(q), weight_type=QuantType.QInt8)
    res = _run_child("opencl-opencv", [{"model": str(q), "inputs": models["mixer"]["inputs"],
                                        "outputs": str(tmp_path / "q_out.npz")}])
    err = res[str(q)].get("error", "")
    assert err.startswith("unsupported: OpenCV DNN") and "int8" in err, res


@pytest.mark.opencl
@needs_opencl
def test_tinygrad_replays_a_cached_jit_with_the_same_numbers_on_opencl(models, tmp_path):
    """A worker that finds the captured JIT of the file skips tinygrad's import and compile: same outputs,
    still proven on the CL device."""
    case = models["mixer"]
    env = {"BLENDBENCH_OPENCL_CACHE": str(tmp_path / "cache")}
    job = [{k: case[k] for k in ("model", "inputs", "outputs")}]
    first = _run_child("opencl-tinygrad", job, env=env)[case["model"]]
    out_first = dict(np.load(case["outputs"]))
    second = _run_child("opencl-tinygrad", job, env=env)[case["model"]]
    out_second = dict(np.load(case["outputs"]))
    assert first["profile"]["evidence"]["jit_cache"]["hit"] is False
    ev = second["profile"]["evidence"]
    assert ev["jit_cache"]["hit"] is True and ev["kernels_first_run"] > 0 and set(ev["jit_kernel_devices"]) == {"CL"}
    assert second["profile"]["ran_on_opencl"] is True
    for k in out_first:
        assert np.array_equal(out_first[k], out_second[k])
