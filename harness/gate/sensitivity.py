"""``blendbench sensitivity DIR|MODEL``: which layer an int8 scheme hurts, per output, in its own units.

The way Polygraphy's layer-wise comparison and ai-edge-quantizer's recipe ladder are used: for each
quantizable layer of the ONNX graph (Conv / MatMul / Gemm), re-quantize the model with that one layer
kept in float (``mode="float-one"``) or with that layer alone quantized (``"quant-one"``), run it on
the held-out sets (onnxruntime, in this process) and measure the per-output task metrics and ΔMNE
(``harness.gate.accuracy.compare``) against the fp32 graph's outputs. The first rows are the whole
scheme and the fp32 file itself (0 by construction). A large drop when a layer stays in float (or a
large error when it alone is quantized) marks the layer that limits the scheme.

``search`` (``--search``) turns the table into a recipe: the smallest set of layers kept float that meets the
model's bounds, found greedily (layers in the order of the float-one table, most harmful first) and/or by
bisection over the first N layers in execution order (Polygraphy's ``debug precision``), each step's cost
printed: layers float, file bytes, a short ONNX Runtime timing against the fully quantized file, and the metric
closest to its bound. The search starts from the fully quantized file whatever ``quantization/float_layers.toml``
keeps float today (its row is overridden to 0 for the search).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models.errors import BadInput

SCHEMES = ("int8-static", "int8-dynamic")
MODES = ("float-one", "quant-one")
SHOWN = ("coef_p99", "rot_p99_deg", "point_p99_px", "dmne", "dmne_noisy")


def _session(data: bytes):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])


def _run_onnx(data: bytes, sets: dict, names_in: list[str], names_out: list[str]) -> dict:
    sess = _session(data)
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


@dataclass
class Probe:
    """One model's fp32 ONNX graph, the scheme's build function and the held-out sets with the fp32 outputs:
    what every re-quantized file of the table (and of a search) is measured against."""
    spec: object
    job: object
    scheme: str
    n: int
    seed: int
    calib_n: int
    sets: dict = field(default_factory=dict)
    ref: dict = field(default_factory=dict)

    @property
    def names(self) -> tuple[list[str], list[str]]:
        return [t.name for t in self.spec.inputs], [t.name for t in self.spec.outputs]

    def build(self, **kw) -> bytes:
        """The scheme's ONNX file; ``exclude``: node names kept float, ``only``: quantize these alone."""
        from quantization import export_onnx
        fn = export_onnx.int8_static if self.scheme == "int8-static" else export_onnx.int8_dynamic
        return fn(self.job, **kw)

    def metrics(self, data: bytes) -> dict:
        """``harness.gate.accuracy.output_metrics`` of the file ``data`` against the fp32 graph's outputs."""
        from harness.gate.output_metrics import output_metrics
        return output_metrics(self.spec, self.sets, self.ref, _run_onnx(data, self.sets, *self.names))

    def nodes(self) -> list[tuple[str, str]]:
        """(name, op) of the quantizable layers, in execution order."""
        from quantization import export_onnx
        return export_onnx.quantizable_nodes(self.job)


def sensitivity_probe(target: str, scheme: str = "int8-static", n: int = 64, seed: int = 7, calib_n: int = 128,
          calib_seed: int = 0) -> Probe:
    """The :class:`Probe` of a registered model or an artifact folder's onnx.fp32 variant."""
    if scheme not in SCHEMES:
        raise BadInput(f"--scheme {scheme!r}: one of {', '.join(SCHEMES)}")
    spec, job = _job(target, calib_n, calib_seed)
    p = Probe(spec, job, scheme, n, seed, calib_n)
    p.sets = {s: spec.eval_set(n, seed, s == "noisy") for s in ("clean", "noisy")}
    p.ref = _run_onnx(job.base("onnx"), p.sets, *p.names)
    return p


