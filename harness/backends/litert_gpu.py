"""LiteRT's GPU accelerator as a backend: "litert-gpu" (the delegate's default precision) and "litert-gpu-f32".

``ai_edge_litert.compiled_model.CompiledModel`` with ``HardwareAccelerator.GPU``: ML Drift on WebGPU (Dawn
on Vulkan), the GPU path of a phone's LiteRT. :meth:`load` compiles for the GPU alone first; when the
delegate refuses some ops ("Some ops are not accelerated") it compiles for GPU + CPU and the profile
says so. "litert-gpu" runs the delegate's default precision (fp16 arithmetic where the device has it);
"litert-gpu-f32" sets ``GpuOptions.enforce_f32`` (fp32 arithmetic): both appear as rows, so a variant's
error from fp16 arithmetic is told apart from the file's own.

Proof of device (``profile()["gpu_delegate"]``, into the row by ``harness.gate.row_checks.gpu_proof``):
fully delegated or not, the ops on the CPU by type and count, the refused op types with the delegate's
reasons, the partitions (``harness.backends.gpu_graph``), the adapter Dawn selected, the Vulkan driver
(ICD and Mesa version) and the precision. On a machine without a GPU the adapter is Mesa's llvmpipe
(``adapterType=CPU / Software``): what runs where carries over to a phone, the latency does not
(``emulated``; docs/gpu.md). A timed run reads every output back: ``run_by_index`` returns before the
device is done. A load ends with one run whose native log is read too: a shader Dawn could not build leaves its
part of the graph unrun while ``run_by_index`` returns normally (LiteRT 2.3, ``enforce_f32`` on MediaPipe's
partly delegated blendshape file: outputs all zero), so such a load fails "unsupported: ... invalid WebGPU shader".

Dawn needs ``XDG_RUNTIME_DIR``; unset, it is pointed at this user's private folder (mode 0700). The row's thread
count is the CPU delegate's (GPU + CPU) and llvmpipe's (``LP_NUM_THREADS``: the cores the emulated GPU runs on).
"""
from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from harness.backends import gpu_graph
from harness.backends._tflite import _natural_key, _Tensor

NO_ADAPTER = "no Vulkan adapter: install mesa-vulkan-drivers from bookworm-backports (scripts/install.sh)"
REPO_ROOT = Path(__file__).resolve().parents[2]
PROBE_TIMEOUT_S = 90.0
_ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")
_LIB_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/lib")
_probe_cache: dict[str, tuple[bool, str, dict]] = {}
# Dawn's validation errors: a shader or pipeline that did not build leaves that part of the graph unrun (the outputs
# keep what the buffer held) while run_by_index returns normally
_INVALID_SHADER = re.compile(r"(Validation error: [^\r\n]*|Error while parsing WGSL[^\r\n]*|"
                             r"Invalid ComputePipeline[^\r\n]*)")


def runtime_dir() -> str:
    """``XDG_RUNTIME_DIR`` (Dawn's Vulkan loader wants one): when unset, this user's private folder under the
    temporary directory (mode 0700, owned by the user; else a fresh ``mkdtemp``). Workers inherit it."""
    cur = os.environ.get("XDG_RUNTIME_DIR")
    if cur and os.path.isdir(cur) and os.access(cur, os.W_OK):
        return cur
    mine = Path(tempfile.gettempdir()) / f"blendbench-xdg-{os.getuid()}"
    try:
        mine.mkdir(mode=0o700, exist_ok=True)
        st = mine.lstat()
        ok = mine.is_dir() and not mine.is_symlink() and st.st_uid == os.getuid() and not st.st_mode & 0o077
    except OSError:
        ok = False
    os.environ["XDG_RUNTIME_DIR"] = str(mine) if ok else tempfile.mkdtemp(prefix="blendbench-xdg-")
    return os.environ["XDG_RUNTIME_DIR"]


