"""torch -> ONNX fp32 / fp16 / int8-dynamic / int8-static (QDQ).

Each function takes an ``ExportJob`` and returns the artifact's bytes.

- fp32: TorchScript exporter (``dynamo=False``; the dynamo exporter needs
  onnxscript, which is not installed, and the Mixer has no GELU for opset 20 to
  fuse), opset 17, static shapes, names from the spec; onnxslim drops the 16
  Identity and 33 Constant nodes and folds 9 Mul/Add; ``onnx.checker`` and
  strict shape inference must pass.
- fp16: onnxconverter-common with fp32 I/O kept (Cast at the edges). Slower
  than fp32 on ORT CPU (0.85 vs 0.76 ms for the default Mixer): reported, not hidden.
- int8-dynamic: the Mixer is all 1x1 Conv2d, so a MatMul/Gemm-only dynamic
  quantization would change nothing. We quantize Conv (-> ConvInteger) with
  per-tensor uint8 weights: 0.91 ms vs 0.76 ms fp32 on one thread, while
  per-channel int8 weights ran 2.24 ms. Rewriting 1x1 Conv to MatMul (for
  MatMulInteger) is not worth a custom graph pass at this model size.
- int8-static: ``quant_pre_process`` then QDQ with per-channel int8 weights
  and int8 activations around Conv only, with a ReLU6 (Clip) after a conv folded
  into it (left out, each conv's int8 output had to span its pre-clip range: the
  landmark model lost 0.25 pp of MNE instead of 0.01) and the output head
  (``head_nodes``) with int8 weights but float activations (``int8_weights``).
  Quantizing the Mixer's norm/activation Mul/Add too made the file 34.6 % of
  fp32 instead of 31.6 % (budget 35 %), 20 % slower and less accurate.
"""
from __future__ import annotations

import tempfile
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import onnx

from .calibration import OrtDataReader, ort_method
from .graph import output_heads

if TYPE_CHECKING:
    from .variants import ExportJob

OPSET = 17


def fp32(job: ExportJob) -> bytes:
    import onnxslim
    import torch

    names_in = [t.name for t in job.spec.inputs]
    names_out = [t.name for t in job.spec.outputs]
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw.onnx"
        torch.onnx.export(job.module, job.example_inputs, str(raw), input_names=names_in,
                          output_names=names_out, dynamo=False, opset_version=OPSET)
        model = onnxslim.slim(onnx.load(str(raw)))
    check(model, job)
    return model.SerializeToString()


def fp16(job: ExportJob) -> bytes:
    from onnxconverter_common.float16 import convert_float_to_float16

    model = convert_float_to_float16(onnx.load_from_string(job.base("onnx")), keep_io_types=True)
    check(model, job)
    return model.SerializeToString()


def int8_static_mixed(job: ExportJob) -> bytes:
    """int8-static with the first convolutions ``float_layers.toml`` names for ``int8-static-mixed`` in float."""
    return int8_static(job, precision="int8-static-mixed")


