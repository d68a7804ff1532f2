"""The report's plots, drawn with matplotlib's Agg canvas from a report dict.

Each ``*_png(report)`` returns PNG bytes, or None when the report has no data for
that plot. No pyplot: figures are plain ``Figure`` objects, so nothing global is
touched and no display is needed.
"""
from __future__ import annotations

import io
import math

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from harness.report.video import trace_png

PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
           "#bcbd22", "#17becf"]


def _png(fig: Figure) -> bytes:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return buf.getvalue()


def _colors(keys) -> dict:
    return {k: PALETTE[i % len(PALETTE)] for i, k in enumerate(sorted(set(keys)))}


def _ok(report: dict, *fields: str) -> list[dict]:
    return [r for r in report.get("rows", []) if r.get("status") == "ok"
            and all(r.get(f) is not None for f in fields)]


def _short(variant: str, model: str) -> str:
    return variant[len(model) + 1:] if variant.startswith(model + ".") else variant


def latency_png(report: dict) -> bytes | None:
    """p50 -> p90 -> p99 per model variant x backend x threads (one line each)."""
    rows = sorted(_ok(report, "p50_ms", "p90_ms", "p99_ms"),
                  key=lambda r: (r["model"], r["variant"], r["backend"], r["threads"]))
    if not rows:
        return None
    colors = _colors(r["backend"] for r in rows)
    fig = Figure(figsize=(9, 0.32 * len(rows) + 1.6))
    ax = fig.add_subplot()
    for i, r in enumerate(rows):
        c = colors[r["backend"]]
        ax.plot([r["p50_ms"], r["p99_ms"]], [i, i], color=c, lw=2, alpha=0.6)
        ax.plot(r["p50_ms"], i, "o", color=c)
        ax.plot(r["p90_ms"], i, "|", color=c, ms=12, mew=2)
        ax.plot(r["p99_ms"], i, ">", color=c)
    ax.set_yticks(range(len(rows)), [f"{r['variant']} · {r['backend']} · {r['threads']}t" for r in rows], fontsize=8)
    ax.invert_yaxis()
    lo, hi = min(r["p50_ms"] for r in rows), max(r["p99_ms"] for r in rows)
    if hi / max(lo, 1e-9) > 30:
        ax.set_xscale("log")
    ax.set_xlabel("latency per inference (ms): ● p50   | p90   ▶ p99")
    ax.set_title("Latency p50–p99 per variant × backend × threads")
    ax.grid(axis="x", alpha=0.3)
    for b, c in colors.items():
        ax.plot([], [], color=c, lw=3, label=b)
    ax.legend(fontsize=8, loc="lower right")
    return _png(fig)


