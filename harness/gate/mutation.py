"""Mutation checks of the gate: a copy of an artifact folder with one fp32 ONNX file changed on purpose.

``scale_output_channel``: one output channel (weight row and bias) of the convolution that feeds a graph
output is multiplied by ``factor``: for the blendshape head, one coefficient's logit x 1.2.
``mix_output_channel``: channel ``dst`` += ``amount`` x channel ``src`` of that convolution: for the
6D rotation head, r10 += 0.1 r00 tilts the first column by ~6° on a frontal face.
``validate`` must fail the mutated file naming that coefficient / the rotation error in degrees, and
pass the untouched one (tests/test_validate.py; the README has the command, research/mutate_onnx.py).
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from models.errors import BadInput


def _head_conv(model, output: str):
    from quantization.export_onnx import _PASS_THROUGH
    from quantization.graph import output_heads
    names = [o.name for o in model.graph.output]
    if output not in names:
        raise BadInput(f"ONNX model has no output {output!r} (outputs: {names})")
    producer = {o: (n.op_type, [i for i in n.input if i], n.name) for n in model.graph.node for o in n.output}
    heads = output_heads([output], producer, {"Conv"}, _PASS_THROUGH)
    if len(heads) != 1:
        raise BadInput(f"output {output!r}: expected one head convolution, found {heads}")
    return next(n for n in model.graph.node if n.name == heads[0])


def _edit(model, output: str, fn) -> str:
    from onnx import numpy_helper
    node = _head_conv(model, output)
    inits = {i.name: i for i in model.graph.initializer}
    for idx in range(1, min(3, len(node.input))):         # weight, then bias
        init = inits.get(node.input[idx])
        if init is None:
            raise BadInput(f"{node.name}: input {node.input[idx]} is not a constant (an fp32 file is needed)")
        a = numpy_helper.to_array(init).astype(np.float32).copy()
        fn(a)
        init.CopyFrom(numpy_helper.from_array(a, init.name))
    return node.name


def mutate(src_dir: str | Path, dst_dir: str | Path, variant: str, output: str, *, channel: int,
           factor: float | None = None, mix_from: int | None = None, amount: float = 0.1) -> dict:
    """Copy ``variant`` of ``src_dir`` (manifest entry and file) to ``dst_dir`` with its head conv for
    ``output`` changed: channel x ``factor``, or channel += ``amount`` x channel ``mix_from``.
    Returns {"variant", "node", "channel", "change"}; the manifest entry's sha256/bytes are updated."""
    import onnx
    from quantization.manifest import load_manifest, sha256_bytes, write_manifest
    src, dst = Path(src_dir), Path(dst_dir)
    manifest = load_manifest(src)
    entry = next((e for e in manifest["variants"] if e["name"] == variant), None)
    if entry is None or entry["format"] != "onnx":
        raise BadInput(f"{src}/manifest.json: no ONNX variant {variant!r}")
    model = onnx.load(str(src / entry["path"]))
    if factor is not None:
        node = _edit(model, output, lambda a: a.__setitem__(channel, a[channel] * factor))
        change = f"channel {channel} x {factor:g}"
    else:
        node = _edit(model, output, lambda a: a.__setitem__(channel, a[channel] + amount * a[mix_from]))
        change = f"channel {channel} += {amount:g} x channel {mix_from}"
    data = model.SerializeToString()
    (dst / entry["path"]).parent.mkdir(parents=True, exist_ok=True)
    (dst / entry["path"]).write_bytes(data)
    for f in ("export.log",):
        if (src / f).is_file():
            shutil.copy(src / f, dst / f)
    write_manifest(dst, {**manifest, "variants": [{**entry, "sha256": sha256_bytes(data), "bytes": len(data),
                                                   "mutation": f"{output} head {node}: {change}"}]})
    return {"variant": variant, "node": node, "channel": channel, "change": change}


def copy_variant(src_dir: str | Path, dst_dir: str | Path, variant: str) -> None:
    """The unmodified ``variant`` alone in ``dst_dir`` (the control of a mutation check)."""
    from quantization.manifest import load_manifest, write_manifest
    src, dst = Path(src_dir), Path(dst_dir)
    manifest = load_manifest(src)
    entry = next(e for e in manifest["variants"] if e["name"] == variant)
    (dst / entry["path"]).parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(src / entry["path"], dst / entry["path"])
    write_manifest(dst, {**manifest, "variants": [entry]})


def coefficient_index(labels, name: str) -> int:
    if name.isdigit():
        return int(name)
    if name not in labels:
        raise BadInput(f"unknown coefficient {name!r} (known: {', '.join(labels)})")
    return list(labels).index(name)