def int8_dynamic(job: ExportJob, exclude: tuple[str, ...] = (), only: list[str] | None = None) -> bytes:
    """``exclude``: node names kept in float; ``only``: quantize these nodes alone (``harness.gate.sensitivity``)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    with tempfile.TemporaryDirectory() as tmp:
        pre, out = _preprocessed(job, Path(tmp)), Path(tmp) / "out.onnx"
        exclude = tuple(exclude) + _float_first(onnx.load(str(pre)), job.spec.name, "int8-dynamic")
        quantize_dynamic(str(pre), str(out), op_types_to_quantize=["Conv", "MatMul", "Gemm"],
                         per_channel=False, weight_type=QuantType.QUInt8, nodes_to_exclude=list(exclude),
                         nodes_to_quantize=only)
        model = onnx.load(str(out))
    check(model, job)
    return model.SerializeToString()


def int8_static(job: ExportJob, exclude: tuple[str, ...] = (), only: list[str] | None = None,
                precision: str = "int8-static") -> bytes:
    """``exclude``: node names kept in float; ``only``: quantize these nodes alone (``harness.gate.sensitivity``);
    ``precision``: whose row of ``float_layers.toml`` says how many first convolutions stay float (none for the
    fully quantized ``int8-static``; the recipe for ``int8-static-mixed``)."""
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static

    with tempfile.TemporaryDirectory() as tmp:
        pre, out = _preprocessed(job, Path(tmp)), Path(tmp) / "out.onnx"
        # The output head keeps float activations (int8 weights only), as in the TFLite int8-static file: the
        # landmark model's last conv has the pixel scale folded in, so an int8 output is a ~1 px grid.
        heads = head_nodes(onnx.load(str(pre)))
        exclude = tuple(exclude) + _float_first(onnx.load(str(pre)), job.spec.name, precision)
        # reduce_range: 7-bit weights. On x86 without VNNI (AVX2 only, e.g. an AMD EPYC) ONNX Runtime multiplies
        # u8 activations by s8 weights with VPMADDUBSW, whose pairwise int16 sums saturate at 8-bit weights
        # (255 * 127 * 2 > 32767): the landmark file lost dMNE 0.142 there against 0.004 on a VNNI machine.
        # With 7 bits ([-64, 64]) the sums fit (255 * 64 * 2 = 32640): the accuracy no longer depends on the CPU.
        quantize_static(str(pre), str(out), OrtDataReader(job.samples), quant_format=QuantFormat.QDQ,
                        per_channel=True, reduce_range=True, activation_type=QuantType.QInt8,
                        weight_type=QuantType.QInt8,
                        calibrate_method=ort_method(job.calib.method), op_types_to_quantize=["Conv", "Clip", "Relu"],
                        nodes_to_exclude=heads + list(exclude), nodes_to_quantize=only)
        model = int8_weights(onnx.load(str(out)), [h for h in heads if h not in exclude and (only is None or h in only)])
    check(model, job)
    return model.SerializeToString()


def _float_first(model: onnx.ModelProto, name: str, precision: str) -> tuple[str, ...]:
    """The first convolutions that stay float for this model and scheme (``quantization/float_layers.toml``)."""
    from .float_layers import float_first
    n = float_first(name, precision)
    return tuple(node.name for node in model.graph.node if node.op_type == "Conv")[:n]


def quantizable_nodes(job: ExportJob) -> list[tuple[str, str]]:
    """(name, op) of the nodes the int8 variants quantize, as named in the pre-processed graph."""
    with tempfile.TemporaryDirectory() as tmp:
        model = onnx.load(str(_preprocessed(job, Path(tmp))))
    return [(n.name, n.op_type) for n in model.graph.node if n.op_type in ("Conv", "MatMul", "Gemm")]


# ops a graph output may pass through after the head's last convolution (as export_tflite._PASS_THROUGH)
_PASS_THROUGH = {"Reshape", "Add", "Mul", "Sub", "Sigmoid", "Transpose", "Squeeze", "Concat", "Flatten"}


def head_nodes(model: onnx.ModelProto) -> list[str]:
    """Names of the Conv/Gemm/MatMul nodes that feed a graph output through element-wise/shape ops only."""
    producer = {o: (n.op_type, [i for i in n.input if i], n.name) for n in model.graph.node for o in n.output}
    return output_heads([o.name for o in model.graph.output], producer, {"Conv", "Gemm", "MatMul"}, _PASS_THROUGH)


def int8_weights(model: onnx.ModelProto, nodes: list[str]) -> onnx.ModelProto:
    """Weight-only int8 for the named Conv nodes: per-output-channel symmetric int8 weights behind a
    DequantizeLinear (the file stores int8; activations stay float)."""
    from onnx import numpy_helper
    inits = {i.name: i for i in model.graph.initializer}
    dq_nodes = []
    for node in model.graph.node:
        if node.name not in nodes or node.op_type != "Conv" or node.input[1] not in inits:
            continue
        w = numpy_helper.to_array(inits[node.input[1]]).astype(np.float32)
        scale = np.maximum(np.abs(w).reshape(len(w), -1).max(1), 1e-12) / 127.0
        q = np.clip(np.round(w / scale.reshape(-1, *[1] * (w.ndim - 1))), -127, 127).astype(np.int8)
        base = node.input[1]
        model.graph.initializer.extend([numpy_helper.from_array(q, base + "_int8"),
                                        numpy_helper.from_array(scale.astype(np.float32), base + "_scale"),
                                        numpy_helper.from_array(np.zeros(len(w), np.int8), base + "_zero")])
        dq_nodes.append(onnx.helper.make_node("DequantizeLinear", [base + "_int8", base + "_scale", base + "_zero"],
                                              [base + "_dq"], name=base + "_DequantizeLinear", axis=0))
        node.input[1] = base + "_dq"
    for n in reversed(dq_nodes):             # constants first: the node list stays topologically sorted
        model.graph.node.insert(0, n)
    used = {i for n in model.graph.node for i in n.input}
    keep = [i for i in model.graph.initializer if i.name in used]      # drops the replaced fp32 weights
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep)
    return model


def _preprocessed(job: ExportJob, tmp: Path) -> Path:
    from onnxruntime.quantization.shape_inference import quant_pre_process

    src, pre = tmp / "fp32.onnx", tmp / "pre.onnx"
    src.write_bytes(job.base("onnx"))
    quant_pre_process(str(src), str(pre))
    return pre


def check(model: onnx.ModelProto, job: ExportJob) -> None:
    """checker + strict shape inference; graph I/O names, shapes and dtypes as in the spec."""
    onnx.checker.check_model(model, full_check=True)
    inferred = onnx.shape_inference.infer_shapes(model, strict_mode=True)
    for kind, got, want in (("input", inferred.graph.input, job.spec.inputs),
                            ("output", inferred.graph.output, job.spec.outputs)):
        got_sig = [(v.name, tuple(d.dim_value for d in v.type.tensor_type.shape.dim),
                    onnx.helper.tensor_dtype_to_np_dtype(v.type.tensor_type.elem_type).name) for v in got]
        want_sig = [(t.name, tuple(t.shape), t.dtype) for t in want]
        if got_sig != want_sig:
            raise RuntimeError(f"{job.spec.name}: ONNX graph {kind}s {got_sig} differ from the spec {want_sig}")


def op_counts(data: bytes) -> dict[str, int]:
    """``{op_type: n}``, with the domain prefixed for non-default domains."""
    model = onnx.load_from_string(data)
    c = Counter((f"{n.domain}." if n.domain not in ("", "ai.onnx") else "") + n.op_type for n in model.graph.node)
    return dict(sorted(c.items()))
