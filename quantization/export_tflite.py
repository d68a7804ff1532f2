"""torch -> TFLite fp32 (litert-torch), then fp16 / int8-dynamic / int8-static (ai-edge-quantizer).

Each function takes an ``ExportJob`` and returns the artifact's bytes.

The module is wrapped so the ``serving_default`` signature carries the
contract's names (``landmarks`` in; ``blendshapes``, ``rotation6d`` out)
instead of ``args_0`` / ``output_0``.

- fp16: weight-only FLOAT_CASTING to 16 bits (fp16 weights + DEQUANTIZE, fp32
  compute), as MediaPipe ships its models.
- int8-dynamic: ``recipe.dynamic_wi8_afp32()`` (per-channel int8 weights,
  activations quantized at run time).
- int8-static: static int8 weights and activations (``static_wi8_ai8``'s
  settings) on every CONV_2D and DEPTHWISE_CONV_2D but the output head
  (``head_tensors``: int8 weights, float activations) and the stem conv on the
  padded float input (``stem_convs``: float), the rest in fp32, so the
  file keeps fp32 I/O; residual ADDs and PADs fed only by int8 convs are int8 too
  (``int8_chain``: no DEQUANTIZE/QUANTIZE pair between int8 convs); calibration:
  min/max. Quantizing every op put the pixel input and its normalization in int8
  and cost the trained model 0.52 pp of MNE.
  The torch-side PT2E route (torchao prepare/convert_pt2e +
  ``litert_torch.convert(quant_config=...)``) fails on the Mixer in litert-torch
  0.10.0: lowering the converted graph breaks the (1, T)-kernel head conv
  (``shape '[1, 52]' is invalid for input of size 832`` on the tiny config, a
  broadcast error in the token-mixing permute on the default one).
"""
from __future__ import annotations

import re
from collections import Counter
from typing import TYPE_CHECKING

from torch import nn

from .graph import output_heads

if TYPE_CHECKING:
    from .variants import ExportJob

SIGNATURE = "serving_default"
# Op codes 0..126 fit the deprecated int8 field every TFLite runtime reads;
# newer ops (GELU = 150, ...) need the extended field and are unknown to old readers.
CLASSIC_OP_LIMIT = 127


class _Named(nn.Module):
    """Keyword inputs and dict outputs, so the TFLite signature uses the spec's names."""

    def __init__(self, module: nn.Module, inputs: list[str], outputs: list[str]):
        super().__init__()
        self.module, self.inputs, self.outputs = module, inputs, outputs

    def forward(self, **kw):
        outs = self.module(*[kw[n] for n in self.inputs])
        return dict(zip(self.outputs, outs))


def fp32(job: ExportJob) -> bytes:
    import litert_torch

    ins = [t.name for t in job.spec.inputs]
    wrapped = _Named(job.module, ins, [t.name for t in job.spec.outputs]).eval()
    edge = litert_torch.convert(wrapped, sample_kwargs=dict(zip(ins, job.example_inputs)))
    return bytes(edge.model_content())


def fp16(job: ExportJob) -> bytes:
    from ai_edge_quantizer import qtyping, recipe_manager
    from ai_edge_quantizer.algorithm_manager import AlgorithmName

    rm = recipe_manager.RecipeManager()
    rm.add_weight_only_config(regex=".*", operation_name=qtyping.TFLOperationName.ALL_SUPPORTED,
                              num_bits=16, algorithm_key=AlgorithmName.FLOAT_CASTING)
    return _quantize(job, rm.get_quantization_recipe(), calibrate=False)


