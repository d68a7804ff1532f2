"""int8 vs fp32 TFLite files on LiteRT XNNPACK: interleaved A/B latency and per-op profiles.

    python research/int8_profile.py artifacts/landmarks/tflite_fp32.tflite \
        artifacts/landmarks/tflite_int8_static.tflite [more.tflite ...] [--threads 1] [--profile] [--no-amx]

The first file is the baseline. Every round runs each file ``--inner`` times in turn (interleaved,
so drift hits all alike); per file: wall p50 over rounds of the per-round median, the fastest round,
and the thread CPU time p50 (1 thread: a run preempted by other work on the cores does not count),
each with its ratio to the baseline; then the load average. ``--profile`` adds the per-op profile of
each file (``harness.backends.op_profile.tflite_prefix_profile``) by op type, side by side.

``--no-amx`` denies this process the AMX tile permission (``arch_prctl(ARCH_REQ_XCOMP_PERM)``
answered EPERM through a seccomp filter, before LiteRT loads): XNNPACK then picks its AVX512-VNNI
int8 kernels instead of the AMX ones (``xnn_qs8_qc8w_gemm_minmax_fp32_ukernel_16x64c4__avx512amx``
on this CPU), to tell what the kernels cost from what the graph costs. Linux x86-64 only.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from harness.backends.xnnpack_amx import deny_amx  # noqa: E402


def _interpreter(path: str, threads: int):
    from ai_edge_litert.interpreter import Interpreter
    it = Interpreter(model_path=path, num_threads=threads)
    it.allocate_tensors()
    rng = np.random.default_rng(0)
    for d in it.get_input_details():
        x = rng.random(d["shape"], dtype=np.float32)
        if np.dtype(d["dtype"]) != np.float32:
            scale, zp = d["quantization"]
            x = np.clip(np.round(x / scale) + zp, -128, 127)
        it.set_tensor(d["index"], x.astype(d["dtype"]))
    return it


def ab(paths: list[str], threads: int, rounds: int, inner: int) -> list[dict]:
    its = [_interpreter(p, threads) for p in paths]
    for it in its:
        for _ in range(20):
            it.invoke()
    wall = [[] for _ in paths]
    cpu = [[] for _ in paths]
    for _ in range(rounds):
        for i, it in enumerate(its):
            w, c = [], []
            for _ in range(inner):
                c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
                it.invoke()
                w.append(time.perf_counter_ns() - t0)
                c.append(time.thread_time_ns() - c0)
            wall[i].append(np.median(w) / 1e6)
            cpu[i].append(np.median(c) / 1e6)
    out = []
    for i, p in enumerate(paths):
        out.append({"file": p, "wall_p50_ms": float(np.median(wall[i])), "wall_min_round_ms": float(min(wall[i])),
                    "cpu_p50_ms": float(np.median(cpu[i]))})
    for o in out:
        for k in ("wall_p50_ms", "wall_min_round_ms", "cpu_p50_ms"):
            o[k.replace("_ms", "_ratio")] = o[k] / out[0][k]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+", help="TFLite files; the first is the baseline")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--inner", type=int, default=30, help="runs per file per round")
    ap.add_argument("--profile", action="store_true", help="per-op profiles by op type, side by side")
    ap.add_argument("--no-amx", action="store_true", help="XNNPACK without its AMX kernels (seccomp)")
    ap.add_argument("--json", help="also write the numbers to this file")
    a = ap.parse_args(argv)
    for f in a.files:
        if not Path(f).is_file():
            print(f"error: {f}: file not found", file=sys.stderr)
            return 2
    if a.no_amx and not deny_amx():
        print("error: cannot install the seccomp filter that denies AMX", file=sys.stderr)
        return 2
    res = {"threads": a.threads, "no_amx": a.no_amx, "ab": ab(a.files, a.threads, a.rounds, a.inner)}
    res["loadavg"] = list(os.getloadavg())
    print(f"{'file':44} {'wall p50':>9} {'ratio':>6} {'min round':>9} {'ratio':>6} {'CPU p50':>8} {'ratio':>6}")
    for o in res["ab"]:
        print(f"{Path(o['file']).name[:44]:44} {o['wall_p50_ms']:9.3f} {o['wall_p50_ratio']:6.3f} "
              f"{o['wall_min_round_ms']:9.3f} {o['wall_min_round_ratio']:6.3f} {o['cpu_p50_ms']:8.3f} "
              f"{o['cpu_p50_ratio']:6.3f}")
    print(f"ms per inference, {a.threads} thread(s), {a.rounds} interleaved rounds x {a.inner} runs; "
          f"AMX {'denied' if a.no_amx else 'allowed'}; load average {' '.join(f'{x:.2f}' for x in res['loadavg'])}")
    if a.profile:
        from ai_edge_litert.interpreter import Interpreter
        from harness.backends.op_profile import tflite_prefix_profile
        profs = []
        for f in a.files:
            it = _interpreter(f, a.threads)
            feed = {d["index"]: it.get_tensor(d["index"]) for d in it.get_input_details()}

            def set_inputs(x, feed=feed):
                for i, v in feed.items():
                    x.set_tensor(i, v)
            profs.append(tflite_prefix_profile(f, Interpreter, a.threads, set_inputs, budget_s=10.0))
        res["profiles"] = profs
        types = sorted({t for p in profs for t in p["by_type"]}, key=lambda t: -max(p["by_type"].get(t, 0) for p in profs))
        print(f"\n{'op type':28}" + "".join(f"{Path(f).stem[:22]:>24}" for f in a.files))
        for t in types:
            print(f"{t:28}" + "".join(f"{p['by_type'].get(t, 0.0):24.3f}" for p in profs))
        print(f"{'total':28}" + "".join(f"{p['total_ms']:24.3f}" for p in profs))
        print(f"ms per inference by op type ({profs[0]['unit_ms']} time; {profs[0]['method']})")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
