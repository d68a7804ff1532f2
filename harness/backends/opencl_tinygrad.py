"""tinygrad on an OpenCL device (backend "opencl-tinygrad"; ONNX only).

``DEV=CL`` (tinygrad >= 0.12 picks its device from ``DEV``; it opens platform 0
and its GPU devices, else the platform's default device, indexed ``CL:<n>``),
``tinygrad.nn.onnx.OnnxRunner`` over the file, the call wrapped in ``TinyJit``
so that steady-state runs replay the captured kernels. ``DEV`` and the kernel
cache (``CACHEDB`` under ``.cache/opencl/tinygrad``) are set in :meth:`load`
before tinygrad is imported.

Proof of device: the device tinygrad opened (name from ``clGetDeviceInfo``),
the device of every output tensor, the kernels executed on the first run
(``GlobalCounters.kernel_count``) and the kernels the JIT captured and replays
(with their device).
"""
from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from harness.backends import opencl_device as cld


def _tinygrad_device(dev: cld.CLDevice, devices: list[cld.CLDevice]) -> str | None:
    """tinygrad's name for ``dev`` ("CL" / "CL:n"), or None when tinygrad cannot open it."""
    if dev.platform_index != 0:
        return None
    plat0 = [d for d in devices if d.platform_index == 0]
    gpus = [d for d in plat0 if d.device_type == "GPU"]
    pool = gpus if gpus else plat0[:1]
    if dev not in pool:
        return None
    i = pool.index(dev)
    return "CL" if i == 0 else f"CL:{i}"


