"""Roofline numbers: work per model from the ONNX graph, the machine's peak, % of peak per row.

FLOPs are counted per node after ONNX shape inference: Conv/ConvInteger/QLinearConv
and MatMul/MatMulInteger/QLinearMatMul/Gemm as 2 x multiply-adds, elementwise ops
as one op per output element, normalisations and reductions as a few ops per input
element. Bytes moved = every weight read once + every activation tensor (graph
inputs included) written once and read once; a lower bound on real traffic.

The peak is measured, not looked up: a short torch matmul burst in fp32 and in
int8 (``torch._int_mm``, or ONNX Runtime's MatMulInteger where that is missing)
per thread count, and a large tensor copy for memory bandwidth.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

ELEMENTWISE = {
    "Add", "Sub", "Mul", "Div", "Pow", "Sqrt", "Reciprocal", "Exp", "Log", "Neg", "Abs", "Relu", "LeakyRelu",
    "PRelu", "Sigmoid", "HardSigmoid", "HardSwish", "Tanh", "Erf", "Gelu", "FastGelu", "QuickGelu", "Clip", "Max",
    "Min", "Where", "Equal", "Greater", "Less", "Not", "And", "Or", "Elu", "Selu", "Softplus", "Mish", "Sin", "Cos",
    "QuantizeLinear", "DequantizeLinear", "DynamicQuantizeLinear", "Floor", "Ceil", "Round", "Sign",
}
# ops per input element for normalisations / reductions / pools
PER_INPUT = {
    "ReduceMean": 1, "ReduceSum": 1, "ReduceMax": 1, "ReduceMin": 1, "ReduceL2": 2, "ReduceSumSquare": 2,
    "Softmax": 3, "LogSoftmax": 4, "LayerNormalization": 5, "SimplifiedLayerNormalization": 4,
    "BatchNormalization": 2, "InstanceNormalization": 5, "GroupNormalization": 5,
    "GlobalAveragePool": 1, "GlobalMaxPool": 1, "AveragePool": 1, "MaxPool": 1,
}
MATMUL = {"MatMul", "MatMulInteger", "QLinearMatMul", "MatMulNBits", "DynamicQuantizeMatMul"}
CONV = {"Conv", "ConvInteger", "QLinearConv"}
_DTYPE_BYTES = {1: 4, 2: 1, 3: 1, 4: 2, 5: 2, 6: 4, 7: 8, 9: 1, 10: 2, 11: 8, 12: 4, 13: 8, 16: 2}


def _shapes(model) -> dict[str, tuple[list[int], int]]:
    """name -> (shape with unknown dims as 1, elem_type) for every typed value in the graph."""
    import onnx

    try:
        model = onnx.shape_inference.infer_shapes(model, strict_mode=False)
    except Exception:  # contrib ops shape inference does not know: keep what the file declares
        pass
    g = model.graph
    out: dict[str, tuple[list[int], int]] = {}
    for vi in list(g.input) + list(g.value_info) + list(g.output):
        t = vi.type.tensor_type
        if not t.HasField("shape"):
            continue
        out[vi.name] = ([d.dim_value if d.HasField("dim_value") and d.dim_value > 0 else 1 for d in t.shape.dim],
                        t.elem_type)
    for init in g.initializer:
        out[init.name] = (list(init.dims), init.data_type)
    return out


def _numel(shape: list[int] | None) -> int:
    return int(np.prod(shape)) if shape is not None else 0


def count_onnx(path: str | Path) -> dict:
    """``{"flops", "weight_bytes", "activation_bytes", "bytes", "intensity", "by_op": {op: flops}, "uncounted"}``."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    shapes = _shapes(model)
    g = model.graph
    inits = {i.name for i in g.initializer}
    weight_bytes = sum(numpy_helper.to_array(i).nbytes for i in g.initializer)
    for n in g.node:
        if n.op_type == "Constant":
            for a in n.attribute:
                if a.name == "value":
                    weight_bytes += numpy_helper.to_array(a.t).nbytes

    def shape(name):
        return shapes.get(name, (None, 0))[0]

    def nbytes(name):
        s, et = shapes.get(name, (None, 0))
        return _numel(s) * _DTYPE_BYTES.get(et, 4) if s is not None else 0

    by_op: dict[str, int] = {}
    uncounted: set[str] = set()
    activation_bytes = sum(nbytes(i.name) for i in g.input if i.name not in inits)
    for n in g.node:
        op = n.op_type
        outs = [o for o in n.output if o]
        activation_bytes += sum(nbytes(o) for o in outs)
        out_shape = shape(outs[0]) if outs else None
        f = 0
        if op in MATMUL:
            a = shape(n.input[0])
            if out_shape is not None and a:
                f = 2 * _numel(out_shape) * a[-1]
            else:
                uncounted.add(op)
        elif op == "Gemm":
            a = shape(n.input[0])
            trans_a = next((at.i for at in n.attribute if at.name == "transA"), 0)
            if out_shape is not None and a and len(a) == 2:
                k = a[0] if trans_a else a[1]
                f = 2 * _numel(out_shape) * k + (_numel(out_shape) if len(n.input) > 2 else 0)
            else:
                uncounted.add(op)
        elif op in CONV:
            w_idx = 3 if op == "QLinearConv" else 1
            w = shape(n.input[w_idx]) if len(n.input) > w_idx else None
            if out_shape is not None and w:
                # out elements x (Cin/group x kernel) multiply-adds; w = [Cout, Cin/g, *k]
                f = 2 * _numel(out_shape) * _numel(w[1:])
            else:
                uncounted.add(op)
        elif op in ELEMENTWISE:
            f = _numel(out_shape)
        elif op in PER_INPUT:
            f = PER_INPUT[op] * _numel(shape(n.input[0]))
        if f:
            by_op[op] = by_op.get(op, 0) + int(f)
    flops = sum(by_op.values())
    total_bytes = weight_bytes + 2 * activation_bytes
    return {"flops": int(flops), "weight_bytes": int(weight_bytes), "activation_bytes": int(activation_bytes),
            "bytes": int(total_bytes), "intensity": flops / total_bytes if total_bytes else None,
            "by_op": by_op, "uncounted": sorted(uncounted)}


