"""Report tables on where the time goes: the nightly's seconds per step / backend / model, and
the per-op profiles of each variant x backend side by side across precisions (pure on the report)."""
from __future__ import annotations

from collections import defaultdict

from harness.cells import cell

PRECISION_ORDER = ("fp32", "fp16", "int8-dynamic", "int8-static", "int8-static-mixed")
PROFILED = "LiteRT (prefix differences), ONNX Runtime (its profiler), OpenCV DNN (getPerfProfile), torch " \
           "(torch.profiler)"
NOT_PROFILED = "tflite-runtime (its venv has no flatbuffer tools for the prefix models) and tinygrad (its JIT " \
               "replays the kernels as one batch)"
TOP = 8


def time_tables(rep: dict) -> list[tuple[str, list[str], list[list[str]], str]]:
    """Bench seconds per backend and per model (latency workers), beside the steps' own seconds."""
    rows = [r for r in rep.get("rows", []) if r.get("bench_s")]
    if not rows:
        return []
    out = []
    total = sum(r["bench_s"] for r in rows)
    for key, title in (("backend", "Bench time per backend"), ("model", "Bench time per model")):
        agg: dict[str, list] = defaultdict(lambda: [0.0, 0])
        for r in rows:
            agg[r[key]][0] += r["bench_s"]
            agg[r[key]][1] += 1
        body = [[k, cell(s, 1), str(n), cell(100 * s / total, 1)] for k, (s, n) in
                sorted(agg.items(), key=lambda kv: -kv[1][0])]
        note = "wall seconds of the latency workers (every repeat, load and warm-up included)"
        acc = ((rep.get("timing") or {}).get("accuracy_s"))
        if acc is not None and key == "backend":
            note += f"; the bench's accuracy pass took {acc:.1f} s more"
        out.append((title, [key, "seconds", "rows", "% of latency time"], body, note))
    slow = sorted(rows, key=lambda r: -r["bench_s"])[:10]
    out.append(("Slowest rows to measure", ["variant", "backend", "threads", "seconds", "runs timed", "p50_ms"],
                [[r["variant"], r["backend"], str(r["threads"]), cell(r["bench_s"], 1), str(r.get("n_runs")),
                  cell(r.get("p50_ms"), 3)] for r in slow], ""))
    return out


def _profiles(rep: dict) -> dict[tuple[str, str, str], dict[str, dict]]:
    """{(model, backend, format): {precision: profile}} of the ok rows that carry one."""
    out: dict = defaultdict(dict)
    for r in rep.get("rows", []):
        prof = r.get("op_profile")
        if prof and prof.get("ops"):
            # an imported release (MediaPipe's files) gets its own table, not a column among ours
            model = r["model"] if r.get("release", "ours") == "ours" else f"{r['release']} {r['model']}"
            out[(model, r["backend"], r.get("format") or "")][r["precision"]] = prof
    return out


def op_profile_tables(rep: dict) -> list[tuple[str, list[str], list[list[str]], str]]:
    """Per model x backend x format: ms per op type, one column per precision; then each variant's top ops."""
    out = []
    for (model, backend, fmt), by_prec in sorted(_profiles(rep).items()):
        precs = [p for p in PRECISION_ORDER if p in by_prec] + sorted(set(by_prec) - set(PRECISION_ORDER))
        totals = {p: by_prec[p]["total_ms"] for p in precs}
        types: dict[str, float] = defaultdict(float)
        for p in precs:
            for t, ms in by_prec[p]["by_type"].items():
                types[t] += ms
        body = [[t] + [_ms_share(by_prec[p]["by_type"].get(t), totals[p]) for p in precs]
                for t, _ in sorted(types.items(), key=lambda kv: -kv[1])]
        body.append(["total"] + [cell(totals[p], 3) for p in precs])
        unit = by_prec[precs[0]]["unit_ms"]
        out.append((f"Per-op profile: {model} {fmt} on {backend}", ["op type"] + precs, body,
                    f"ms per inference ({unit} time) and % of the profile's total; {by_prec[precs[0]]['method']}"))
        top = []
        for p in precs:
            for o in sorted(by_prec[p]["ops"], key=lambda o: -o["ms"])[:TOP]:
                name = o["name"] + (f" (+ fused {o['fused'].split(':')[1].split()[0]})" if o.get("fused") else "")
                top.append([p, name[:80], o["type"], cell(o["ms"], 3), cell(100 * o["ms"] / max(totals[p], 1e-9), 1)])
        out.append((f"Top ops: {model} {fmt} on {backend}", ["precision", "op", "type", "ms", "%"], top, ""))
    errors = [[f"no profile: {r['variant']} on {r['backend']}", str(r["op_profile"]["error"])[:160]]
              for r in rep.get("rows", []) if (r.get("op_profile") or {}).get("error")]
    if out or errors:
        out.insert(0, ("Per-op profiles: which runtimes give one", ["", ""],
                       [["profiled", PROFILED], ["not profiled", NOT_PROFILED]] + errors,
                       "one profile per variant x backend, at the first thread count, in a worker of its own; "
                       "measured again when the file or the runtime changes or after 7 days (its date: "
                       "op_profile.measured in report.json)"))
    return out


def _ms_share(ms, total) -> str:
    if ms is None:
        return "–"
    return f"{ms:.3f} ({100 * ms / max(total, 1e-9):.0f} %)"
