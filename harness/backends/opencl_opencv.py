"""OpenCV DNN on an OpenCL device (backend "opencl-opencv"; ONNX and TFLite).

``cv2.dnn.readNetFromONNX`` / ``readNetFromTFLite`` with ``DNN_BACKEND_OPENCV``
and ``DNN_TARGET_OPENCL`` (``DNN_TARGET_OPENCL_FP16`` for fp16 variants when the
device has ``cl_khr_fp16``; otherwise the fp16 weights are computed in fp32 and
the profile says so). OpenCV reads its device from ``OPENCV_OPENCL_DEVICE`` and
only uses non-Intel-GPU devices with ``OPENCV_DNN_OPENCL_ALLOW_ALL_DEVICES=1``;
both are set in :meth:`load` before ``cv2`` is imported, together with the
kernel caches under ``.cache/opencl/``.

Proof of device (``profile()["evidence"]``): ``cv2.ocl.useOpenCL()``, the
device OpenCV actually opened, the per-layer target from ``net.dump()``
(OpenCV silently switches a net to its CPU target, e.g. for quantized graphs),
the OpenCL programs that failed to build on this device (captured from the
driver's build log; OpenCV then runs those layers' CPU code) and the layers
they hit, and the per-layer times of ``net.getPerfProfile()``.
"""
from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import re
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from harness.backends import opencl_device as cld

# Layer types whose OpenCL code lives in OpenCV's "dnn/activations" program
# (the kernels "<Type>Forward" in activations.cl, plus the layer names that differ).
_ACTIVATION_TYPES = frozenset("""
AbsVal Acos Acosh Asin Asinh Atan Atanh BNLL Ceil Celu ChannelsPReLU Cos Cosh ELU Exp Floor Gelu
GeluApproximation HardSigmoid HardSwish Log Mish Not PReLU Pow Power ReLU ReLU6 Reciprocal Round Selu
Shrink Sigmoid Sign Sin Sinh Softplus Softsign Sqrt Swish Tan TanH ThresholdedRelu
""".split())
_PROGRAM_LAYER_TYPES = {"dnn/activations": _ACTIVATION_TYPES}
_PROBE_PROGRAMS = {"dnn/dummy"}  # OpenCV's subgroup-option probe; failing it is expected and harmless
_NON_COMPUTE = {"Const", "Reshape", "Flatten", "Identity", "Split", "Slice", "Concat"}


class _CaptureNativeOutput:
    """Collects what native code writes to fds 1 and 2 (OpenCV prints OpenCL build logs to stdout).

    The text is replayed to stderr afterwards, so a worker that speaks a protocol on stdout stays clean.
    """

    def __enter__(self):
        sys.stdout.flush()
        sys.stderr.flush()
        self._tmp = tempfile.TemporaryFile(mode="w+b")
        self._saved = {fd: os.dup(fd) for fd in (1, 2)}
        for fd in (1, 2):
            os.dup2(self._tmp.fileno(), fd)
        self.text = ""
        return self

    def __exit__(self, *exc):
        sys.stdout.flush()
        sys.stderr.flush()
        for fd, saved in self._saved.items():
            os.dup2(saved, fd)
            os.close(saved)
        self._tmp.seek(0)
        self.text = self._tmp.read().decode(errors="replace")
        self._tmp.close()
        if self.text:
            sys.stderr.write(self.text)
            sys.stderr.flush()
        return False


def _failed_programs(log: str) -> list[str]:
    """Names of OpenCL programs whose build failed, from OpenCV's 'OpenCL program build log: <name>' blocks."""
    failed = []
    for block in re.split(r"(?=OpenCL program build log: )", log):
        m = re.match(r"OpenCL program build log: (\S+)", block)
        if m and re.search(r"Status -\d+", block) and m.group(1) not in failed:
            failed.append(m.group(1))
    return failed


def _onnx_info(path: Path) -> dict:
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    inits = {i.name for i in model.graph.initializer}
    f16 = onnx.TensorProto.FLOAT16
    ops = Counter(n.op_type for n in model.graph.node)
    quant_ops = {"QuantizeLinear", "DequantizeLinear", "QLinearConv", "QLinearMatMul", "MatMulInteger",
                 "ConvInteger", "DynamicQuantizeLinear"}
    return {
        "inputs": [(i.name, [d.dim_value for d in i.type.tensor_type.shape.dim]) for i in model.graph.input
                   if i.name not in inits],
        "outputs": [(o.name, [d.dim_value for d in o.type.tensor_type.shape.dim]) for o in model.graph.output],
        "fp16": any(t.data_type == f16 for t in model.graph.initializer)
        or any(i.type.tensor_type.elem_type == f16 for i in model.graph.input),
        "int8": bool(quant_ops & set(ops)),
    }


def _tflite_info(path: Path) -> dict:
    from ai_edge_litert.interpreter import Interpreter

    it = Interpreter(model_path=str(path))
    details = it.get_tensor_details()
    return {
        "inputs": [(d["name"], [int(x) for x in d["shape"]]) for d in it.get_input_details()],
        "outputs": [(d["name"], [int(x) for x in d["shape"]]) for d in it.get_output_details()],
        "fp16": any(d["dtype"] == np.float16 for d in details),
        "int8": any(d["dtype"] in (np.int8, np.uint8) for d in details),
    }