def variant_costs(artifact_dir: str | Path, manifest: dict) -> dict[str, dict]:
    """Cost per variant name, plus ``"<model>.torch.fp32"`` for the torch reference.

    ONNX variants are counted from their own graph. TFLite variants and the torch
    reference take FLOPs and activations from the model's fp32 ONNX graph, with the
    variant's file size as its weight bytes (activations at 1 byte for int8-static).
    """
    artifact_dir = Path(artifact_dir)
    costs: dict[str, dict] = {}
    fp32_onnx: dict[str, dict] = {}
    for v in manifest.get("variants", []):
        if v.get("format") == "onnx":
            try:
                costs[v["name"]] = c = count_onnx(artifact_dir / v["path"])
            except Exception as e:  # unreadable graph: the row keeps gflops None, the reason is kept
                costs[v["name"]] = {"error": f"{type(e).__name__}: {e}"}
                continue
            if v.get("precision") == "fp32" and not v.get("release"):
                fp32_onnx[v["model"]] = c
    for v in manifest.get("variants", []):
        ref = fp32_onnx.get(v["model"])
        # an imported file (its own "release") is another network: our graph's FLOPs say nothing of it
        if v.get("format") != "onnx" and ref is not None and not v.get("release"):
            act = ref["activation_bytes"] // (4 if v.get("precision") == "int8-static" else 1)
            wb = int(v.get("bytes") or ref["weight_bytes"])
            costs[v["name"]] = _derived(ref, wb, act)
    for model, ref in fp32_onnx.items():
        costs[f"{model}.torch.fp32"] = dict(ref)
    return costs


def _derived(ref: dict, weight_bytes: int, activation_bytes: int) -> dict:
    total = weight_bytes + 2 * activation_bytes
    return {"flops": ref["flops"], "weight_bytes": weight_bytes, "activation_bytes": activation_bytes,
            "bytes": total, "intensity": ref["flops"] / total if total else None, "by_op": ref["by_op"],
            "uncounted": ref["uncounted"], "derived_from_onnx_fp32": True}