def int8_dynamic(job: ExportJob) -> bytes:
    from ai_edge_quantizer import qtyping, recipe, recipe_manager

    keep = first_convs(job, "int8-dynamic")
    if not keep:
        return _quantize(job, recipe.dynamic_wi8_afp32(), calibrate=False)
    # the model's first convolutions stay float (quantization/float_layers.toml); every other conv as
    # dynamic_wi8_afp32 does it (the Mixer's only weight ops are convolutions)
    rm = recipe_manager.RecipeManager()
    for name in conv_outputs(job.base("tflite")):
        if name not in keep:
            for op in (qtyping.TFLOperationName.CONV_2D, qtyping.TFLOperationName.DEPTHWISE_CONV_2D):
                rm.add_dynamic_config(regex=re.escape(name) + ";$", operation_name=op, num_bits=8)
    return _quantize(job, rm.get_quantization_recipe(), calibrate=False)


def first_convs(job: ExportJob, precision: str) -> list[str]:
    """The first convolutions that stay float for this model and scheme (``quantization/float_layers.toml``)."""
    from .float_layers import float_first
    return conv_outputs(job.base("tflite"))[:float_first(job.spec.name, precision)]


def int8_static_mixed(job: ExportJob) -> bytes:
    """int8-static with the first convolutions ``float_layers.toml`` names for ``int8-static-mixed`` in float."""
    return int8_static(job, precision="int8-static-mixed")


def int8_static(job: ExportJob, precision: str = "int8-static") -> bytes:
    """Static int8 convolutions; ``precision``: whose ``float_layers.toml`` row keeps first convolutions float
    (none for the fully quantized file)."""
    from ai_edge_quantizer import qtyping, recipe_manager
    from ai_edge_quantizer.algorithm_manager import AlgorithmName

    ops = qtyping.TFLOperationName
    rm = recipe_manager.RecipeManager()
    # Convolutions only (as the ONNX QDQ variant): with every op quantized, the raw pixel input
    # and its centroid/scale normalization ran in int8 (1 px steps, ~1.5 % of the inter-ocular
    # distance) and SQRT in int8 (which tflite-runtime 2.14 cannot run): the trained model's
    # ΔMNE was 0.52 pp on LiteRT, over the 0.3 pp threshold.
    # The stem conv (fed by a PAD of the float input) stays float: in int8 a QUANTIZE sits between that
    # PAD and the conv, so XNNPACK cannot fold the PAD into it (it folds PADs into convs of the same
    # type only) and runs it as a separate op over every pixel of the 258x258 input: 0.5 ms of a 3.3 ms
    # int8 landmark file (docs/quantization.md, research/int8_profile.py).
    base = job.base("tflite")
    stems = stem_convs(base) + first_convs(job, precision)     # + the first ones float_layers.toml keeps
    int8_convs = [n for n in conv_outputs(base) if n not in stems]
    for name in int8_convs:
        for op in (ops.CONV_2D, ops.DEPTHWISE_CONV_2D):
            rm.add_static_config(regex=re.escape(name) + ";$", operation_name=op, activation_num_bits=8,
                                 weight_num_bits=8)
    # The output head stays float in its activations (int8 weights, dynamic range): the landmark
    # model's last conv has the pixel scale folded in, so an int8 output there is a 1-pixel grid
    # over the 256-pixel crop (ΔMNE +0.50 pp on the trained model). A scope is its output names + ";".
    heads = head_tensors(base)
    for name in heads:
        rm.add_dynamic_config(regex=re.escape(name) + ";$", operation_name=ops.CONV_2D, num_bits=8)
    # Residual ADDs and PADs whose inputs are all int8 convolutions (or such ADD/PADs) run in int8 too:
    # left in float, each costs a DEQUANTIZE/QUANTIZE pair between int8 convs.
    for op_name, name in int8_chain(base, heads + stems):
        rm.add_static_config(regex=re.escape(name) + ";$", operation_name=getattr(ops, op_name),
                             activation_num_bits=8, weight_num_bits=8)
    for io in (ops.INPUT, ops.OUTPUT):
        rm.add_quantization_config(regex=".*", operation_name=io, algorithm_key=AlgorithmName.NO_QUANTIZE)
    return _quantize(job, rm.get_quantization_recipe(), calibrate=True)


