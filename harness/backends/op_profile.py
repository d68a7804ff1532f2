"""Per-op time profiles, in the worker, of a loaded backend; one shape for every runtime.

A profile is ``{"method": str, "unit_ms": "thread CPU" | "wall", "total_ms": float,
"ops": [{"name", "type", "ms"}], "by_type": {type: ms}}``: ``ops`` in execution order,
``type`` the runtime's op type (TFLite ops keyed like ``quantization.export_tflite.op_counts``,
``CONV_2D[int8]``), ``ms`` per inference. What each runtime gives:

* LiteRT (XNNPACK): no profiler reachable from Python (``benchmark_model
  --enable_op_profiling`` is a C++ binary no pip package ships). :func:`tflite_prefix_profile`
  times the model cut after each op (``ai_edge_litert.tools.flatbuffer_utils``), interleaved
  rounds, thread CPU time at 1 thread (robust to other work on the cores); an op's time is the
  difference of consecutive prefixes. XNNPACK fuses ops (a PAD into the next conv), and a prefix
  that ends on the first of a pair pays for it unfused, so the next difference comes out negative:
  the pair's time then goes to the second op (``"fused"`` names the first, left at 0). The sum is
  the whole model's time.
* ONNX Runtime: its own profiler (``SessionOptions.enable_profiling``), node kernel times.
* OpenCV DNN: ``net.getPerfProfile()`` per-layer times.
* torch: ``torch.profiler``, self CPU time per aten op.
* tflite-runtime (its venv has no flatbuffer tools) and tinygrad (the JIT replays its kernels
  as one batch, with no per-kernel timing without a synchronizing debug mode): none.

numpy only at import time (the worker of a side venv imports this module too).
"""
from __future__ import annotations

import json
import os
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Callable

import numpy as np

TOP_N = 12


def profile_summary(method: str, ops: list[dict], unit: str) -> dict:
    """The common profile shape from ``[{"name", "type", "ms"}]`` (pure)."""
    by_type: dict[str, float] = defaultdict(float)
    for o in ops:
        by_type[o["type"]] += o["ms"]
    return {"method": method, "unit_ms": unit, "total_ms": round(sum(o["ms"] for o in ops), 4),
            "ops": [{**o, "ms": round(o["ms"], 4)} for o in ops],
            "by_type": {k: round(v, 4) for k, v in sorted(by_type.items(), key=lambda kv: -kv[1])}}


def _clock(threads: int) -> tuple[Callable[[], int], str]:
    """Thread CPU time at one thread (a preempted run does not count), wall time otherwise."""
    return (time.thread_time_ns, "thread CPU") if threads == 1 else (time.perf_counter_ns, "wall")


def interleaved_min_median(calls: list[Callable[[], object]], clock, budget_s: float, inner: int = 5,
                           min_rounds: int = 3, max_rounds: int = 25) -> list[float]:
    """Per call, the median over interleaved rounds of the fastest of ``inner`` runs (ms)."""
    rounds: list[list[float]] = []
    t_end = time.perf_counter() + budget_s
    while len(rounds) < max_rounds and (len(rounds) < min_rounds or time.perf_counter() < t_end):
        row = []
        for fn in calls:
            best = None
            for _ in range(inner):
                t0 = clock()
                fn()
                dt = clock() - t0
                best = dt if best is None or dt < best else best
            row.append(best / 1e6)
        rounds.append(row)
    return [float(v) for v in np.median(np.asarray(rounds), axis=0)]