def _icd_files() -> list[Path]:
    listed = os.environ.get("VK_DRIVER_FILES") or os.environ.get("VK_ICD_FILENAMES")
    if listed:
        return [Path(p) for p in listed.split(os.pathsep) if p]
    return sorted(p for d in _ICD_DIRS if Path(d).is_dir() for p in Path(d).glob("*.json"))


def _driver_of_library(lib: Path) -> str | None:
    """The Mesa version a Vulkan driver library carries in its strings (``Mesa 25.0.7-2~bpo12+1``)."""
    try:
        m = re.search(rb"Mesa \d+\.\d+\.\d+[0-9A-Za-z.~+-]*", lib.read_bytes())
    except OSError:
        return None
    return m.group(0).decode() if m else None


def vulkan_driver(adapter_name: str | None) -> dict:
    """The Vulkan ICD behind the adapter (Mesa's lavapipe for llvmpipe) and its driver version: ``vulkaninfo
    --summary`` when installed, else the version string in the ICD's library."""
    import json
    icds = []
    for f in _icd_files():
        try:
            lib = json.loads(f.read_text())["ICD"]["library_path"]
        except (OSError, ValueError, KeyError, TypeError):
            continue
        found = [Path(d) / lib for d in _LIB_DIRS if (Path(d) / lib).is_file()]
        path = Path(lib) if os.path.isabs(lib) or not found else found[0]
        icds.append((f, path))
    want = "lvp" if adapter_name and "llvmpipe" in adapter_name else None
    pick = next(((f, p) for f, p in icds if want and want in p.name), icds[0] if len(icds) == 1 else None)
    out = {"icd_files": [str(f) for f, _ in icds], "icd": str(pick[0]) if pick else None,
           "driver": _driver_of_library(pick[1]) if pick else None, "driver_source": "ICD library" if pick else None}
    if shutil.which("vulkaninfo"):
        try:
            text = subprocess.run(["vulkaninfo", "--summary"], capture_output=True, text=True, timeout=30).stdout
        except (OSError, subprocess.SubprocessError):
            text = ""
        infos = re.findall(r"driverInfo\s*=\s*(.+)", text)
        if infos:
            out.update(driver=infos[0].strip(), driver_source="vulkaninfo --summary")
    return out


def probe(timeout: float = PROBE_TIMEOUT_S) -> tuple[bool, str, dict]:
    """Can the GPU accelerator compile a one-op graph here? ``(ok, reason, {"adapter", "log_tail"})``, in a child
    process (a broken driver cannot take the caller down, and the caller imports no engine); cached per process
    and per Vulkan driver setting."""
    runtime_dir()
    key = os.environ.get("VK_DRIVER_FILES", "") + "|" + os.environ.get("VK_ICD_FILENAMES", "")
    if key in _probe_cache:
        return _probe_cache[key]
    try:
        proc = subprocess.run([sys.executable, "-c", "from harness.backends.litert_gpu import _probe_main as m; "
                               "raise SystemExit(m())"], cwd=REPO_ROOT,
                              capture_output=True, text=True, timeout=timeout, env=os.environ.copy())
        text, rc = proc.stdout + proc.stderr, proc.returncode
    except subprocess.TimeoutExpired:
        text, rc = "", None
    log = gpu_graph.parse_delegate_log(text)
    tail = [ln for ln in text.splitlines() if ln.strip()][-3:]
    info = {"adapter": log["adapter"], "log_tail": tail}
    if rc == 0 and "PROBE-OK" in text:
        res = (True, "", info)
    elif log["no_adapter"]:
        res = (False, NO_ADAPTER, info)
    elif rc is None:
        res = (False, f"GPU accelerator probe hung for {timeout:.0f} s", info)
    else:
        why = next((ln.strip() for ln in reversed(tail) if "rror" in ln), tail[-1].strip() if tail else f"exit {rc}")
        res = (False, f"GPU accelerator unusable here: {why[:200]}", info)
    _probe_cache[key] = res
    return res


