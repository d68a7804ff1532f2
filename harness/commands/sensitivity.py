"""``blendbench sensitivity DIR|MODEL``: per-layer sensitivity of an int8 scheme, per output; ``--search``: the
smallest set of layers kept float that meets the model's bounds, and what each step costs."""
from __future__ import annotations

import argparse
import json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sensitivity", help="Per-layer table: one layer kept in float (or quantized alone), per-output errors.",
        description="For every Conv/MatMul/Gemm of the model's fp32 ONNX graph, re-quantize with that layer kept "
                    "in float (--mode float-one) or with that layer alone quantized (--mode quant-one), run it on "
                    "the held-out sets with onnxruntime and print the per-output errors (worst coefficient p99 "
                    "with its name, rotation p99 in degrees, landmark p99 in pixels) and ΔMNE vs the fp32 graph. "
                    "TARGET is an artifact folder (its onnx.fp32 variant) or a registered model (shipped weights). "
                    "--search starts from the fully quantized file (quantization/float_layers.toml's row for the "
                    "model ignored) and finds the smallest set of layers kept float that meets the model's bounds "
                    "(harness/gate/thresholds.toml, or --config): greedy adds layers most harmful first (by the "
                    "float-one table), bisect finds the smallest N first layers in execution order as Polygraphy's "
                    "`debug precision` does; every step prints the layers float, the file's bytes, its latency "
                    "against the fully quantized file (a short ONNX Runtime timing in this process, labelled so; "
                    "not a bench row) and the metric closest to its bound. The search measures the ONNX file; "
                    "--tflite also exports the TFLite file with the first-N answer and validates it on LiteRT "
                    "(float_layers.toml keeps the same first N in both formats), bisecting upward when it misses. "
                    "--search exits 0 when a set is found, 3 "
                    "when not even every layer kept float meets the bounds, 2 on bad input.")
    p.add_argument("target", help="artifact folder written by `blendbench export`, or a registered model name")
    p.add_argument("--scheme", default="int8-static", choices=("int8-static", "int8-dynamic"))
    p.add_argument("--mode", choices=("float-one", "quant-one"), help="table: float-one (default) or quant-one")
    p.add_argument("--n", type=int, default=64, help="held-out samples per set (default 64)")
    p.add_argument("--calib-n", type=int, default=128, help="calibration samples (default 128)")
    p.add_argument("--layers", help="comma-separated node names (default: every quantizable layer; with --search, "
                                    "the layers the search may keep float)")
    p.add_argument("--json", metavar="FILE", help="also write the table's (or the search's) data as JSON")
    s = p.add_argument_group("search")
    s.add_argument("--search", nargs="?", const="both", choices=("greedy", "bisect", "both"),
                   help="find the smallest set of layers kept float that passes: greedy, bisect or both (default)")
    s.add_argument("--direction", default="forward", choices=("forward", "reverse"),
                   help="bisect over the first (forward, default) or the last (reverse) layers in execution order")
    s.add_argument("--config", metavar="TOML", help="bounds TOML overriding harness/gate/thresholds.toml key by key")
    s.add_argument("--timing-s", type=float, default=0.2, metavar="S",
                   help="seconds per timed block, 3 blocks per file interleaved with the fully quantized file "
                        "(default 0.2; 0 = no timing)")
    s.add_argument("--tflite", action="store_true",
                   help="also check the first-N answer on the TFLite file (export, validate on LiteRT) and bisect "
                        "upward when it misses: float_layers.toml keeps the same first N float in both formats")
    s.add_argument("--write-recipe", metavar="FILE",
                   help="write the layers found into FILE as a float_layers.toml row ([model] scheme = N when they "
                        "are the first N convolutions, else the list of node names); FILE's other lines are kept")


def _worst_text(w: dict | None) -> str:
    if not w:
        return "-"
    who = w.get("worst") or w.get("output")
    return f"{w['metric']} {w['value']:.4g} / {w['threshold']:g}" + (f" ({who})" if who else "")


def search_table(res: dict) -> str:
    """Markdown: one row per step of each strategy, then the recipe found. Pure."""
    bounds = ", ".join(f"{k} {v:g}" for k, v in res["bounds"].items())
    lines = [f"{res['model']} ONNX {res['scheme']}: the smallest set of layers kept float (of "
             f"{res['layers_total']}) meeting its bounds ({bounds}) on {res['n']} clean + {res['n']} noisy "
             f"held-out samples, vs the fp32 graph. Latency: {res['timing'] or 'not timed (--timing-s 0)'}."
             + (" Rows \"tflite\": the TFLite file of the first N convolutions float, exported and validated on "
                "LiteRT as `blendbench validate` does (bytes vs the TFLite fp32 file; not timed)."
                if res.get("tflite") else ""),
             "", "| strategy | step | layers float | change | bytes (% of fp32) | latency vs fully quantized | "
             "worst metric / bound | verdict |", "|---|---:|---:|---|---:|---:|---|---|"]
    for s in res["steps"]:
        lat = "-" if s["latency_ratio"] is None else f"x{s['latency_ratio']:.2f}"
        lines.append(f"| {s['strategy']} | {s['step']} | {s['n_float']} | {s['change']} | {s['bytes']:,} "
                     f"({s['bytes_pct']:.0f} %) | {lat} | {_worst_text(s['worst'])} | "
                     f"{'PASS' if s['passed'] else 'FAIL'} |")
    r = res["recipe"]
    lines.append("")
    if r is None:
        lines.append("no set of layers kept float meets the bounds (not even every layer float)")
    else:
        form = (f"the first {r['first_n']} convolutions (quantization/float_layers.toml: "
                f"{_recipe_row(res['scheme'])} = {r['first_n']})" if r["first_n"] is not None else "not a first-N prefix")
        lines.append(f"recipe ({r['found_by']}): {r['n_float']} layer(s) float, {form}: "
                     + (", ".join(r["layers"]) or "(none)"))
    return "\n".join(lines)