def layer_rows(p: Probe, mode: str = "float-one", layers: list[str] | None = None, progress=None) -> list[dict]:
    """[{"layer", "op", "metrics"}]: the whole scheme, the fp32 file, then one row per layer (``mode``)."""
    if mode not in MODES:
        raise BadInput(f"--mode {mode!r}: one of {', '.join(MODES)}")
    nodes = p.nodes()
    if layers:
        unknown = sorted(set(layers) - {nm for nm, _ in nodes})
        if unknown:
            raise BadInput(f"--layers: no such node {', '.join(unknown)} (nodes: {', '.join(nm for nm, _ in nodes)})")
        nodes = [(nm, op) for nm, op in nodes if nm in layers]
    tick = progress or (lambda _msg: None)
    rows = [{"layer": "(all layers quantized)", "op": "", "data": lambda: p.build()},
            {"layer": "(fp32 file)", "op": "", "data": lambda: p.job.base("onnx")}]
    for name, op in nodes:
        kw = {"exclude": (name,)} if mode == "float-one" else {"only": [name]}
        rows.append({"layer": name, "op": op, "data": (lambda kw=kw: p.build(**kw))})
    out = []
    for r in rows:
        tick(f"{p.scheme} {mode}: {r['layer']}")
        out.append({"layer": r["layer"], "op": r["op"], "metrics": p.metrics(r["data"]())})
    return out


def sensitivity(target: str, scheme: str = "int8-static", mode: str = "float-one", n: int = 64, seed: int = 7,
                calib_n: int = 128, calib_seed: int = 0, layers: list[str] | None = None, progress=None) -> dict:
    """{"model", "scheme", "mode", "n", "rows": [{"layer", "op", "metrics": {...}}], "bounds"}; the first
    rows are "(all layers quantized)" and "(fp32 file)". ``layers``: only these node names."""
    from harness.gate.bounds import bounds_for, load_thresholds
    if mode not in MODES:
        raise BadInput(f"--mode {mode!r}: one of {', '.join(MODES)}")
    p = sensitivity_probe(target, scheme, n, seed, calib_n, calib_seed)
    rows = layer_rows(p, mode, layers, progress)
    return {"model": p.spec.name, "scheme": scheme, "mode": mode, "n": n, "seed": seed, "calib_n": calib_n,
            "rows": rows, "bounds": bounds_for(load_thresholds(), p.spec.name, scheme) or {}}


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


# ---------------------------------------------------------------- search: the smallest float set that passes

TIMING_LABEL = ("ONNX Runtime CPU, 1 thread, in this process, interleaved with the fully quantized file "
                "(a short timing, not a bench row)")


def _block_ms(sess, feed: dict, seconds: float) -> float:
    """Median ms per call over ``seconds`` of back-to-back calls (at least 5)."""
    import time
    times, t_end = [], time.perf_counter() + seconds
    while len(times) < 5 or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        sess.run(None, feed)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


class _Clock:
    """Latency of a file relative to the fully quantized one: ``rounds`` alternating blocks of each."""

    def __init__(self, base: bytes, feed: dict, seconds: float, rounds: int = 3):
        self.feed, self.seconds, self.rounds = feed, seconds, rounds
        self.base = _session(base) if seconds > 0 else None

    def ratio(self, data: bytes) -> tuple[float | None, float | None]:
        """(median ms of ``data`` / median ms of the fully quantized file, ms of ``data``); None without timing."""
        if self.base is None:
            return None, None
        sess = _session(data)
        for s in (self.base, sess):                     # warm-up
            _block_ms(s, self.feed, 0.0)
        base, mine = [], []
        for _ in range(self.rounds):
            base.append(_block_ms(self.base, self.feed, self.seconds))
            mine.append(_block_ms(sess, self.feed, self.seconds))
        return float(np.median(mine) / np.median(base)), float(np.median(mine))


class _Steps:
    """Evaluates float sets (kept once per set): bytes, latency ratio, checks against the bounds."""

    def __init__(self, p: Probe, thresholds: dict, seconds: float, tick):
        self.p, self.thresholds, self.tick, self.seen = p, thresholds, tick, {}
        self.order = [nm for nm, _ in p.nodes()]
        self.fp32_bytes = len(p.job.base("onnx"))
        es = p.sets["clean"]
        feed = {k: es.inputs[k][:1] for k in p.names[0]}
        self.clock = _Clock(p.build(), feed, seconds)

    def __call__(self, floated, timed: bool = True) -> dict:
        from harness.gate.bounds import judge
        key = frozenset(floated)
        e = self.seen.get(key)
        if e is None:
            names = [nm for nm in self.order if nm in key]
            self.tick(f"{len(names)} layer(s) float: {', '.join(names[-3:]) or '(none)'}")
            data = self.p.build(exclude=tuple(names))
            v = judge(self.p.metrics(data), self.thresholds, self.p.spec.name, self.p.scheme, self.p.spec.outputs)
            e = self.seen[key] = {"float": names, "n_float": len(names), "bytes": len(data), "_data": data,
                                  "bytes_pct": 100.0 * len(data) / self.fp32_bytes, "latency_ratio": None,
                                  "ms": None, "passed": v["passed"], "worst": v["limiting"]}
        if timed and e["latency_ratio"] is None and self.clock.base is not None:
            e["latency_ratio"], e["ms"] = self.clock.ratio(e["_data"])
        return e


