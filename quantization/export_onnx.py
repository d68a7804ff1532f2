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
  and int8 activations around Conv only. Quantizing the norm/activation
  Mul/Add too made the file 34.6 % of fp32 instead of 31.6 % (budget 35 %),
  20 % slower and less accurate.
"""
from __future__ import annotations

import tempfile
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

import onnx

from .calibration import OrtDataReader, ort_method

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


def int8_dynamic(job: ExportJob) -> bytes:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    with tempfile.TemporaryDirectory() as tmp:
        pre, out = _preprocessed(job, Path(tmp)), Path(tmp) / "out.onnx"
        quantize_dynamic(str(pre), str(out), op_types_to_quantize=["Conv", "MatMul", "Gemm"],
                         per_channel=False, weight_type=QuantType.QUInt8)
        model = onnx.load(str(out))
    check(model, job)
    return model.SerializeToString()


def int8_static(job: ExportJob) -> bytes:
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static

    with tempfile.TemporaryDirectory() as tmp:
        pre, out = _preprocessed(job, Path(tmp)), Path(tmp) / "out.onnx"
        quantize_static(str(pre), str(out), OrtDataReader(job.samples), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                        calibrate_method=ort_method(job.calib.method), op_types_to_quantize=["Conv"])
        model = onnx.load(str(out))
    check(model, job)
    return model.SerializeToString()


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