class OpenCLOpenCVBackend:
    name = "opencl-opencv"
    # slow on PoCL's CPU device (25-230 ms per landmark inference): a time-bounded latency row and a
    # smaller accuracy set (harness.timing.plan)
    latency_protocol = {"warmup_runs": 2, "warmup_s": 0.0, "min_runs": 10, "min_s": 0.2, "max_s": 1.5, "block": 5}
    eval_n = 64
    rotation_every = 7         # harness.timing.rotating_rows: PoCL emulates the device, each file once in 7 nightlies
    formats = ("onnx", "tflite")
    python = None

    def __init__(self, device: str | None = None):
        self.device_spec = device
        self.net = None
        self._profile: dict | None = None

    def version(self) -> str:
        for dist in ("opencv-python-headless", "opencv-python", "opencv-contrib-python-headless"):
            try:
                return importlib.metadata.version(dist)
            except importlib.metadata.PackageNotFoundError:
                continue
        return "unknown"

    def device_key(self) -> str:
        """The OpenCL device and driver this backend runs on (kept outputs are keyed on it)."""
        return cld.device_key(self.device_spec)

    def available(self) -> tuple[bool, str]:
        if importlib.util.find_spec("cv2") is None:
            return False, "opencv-python-headless not installed"
        dev, reason = cld.pick_device(self.device_spec)
        if dev is None:
            return False, reason
        return True, ""

    def _configure(self, dev: cld.CLDevice, threads: int) -> dict:
        late = "cv2" in sys.modules and cld.opencl_runtime_initialized()
        os.environ["OPENCV_OPENCL_DEVICE"] = os.environ.get(
            "BLENDBENCH_OPENCV_OPENCL_DEVICE", f"{dev.platform}:{dev.device_type}:{dev.device}")
        os.environ["OPENCV_DNN_OPENCL_ALLOW_ALL_DEVICES"] = "1"
        cache = cld.configure_cache_env()
        pocl = cld.configure_threads(threads)
        return {"cache_env": cache, "thread_env": pocl, "env_set_after_opencl_init": late,
                "OPENCV_OPENCL_DEVICE": os.environ["OPENCV_OPENCL_DEVICE"]}

    def load(self, path: Path, threads: int) -> None:
        path = Path(path)
        dev, reason = cld.pick_device(self.device_spec)
        if dev is None:
            raise RuntimeError(reason)
        fmt = "tflite" if path.suffix.lower() == ".tflite" else "onnx"
        env = self._configure(dev, threads)
        import cv2

        cv2.setNumThreads(int(threads))
        cv2.ocl.setUseOpenCL(True)
        info = _tflite_info(path) if fmt == "tflite" else _onnx_info(path)
        self._fmt, self._inputs, self._outputs = fmt, info["inputs"], info["outputs"]
        if info["fp16"] and dev.fp16:
            target, target_name, precision_note = cv2.dnn.DNN_TARGET_OPENCL_FP16, "OPENCL_FP16", "fp16 on device"
        else:
            target, target_name = cv2.dnn.DNN_TARGET_OPENCL, "OPENCL"
            precision_note = ("fp16 variant computed in fp32: device has no cl_khr_fp16" if info["fp16"]
                              else "fp32")
        t0 = time.perf_counter()
        with _CaptureNativeOutput() as cap:
            try:
                net = cv2.dnn.readNetFromTFLite(str(path)) if fmt == "tflite" else cv2.dnn.readNetFromONNX(str(path))
                net.setPreferableBackend(cv2.dnn.DNN_BACKEND_OPENCV)
                net.setPreferableTarget(target)
                self._cv_outputs = self._output_layers(net)
                load_ms = (time.perf_counter() - t0) * 1e3
                self.net = net
                t1 = time.perf_counter()
                first = self.run(self._example_inputs())
                compile_ms = (time.perf_counter() - t1) * 1e3
            except cv2.error as e:
                # The file parsed with the format's reference reader above, so this is OpenCV's limit.
                msg = " ".join(str(e).split())
                raise RuntimeError(f"unsupported: OpenCV DNN {cv2.__version__} cannot run this "
                                   f"{'int8 ' if info['int8'] else ''}{fmt} graph: {msg}") from e
        self._first_outputs = first
        self._profile = self._evidence(cv2, dev, cap.text, env, target_name, precision_note, info,
                                       load_ms, compile_ms)

    def _output_layers(self, net) -> list[str]:
        """OpenCV layer name per model output (the TFLite importer appends '/activ' for a fused activation)."""
        if self._fmt == "onnx":
            return [n for n, _ in self._outputs]
        ends = list(net.getUnconnectedOutLayersNames())
        names = []
        for tensor, _shape in self._outputs:
            hit = [e for e in ends if e == tensor] or [e for e in ends if e.startswith(tensor + "/")]
            if not hit:
                raise RuntimeError(f"unsupported: OpenCV's TFLite importer has no layer for output {tensor!r} "
                                   f"(its outputs: {ends})")
            names.append(hit[0])
        return names

    def _example_inputs(self) -> dict[str, np.ndarray]:
        rng = np.random.default_rng(0)
        return {n: rng.random([max(1, d) for d in shape], dtype=np.float32) for n, shape in self._inputs}

    def input_meta(self) -> list[tuple[str, tuple[int, ...], str]]:
        return [(n, tuple(shape), "float32") for n, shape in self._inputs]

    def output_names(self) -> list[str]:
        return [n for n, _ in self._outputs]

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        for name, _shape in self._inputs:
            x = np.ascontiguousarray(inputs[name], dtype=np.float32)
            if self._fmt == "tflite" and x.ndim == 4:
                x = np.ascontiguousarray(x.transpose(0, 3, 1, 2))  # OpenCV's TFLite importer takes NCHW blobs
            self.net.setInput(x, name)
        outs = self.net.forward(self._cv_outputs)
        result = {}
        for (name, shape), y in zip(self._outputs, outs):
            y = np.asarray(y)
            if self._fmt == "tflite" and y.ndim == 4 and list(y.shape) != list(shape):
                y = y.transpose(0, 2, 3, 1)
            if shape and all(d > 0 for d in shape) and int(np.prod(shape)) == y.size:
                y = y.reshape(shape)
            result[name] = np.ascontiguousarray(y)
        return result

    def _evidence(self, cv2, dev, log, env, target_name, precision_note, info, load_ms, compile_ms) -> dict:
        net = self.net
        names = list(net.getLayerNames())
        types = {n: net.getLayer(n).type for n in names}
        dump = net.dump()
        layer_targets = Counter(re.findall(r"\\l(OCV/[A-Z0-9_]+)\\n", dump))
        per_layer_ms = self._per_layer_ms(cv2)
        failed = [p for p in _failed_programs(log) if p not in _PROBE_PROGRAMS]
        fallback_types = set().union(*(_PROGRAM_LAYER_TYPES.get(p, set()) for p in failed)) if failed else set()
        cpu_layers = [n for n in names if types[n] in fallback_types]
        ocv_dev = cv2.ocl.Device.getDefault()
        opened = ocv_dev.name() if cv2.ocl.haveOpenCL() else ""
        on_ocl_target = layer_targets.get("OCV/OCL", 0) + layer_targets.get("OCV/OCL_FP16", 0)
        compute = [n for n in names if types[n] not in _NON_COMPUTE]
        ran = bool(cv2.ocl.useOpenCL() and opened == dev.device and on_ocl_target > 0
                   and on_ocl_target == sum(layer_targets.values()) and len(cpu_layers) < len(compute))
        return {
            **dev.summary(),
            "opencl_version": dev.opencl_version,
            "ran_on_opencl": ran,
            "compile_ms": round(compile_ms, 3),
            "load_ms": round(load_ms, 3),
            "target": target_name,
            "precision": precision_note,
            "kernel_cache": {"dir": str(cld.kernel_cache_dir()), **env["cache_env"]},
            "evidence": {
                "cv2_ocl_useOpenCL": bool(cv2.ocl.useOpenCL()),
                "opencv_opened_device": opened,
                "OPENCV_OPENCL_DEVICE": env["OPENCV_OPENCL_DEVICE"],
                "env_set_after_opencl_init": env["env_set_after_opencl_init"],
                "thread_env": env["thread_env"],
                "layers": len(names),
                "layer_targets": dict(layer_targets),
                "failed_opencl_programs": failed,
                "cpu_fallback_layers": len(cpu_layers),
                "cpu_fallback_layer_types": dict(Counter(types[n] for n in cpu_layers)),
                "per_layer_ms_first_run": per_layer_ms,
                "int8_graph": info["int8"],
            },
        }

    def _per_layer_ms(self, cv2) -> dict[str, float]:
        _, per_layer = self.net.getPerfProfile()
        tick_ms = 1e3 / cv2.getTickFrequency()
        return {n: round(float(t) * tick_ms, 4) for n, t in zip(self.net.getLayerNames(), np.ravel(per_layer))}

    def op_profile(self, inputs: dict[str, np.ndarray], budget_s: float = 1.5) -> dict:
        """Per-layer times (``net.getPerfProfile``), the median of a few forwards within ``budget_s``."""
        import cv2

        from harness.backends.op_profile import layer_profile
        runs, t_end = [], time.perf_counter() + budget_s
        while len(runs) < 3 or (time.perf_counter() < t_end and len(runs) < 20):
            self.run(inputs)
            runs.append(self._per_layer_ms(cv2))
        names = list(runs[0])
        med = {n: float(np.median([r[n] for r in runs])) for n in names}
        types = {n: self.net.getLayer(n).type for n in names}
        return layer_profile(med, types, "OpenCV DNN getPerfProfile (per-layer time, median of forwards)")

    def profile(self) -> dict | None:
        """Device, evidence and compile time; per-layer times of the first and of the latest forward."""
        if self._profile is None:
            return None
        import cv2

        self._profile["evidence"]["per_layer_ms_last_run"] = self._per_layer_ms(cv2)
        return self._profile