# ops a graph output may pass through after the head's last convolution
_PASS_THROUGH = {"RESHAPE", "ADD", "MUL", "SUB", "LOGISTIC", "TRANSPOSE", "SQUEEZE", "CONCATENATION"}


def head_tensors(data: bytes) -> list[str]:
    """Output tensor names of the convolutions that feed a graph output through
    element-wise/shape ops only (the model's output head)."""
    s = _schema()
    names = _builtin_names(s)
    m = s.Model.GetRootAs(data, 0)
    sg = m.Subgraphs(0)
    producer = {}
    for j in range(sg.OperatorsLength()):
        op = sg.Operators(j)
        inputs = [int(i) for i in op.InputsAsNumpy() if i >= 0]
        for t in op.OutputsAsNumpy():
            producer[int(t)] = (_op_name(m, op, names), inputs, sg.Tensors(int(t)).Name().decode())
    return output_heads([int(t) for t in sg.OutputsAsNumpy()], producer, {"CONV_2D", "FULLY_CONNECTED"},
                        _PASS_THROUGH)


_INT8_SOURCES = {"CONV_2D", "DEPTHWISE_CONV_2D"}


def _graph(data: bytes):
    """(model, subgraph 0, {tensor: (op name, activation inputs)} of its producers, op names in order)."""
    s = _schema()
    names = _builtin_names(s)
    m = s.Model.GetRootAs(data, 0)
    sg = m.Subgraphs(0)
    producer, order = {}, []
    for j in range(sg.OperatorsLength()):
        op = sg.Operators(j)
        name = _op_name(m, op, names)
        acts = [int(i) for i in op.InputsAsNumpy() if i >= 0 and not _is_constant(m, sg, int(i))]
        outs = [int(t) for t in op.OutputsAsNumpy()]
        for t in outs:
            producer[t] = (name, acts)
        order.append((name, acts, outs))
    return m, sg, producer, order


def conv_outputs(data: bytes) -> list[str]:
    """Output tensor names of every CONV_2D / DEPTHWISE_CONV_2D, in execution order."""
    _m, sg, _producer, order = _graph(data)
    return [sg.Tensors(outs[0]).Name().decode() for name, _acts, outs in order if name in _INT8_SOURCES]


def stem_convs(data: bytes) -> list[str]:
    """Output tensor names of the stem convolutions: those fed by a PAD of the model input (through element-wise
    ops only: the input's scale and shift). A PAD deeper in the graph (a stride-2 block after a float residual
    ADD or a channel TRANSPOSE) does not make its convolution a stem: that one is quantized like the rest."""
    _m, sg, producer, order = _graph(data)

    def from_input(t: int) -> bool:
        if t not in producer:                      # a graph input (constants are not activations)
            return True
        kind, acts = producer[t]
        return kind in _ON_INPUT and bool(acts) and all(map(from_input, acts))
    out = []
    for name, acts, outs in order:
        if name in _INT8_SOURCES and acts and producer.get(acts[0], ("",))[0] == "PAD" and from_input(acts[0]):
            out.append(sg.Tensors(outs[0]).Name().decode())
    return out


_ON_INPUT = {"PAD", "MUL", "SUB", "ADD", "DIV", "QUANTIZE", "DEQUANTIZE", "CAST"}   # what may sit between input and stem
_INT8_FOLLOWERS = {"ADD", "PAD"}