def pareto_front(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Points not dominated in (lower x, lower y), sorted by x."""
    front, best_y = [], math.inf
    for x, y in sorted(points):
        if y < best_y:
            front.append((x, y))
            best_y = y
    return front


def pareto_png(report: dict) -> bytes | None:
    """MNE (clean) vs p50 latency per model, with the Pareto front."""
    rows = _ok(report, "p50_ms", "mne_avg")
    if not rows:
        return None
    models = sorted({r["model"] for r in rows})
    colors = _colors(r["backend"] for r in rows)
    fig = Figure(figsize=(6.5 * len(models), 4.8))
    for j, model in enumerate(models):
        ax = fig.add_subplot(1, len(models), j + 1)
        mr = [r for r in rows if r["model"] == model]
        for r in mr:
            ax.scatter(r["p50_ms"], r["mne_avg"], color=colors[r["backend"]],
                       marker="o" if int(r["threads"]) == 1 else "s", s=36, zorder=3)
        front = pareto_front([(r["p50_ms"], r["mne_avg"]) for r in mr])
        ax.step([p[0] for p in front], [p[1] for p in front], where="post", color="k", lw=1, ls="--",
                label="Pareto front", zorder=2)
        on_front = set(front)
        for r in mr:
            if (r["p50_ms"], r["mne_avg"]) in on_front:
                ax.annotate(f"{_short(r['variant'], model)} {r['backend']} {r['threads']}t",
                            (r["p50_ms"], r["mne_avg"]), fontsize=7, xytext=(4, 4), textcoords="offset points")
        xs = [r["p50_ms"] for r in mr]
        if max(xs) / max(min(xs), 1e-9) > 30:
            ax.set_xscale("log")
        ax.set_xlabel("p50 latency (ms)")
        ax.set_ylabel("MNE avg (%)")
        ax.set_title(f"{model}: accuracy vs latency")
        ax.grid(alpha=0.3)
        for b, c in colors.items():
            ax.scatter([], [], color=c, label=b)
        ax.scatter([], [], color="gray", marker="o", label="1 thread")
        ax.scatter([], [], color="gray", marker="s", label="2 threads")
        ax.legend(fontsize=7)
    return _png(fig)


def size_dmne_png(report: dict) -> bytes | None:
    """Artifact size vs ΔMNE (vs torch fp32), one point per variant x backend."""
    size = {r["variant"]: r["bytes"] for r in report.get("rows", []) if r.get("bytes")}
    size.update({a["name"]: a["bytes"] for a in report.get("artifacts", []) if a.get("bytes")})
    rows = [r for r in _ok(report, "dmne") if r["variant"] in size]
    if not rows:
        return None
    seen, pts = set(), []
    for r in sorted(rows, key=lambda r: r["threads"]):
        if (r["variant"], r["backend"]) not in seen:
            seen.add((r["variant"], r["backend"]))
            pts.append(r)
    colors = _colors(r["backend"] for r in pts)
    fig = Figure(figsize=(8, 4.8))
    ax = fig.add_subplot()
    for r in pts:
        ax.scatter(size[r["variant"]] / 1e6, r["dmne"], color=colors[r["backend"]], s=40, zorder=3)
        ax.annotate(r["variant"], (size[r["variant"]] / 1e6, r["dmne"]), fontsize=7, xytext=(4, 3),
                    textcoords="offset points")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("artifact size (MB)")
    ax.set_ylabel("ΔMNE vs torch fp32 (percentage points)")
    ax.set_title("Size vs accuracy cost")
    ax.grid(alpha=0.3)
    for b, c in colors.items():
        ax.scatter([], [], color=c, label=b)
    ax.legend(fontsize=8)
    return _png(fig)


def budget_png(report: dict) -> bytes | None:
    """Pipeline p90 per backend x variant x threads against the device's frame budget."""
    entries = sorted(report.get("budget", []), key=lambda e: (e["pipeline"], e["p90_ms"]))
    if not entries:
        return None
    fig = Figure(figsize=(9, 0.32 * len(entries) + 1.6))
    ax = fig.add_subplot()
    ys = range(len(entries))
    ax.barh(list(ys), [e["p90_ms"] for e in entries],
            color=["#2ca02c" if e["passed"] else "#d62728" for e in entries])
    for b in sorted({e["budget_ms"] for e in entries}):
        ax.axvline(b, color="k", ls="--", lw=1)
        ax.text(b, -0.8, f" budget {b:g} ms", fontsize=8, va="bottom")
    for i, e in enumerate(entries):
        ax.text(e["p90_ms"], i, f" {e['fps']:.0f} FPS", va="center", fontsize=7)
    ax.set_yticks(list(ys), [f"{e['pipeline']} · {e['variant']} · {e['backend']} · {e['threads']}t"
                             for e in entries], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("pipeline p90 (ms); green = within budget, red = over")
    ax.set_title(f"Frame budget ({entries[0]['device']})")
    ax.grid(axis="x", alpha=0.3)
    return _png(fig)


def history_png(trends: list[dict]) -> bytes:
    """p50 per variant x backend x threads over stored runs (``blendbench history --plot``)."""
    fig = Figure(figsize=(10, 5.5))
    ax = fig.add_subplot()
    runs = sorted({r for t in trends for r in t["runs"]})
    pos = {r: i for i, r in enumerate(runs)}
    for i, t in enumerate(trends):
        ax.plot([pos[r] for r in t["runs"]], t["p50_ms"], marker="o", ms=3, color=PALETTE[i % len(PALETTE)],
                ls="-" if int(t["threads"]) == 1 else "--", label=f"{t['variant']} · {t['backend']} · {t['threads']}t"
                + (f" · {t['device']}" if t.get("device") else ""))
    ax.set_xticks(range(len(runs)), [r[:15] for r in runs], rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("p50 latency (ms)")
    ax.set_title("p50 over stored runs" if trends else "no ok rows stored yet")
    ax.grid(alpha=0.3)
    if trends:
        vals = [p for t in trends for p in t["p50_ms"]]
        if max(vals) / max(min(vals), 1e-9) > 10:
            ax.set_yscale("log")
        ax.legend(fontsize=6, ncol=2, loc="upper left", bbox_to_anchor=(1.01, 1))
    return _png(fig)


def op_profile_png(report: dict) -> bytes | None:
    """Each variant x backend profile as 100 % stacked by op type (its total ms in the label)."""
    bars = sorted(((r["model"], r["backend"], r["variant"], r["op_profile"]) for r in report.get("rows", [])
                   if (r.get("op_profile") or {}).get("by_type")), key=lambda b: b[:3])
    if not bars:
        return None
    keys: list[str] = []
    for *_, prof in bars:          # each bar's four biggest op types get a colour, the rest is "other"
        base: dict = {}
        for t, ms in prof["by_type"].items():
            base[t.split("[")[0]] = base.get(t.split("[")[0], 0.0) + max(ms, 0.0)
        keys += [t for t, _ in sorted(base.items(), key=lambda kv: -kv[1])[:4] if t not in keys]
    cmap = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf",
            "#aec7e8", "#ffbb78", "#98df8a", "#ff9896", "#c5b0d5", "#c49c94", "#f7b6d2", "#dbdb8d", "#9edae5"]
    colors = {k: cmap[i % len(cmap)] for i, k in enumerate(keys)}
    colors["other"] = "#d9d9d9"
    fig = Figure(figsize=(9, 0.3 * len(bars) + 1.8))
    ax = fig.add_subplot()
    seen: set = set()
    for i, (model, backend, variant, prof) in enumerate(bars):
        parts: dict = {}
        for t, ms in prof["by_type"].items():
            k = t.split("[")[0] if t.split("[")[0] in keys else "other"
            parts[k] = parts.get(k, 0.0) + max(ms, 0.0)
        whole, left = max(sum(parts.values()), 1e-9), 0.0
        for k in keys + ["other"]:
            if parts.get(k):
                ax.barh(i, 100 * parts[k] / whole, left=left, color=colors[k], label=None if k in seen else k)
                seen.add(k)
                left += 100 * parts[k] / whole
    ax.set_yticks(range(len(bars)), [f"{v} · {b} ({p['total_ms']:.2f} ms)" for _m, b, v, p in bars], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    ax.set_xlabel("% of the variant's profiled time by op type (int8 and float kinds of an op together)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
    ax.set_title("Where each variant's time goes")
    return _png(fig)


PLOTS = {
    "latency": ("Latency p50–p99", latency_png),
    "pareto": ("MNE vs latency (Pareto front per model)", pareto_png),
    "size_dmne": ("Size vs ΔMNE", size_dmne_png),
    "budget": ("Frame budget", budget_png),
    "op_profile": ("Per-op profile by op type", op_profile_png),
    "video_trace": ("Video: one coefficient over a still and a step sequence (truth, raw, filtered)", trace_png),
}
