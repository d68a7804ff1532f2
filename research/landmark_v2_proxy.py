"""Landmark v2 proxy: the candidate layouts of ``models.landmarks.network_v2`` against v1 and MediaPipe's landmark
model, on latency only (untrained weights: latency does not depend on them), before the long training.

    python research/landmark_v2_proxy.py export [--out .cache/proxy/landmark_v2] [--calib-n 32] [--only fused4]
    python research/landmark_v2_proxy.py time [--out ...] [--rounds 15] [--inner 20] [--profile] [--json F]
    python research/landmark_v2_proxy.py instructions [--out ...] [--json F]

``export``: v1 (``landmarks``, the shipped weights) and every candidate (``CANDIDATES``, random init, BatchNorm
at its initial statistics) to TFLite fp32 / int8-static and ONNX fp32 / int8-static, through the project's own
export (``quantization.export.export_all``: the same converters, recipes and calibration as a nightly, here on
``--calib-n`` renders), into ``OUT/<name>/``.

``time``: one interleaved run on LiteRT (XNNPACK), 1 thread (``research/int8_profile.py``'s A/B loop: every
round runs each file ``--inner`` times in turn), MediaPipe's landmark file first (the baseline of every ratio);
per file the wall p50, the fastest round, the thread CPU time p50 (a run preempted by other work on the cores
does not count) and each one's ratio to MediaPipe, plus each v2 file's int8-static / fp32 ratio; then the load
average and ``machine.isa``. ``--profile`` adds the per-op profiles by op type: LiteRT by prefix differences
(``harness.backends.op_profile.tflite_prefix_profile``, thread CPU time) and ONNX Runtime's profiler.

``instructions``: instructions retired per inference under valgrind (callgrind, one dump per
``Interpreter::Invoke``, the last of 3 taken), load-immune: a second, independent view of the same ratios.
Valgrind reports its own CPU to XNNPACK, so the kernels it runs may not be the native ones: the record says so.

Decision rule (fixed before the first measurement): among candidates with fp32 CPU p50 <= 0.6 x MediaPipe's
and int8-static / fp32 <= 1.0 (both from the thread CPU time of this run), the one with the lowest int8-static
CPU time; none passing both -> the lowest fp32 CPU time, reported as missing the bar.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "research"))

DEFAULT_OUT = ROOT / ".cache/proxy/landmark_v2"
VARIANTS = "tflite.fp32,tflite.int8-static,onnx.fp32,onnx.int8-static"
FILES = {"fp32": "tflite_fp32.tflite", "int8-static": "tflite_int8_static.tflite"}
ONNX = {"fp32": "onnx_fp32.onnx", "int8-static": "onnx_int8_static.onnx"}


def specs() -> dict:
    """name -> ModelSpec: v1 on its shipped weights, then every v2 candidate (random init)."""
    from models.landmarks.network_v2 import CANDIDATES, LandmarkNetV2, LandmarkV2Config
    from models.landmarks.task import spec
    from models.registry import get_model
    out = {"v1": get_model("landmarks")}
    for name in CANDIDATES:
        out[name] = spec(f"landmarks-v2-{name}", lambda n=name: LandmarkNetV2(LandmarkV2Config.candidate(n)), None,
                         f"v2 candidate {name} (random init)")
    return out


def export(out: Path, calib_n: int, only: list[str] | None = None) -> None:
    import torch
    from models.landmarks.network import flops
    from models.training import count_params
    from quantization.export import export_all
    torch.manual_seed(0)
    models_json = out / "models.json"
    info = json.loads(models_json.read_text()) if only and models_json.is_file() else {}
    for name, sp in specs().items():
        if only and name not in only:
            continue
        export_all(out / name, [sp], calib_n=calib_n, variants=VARIANTS, progress=False)
        m = sp.build()
        info[name] = {"params": count_params(m), "mflops": flops(m) / 1e6,
                      "config": getattr(m.cfg, "to_dict", lambda: {})()}
        print(f"{name}: {info[name]['params']:,} params, {info[name]['mflops']:.0f} MFLOPs -> {out / name}")
    models_json.write_text(json.dumps(info, indent=2) + "\n")


def files(out: Path, table: dict) -> list[tuple[str, str, Path]]:
    """(model, precision, path): MediaPipe's landmark file first, then each model's files of ``table``."""
    from harness.imports.baselines import locate
    found = locate()
    if not found.paths:
        raise SystemExit(f"error: {found.reason}")
    rows = [("mediapipe", "fp32 (fp16 weights)", found.paths["landmarks"])] if table is FILES else []
    for name in json.loads((out / "models.json").read_text()):
        for prec, fname in table.items():
            p = out / name / "landmarks" / fname
            if not p.is_file():
                p = next((out / name).glob(f"*/{fname}"), p)
            if not p.is_file():
                raise SystemExit(f"error: {p}: not exported (run `export` first)")
            rows.append((name, prec, p))
    return rows


def decide(res: list[dict], mp_cpu: float) -> dict:
    """The decision rule of the module docstring over the measured rows."""
    by = {(r["model"], r["precision"]): r for r in res}
    cands = sorted({r["model"] for r in res} - {"mediapipe", "v1"})
    judged = []
    for c in cands:
        fp, q = by[(c, "fp32")]["cpu_p50_ms"], by[(c, "int8-static")]["cpu_p50_ms"]
        judged.append({"candidate": c, "fp32_vs_mediapipe": fp / mp_cpu, "int8_over_fp32": q / fp, "int8_ms": q,
                       "fp32_ms": fp, "passes": fp / mp_cpu <= 0.6 and q / fp <= 1.0})
    passing = [j for j in judged if j["passes"]]
    pick = min(passing, key=lambda j: j["int8_ms"]) if passing else min(judged, key=lambda j: j["fp32_ms"])
    return {"judged": judged, "chosen": pick["candidate"], "meets_bars": bool(passing)}


def time_run(out: Path, rounds: int, inner: int, profile: bool) -> dict:
    from harness.machine import machine_info
    from int8_profile import ab
    rows = files(out, FILES)
    res = ab([str(p) for _, _, p in rows], 1, rounds, inner)
    for (model, prec, _), r in zip(rows, res):
        r.update(model=model, precision=prec)
    mp_cpu = res[0]["cpu_p50_ms"]
    by = {(r["model"], r["precision"]): r for r in res}
    for r in res:
        if r["precision"] == "int8-static":
            base = by[(r["model"], "fp32")]
            r["int8_over_fp32_cpu"] = r["cpu_p50_ms"] / base["cpu_p50_ms"]
            r["int8_over_fp32_wall"] = r["wall_p50_ms"] / base["wall_p50_ms"]
    out_d = {"threads": 1, "rounds": rounds, "inner": inner, "ab": res, "loadavg": list(os.getloadavg()),
             "machine": machine_info(), "decision": decide(res, mp_cpu)}
    if profile:
        out_d["profiles"] = profiles(rows, out)
    return out_d


def profiles(rows, out: Path) -> dict:
    from ai_edge_litert.interpreter import Interpreter
    from harness.backends.op_profile import ort_profile, tflite_prefix_profile
    from int8_profile import _interpreter
    prof = {}
    for model, prec, p in rows:
        it = _interpreter(str(p), 1)
        feed = {d["index"]: it.get_tensor(d["index"]) for d in it.get_input_details()}

        def set_inputs(x, feed=feed):
            for i, v in feed.items():
                x.set_tensor(i, v)
        prof[f"litert {model} {prec}"] = tflite_prefix_profile(p, Interpreter, 1, set_inputs, budget_s=6.0)
    x = np.random.default_rng(0).random((1, 256, 256, 3), dtype=np.float32)
    for model, prec, p in files(out, ONNX):
        prof[f"onnxruntime {model} {prec}"] = ort_profile(p, 1, {"image": x}, budget_s=3.0)
    return prof


CALLGRIND_CHILD = """
import sys, numpy as np
from ai_edge_litert.interpreter import Interpreter
it = Interpreter(model_path=sys.argv[1], num_threads=1); it.allocate_tensors()
d = it.get_input_details()[0]; x = np.random.default_rng(0).random(d["shape"], dtype=np.float32)
it.set_tensor(d["index"], x.astype(d["dtype"]))
for _ in range(3): it.invoke()
"""


def instructions(path: Path) -> dict:
    """Instructions per inference (the 3rd Invoke) of one TFLite file under callgrind."""
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "cg.out"
        cmd = ["valgrind", "--tool=callgrind", "--collect-atstart=no", "--toggle-collect=*Interpreter::Invoke*",
               "--dump-after=*Interpreter::Invoke*", f"--callgrind-out-file={base}", sys.executable, "-c",
               CALLGRIND_CHILD, str(path)]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
        dumps = sorted(Path(tmp).glob("cg.out*"), key=lambda q: int(q.name.rsplit(".", 1)[-1])
                       if q.name.rsplit(".", 1)[-1].isdigit() else -1)
        totals = []
        for q in dumps:
            m = re.search(r"^(?:summary|totals):\s+(\d+)", q.read_text(errors="replace"), re.M)
            if m and int(m.group(1)) > 0:
                totals.append(int(m.group(1)))
        if not totals:
            return {"error": (proc.stderr or "no callgrind dump")[-400:]}
        return {"instructions": totals[-1], "dumps": len(totals)}


def instructions_run(out: Path) -> dict:
    from harness.machine import machine_info
    res = []
    for model, prec, p in files(out, FILES):
        r = {"model": model, "precision": prec, **instructions(p)}
        print(f"{model:10} {prec:20} {r.get('instructions', r.get('error'))}", flush=True)
        res.append(r)
    return {"rows": res, "machine": machine_info(), "note": "callgrind: valgrind's own CPUID decides the kernels"}


def print_time(d: dict) -> None:
    print(f"{'model':10} {'precision':20} {'wall p50':>9} {'/MP':>6} {'CPU p50':>8} {'/MP':>6} {'int8/fp32 CPU':>14}")
    mp = d["ab"][0]
    for r in d["ab"]:
        q = f"{r['int8_over_fp32_cpu']:14.3f}" if "int8_over_fp32_cpu" in r else f"{'':14}"
        print(f"{r['model']:10} {r['precision']:20} {r['wall_p50_ms']:9.3f} {r['wall_p50_ms'] / mp['wall_p50_ms']:6.3f} "
              f"{r['cpu_p50_ms']:8.3f} {r['cpu_p50_ms'] / mp['cpu_p50_ms']:6.3f} {q}")
    print(f"ms per inference, LiteRT XNNPACK, 1 thread, {d['rounds']} interleaved rounds x {d['inner']}; load average "
          f"{' '.join(f'{x:.2f}' for x in d['loadavg'])}; machine.isa {d['machine'].get('isa')!r}")
    dec = d["decision"]
    print(f"chosen: {dec['chosen']} ({'meets both bars' if dec['meets_bars'] else 'no candidate meets both bars'})")
    for name, p in (d.get("profiles") or {}).items():
        if p:
            top = sorted(p["by_type"].items(), key=lambda kv: -kv[1])[:6]
            print(f"  {name:34} total {p['total_ms']:7.3f} ms: " + ", ".join(f"{t} {ms:.3f}" for t, ms in top))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=["export", "time", "instructions"])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--calib-n", type=int, default=32)
    ap.add_argument("--only", help="export: only these comma-separated names (v1 or candidates), keeping the others")
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--inner", type=int, default=20)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--json", type=Path, help="also write the numbers to this file")
    a = ap.parse_args(argv)
    if a.what == "export":
        export(a.out, a.calib_n, a.only.split(",") if a.only else None)
        return 0
    if not (a.out / "models.json").is_file():
        print(f"error: {a.out}: no exported proxy (run `export` first)", file=sys.stderr)
        return 2
    if a.what == "time":
        d = time_run(a.out, a.rounds, a.inner, a.profile)
        print_time(d)
    else:
        d = instructions_run(a.out)
    if a.json:
        a.json.write_text(json.dumps(d, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