def _best_rate(fn, work: float, seconds: float) -> float:
    """Best work/s over short bursts within ``seconds`` (the peak is the best sustained burst)."""
    fn()
    best, t_end = 0.0, time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            dt = time.perf_counter() - t0
            if dt > seconds / 6:
                break
        best = max(best, work * n / dt)
    return best


def _int8_matmul(n: int):
    import torch

    a = torch.randint(-128, 127, (n, n), dtype=torch.int8)
    b = torch.randint(-128, 127, (n, n), dtype=torch.int8)
    try:
        torch._int_mm(a, b)
        return (lambda: torch._int_mm(a, b)), "torch._int_mm"
    except (AttributeError, RuntimeError):
        pass
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        [helper.make_node("MatMulInteger", ["A", "B"], ["C"])], "mmi",
        [helper.make_tensor_value_info("A", TensorProto.INT8, [n, n]),
         helper.make_tensor_value_info("B", TensorProto.INT8, [n, n])],
        [helper.make_tensor_value_info("C", TensorProto.INT32, [n, n])])
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    so = ort.SessionOptions()
    so.intra_op_num_threads = torch.get_num_threads()
    sess = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])
    feeds = {"A": a.numpy(), "B": b.numpy()}
    onnx.checker.check_model(m)
    return (lambda: sess.run(None, feeds)), "onnxruntime MatMulInteger"


def measure_peak(threads: tuple[int, ...] = (1, 2), seconds: float = 0.3, n: int = 512) -> dict:
    """``{"fp32_gflops": {t: x}, "int8_gops": {t: x}, "bandwidth_gbs": {t: x}, "int8_kernel", "seconds", "n"}``."""
    import torch

    saved = torch.get_num_threads()
    out = {"fp32_gflops": {}, "int8_gops": {}, "bandwidth_gbs": {}, "n": n, "seconds_per_burst": seconds}
    work = 2.0 * n ** 3
    try:
        for t in threads:
            torch.set_num_threads(t)
            x, y = torch.randn(n, n), torch.randn(n, n)
            out["fp32_gflops"][str(t)] = round(_best_rate(lambda: torch.mm(x, y), work, seconds) / 1e9, 2)
            fn, kernel = _int8_matmul(n)
            out["int8_kernel"] = kernel
            out["int8_gops"][str(t)] = round(_best_rate(fn, work, seconds) / 1e9, 2)
            src = torch.empty(8 * 1024 * 1024, dtype=torch.float32).fill_(1.0)
            dst = torch.empty_like(src)
            out["bandwidth_gbs"][str(t)] = round(
                _best_rate(lambda: dst.copy_(src), 2.0 * src.numel() * 4, seconds / 2) / 1e9, 2)
    finally:
        torch.set_num_threads(saved)
    return out


def peak_kind(precision: str | None) -> str:
    return "int8_gops" if precision and precision.startswith("int8") else "fp32_gflops"


def roof_at(peaks: dict[str, float], threads: int) -> float | None:
    """The roof for a row on ``threads`` threads: the best peak measured on at most that many
    (a busy shared core can make a 2-thread burst slower than a 1-thread one; the roof is still there)."""
    vals = [v for t, v in peaks.items() if int(t) <= threads and v]
    return max(vals) if vals else None


def annotate(rows: list[dict], costs: dict[str, dict], peak: dict | None) -> list[dict]:
    """Per ok row: ``flops``, ``bytes``, ``intensity``, ``gflops`` (achieved at p50) and ``pct_peak``."""
    for r in rows:
        ours = r.get("release", "ours") == "ours"
        key = r["variant"] if r["variant"] in costs or not ours else f"{r['model']}.{r.get('format')}.{r.get('precision')}"
        c = costs.get(key)
        if c is None or "flops" not in c:
            continue
        r["flops"], r["bytes_moved"], r["intensity"] = c["flops"], c["bytes"], c["intensity"]
        if r.get("status") != "ok" or not r.get("p50_ms"):
            continue
        r["gflops"] = round(c["flops"] / (r["p50_ms"] * 1e-3) / 1e9, 4)
        roof = roof_at((peak or {}).get(peak_kind(r.get("precision")), {}), int(r.get("threads") or 1))
        r["peak_gflops"] = roof
        r["pct_peak"] = round(100.0 * r["gflops"] / roof, 3) if roof else None
    return rows
