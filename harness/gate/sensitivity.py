"""``blendbench sensitivity DIR|MODEL``: which layer an int8 scheme hurts, per output, in its own units.

The way Polygraphy's layer-wise comparison and ai-edge-quantizer's recipe ladder are used: for each
quantizable layer of the ONNX graph (Conv / MatMul / Gemm), re-quantize the model with that one layer
kept in float (``mode="float-one"``) or with that layer alone quantized (``"quant-one"``), run it on
the held-out sets (onnxruntime, in this process) and measure the per-output task metrics and ΔMNE
(``harness.gate.accuracy.compare``) against the fp32 graph's outputs. The first rows are the whole
scheme and the fp32 file itself (0 by construction). A large drop when a layer stays in float (or a
large error when it alone is quantized) marks the layer that limits the scheme.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from models.errors import BadInput

SCHEMES = ("int8-static", "int8-dynamic")
MODES = ("float-one", "quant-one")
SHOWN = ("coef_p99", "rot_p99_deg", "point_p99_px", "dmne", "dmne_noisy")


def _run_onnx(data: bytes, sets: dict, names_in: list[str], names_out: list[str]) -> dict:
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])
    out = {}
    for s, es in sets.items():
        x = {k: es.inputs[k] for k in names_in}
        res = [sess.run(names_out, {k: v[i:i + 1] for k, v in x.items()}) for i in range(len(es))]
        out[s] = {k: np.concatenate([r[j] for r in res]) for j, k in enumerate(names_out)}
    return out


def _job(target: str, calib_n: int, calib_seed: int):
    """(ModelSpec, ExportJob with its fp32 ONNX bytes) for a registered model or an artifact folder."""
    from models.registry import get_model, load_checkpoint_module
    from quantization.calibration import CalibrationConfig, calibration_samples
    from quantization.variants import ExportJob
    p = Path(target)
    if p.is_dir():
        from quantization.manifest import load_manifest
        fp32 = [e for e in load_manifest(p)["variants"] if e["format"] == "onnx" and e["precision"] == "fp32"]
        if not fp32:
            raise BadInput(f"{p}/manifest.json: no onnx.fp32 variant to start from")
        e = fp32[0]
        spec = get_model(e["model"])
        calib = CalibrationConfig(calib_n, calib_seed)
        job = ExportJob(spec, None, calib, calibration_samples(spec, calib))
        job._base["onnx"] = (p / e["path"]).read_bytes()
        return spec, job
    try:
        spec = get_model(target)
    except KeyError as e:
        raise BadInput(f"{target}: neither an artifact folder nor a registered model ({e.args[0]})") from None
    module = (load_checkpoint_module(spec.weights, spec.build) if spec.weights else spec.build()).eval()
    calib = CalibrationConfig(calib_n, calib_seed)
    return spec, ExportJob(spec, module, calib, calibration_samples(spec, calib))


def sensitivity(target: str, scheme: str = "int8-static", mode: str = "float-one", n: int = 64, seed: int = 7,
                calib_n: int = 128, calib_seed: int = 0, layers: list[str] | None = None, progress=None) -> dict:
    """{"model", "scheme", "mode", "n", "rows": [{"layer", "op", "metrics": {...}}], "bounds"}; the first
    rows are "(all layers quantized)" and "(fp32 file)". ``layers``: only these node names."""
    from harness.gate.accuracy import bounds_for, output_metrics
    from harness.gate.validate import load_thresholds
    from quantization import export_onnx
    if scheme not in SCHEMES:
        raise BadInput(f"--scheme {scheme!r}: one of {', '.join(SCHEMES)}")
    if mode not in MODES:
        raise BadInput(f"--mode {mode!r}: one of {', '.join(MODES)}")
    spec, job = _job(target, calib_n, calib_seed)
    build = export_onnx.int8_static if scheme == "int8-static" else export_onnx.int8_dynamic
    sets = {s: spec.eval_set(n, seed, s == "noisy") for s in ("clean", "noisy")}
    ins, outs = [t.name for t in spec.inputs], [t.name for t in spec.outputs]
    ref = _run_onnx(job.base("onnx"), sets, ins, outs)
    nodes = export_onnx.quantizable_nodes(job)
    if layers:
        unknown = sorted(set(layers) - {nm for nm, _ in nodes})
        if unknown:
            raise BadInput(f"--layers: no such node {', '.join(unknown)} (nodes: {', '.join(nm for nm, _ in nodes)})")
        nodes = [(nm, op) for nm, op in nodes if nm in layers]
    tick = progress or (lambda _msg: None)
    rows = [{"layer": "(all layers quantized)", "op": "", "data": lambda: build(job)},
            {"layer": "(fp32 file)", "op": "", "data": lambda: job.base("onnx")}]
    for name, op in nodes:
        kw = {"exclude": (name,)} if mode == "float-one" else {"only": [name]}
        rows.append({"layer": name, "op": op, "data": (lambda kw=kw: build(job, **kw))})
    out = []
    for r in rows:
        tick(f"{scheme} {mode}: {r['layer']}")
        m = output_metrics(spec, sets, ref, _run_onnx(r["data"](), sets, ins, outs))
        out.append({"layer": r["layer"], "op": r["op"], "metrics": m})
    return {"model": spec.name, "scheme": scheme, "mode": mode, "n": n, "seed": seed, "calib_n": calib_n,
            "rows": out, "bounds": bounds_for(load_thresholds(), spec.name, scheme) or {}}


def sensitivity_table(res: dict) -> str:
    """Markdown: one row per layer, the per-output metrics (worst coefficient named) and ΔMNE. Pure."""
    shown = [k for k in SHOWN if any(r["metrics"].get(k) is not None for r in res["rows"])]
    what = "kept in float (the rest quantized)" if res["mode"] == "float-one" else "quantized alone"
    head = "| layer " + what + " | op | " + " | ".join(shown) + " |"
    lines = [f"{res['model']} ONNX {res['scheme']}, one layer {what}; vs the fp32 graph on {res['n']} clean + "
             f"{res['n']} noisy held-out samples; bounds: "
             + ", ".join(f"{k} {v:g}" for k, v in res["bounds"].items() if k.split('_clean')[0] in shown or k in shown),
             "", head, "|" + "---|" * (len(shown) + 2)]
    for r in res["rows"]:
        m = r["metrics"]
        cells = []
        for k in shown:
            v = m.get(k)
            who = ((m.get("task") or {}).get(k) or {}).get("worst")
            cells.append("-" if v is None else f"{v:.4g}" + (f" ({who})" if who else ""))
        lines.append(f"| {r['layer']} | {r['op']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