def int8_chain(data: bytes, floats: list[str]) -> list[tuple[str, str]]:
    """``(op, output tensor name)`` of the ADD/PAD ops whose every activation input comes from a
    static-int8 convolution (not one of ``floats``: the output head, the stem) or from another such ADD/PAD; constant inputs
    (paddings) do not count. A layer norm's ``var + eps`` or an ADD on the raw input stays float."""
    _m, sg, _producer, order = _graph(data)
    int8, out, pads, int8_inputs, readers = set(), [], [], set(), Counter()
    for name, acts, outs in order:                 # operators are stored in execution order
        readers.update(acts)
        if name in _INT8_SOURCES:
            if not any(sg.Tensors(t).Name().decode() in floats for t in outs):
                int8.update(outs)
                int8_inputs.update(acts)
        elif name in _INT8_FOLLOWERS:
            if acts and all(i in int8 for i in acts):
                int8.update(outs)
                out.append((name, sg.Tensors(outs[0]).Name().decode()))
            elif name == "PAD":
                pads.append((outs[0], acts))
    # A PAD of a float tensor (a float stem's output) that only an int8 convolution reads runs in int8 too: its
    # QUANTIZE then comes before it, and XNNPACK folds an int8 PAD into the int8 convolution after it; left in
    # float, the PAD runs as an op of its own over the whole padded map (0.18 ms of a 2.8 ms int8 landmark file).
    for t, acts in pads:
        if t in int8_inputs and readers[t] == 1 and len(acts) == 1:
            out.append(("PAD", sg.Tensors(t).Name().decode()))
    return out


def _is_constant(m, sg, t: int) -> bool:
    return m.Buffers(sg.Tensors(t).Buffer()).DataLength() > 0


def _quantize(job: ExportJob, recipe, calibrate: bool) -> bytes:
    from ai_edge_quantizer import quantizer

    q = quantizer.Quantizer(job.base("tflite"))
    q.load_quantization_recipe(recipe)
    calib = q.calibrate({SIGNATURE: job.samples}, num_threads=1) if calibrate else None
    return bytes(q.quantize(calib).quantized_model)


def _schema():
    from ai_edge_litert import schema_py_generated as s
    return s


def _builtin_names(s) -> dict[int, str]:
    return {v: k for k, v in vars(s.BuiltinOperator).items() if not k.startswith("_")}


def _code(oc) -> int:
    """An op code's builtin code: codes >= 127 live only in the extended field."""
    return max(oc.BuiltinCode(), oc.DeprecatedBuiltinCode())


def _op_name(m, op, names: dict[int, str]) -> str:
    return names.get(_code(m.OperatorCodes(op.OpcodeIndex())), "CUSTOM")


def op_codes(data: bytes) -> dict[str, int]:
    """``{op name: builtin code}`` of every op code the model declares."""
    s = _schema()
    names = _builtin_names(s)
    m = s.Model.GetRootAs(data, 0)
    out = {}
    for i in range(m.OperatorCodesLength()):
        oc = m.OperatorCodes(i)
        code = _code(oc)
        out[names.get(code, f"CUSTOM:{oc.CustomCode()!r}" if code == 32 else f"CODE_{code}")] = code
    return out


def op_counts(data: bytes) -> dict[str, int]:
    """``{op: n}`` over all subgraphs; an op with non-fp32 inputs (int32 shape/bias
    tensors aside) is keyed ``OP[dtypes]``, e.g. ``CONV_2D[float32,int8]`` for
    dynamic-range and ``CONV_2D[int8]`` for full-integer convolutions."""
    s = _schema()
    op_names = _builtin_names(s)
    type_names = {v: k.lower() for k, v in vars(s.TensorType).items() if not k.startswith("_")}
    m = s.Model.GetRootAs(data, 0)
    c: Counter = Counter()
    for g in range(m.SubgraphsLength()):
        sg = m.Subgraphs(g)
        for j in range(sg.OperatorsLength()):
            op = sg.Operators(j)
            name = _op_name(m, op, op_names)
            types = {type_names[sg.Tensors(int(i)).Type()] for i in op.InputsAsNumpy() if i >= 0} - {"int32"}
            c[name if types <= {"float32"} else f"{name}[{','.join(sorted(types))}]"] += 1
    return dict(sorted(c.items()))