def _layers(text: str | None) -> list[str] | None:
    return [x.strip() for x in text.split(",") if x.strip()] if text else None


def _recipe_comment(res: dict, target: str) -> list[str]:
    r, checked = res["recipe"], bool(res.get("tflite"))
    w, on_tflite = r["worst"], "tflite" in r["found_by"]
    if on_tflite:
        which, size = "the TFLite file on LiteRT; the ONNX file met its bounds with fewer", "the TFLite fp32 file"
    else:
        which = "the ONNX file; " + ("the TFLite file with the same first N met its bounds on LiteRT" if checked
                                     else "the TFLite file keeps the same first N convolutions, not checked")
        size = "the ONNX fp32 file"
    lat = "" if r["latency_ratio"] is None else f", ONNX Runtime 1 thread x{r['latency_ratio']:.2f} of the fully quantized file"
    return [f"`blendbench sensitivity {target} --scheme {res['scheme']} --search{' --tflite' if checked else ''}`: "
            f"{r['n_float']} of {res['layers_total']} layers float ({r['found_by']}),",
            f"{w['metric']} {w['value']:.4g} (bound {w['threshold']:g}) on {res['n']} clean + {res['n']} noisy "
            f"held-out samples ({which});",
            f"file {r['bytes']:,} bytes ({r['bytes_pct']:.0f} % of {size}){lat}."]


def _run_search(args, console) -> int:
    import tempfile

    from harness.exitcodes import CLEAN, GATE_FAILURE
    from harness.gate.sensitivity import search, tflite_check
    from models.errors import BadInput
    from models.jsonsafe import json_clean
    if args.mode == "quant-one":
        raise BadInput("--search ranks the layers by the float-one table; --mode quant-one does not apply")
    if args.timing_s < 0:
        raise BadInput(f"--timing-s {args.timing_s:g}: must be 0 or more")
    res = search(args.target, args.scheme, args.search, n=args.n, calib_n=args.calib_n, config=args.config,
                 direction=args.direction, layers=_layers(args.layers), timing_s=args.timing_s,
                 progress=lambda msg: console.print(f"  {msg}"))
    if args.tflite:
        with tempfile.TemporaryDirectory(prefix="bb-search-tflite-") as tmp:
            tflite_check(res, args.target, tmp, config=args.config, progress=lambda msg: console.print(f"  {msg}"))
    print(search_table(res))
    r = res["recipe"]
    if args.write_recipe and r is not None:
        from quantization.float_layers import write_recipe
        value = r["first_n"] if r["first_n"] is not None else r["layers"]
        print(f"wrote {write_recipe(args.write_recipe, res['model'], _recipe_row(res['scheme']), value, _recipe_comment(res, args.target))}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(json_clean(res), f, indent=1)
    return CLEAN if r is not None else GATE_FAILURE


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from harness.gate.sensitivity import sensitivity, sensitivity_table
    from models.jsonsafe import json_clean
    from models.errors import BadInput
    if args.n < 1 or args.calib_n < 1:
        raise BadInput("--n and --calib-n must be at least 1")
    console = Console(stderr=True)
    if args.search:
        return _run_search(args, console)
    if args.write_recipe:
        raise BadInput("--write-recipe needs --search")
    res = sensitivity(args.target, args.scheme, args.mode or "float-one", n=args.n, calib_n=args.calib_n,
                      layers=_layers(args.layers), progress=lambda msg: console.print(f"  {msg}"))
    print(sensitivity_table(res))
    if args.json:
        rows = [{"layer": r["layer"], "op": r["op"], **{k: v for k, v in r["metrics"].items() if k != "per_output"}}
                for r in res["rows"]]
        with open(args.json, "w") as f:
            json.dump(json_clean({**res, "rows": rows}), f, indent=1)
    return 0


def _recipe_row(scheme: str) -> str:
    """The float_layers.toml row a found recipe sets: a static int8 file with float layers is the mixed variant
    (int8-static stays the fully quantized file)."""
    return "int8-static-mixed" if scheme == "int8-static" else scheme