def tiny_add_model() -> bytes:
    """A TFLite flatbuffer of one ADD (y = x + x, x of shape [1, 4]): what the probe compiles."""
    import flatbuffers
    from ai_edge_litert import schema_py_generated as s
    m = s.ModelT()
    m.version, m.buffers = 3, [s.BufferT()]
    code = s.OperatorCodeT()
    code.builtinCode = code.deprecatedBuiltinCode = s.BuiltinOperator.ADD
    code.version = 1
    m.operatorCodes = [code]
    tensors = []
    for name in ("x", "y"):
        t = s.TensorT()
        t.shape, t.type, t.buffer, t.name = [1, 4], s.TensorType.FLOAT32, 0, name
        tensors.append(t)
    op = s.OperatorT()
    op.opcodeIndex, op.inputs, op.outputs = 0, [0, 0], [1]
    op.builtinOptionsType, op.builtinOptions = s.BuiltinOptions.AddOptions, s.AddOptionsT()
    g = s.SubGraphT()
    g.tensors, g.inputs, g.outputs, g.operators = tensors, [0], [1], [op]
    m.subgraphs = [g]
    b = flatbuffers.Builder(1024)
    b.Finish(m.Pack(b), file_identifier=b"TFL3")
    return bytes(b.Output())


def _probe_main() -> int:
    from ai_edge_litert.compiled_model import CompiledModel
    from ai_edge_litert.hardware_accelerator import HardwareAccelerator
    cm = CompiledModel.from_buffer(tiny_add_model(), hardware_accel=HardwareAccelerator.GPU)
    ins, outs = cm.create_input_buffers(0), cm.create_output_buffers(0)
    ins[0].write(np.arange(4, dtype=np.float32))
    cm.run_by_index(0, ins, outs)
    y = outs[0].read(4, np.float32)
    if not np.array_equal(y, np.arange(4, dtype=np.float32) * 2):
        print(f"probe: wrong result {y.tolist()}", file=sys.stderr)
        return 1
    sys.stderr.flush()
    print(f"PROBE-OK fully_accelerated={cm.is_fully_accelerated()}", flush=True)
    return 0


class _IO:
    """One signature tensor: its name, buffer, element count, shape, dtype and quantization (``_Tensor``)."""
    __slots__ = ("name", "buf", "size", "shape", "dtype", "q")

    def __init__(self, name: str, buf, detail: dict, q: _Tensor):
        self.name, self.buf, self.q = name, buf, q
        self.shape = tuple(int(s) for s in detail["shape"])
        self.size = int(np.prod(self.shape)) if self.shape else 1
        self.dtype = np.dtype(detail["dtype"])