def tflite_prefix_profile(path: str | Path, interpreter_cls, threads: int, set_inputs: Callable,
                          budget_s: float = 3.0) -> dict | None:
    """Per-op times of a TFLite file by prefix differences (see the module docstring).
    ``set_inputs(interpreter)`` feeds a prefix model (same input tensors as the file)."""
    try:
        import flatbuffers
        from ai_edge_litert import schema_py_generated as schema
        from ai_edge_litert.tools import flatbuffer_utils as fu
    except ImportError:
        return None
    names = {v: k for k, v in vars(schema.BuiltinOperator).items() if not k.startswith("_")}
    types = {v: k.lower() for k, v in vars(schema.TensorType).items() if not k.startswith("_")}
    base = fu.read_model_from_bytearray(Path(path).read_bytes())
    if len(base.subgraphs) != 1:
        return None
    for b in base.buffers:      # numpy buffers pack as one vector each (bytes pack byte by byte: seconds)
        if isinstance(b.data, (bytes, bytearray)):
            b.data = np.frombuffer(b.data, np.uint8)
    sg = base.subgraphs[0]
    all_ops, outputs, base.signatureDefs = list(sg.operators), list(sg.outputs), []
    def constant(t: int) -> bool:
        buf = base.buffers[sg.tensors[t].buffer]
        return (buf.data is not None and len(buf.data) > 0) or bool(getattr(buf, "size", 0))
    labels, invokes = [], []
    for k, op in enumerate(all_ops):
        if all(constant(i) for i in op.inputs if i >= 0):
            # an op on weights only (fp16 weights' DEQUANTIZE): XNNPACK folds it at load and refuses a model
            # that ends on it; it costs nothing per inference
            invokes.append(None)
        else:
            sg.operators, sg.outputs = all_ops[:k + 1], list(op.outputs)
            builder = flatbuffers.Builder(1024)
            builder.Finish(base.Pack(builder), file_identifier=b"TFL3")
            it = interpreter_cls(model_content=bytes(builder.Output()), num_threads=threads)
            it.allocate_tensors()
            set_inputs(it)
            it.invoke()
            invokes.append(it.invoke)
        oc = base.operatorCodes[op.opcodeIndex]
        kind = names.get(max(oc.builtinCode, oc.deprecatedBuiltinCode), "CUSTOM")
        dtypes = {types.get(sg.tensors[i].type, "?") for i in op.inputs if i >= 0} - {"int32"}
        out = sg.tensors[op.outputs[0]]
        labels.append((f"{k}:{kind} {list(out.shape)}", kind if dtypes <= {"float32"} else
                       f"{kind}[{','.join(sorted(dtypes))}]"))
    sg.operators, sg.outputs = all_ops, outputs
    clock, unit = _clock(threads)
    timed = interleaved_min_median([f for f in invokes if f is not None], clock, budget_s)
    cum, it_t, last = [], iter(timed), 0.0
    for f in invokes:
        last = next(it_t) if f is not None else last
        cum.append(last)
    diffs = np.diff(np.concatenate([[0.0], cum]))
    ops = [{"name": n, "type": t, "ms": float(d)} for (n, t), d in zip(labels, diffs)]
    for k in range(1, len(ops)):
        # a prefix ending on an earlier op paid for it unfused (a PAD that XNNPACK folds into the next conv;
        # ops on weights only in between cost 0): the pair's time goes to op k, the other is marked fused
        j = k - 1
        while j > 0 and ops[j]["ms"] == 0.0:
            j -= 1
        if ops[k]["ms"] < 0 and ops[j]["ms"] > 0:
            ops[k]["ms"] += ops[j]["ms"]
            ops[k]["fused"] = ops[j]["name"]
            ops[j]["ms"] = 0.0
    return profile_summary("prefix differences of the model cut after each op (XNNPACK as delegated)", ops, unit)


def ort_profile(path: str | Path, threads: int, feed: dict, budget_s: float = 1.5) -> dict:
    """Node kernel times from ONNX Runtime's profiler (mean per run)."""
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    so.enable_profiling = True
    so.profile_file_prefix = os.path.join(tempfile.gettempdir(), f"bb-ort-{os.getpid()}")
    sess = ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
    outs = [o.name for o in sess.get_outputs()]
    for _ in range(3):
        sess.run(outs, feed)
    n, t_end = 0, time.perf_counter() + budget_s
    while n < 10 or (time.perf_counter() < t_end and n < 500):
        sess.run(outs, feed)
        n += 1
    prof = Path(sess.end_profiling())
    try:
        events = json.loads(prof.read_text())
    finally:
        prof.unlink(missing_ok=True)
    per: dict[str, list] = {}
    order: list[str] = []
    for ev in events:
        if ev.get("cat") != "Node" or not str(ev.get("name", "")).endswith("_kernel_time"):
            continue
        name = ev["name"][: -len("_kernel_time")]
        if name not in per:
            per[name] = [ev.get("args", {}).get("op_name", "?"), []]
            order.append(name)
        per[name][1].append(float(ev.get("dur", 0)) / 1e3)
    # the first 3 (warm-up) runs are in the file too: keep each node's last n samples
    ops = [{"name": nm, "type": per[nm][0], "ms": float(np.mean(per[nm][1][-n:]))} for nm in order]
    return profile_summary("ONNX Runtime profiler (node kernel time, mean per run)", ops, "wall")


def layer_profile(per_layer_ms: dict[str, float], layer_types: dict[str, str], method: str) -> dict:
    """A profile from per-layer times (OpenCV DNN's getPerfProfile)."""
    ops = [{"name": n, "type": layer_types.get(n, "?"), "ms": float(ms)} for n, ms in per_layer_ms.items() if ms > 0]
    return profile_summary(method, ops, "wall")


def torch_profile(call: Callable[[], object], budget_s: float = 1.0) -> dict:
    """Self CPU time per aten op over a few runs of ``call`` (torch.profiler)."""
    from torch.profiler import ProfilerActivity, profile
    for _ in range(3):
        call()
    n, t_end = 0, time.perf_counter() + budget_s
    with profile(activities=[ProfilerActivity.CPU]) as p:
        while n < 5 or (time.perf_counter() < t_end and n < 200):
            call()
            n += 1
    ops = [{"name": e.key, "type": e.key, "ms": e.self_cpu_time_total / 1e3 / n}
           for e in p.key_averages() if e.self_cpu_time_total > 0]
    ops.sort(key=lambda o: -o["ms"])
    return profile_summary("torch.profiler (self CPU time per aten op, mean per run)", ops, "wall")


def top_ops(profile: dict, n: int = TOP_N) -> list[dict]:
    """The ``n`` slowest ops of a profile (pure)."""
    return sorted(profile.get("ops", []), key=lambda o: -o["ms"])[:n]