class OpenCLTinygradBackend:
    name = "opencl-tinygrad"
    # slow on PoCL's CPU device (25-230 ms per landmark inference): a time-bounded latency row and a
    # smaller accuracy set (harness.timing.plan)
    latency_protocol = {"warmup_runs": 2, "warmup_s": 0.0, "min_runs": 10, "min_s": 0.2, "max_s": 1.5, "block": 5}
    eval_n = 64
    rotation_every = 7         # harness.timing.rotating_rows: PoCL emulates the device, each file once in 7 nightlies
    # each worker imports the ONNX graph, compiles and captures the JIT again: 4-16 s before the first timed
    # run, against 13-60 ms per inference; two interleaved repeats instead of three
    max_repeats = 2
    cold_timeout = 300.0       # a file's first import, compile and JIT capture here (cold kernel cache): >60 s
    formats = ("onnx",)
    python = None

    def __init__(self, device: str | None = None):
        self.device_spec = device
        self._profile: dict | None = None

    def version(self) -> str:
        try:
            return importlib.metadata.version("tinygrad")
        except importlib.metadata.PackageNotFoundError:
            return "unknown"

    def _resolve(self) -> tuple[cld.CLDevice | None, str | None, str]:
        devices, reason = cld.list_devices()
        if not devices:
            return None, None, reason
        dev, reason = cld.pick_device(self.device_spec, devices)
        if dev is None:
            return None, None, reason
        tg = _tinygrad_device(dev, devices)
        if tg is None:
            return None, None, (f"tinygrad's CL runtime opens only platform 0's GPUs or its default device, "
                                f"not {dev.device!r} on platform {dev.platform_index}")
        return dev, tg, ""

    def device_key(self) -> str:
        """The OpenCL device and driver this backend runs on (kept outputs are keyed on it)."""
        return cld.device_key(self.device_spec)

    def available(self) -> tuple[bool, str]:
        if importlib.util.find_spec("tinygrad") is None:
            return False, "tinygrad not installed"
        dev, _tg, reason = self._resolve()
        return (dev is not None), reason

    def load(self, path: Path, threads: int) -> None:
        path = Path(path)
        dev, tg_dev, reason = self._resolve()
        if dev is None:
            raise RuntimeError(reason)
        late = "tinygrad" in sys.modules
        os.environ["DEV"] = tg_dev
        cache = cld.configure_cache_env()
        thread_env = cld.configure_threads(threads)
        from tinygrad import Device, Tensor, TinyJit
        from tinygrad.helpers import GlobalCounters
        from tinygrad.nn.onnx import OnnxRunner

        self._Tensor = Tensor
        t0 = time.perf_counter()
        jit_file = self._jit_file(path, dev, threads)
        cached = self._load_jit(jit_file)
        if cached is None:
            try:
                runner = OnnxRunner(path)
            except NotImplementedError as e:
                raise RuntimeError(f"unsupported: tinygrad {self.version()} ONNX import: {e}") from e
            runner.to(tg_dev)
            self._inputs = list(runner.graph_inputs)
            self._input_shapes = {n: tuple(d if isinstance(d, int) else -1 for d in runner.graph_inputs[n].shape)
                                  for n in self._inputs}
            self._outputs = list(runner.graph_outputs)
            outputs = self._outputs

            def step(**feeds):
                outs = runner(feeds)
                return tuple(outs[n].contiguous().realize() for n in outputs)

            self._jit = TinyJit(step)
        else:
            self._jit, self._inputs, self._input_shapes, self._outputs = cached
        opened = Device[tg_dev]
        load_ms = (time.perf_counter() - t0) * 1e3

        rng = np.random.default_rng(0)
        example = {n: rng.random([max(1, int(d)) if d > 0 else 1 for d in self._input_shapes[n]], dtype=np.float32)
                   for n in self._inputs}
        GlobalCounters.reset()
        t1 = time.perf_counter()
        try:
            first = self.run(example)
        except NotImplementedError as e:
            raise RuntimeError(f"unsupported: tinygrad {self.version()} cannot run this ONNX graph: {e}") from e
        compile_ms = (time.perf_counter() - t1) * 1e3
        first_kernels = GlobalCounters.kernel_count
        GlobalCounters.reset()
        t2 = time.perf_counter()
        self.run(example)  # second call: the JIT captures the kernels
        capture_ms = (time.perf_counter() - t2) * 1e3
        if cached is None:
            self._save_jit(jit_file)
        self._jit_cache = {"file": str(jit_file), "hit": cached is not None}
        self._run_t = {"load_ms": load_ms, "compile_ms": compile_ms, "jit_capture_ms": capture_ms}
        self._first_kernels = first_kernels
        self._opened = opened
        self._first_outputs = first
        self._env = {"DEV": tg_dev, "cache_env": cache, "thread_env": thread_env, "env_set_after_import": late}
        self._dev = dev

    def _jit_file(self, path: Path, dev, threads: int) -> Path:
        """Where the captured JIT of this file on this device and thread count is kept: a worker that finds
        it skips tinygrad's ONNX import, scheduling and compile (8-20 s for the landmark model) and
        replays the same kernels."""
        import hashlib
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()[:24]
        dev_id = hashlib.sha256(f"{dev.platform}|{dev.device}|{dev.driver_version}".encode()).hexdigest()[:12]
        return cld.kernel_cache_dir() / "tinygrad" / "jit" / f"{digest}-{self.version()}-{dev_id}-t{threads}.pkl"

    def _load_jit(self, jit_file: Path):
        import pickle
        try:
            with open(jit_file, "rb") as f:
                return pickle.load(f)
        except Exception:      # none yet, from another tinygrad build, or cut short: built again below
            return None

    def _save_jit(self, jit_file: Path) -> None:
        import pickle

        from models.atomic import atomic_write
        try:
            jit_file.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(jit_file, pickle.dumps((self._jit, self._inputs, self._input_shapes, self._outputs)))
        except Exception:      # no cache then; the row is measured all the same
            pass

    def input_meta(self) -> list[tuple[str, tuple[int, ...], str]]:
        return [(n, self._input_shapes[n], "float32") for n in self._inputs]

    def output_names(self) -> list[str]:
        return list(self._outputs)

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        feeds = {n: self._Tensor(np.ascontiguousarray(inputs[n], dtype=np.float32)).realize() for n in self._inputs}
        outs = self._jit(**feeds)
        self._out_devices = [o.device for o in outs]
        return {n: o.numpy() for n, o in zip(self._outputs, outs)}

    def _jit_kernels(self) -> list[tuple[str, str]]:
        """(kernel name, target device) of each compiled program the JIT replays."""
        from tinygrad.helpers import ansistrip
        from tinygrad.uop.ops import Ops

        captured = self._jit.captured
        if captured is None:
            return []
        out = []
        for call in captured.linear.src:
            fn = call.src[0] if call.src else None
            if fn is None or fn.op is not Ops.PROGRAM:
                continue
            info = fn.arg
            out.append((ansistrip(str(info.name)), str(getattr(info.target, "device", "") or "?")))
        return out

    def profile(self) -> dict | None:
        if not hasattr(self, "_dev"):
            return None
        dev, opened = self._dev, self._opened
        captured = self._jit_kernels()
        kdevs = Counter(d for _n, d in captured)
        names = [n for n, _d in captured]
        opened_name = getattr(opened, "device_name", "")
        out_on_cl = all(str(d).split(":")[0] == "CL" for d in self._out_devices)
        jit_on_cl = bool(captured) and all(d.split(":")[0] == "CL" for d in kdevs)
        ran = bool(out_on_cl and jit_on_cl and opened_name == dev.device and self._first_kernels > 0)
        return {
            **dev.summary(),
            "opencl_version": dev.opencl_version,
            "ran_on_opencl": ran,
            "compile_ms": round(self._run_t["compile_ms"], 3),
            "load_ms": round(self._run_t["load_ms"], 3),
            "target": self._env["DEV"],
            "precision": "fp32",
            "kernel_cache": {"dir": str(cld.kernel_cache_dir()), **self._env["cache_env"]},
            "evidence": {
                "tinygrad_device": self._env["DEV"],
                "tinygrad_opened_device": opened_name,
                "tinygrad_driver_version": getattr(opened, "driver_version", ""),
                "output_devices": [str(d) for d in self._out_devices],
                "kernels_first_run": self._first_kernels,
                "jit_captured_kernels": len(captured),
                "jit_kernel_devices": dict(kdevs),
                "jit_kernel_names": names[:50],
                "jit_capture_ms": round(self._run_t["jit_capture_ms"], 3),
                "jit_cache": self._jit_cache,
                "thread_env": self._env["thread_env"],
                "env_set_after_import": self._env["env_set_after_import"],
            },
        }
