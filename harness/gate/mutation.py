"""Mutation checks of the gate: a copy of an artifact folder with one fp32 ONNX file changed on purpose.

``scale_output_channel``: one output channel (weight row and bias) of the convolution that feeds a graph
output is multiplied by ``factor``: for the blendshape head, one coefficient's logit x 1.2.
``mix_output_channel``: channel ``dst`` += ``amount`` x channel ``src`` of that convolution: for the
6D rotation head, r10 += 0.1 r00 tilts the first column by ~6° on a frontal face.
``validate`` must fail the mutated file naming that coefficient / the rotation error in degrees, and
pass the untouched one (tests/test_validate.py).

``gate_selftest`` (``blendbench selftest gate DIR``) runs that check end to end: one mutated copy per output
of one fp32 ONNX file (:func:`mutations`), plus the untouched control, each validated by the gate itself
(``harness.gate.validate.validate_dir``); a mutation is caught when the gate fails the copy on a metric of the
output that was changed (the coefficient named, for a coefficient), the control when the gate passes it.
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


# metrics that say an output of each kind changed (``max_abs`` sees any output)
EXPECTED = {"coefficients": ("coef_p99", "coef_max"), "rotation6d": ("rot_p99_deg", "rot_max_deg", "rot_mean_deg"),
            "points": ("point_p99_px", "point_max_px", "point_mean_px", "max_abs"), "": ("value_p99", "value_max",
                                                                                        "max_abs")}


def pick_variant(manifest: dict, variant: str | None = None) -> dict:
    """The manifest entry to mutate: ``variant``, else the first ONNX fp32 file of a model with a coefficient
    output (the blendshape model: the README's mutation check), else the first ONNX fp32 file."""
    onnx32 = [e for e in manifest["variants"] if e["format"] == "onnx" and e["precision"] == "fp32"]
    if variant is not None:
        hit = next((e for e in onnx32 if e["name"] == variant), None)
        if hit is None:
            raise BadInput(f"manifest.json: no ONNX fp32 variant {variant!r} (have: "
                           f"{', '.join(e['name'] for e in onnx32) or 'none'})")
        return hit
    if not onnx32:
        raise BadInput("manifest.json: no ONNX fp32 variant to mutate (export one: --variants onnx.fp32)")
    from models.registry import get_model

    def kinds(e):
        try:
            return {t.kind for t in get_model(e["model"]).outputs}
        except KeyError:
            return set()
    return next((e for e in onnx32 if "coefficients" in kinds(e)), onnx32[0])


def mutations(spec, coefficient: str = "jawOpen", factor: float = 1.2, amount: float = 0.1) -> list[dict]:
    """One mutation per output of ``spec``: {"name", "output", "kw" (for :func:`mutate`), "expect", "worst"}.
    Coefficients: the named coefficient's channel x ``factor``; a 6D rotation: r10 += ``amount`` x r00 (a tilt of
    ~6°); any other output: its channel 0 x ``factor``."""
    out = []
    for t in spec.outputs:
        kind = t.kind if t.kind in EXPECTED else ""
        if kind == "coefficients":
            labels = list(t.labels or ())
            if labels:
                k = coefficient_index(labels, coefficient)
            else:
                k = int(coefficient) if coefficient.isdigit() else 0
            who = labels[k] if k < len(labels) else f"#{k}"
            out.append({"name": f"{t.name}: {who} x{factor:g}", "output": t.name, "kw": {"channel": k, "factor": factor},
                        "expect": EXPECTED[kind], "worst": who})
        elif kind == "rotation6d":
            out.append({"name": f"{t.name}: r10 += {amount:g} x r00", "output": t.name,
                        "kw": {"channel": 1, "mix_from": 0, "amount": amount}, "expect": EXPECTED[kind], "worst": None})
        else:
            out.append({"name": f"{t.name}: channel 0 x{factor:g}", "output": t.name,
                        "kw": {"channel": 0, "factor": factor}, "expect": EXPECTED[kind], "worst": None})
    return out


def _judged(m: dict | None, entry: dict | None) -> dict:
    """Did the gate catch mutation ``m`` (None: the control) in its validate entry: {"caught", "verdict"}."""
    if entry is None:
        return {"caught": False, "verdict": "no validate row for the variant"}
    failed = {c["metric"] for c in entry.get("checks") or [] if not c["passed"]}
    verdict = "PASS" if entry["passed"] else f"FAIL: {entry.get('reason') or entry.get('status')}"
    if m is None:
        return {"caught": bool(entry["passed"]), "verdict": verdict}
    hit = sorted(failed & set(m["expect"]))
    named = m["worst"] is None or ((entry.get("task") or {}).get("coef_p99") or {}).get("worst") == m["worst"]
    if entry["passed"] is False and not (hit and named):
        verdict += f" (not on {m['output']}: expected {' / '.join(m['expect'])}" + (
            f" naming {m['worst']})" if m["worst"] else ")")
    return {"caught": entry["passed"] is False and bool(hit) and named, "verdict": verdict}


def gate_selftest(src_dir: str | Path, work: str | Path, *, variant: str | None = None, coefficient: str = "jawOpen",
                  factor: float = 1.2, amount: float = 0.1, n: int = 64, seed: int = 7, config=None,
                  backends=("onnxruntime",), progress=None) -> dict:
    """Copy, mutate and validate (module docstring) into ``work``: {"variant", "rows": [{"mutation", "output",
    "node", "change", "expect", "caught", "verdict", "dir"}], "passed"} with the control row last."""
    from harness.gate.validate import validate_dir
    from models.registry import get_model
    from quantization.manifest import load_manifest
    src, work = Path(src_dir), Path(work)
    entry = pick_variant(load_manifest(src), variant)
    try:
        spec = get_model(entry["model"])
    except KeyError as e:
        raise BadInput(f"{entry['name']}: model {entry['model']!r} is not registered ({e.args[0]})") from None
    tick = progress or (lambda _msg: None)
    rows = []
    for i, m in enumerate([*mutations(spec, coefficient, factor, amount), None]):
        d = work / (f"mutation-{i + 1}" if m else "control")
        row = {"mutation": m["name"] if m else "(control: unchanged copy, must pass)", "output": m["output"] if m else "",
               "expect": list(m["expect"]) if m else [], "dir": str(d)}
        try:
            info = mutate(src, d, entry["name"], m["output"], **m["kw"]) if m else None
        except BadInput as e:            # an output no single head conv feeds (e.g. the detector's concatenated heads)
            rows.append({**row, "node": "", "change": "not mutated", "caught": None, "verdict": f"skipped: {e}"})
            continue
        if m is None:
            copy_variant(src, d, entry["name"])
        tick(f"validating {d.name}: {row['mutation']}")
        res = validate_dir(d, n=n, seed=seed, config=config, backends=list(backends))
        e = next((v for v in res["variants"] if v["name"] == entry["name"]), None)
        rows.append({**row, "node": info["node"] if info else "", "change": info["change"] if info else "unchanged copy",
                     **_judged(m, e)})
    done = [r for r in rows if r["caught"] is not None]
    return {"variant": entry["name"], "model": entry["model"], "n": n, "backends": list(backends), "rows": rows,
            "passed": len(done) > 1 and all(r["caught"] for r in done)}


def selftest_table(res: dict) -> str:
    """Markdown: mutation -> caught, with the gate's verdict. Pure."""
    lines = [f"gate self-test: {res['variant']} mutated on purpose, each copy validated on "
             f"{', '.join(res['backends'])} ({res['n']} clean + {res['n']} noisy held-out samples)", "",
             "| mutation | head conv changed | caught | gate verdict |", "|---|---|---|---|"]
    for r in res["rows"]:
        if r["caught"] is None:
            caught = "skipped"
        elif r["output"]:
            caught = "yes" if r["caught"] else "**NO**"
        else:
            caught = "ok" if r["caught"] else "**FALSE ALARM**"
        where = f"{r['node']}: {r['change']}" if r["node"] else r["change"]
        lines.append(f"| {r['mutation']} | {where} | {caught} | {r['verdict'].replace('|', '/')} |")
    n_m = sum(1 for r in res["rows"] if r["output"] and r["caught"] is not None)
    caught = sum(1 for r in res["rows"] if r["output"] and r["caught"])
    control = next((r for r in res["rows"] if not r["output"]), None)
    if n_m == 0:
        return "\n".join(lines + ["", "FAILED: no output of this file could be mutated (each needs one head "
                                       "convolution), so nothing was checked"])
    lines += ["", f"{'PASSED' if res['passed'] else 'FAILED'}: {caught} of {n_m} mutations caught; control "
              + ("passed" if control and control["caught"] else "FAILED (the gate fails an unchanged file)")]
    return "\n".join(lines)
