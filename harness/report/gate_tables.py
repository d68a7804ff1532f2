"""The report's gate tables (rendered by ``harness.report.write`` in report.md and report.html):
the proof of device of every OpenCL row, and per variant the output and metric closest to its bound."""
from __future__ import annotations

OPENCL_BACKENDS = ("opencl-opencv", "opencl-tinygrad")


def _f(v, nd=3) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}g}"
    return str(v)


def opencl_table(rows: list[dict]) -> tuple | None:
    """Every OpenCL row that ran: platform, device, ran_on_opencl, target, fallback layer counts."""
    ran = [r for r in rows if r.get("backend") in OPENCL_BACKENDS and r.get("status") in ("ok", "fallback", "partial")]
    if not ran:
        return None
    out = []
    for r in sorted(ran, key=lambda r: (r["variant"], r["backend"], r["threads"])):
        d = r.get("opencl") or {}
        targets = ", ".join(f"{t} {n}" for t, n in (d.get("layer_targets") or {}).items())
        if d.get("jit_captured_kernels") is not None:
            targets = targets or f"{d['jit_captured_kernels']} JIT kernels on {', '.join(d.get('jit_kernel_devices') or [])}"
        fb = d.get("cpu_fallback_layers")
        out.append([r["variant"], r["backend"], str(r["threads"]), r["status"], _f(d.get("platform")),
                    _f(d.get("device")), _f(d.get("ran_on_opencl")), _f(d.get("target")),
                    "–" if fb is None else f"{fb} of {d.get('layers', '?')}", targets or "–"])
    note = ("ran_on_opencl: the engine's own evidence (harness/backends/opencl_*.py, docs/opencl.md); a row whose "
            "net ran on the CPU target is status 'fallback' and never counted as an OpenCL result. A row without "
            "a device ran without a proof and is a bug.")
    return ("OpenCL rows: proof of device", ["variant", "backend", "threads", "status", "platform", "device",
                                              "ran_on_opencl", "target", "CPU-fallback layers", "layer targets"],
            out, note)


def limiting_table(rows: list[dict], validation: dict | None) -> tuple | None:
    """Per variant (validation entries, else bench rows at 1 thread): the metric closest to its bound."""
    from harness.timing.arm64 import X86_CPU_BACKENDS
    entries = [e for e in (validation or {}).get("variants", []) if e.get("limiting")]
    src = "validation"
    if not entries:
        entries = [{**r, "name": r["variant"], "runtime": r["backend"]} for r in rows
                   if r.get("limiting") and r.get("threads") == 1]
        src = "bench rows (1 thread)"
    else:       # the aarch64 rows are bench-only (emulated): their verdicts beside validate's x86 ones
        entries += [{**r, "name": r["variant"], "runtime": r["backend"]} for r in rows
                    if r.get("limiting") and str(r.get("kernels") or "").startswith("aarch64")]
    if not entries:
        return None
    out = []
    for e in sorted(entries, key=lambda e: (e["name"], e["runtime"])):
        lim = e["limiting"]
        where = ": ".join(x for x in (lim.get("output"), lim.get("worst")) if x)
        kernels = e.get("kernels") or ("x86" if e["runtime"] in X86_CPU_BACKENDS else "–")
        x86 = "; ".join(f"{o} {_f(d.get('max_abs'), 3)}" for o, d in (e.get("x86_diff") or {}).items()) or "–"
        out.append([e["name"], e["runtime"], kernels, lim["metric"], where or "–", _f(lim.get("value"), 4),
                    f"{lim['op']} {lim['threshold']:g}", _f(lim.get("ratio"), 3),
                    "PASS" if lim.get("passed") else "FAIL", x86])
    return ("Closest to its bound, per variant", ["variant", "runtime", "kernels", "metric", "output", "value",
                                                  "bound", "value / bound", "verdict", "max |x86 - aarch64|"], out,
            f"from the {src}; bounds per model x precision in harness/gate/thresholds.toml (each with why); "
            "kernels: where the numbers were computed (x86: this machine's; aarch64: LiteRT's aarch64 build "
            "under qemu-user with that CPU model, the kernels a phone runs, on 8 samples per set)")


GPU_BACKENDS = ("litert-gpu", "litert-gpu-f32")     # harness.backends.litert_gpu: default precision, enforce_f32


def _gpu_error(r: dict | None) -> str:
    """A GPU row's error vs its reference: max |diff| and the metric closest to its bound, or its status."""
    if r is None:
        return "–"
    lim = r.get("limiting") or {}
    near = (f"{lim['metric']} {_f(lim.get('value'), 3)} {'<=' if lim.get('passed') else '>'} {lim['threshold']:g}"
            if lim.get("metric") and lim.get("threshold") is not None else "")
    if r.get("max_abs") is None and not near:
        return f"{r.get('status')}: {(r.get('reason') or '')[:90]}".rstrip(": ")
    text = f"{_f(r.get('max_abs'), 3)}" + (f" ({near})" if near else "")
    return text if r.get("status") in ("ok", "partial") else f"{r.get('status')}: {text}"


def gpu_table(rows: list[dict]) -> tuple | None:
    """Per TFLite variant on LiteRT's GPU delegate: delegated whole or not, the ops left on the CPU, the
    partitions, and the error at the delegate's default precision and at fp32 (first thread count's rows)."""
    gpu = [r for r in rows if r.get("backend") in GPU_BACKENDS and (r.get("gpu") or r.get("status") == "failed")]
    if not gpu:
        return None
    first = min(int(r.get("threads") or 1) for r in gpu)
    by: dict = {}
    for r in gpu:
        if int(r.get("threads") or 1) == first:
            by.setdefault(r["variant"], {})[r["backend"]] = r
    out = []
    for variant in sorted(by):
        pair = by[variant]
        d = next((r["gpu"] for r in pair.values() if r.get("gpu")), {})
        parts = d.get("partitions") or {}
        cpu = "–" if d.get("cpu_ops") is None else (
            "none" if not d["cpu_ops"] else f"{d['cpu_ops']} of {d.get('ops', '?')}: " + ", ".join(
                f"{k} x{n}" for k, n in (d.get("cpu_op_types") or d.get("refused_ops") or {}).items()))
        out.append([variant, _f(d.get("fully_delegated")), cpu,
                    f"{parts.get('gpu', '?')} GPU / {parts.get('cpu', '?')} CPU" if parts else "–",
                    _f(d.get("device")), _gpu_error(pair.get("litert-gpu")), _gpu_error(pair.get("litert-gpu-f32"))])
    labels = sorted({r["latency_label"] for r in gpu if r.get("latency_label")})
    note = ("what keeps a file off the GPU: the ops the delegate left on the CPU (the refused types and the "
            "GPU-capable ops outside the one partition it takes) and the partitions a frame crosses; the error is "
            "max |diff| vs the row's reference, with the metric closest to its bound (harness/gate/thresholds.toml), "
            "at the delegate's default precision (fp16 arithmetic) and with enforce_f32. "
            + (f"Latency of these rows: {'; '.join(labels)}, no phone's GPU latency (docs/gpu.md)." if labels else ""))
    return ("GPU delegate", ["variant", "delegated", "ops on CPU", "partitions", "device", "error, default precision",
                             "error, fp32"], out, note)