class LiteRTGPUBackend:
    """The GPU accelerator at the delegate's default precision (module docstring)."""
    name = "litert-gpu"
    formats = ("tflite",)
    python = None
    enforce_f32 = False
    # the delegate's default fp16 arithmetic is an app's setting, not the file's: its rows show how far it moves
    # each output against the file's bounds, and the fp32-arithmetic rows (litert-gpu-f32) are the ones gated
    advisory_accuracy = "the GPU delegate's default fp16 arithmetic (litert-gpu-f32 rows are gated)"
    # Mesa's llvmpipe: no phone's GPU latency; out of the frame budget (harness.timing.budget) unless a device
    # profile counts it
    emulated = True
    # 25-400 ms an inference on llvmpipe: a few timed runs, one repeat, 8 samples per set (harness.timing.plan)
    latency_protocol = {"warmup_runs": 2, "warmup_s": 0.0, "min_runs": 5, "min_s": 0.0, "max_s": 1.5, "block": 5}
    max_repeats = 1
    eval_n = 8
    rotation_every = 7         # harness.timing.rotating_rows: an emulated device, each file once in 7 nightlies

    def __init__(self):
        self._cm = None
        self._profile: dict | None = None
        self._in: list[_IO] = []
        self._out: list[_IO] = []

    def version(self) -> str:
        return importlib.metadata.version("ai-edge-litert")

    def available(self) -> tuple[bool, str]:
        spec = importlib.util.find_spec("ai_edge_litert")
        if spec is None:
            return False, "ai-edge-litert not installed (pip install ai-edge-litert)"
        where = spec.submodule_search_locations or ()
        if not any((Path(p) / "libLiteRtWebGpuAccelerator.so").is_file() for p in where):
            return False, "ai-edge-litert without its GPU accelerator (libLiteRtWebGpuAccelerator.so)"
        ok, why, _info = probe()
        return ok, why

    def device_key(self) -> str:
        """The adapter and Vulkan driver the rows ran on (kept outputs are keyed on it)."""
        _ok, _why, info = probe()
        return f"{info.get('adapter') or '?'}|{vulkan_driver(info.get('adapter')).get('driver') or '?'}"

    def _options(self, accel, threads: int):
        from ai_edge_litert.options import CpuOptions, GpuOptions, Options
        return Options(hardware_accelerators=accel, cpu_options=CpuOptions(num_threads=int(threads)),
                       gpu_options=GpuOptions(enforce_f32=self.enforce_f32))

    def _compile(self, path: Path, threads: int):
        """GPU alone, else (ops refused) GPU + CPU: ``(model, fallback error or None, native log, compile ms)``."""
        from ai_edge_litert.compiled_model import CompiledModel
        from ai_edge_litert.hardware_accelerator import HardwareAccelerator as HA
        from harness.backends.opencl_opencv import _CaptureNativeOutput
        t0 = time.perf_counter()
        with _CaptureNativeOutput() as cap:
            try:
                cm, refused = CompiledModel.from_file(str(path), options=self._options(HA.GPU, threads)), None
            except RuntimeError as e:
                refused = " ".join(str(e).split())
                cm = None
        log = cap.text
        if cm is None:
            if gpu_graph.parse_delegate_log(log)["no_adapter"]:
                raise RuntimeError(f"{NO_ADAPTER} (Dawn: No adapters found)")
            if "not accelerated" not in refused:
                raise RuntimeError(f"GPU accelerator cannot compile {path.name}: {refused[:300]}")
            with _CaptureNativeOutput() as cap2:
                cm = CompiledModel.from_file(str(path), options=self._options(HA.GPU | HA.CPU, threads))
            log += cap2.text
        return cm, refused, log, (time.perf_counter() - t0) * 1e3

    def load(self, path: Path, threads: int) -> None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: model file not found")
        runtime_dir()
        # Mesa's llvmpipe runs the shaders on LP_NUM_THREADS cores (default: all): the row's thread count, so a
        # 1-thread row timed beside another (harness.timing.plan.pass_plan) takes one core, not both
        os.environ["LP_NUM_THREADS"] = str(int(threads))
        cm, refused, log, compile_ms = self._compile(path, threads)
        self._bind(cm, path)
        self._cm, self._path = cm, path
        from harness.backends.opencl_opencv import _CaptureNativeOutput
        with _CaptureNativeOutput() as cap:          # one run: Dawn reports a pipeline it could not build here
            self.run({t.name: np.zeros(t.shape, np.float32) for t in self._in})
        bad = _INVALID_SHADER.search(log + cap.text)
        if bad:
            how = ("enforce_f32" if self.enforce_f32 else "default precision") + (", GPU+CPU" if refused else "")
            raise RuntimeError(f"unsupported: LiteRT {self.version()} GPU ({how}) built an invalid WebGPU shader for "
                               f"this graph, its outputs would be stale: {bad.group(0).strip()[:240]}")
        self._profile = self._evidence(cm, path, refused, log, compile_ms)

    def _bind(self, cm, path: Path) -> None:
        """Input/output buffers in signature order, with the quantization of each tensor (from the interpreter)."""
        from ai_edge_litert.interpreter import Interpreter
        it = Interpreter(model_path=str(path))
        by_index = {int(d["index"]): d for d in [*it.get_input_details(), *it.get_output_details()]}
        self._sig_key = next(iter(cm.get_signature_list()))
        sig = cm.get_signature_list()[self._sig_key]
        self._sig = cm.get_signature_index(self._sig_key) if cm.get_num_signatures() > 1 else 0
        in_det, out_det = cm.get_input_tensor_details(self._sig_key), cm.get_output_tensor_details(self._sig_key)

        def ios(names, details, bufs):
            return [_IO(n, b, details[n], _Tensor(n, by_index.get(int(details[n]["index"]), details[n])))
                    for n, b in zip(names, bufs)]
        self._in = ios(sig["inputs"], in_det, cm.create_input_buffers(self._sig))
        self._out = ios(sig["outputs"], out_det, cm.create_output_buffers(self._sig))

    def _evidence(self, cm, path: Path, refused: str | None, log: str, compile_ms: float) -> dict:
        info = gpu_graph.parse_delegate_log(log)
        adapter = info["adapter"] or probe()[2].get("adapter")
        nodes = gpu_graph.graph_nodes(path)
        fully = refused is None and bool(cm.is_fully_accelerated())
        if fully:
            place = {"ops": len(nodes), "gpu_ops": len(nodes), "cpu_ops": 0, "counts_match": True, "refused_ops": {},
                     "cpu_op_types": {}, "partitions": {"gpu": 1, "cpu": 0}, "gpu_capable_partitions": 1}
        else:
            place = gpu_graph.placement(nodes, info["refused"], info["gpu_ops"], info["cpu_ops"])
        fields = gpu_graph.adapter_fields(adapter)
        return {"gpu_delegate": {
            "accelerator": "LiteRT GPU (ML Drift, WebGPU)", "compiled_for": "GPU" if refused is None else "GPU+CPU",
            "fully_delegated": fully, "gpu_only_error": refused, **place,
            "refused_op_types": info["refused"], "adapter": adapter, "device": fields.get("name"),
            "adapter_type": fields.get("adapter_type"), "graphics_api": fields.get("backend"),
            "emulated": (fields.get("adapter_type") or "").startswith("CPU") or fields.get("arch") == "software",
            **vulkan_driver(fields.get("name")),
            "precision": ("fp32 arithmetic (GpuOptions.enforce_f32)" if self.enforce_f32
                          else "the delegate's default (fp16 arithmetic)"),
            "arithmetic": "fp32" if self.enforce_f32 else "fp16",
            "compile_ms": round(compile_ms, 2), "XDG_RUNTIME_DIR": os.environ.get("XDG_RUNTIME_DIR"),
            "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS"),
            "delegate_log": info["lines"],
        }}

    def input_meta(self) -> list[tuple[str, tuple[int, ...], str]]:
        return [(t.name, t.shape, "float32" if t.q.scale is not None else t.dtype.name)
                for t in sorted(self._in, key=lambda t: _natural_key(t.name))]

    def output_names(self) -> list[str]:
        return [t.name for t in sorted(self._out, key=lambda t: _natural_key(t.name))]

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Inputs written, the graph run, every output read back (the read waits for the device)."""
        for t in self._in:
            t.buf.write(t.q.quantize(inputs[t.name]).reshape(-1))
        self._cm.run_by_index(self._sig, [t.buf for t in self._in], [t.buf for t in self._out])
        return {t.name: t.q.dequantize(t.buf.read(t.size, t.dtype).reshape(t.shape)) for t in self._out}

    def profile(self) -> dict | None:
        return self._profile


class LiteRTGPUF32Backend(LiteRTGPUBackend):
    """The GPU accelerator with fp32 arithmetic (``GpuOptions.enforce_f32``)."""
    name = "litert-gpu-f32"
    enforce_f32 = True
    advisory_accuracy = None