def _step_row(strategy: str, i: int, change: str, e: dict) -> dict:
    return {"strategy": strategy, "step": i, "change": change, **{k: v for k, v in e.items() if k != "_data"}}


def _greedy(ev: _Steps, candidates: list[str], tick) -> tuple[list[dict], dict | None]:
    """Layers added most harmful first (lowest worst-check ratio when that layer alone is kept float)."""
    base = ev(())
    steps = [_step_row("greedy", 0, "(fully quantized)", base)]
    if base["passed"]:
        return steps, base
    tick("greedy: ranking the layers, one kept float at a time")
    score = {nm: ev((nm,), timed=False)["worst"]["ratio"] for nm in candidates}
    ranked = sorted(candidates, key=lambda nm: (score[nm], ev.order.index(nm)))
    chosen: list[str] = []
    for nm in ranked:
        chosen.append(nm)
        e = ev(chosen)
        steps.append(_step_row("greedy", len(steps), f"+ {nm}", e))
        if e["passed"]:
            return steps, e
    return steps, None


def _bisect(ev: _Steps, candidates: list[str], direction: str) -> tuple[list[dict], dict | None]:
    """The smallest N whose first (``forward``) or last (``reverse``) N layers kept float pass, by bisection
    (assumes more float layers never hurt, as Polygraphy's ``debug precision`` does)."""
    order = candidates if direction == "forward" else candidates[::-1]
    word = "first" if direction == "forward" else "last"
    steps: list[dict] = []
    if not order:
        return [_step_row("bisect", 0, "(fully quantized)", ev(()))], (ev(()) if ev(())["passed"] else None)

    def at(k: int) -> dict:
        e = ev(order[:k])
        steps.append(_step_row("bisect", len(steps), f"{word} {k}" if k else "(fully quantized)", e))
        return e
    if at(0)["passed"]:
        return steps, ev(())
    lo, hi = 0, len(order)
    if not at(hi)["passed"]:
        return steps, None
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if at(mid)["passed"] else (mid, hi)
    return steps, ev(order[:hi])


def search(target: str, scheme: str = "int8-static", strategy: str = "both", n: int = 64, seed: int = 7,
           calib_n: int = 128, calib_seed: int = 0, config=None, direction: str = "forward",
           layers: list[str] | None = None, timing_s: float = 0.2, progress=None) -> dict:
    """The smallest set of layers kept float whose file meets the model's bounds (module docstring):
    {"model", "scheme", "n", "bounds", "steps": [...], "results": {strategy: step | None}, "recipe"}."""
    from harness.gate.bounds import applicable, bounds_for, load_thresholds
    from quantization import float_layers
    if strategy not in ("greedy", "bisect", "both"):
        raise BadInput(f"--search {strategy!r}: greedy, bisect or both")
    if direction not in ("forward", "reverse"):
        raise BadInput(f"--direction {direction!r}: forward or reverse")
    p = sensitivity_probe(target, scheme, n, seed, calib_n, calib_seed)
    thresholds = load_thresholds(config)
    bounds = applicable(bounds_for(thresholds, p.spec.name, scheme) or {}, p.spec.outputs)
    if not bounds:
        raise BadInput(f"{p.spec.name} {scheme}: no accuracy bounds to search against (see --config)")
    tick = progress or (lambda _msg: None)
    with float_layers.overridden(p.spec.name, scheme, 0):
        ev = _Steps(p, thresholds, timing_s, tick)
        candidates = [nm for nm in ev.order if not layers or nm in layers]
        unknown = sorted(set(layers or ()) - set(ev.order))
        if unknown:
            raise BadInput(f"--layers: no such node {', '.join(unknown)} (nodes: {', '.join(ev.order)})")
        steps, results = [], {}
        for name, fn in (("bisect", lambda: _bisect(ev, candidates, direction)),
                         ("greedy", lambda: _greedy(ev, candidates, tick))):
            if strategy in (name, "both"):
                s, results[name] = fn()
                steps += s
    found = sorted(((k, r) for k, r in results.items() if r), key=lambda kr: (kr[1]["n_float"], kr[1]["bytes"]))
    convs = [nm for nm, op in p.nodes() if op == "Conv"]
    recipe = None
    if found:
        how, best = found[0]
        first_n = best["n_float"] if set(best["float"]) == set(convs[:best["n_float"]]) else None
        recipe = {"found_by": how, "layers": best["float"], "first_n": first_n,
                  **{k: best[k] for k in ("n_float", "bytes", "bytes_pct", "latency_ratio", "worst")}}
    clean = lambda r: r and {k: v for k, v in r.items() if k != "_data"}  # noqa: E731
    return {"model": p.spec.name, "scheme": scheme, "n": n, "seed": seed, "calib_n": calib_n, "bounds": bounds,
            "direction": direction, "layers_total": len(candidates), "timing": TIMING_LABEL if timing_s > 0 else None,
            "convs": convs, "steps": steps, "results": {k: clean(r) for k, r in results.items()}, "recipe": recipe}


