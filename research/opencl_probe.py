"""Latency of the default Mixer on the OpenCL backends (PoCL here) vs ONNX Runtime CPU.

    python research/opencl_probe.py [--runs 200] [--threads 2] [--json out.json]

Exports models.blendshapes.mixer.MixerConfig() (random init, seed 0) to ONNX opset 20, then
runs each engine in its own child process: ORT CPU EP, opencl-opencv and
opencl-tinygrad, the OpenCL ones twice: with an empty kernel cache (cold: the
full kernel compile) and again with the cache the first run filled (warm).
Prints compile (first run) ms, steady-state p50/p90 ms and max |diff| vs ORT.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

_CHILD = textwrap.dedent("""
    import json, sys, time
    from pathlib import Path
    import numpy as np
    backend, model, inputs, outputs, threads, runs = sys.argv[1:7]
    threads, runs = int(threads), int(runs)
    data = np.load(inputs)
    feeds = {k: data[k] for k in data.files}
    if backend == "onnxruntime":
        import onnxruntime as ort
        so = ort.SessionOptions(); so.intra_op_num_threads = threads; so.inter_op_num_threads = 1
        t = time.perf_counter()
        sess = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
        names = [o.name for o in sess.get_outputs()]
        call = lambda: dict(zip(names, sess.run(names, feeds)))
        t1 = time.perf_counter(); call(); first = (time.perf_counter() - t1) * 1e3
        prof = {"compile_ms": first, "ran_on_opencl": False}
    else:
        from harness.backends.opencl_opencv import OpenCLOpenCVBackend
        from harness.backends.opencl_tinygrad import OpenCLTinygradBackend
        b = {"opencl-opencv": OpenCLOpenCVBackend, "opencl-tinygrad": OpenCLTinygradBackend}[backend]()
        b.load(Path(model), threads)
        call = lambda: b.run(feeds)
        prof = None
    for _ in range(max(10, runs // 10)):
        call()
    ts = []
    for _ in range(runs):
        t = time.perf_counter(); out = call(); ts.append((time.perf_counter() - t) * 1e3)
    np.savez(outputs, **out)
    if prof is None:
        prof = b.profile()
        ev = prof["evidence"]
        ev.pop("per_layer_ms_first_run", None); ev.pop("per_layer_ms_last_run", None); ev.pop("jit_kernel_names", None)
    print("RESULT " + json.dumps({"p50_ms": float(np.percentile(ts, 50)), "p90_ms": float(np.percentile(ts, 90)),
                                  "min_ms": float(np.min(ts)), "n_runs": runs, "profile": prof}))
""")


def _child(backend, model, inputs, outputs, threads, runs, env=None) -> dict:
    proc = subprocess.run([sys.executable, "-c", _CHILD, backend, str(model), str(inputs), str(outputs), str(threads),
                           str(runs)], cwd=ROOT, capture_output=True, text=True, env={**os.environ, **(env or {})},
                          timeout=900)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        return {"error": f"exit {proc.returncode}: {proc.stderr.strip()[-500:]}"}
    return json.loads(lines[-1][len("RESULT "):])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=200, help="timed runs per engine (after warm-up)")
    ap.add_argument("--threads", type=int, default=2, help="ORT intra-op threads / PoCL worker threads")
    ap.add_argument("--json", type=Path, help="write all results here")
    args = ap.parse_args()

    import torch

    from harness.backends.opencl_device import pick_device
    from models.blendshapes.mixer import BlendshapeMixer, MixerConfig, flops_per_sample

    dev, reason = pick_device()
    work = Path(tempfile.mkdtemp(prefix="opencl_probe_"))
    torch.manual_seed(0)
    cfg = MixerConfig()
    model = BlendshapeMixer(cfg).eval()
    x = (torch.rand(1, 146, 2) * 200).float()
    onnx_path = work / "mixer.onnx"
    torch.onnx.export(model, (x,), str(onnx_path), input_names=["landmarks"], output_names=["blendshapes", "rotation6d"],
                      opset_version=20, dynamo=False)
    inputs = work / "in.npz"
    np.savez(inputs, landmarks=x.numpy())
    print(f"model: MixerConfig() {cfg.to_dict()}, {flops_per_sample(cfg) / 1e6:.1f} MFLOP; "
          f"device: {dev.device if dev else reason}")

    results = {"ort": _child("onnxruntime", onnx_path, inputs, work / "ort.npz", args.threads, args.runs)}
    ref = np.load(work / "ort.npz")
    cold = work / "cold_cache"
    for backend in ("opencl-opencv", "opencl-tinygrad"):
        for label, env in (("cold", {"BLENDBENCH_OPENCL_CACHE": str(cold / backend)}), ("warm", {})):
            if label == "warm":  # fill the project cache first, then measure a run that reads it
                _child(backend, onnx_path, inputs, work / "fill.npz", args.threads, 10)
            out = work / f"{backend}_{label}.npz"
            r = _child(backend, onnx_path, inputs, out, args.threads, args.runs, env)
            if "error" not in r:
                got = np.load(out)
                r["max_abs_diff_vs_ort"] = max(float(np.abs(got[k] - ref[k]).max()) for k in ref.files)
            results[f"{backend}:{label}"] = r

    print(f"{'engine':<26}{'compile/first ms':>17}{'p50 ms':>9}{'p90 ms':>9}{'diff vs ORT':>13}  on OpenCL")
    for name, r in results.items():
        if "error" in r:
            print(f"{name:<26} error: {r['error']}")
            continue
        p = r["profile"]
        print(f"{name:<26}{p['compile_ms']:>17.1f}{r['p50_ms']:>9.3f}{r['p90_ms']:>9.3f}"
              f"{r.get('max_abs_diff_vs_ort', 0.0):>13.2e}  {p['ran_on_opencl']}")
    for name, r in results.items():
        ev = r.get("profile", {}).get("evidence")
        if ev:
            keys = ("layer_targets", "failed_opencl_programs", "cpu_fallback_layers", "cpu_fallback_layer_types",
                    "kernels_first_run", "jit_captured_kernels", "jit_kernel_devices", "output_devices")
            print(f"{name}: " + json.dumps({k: ev[k] for k in keys if k in ev}))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