def _source_checkpoint(target: str) -> str | None:
    """The checkpoint an artifact folder's onnx.fp32 file was exported from (None: a registered model's weights)."""
    if not Path(target).is_dir():
        return None
    from quantization.manifest import load_manifest
    e = next(e for e in load_manifest(target)["variants"] if e["format"] == "onnx" and e["precision"] == "fp32")
    return e.get("source_checkpoint")


def tflite_check(res: dict, target: str, workdir: str | Path, config=None, progress=None) -> dict:
    """The search's first-N answer on the TFLite file (``float_layers.toml`` keeps the same first N convolutions
    float in both formats): ``blendbench export`` of tflite.fp32 + the scheme with N first convolutions float,
    ``validate_dir`` on LiteRT; when it misses the bounds, bisection between N and every convolution. Adds the
    steps (strategy "tflite") to ``res`` and, when the TFLite file needs more, makes that N the recipe."""
    from harness.gate.validate import validate_dir
    from quantization import float_layers
    from quantization.export import export_all
    bis, rec = res["results"].get("bisect"), res["recipe"]
    start = rec["first_n"] if rec and rec["first_n"] is not None else (bis or {}).get("n_float")
    if start is None:
        raise BadInput("--tflite checks a first-N answer: the search found none (use --search bisect or both)")
    tick, ckpt, steps = progress or (lambda _m: None), _source_checkpoint(target), []

    def at(k: int) -> bool:
        d = Path(workdir) / f"first-{k}"
        tick(f"TFLite {res['scheme']}, first {k} convolutions float: export, validate on LiteRT")
        with float_layers.overridden(res["model"], res["scheme"], k):
            export_all(d, [res["model"]], checkpoint=ckpt, calib_n=res["calib_n"],
                       variants=f"tflite.fp32,tflite.{res['scheme']}", progress=False)
        v = validate_dir(d, n=res["n"], seed=res["seed"], config=config, backends=["litert"])["variants"]
        e, f = (next(x for x in v if x["precision"] == prec) for prec in (res["scheme"], "fp32"))
        steps.append({"strategy": "tflite", "step": len(steps), "change": f"first {k} (LiteRT)", "n_float": k,
                      "float": res["convs"][:k], "bytes": e["bytes"], "bytes_pct": 100.0 * e["bytes"] / f["bytes"],
                      "latency_ratio": None, "ms": None, "passed": bool(e["passed"]), "worst": e["limiting"]})
        return bool(e["passed"])
    found, total = start, len(res["convs"])
    if not at(start):
        lo, hi, found = start, total, None
        if at(total):
            while hi - lo > 1:
                mid = (lo + hi) // 2
                lo, hi = (lo, mid) if at(mid) else (mid, hi)
            found = hi
    res["steps"] += steps
    res["tflite"] = {"first_n": found, "checked_from": start}
    if found is None:
        res["recipe"] = None
    elif rec is None or rec["first_n"] != found:
        last = next(s for s in steps[::-1] if s["n_float"] == found)
        res["recipe"] = {"found_by": "bisect + tflite", "layers": res["convs"][:found], "first_n": found,
                         **{k: last[k] for k in ("n_float", "bytes", "bytes_pct", "latency_ratio", "worst")}}
    return res
