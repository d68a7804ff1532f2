"""``blendbench compare A B``: is release B better, worse or the same as release A?

A and B are stored runs (a run id in the history, a report folder, a run id under
``reports/``) or artifact folders. Two artifact folders are benchmarked together
in one interleaved run (their files copied side by side into one scratch folder,
names prefixed ``A:`` / ``B:``), so repeat i of both ran in the same pass and the
latency ratio is paired; two stored runs are compared unpaired (their repeats).

Rows are paired per (model, variant kind = format.precision, backend, threads);
a model whose kinds differ between the sides (ours vs MediaPipe's fp16 file) is
paired per (model, format, backend, threads) when one side has a single variant
of that format. Per pair: latency ratio B/A with its interval
(``harness.imports.ratios.ratio_ci``), accuracy deltas B − A (MNE avg / lips / eyes /
noisy in pp, per-output max/mean abs vs the reference), bytes. Verdict per pair:
``worse`` when the latency interval lies above 1 + tol or an MNE delta exceeds the
precision's ΔMNE bound (``harness/gate/thresholds.toml``), ``better`` for the mirror
image, else ``same`` (within noise). :func:`compare_sides` is pure on rows.
"""
from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

from models.errors import BadInput

from harness.cells import cell_spec
from harness.imports.ratios import ratio_ci
from harness.history.regression import repeat_medians

DEFAULT_LATENCY_TOL = 0.05       # a ratio interval inside 1 ± 5 % is "same within noise"
ACCURACY_FIELDS = ("mne_avg", "mne_avg_noisy", "mne_lips", "mne_eyes", "real_value")   # the first two decide


def is_artifact_dir(arg: str) -> bool:
    return Path(arg).is_dir() and (Path(arg) / "manifest.json").is_file()


def load_run(arg: str, reports: str | Path = "reports", db: str | Path | None = None) -> dict:
    """``{"label", "rows", "run_id", "machine"}`` of a stored run: report folder, run id under ``reports``,
    or run id in the history database."""
    from harness.report.write import load_report, resolve_run
    try:
        rep = load_report(resolve_run(arg, reports))
        return {"source": arg, "run_id": rep["run_id"], "rows": rep["rows"], "machine": rep.get("machine"),
                "kind": "run"}
    except BadInput as first:
        if db is not None and Path(db).is_file():
            from harness.history.store import History
            with History(db, create=False) as h:
                if any(r["run_id"] == arg for r in h.runs()):
                    return {"source": arg, "run_id": arg, "rows": h.run_rows(arg), "machine": None, "kind": "run"}
        raise BadInput(f"{arg}: not an artifact folder (no manifest.json), a report folder or a stored run id "
                       f"({first})") from None


def merge_artifacts(dirs: dict[str, Path], out: Path) -> Path:
    """One artifact folder holding every entry of each ``dirs`` side, named ``<side>:<name>``."""
    from quantization.manifest import SCHEMA, load_manifest, write_manifest
    entries = []
    for side, d in dirs.items():
        m = load_manifest(d)
        for e in m["variants"]:
            e = json.loads(json.dumps(e))
            for holder in (e, e.get("reference") if isinstance(e.get("reference"), dict) else None):
                if holder and holder.get("path"):
                    dst = out / side / holder["path"]
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(Path(d) / holder["path"], dst)
                    holder["path"] = f"{side}/{holder['path']}"
            e["name"] = f"{side}:{e['name']}"
            entries.append(e)
    write_manifest(out, {"schema": SCHEMA, "created": None, "git_sha": None, "variants": entries})
    return out


def bench_artifacts(a: str, b: str, **bench_kw) -> tuple[dict, dict, dict]:
    """Bench two artifact folders in one interleaved run; (side A, side B, the whole bench result)."""
    from harness.timing.bench import run_bench
    with tempfile.TemporaryDirectory(prefix="bb-compare-") as tmp:
        merged = merge_artifacts({"A": Path(a), "B": Path(b)}, Path(tmp))
        res = run_bench(merged, **bench_kw)
    sides = {}
    for side, src in (("A", a), ("B", b)):
        rows = []
        for r in res["rows"]:
            if r["variant"].startswith(f"{side}:"):
                rows.append({**r, "variant": r["variant"][len(side) + 1:]})
        sides[side] = {"source": src, "run_id": None, "rows": rows, "machine": res["machine"], "kind": "artifacts"}
    return sides["A"], sides["B"], res


def _kind(r: dict) -> str:
    return f"{r['format']}.{r['precision']}"


def pair_rows(a_rows: list[dict], b_rows: list[dict]) -> list[tuple[dict, dict, str]]:
    """(A row, B row, how) for every configuration both sides measured (torch reference rows left out)."""
    usable = lambda rows: [r for r in rows if r.get("format") != "torch"]  # noqa: E731
    a_rows, b_rows = usable(a_rows), usable(b_rows)
    key = lambda r: (r["model"], _kind(r), r["backend"], int(r["threads"]))  # noqa: E731
    b_by = {key(r): r for r in b_rows}
    pairs, used_a, used_b = [], set(), set()
    for r in a_rows:
        if key(r) in b_by:
            pairs.append((r, b_by[key(r)], "same kind"))
            used_a.add(id(r))
            used_b.add(id(b_by[key(r)]))
    # the rest: per model x format x backend x threads, when one side has a single variant there
    loose = lambda r: (r["model"], r["format"], r["backend"], int(r["threads"]))  # noqa: E731
    rest_a = [r for r in a_rows if id(r) not in used_a]
    rest_b = [r for r in b_rows if id(r) not in used_b]
    for k in dict.fromkeys(loose(r) for r in rest_a):
        ca = [r for r in rest_a if loose(r) == k]
        cb = [r for r in rest_b if loose(r) == k]
        if cb and (len(ca) == 1 or len(cb) == 1):
            pairs += [(x, y, "same format") for x in ca for y in cb]
    return pairs


def _delta(a, b):
    return None if a is None or b is None else float(b) - float(a)


def judge_pair(a: dict, b: dict, how: str, paired: bool, thresholds: dict, tol: float = DEFAULT_LATENCY_TOL) -> dict:
    """One pair's numbers and verdict (see the module docstring). Pure."""
    from harness.gate.bounds import bounds_for
    out = {"model": a["model"], "kind": _kind(a) if how == "same kind" else f"{_kind(a)} vs {_kind(b)}",
           "backend": a["backend"], "threads": int(a["threads"]), "a": a["variant"], "b": b["variant"],
           "paired_by": how, "status_a": a.get("status"), "status_b": b.get("status"),
           "bytes_a": a.get("bytes"), "bytes_b": b.get("bytes"),
           "bytes_ratio": b["bytes"] / a["bytes"] if a.get("bytes") and b.get("bytes") else None,
           "p50_a": a.get("p50_ms"), "p50_b": b.get("p50_ms"), "reasons": []}
    # timed and scored, but outside its bounds: the row carries its structured failures (harness.gate.bounds)
    measured = lambda r: r.get("status") == "ok" or bool(r.get("failures"))  # noqa: E731
    for side, r in (("A", a), ("B", b)):
        if r.get("status") != "ok" and measured(r):   # timed and scored, but outside its validation bounds
            out["reasons"].append(f"{side} {r['reason'][:160]}")
    if b.get("status") != "ok" and measured(b) and measured(a):
        out["wrong_numbers_b"] = True
    if not (measured(a) and measured(b)):
        bad = [f"{s}: {r.get('status')} ({(r.get('reason') or '')[:120]})" for s, r in (("A", a), ("B", b))
               if r.get("status") != "ok"]
        worse = b.get("status") == "failed" and a.get("status") == "ok"
        return {**out, "verdict": "worse" if worse else "not compared", "reasons": bad}
    ci = ratio_ci(repeat_medians(b), repeat_medians(a), paired=paired)
    out.update(ratio=ci["ratio"], ratio_lo=ci["lo"], ratio_hi=ci["hi"], repeats=ci["n"])
    lo, hi = (ci["lo"], ci["hi"]) if ci["lo"] is not None else (ci["ratio"], ci["ratio"])
    verdicts = []
    if lo > 1 + tol:
        verdicts.append("worse")
        out["reasons"].append(f"latency ×{ci['ratio']:.3f} (interval {lo:.3f}–{hi:.3f} above 1 + {tol:g})")
    elif hi < 1 - tol:
        verdicts.append("better")
        out["reasons"].append(f"latency ×{ci['ratio']:.3f} (interval {lo:.3f}–{hi:.3f} below 1 − {tol:g})")
    bound = (bounds_for(thresholds, b["model"], b["precision"]) or {}).get("dmne_clean")
    for f in ACCURACY_FIELDS:
        out[f"d_{f}"] = d = _delta(a.get(f), b.get(f))
        if d is None or bound is None or f not in ("mne_avg", "mne_avg_noisy"):
            continue
        if d > bound:
            verdicts.append("worse")
            out["reasons"].append(f"{f} +{d:.4f} pp (bound {bound:g})")
        elif d < -bound:
            verdicts.append("better")
            out["reasons"].append(f"{f} {d:.4f} pp (bound {bound:g})")
    per_a, per_b = a.get("per_output") or {}, b.get("per_output") or {}
    out["per_output"] = {k: {m: _delta(per_a[k].get(m), per_b[k].get(m)) for m in ("max_abs", "mean_abs")}
                         for k in per_a if k in per_b}
    out["mne_bound"] = bound
    if out.get("wrong_numbers_b") and a.get("status") == "ok":
        verdicts.append("worse")
    out["verdict"] = "worse" if "worse" in verdicts else "better" if "better" in verdicts else "same"
    return out


def compare_sides(a: dict, b: dict, thresholds: dict, tol: float = DEFAULT_LATENCY_TOL) -> dict:
    """The comparison document (``--json``): sides, pairs with verdicts, counts and the overall verdict."""
    paired = a["kind"] == b["kind"] == "artifacts"
    pairs = [judge_pair(x, y, how, paired, thresholds, tol) for x, y, how in pair_rows(a["rows"], b["rows"])]
    if not pairs:
        raise BadInput(f"{a['source']} and {b['source']}: no configuration (model, format, backend, threads) "
                       f"was measured on both sides")
    count = {v: sum(p["verdict"] == v for p in pairs) for v in ("worse", "better", "same", "not compared")}
    overall = "worse" if count["worse"] else "better" if count["better"] else "same"
    side = lambda s: {k: s.get(k) for k in ("source", "kind", "run_id")} | {  # noqa: E731
        "loadavg": (s.get("machine") or {}).get("loadavg")}
    return {"a": side(a), "b": side(b), "paired": paired, "latency_tol": tol, "pairs": pairs, "counts": count,
            "verdict": overall,
            "method": ("one interleaved run, paired per repeat" if paired else
                       "two stored runs, unpaired (their repeats; run-to-run load differences are not removed)")}


COLUMNS = ["model", "kind", "backend", "thr", "A", "B", "p50 A", "p50 B", "ratio B/A", "interval", "ΔMNE avg",
           "ΔMNE noisy", "bytes B/A", "verdict", "why"]


def comparison_rows(doc: dict) -> list[list[str]]:
    return [[p["model"], p["kind"], p["backend"], str(p["threads"]), p["a"], p["b"], cell_spec(p["p50_a"], ".3f"), cell_spec(p["p50_b"], ".3f"),
             cell_spec(p.get("ratio"), ".3f"), "–" if p.get("ratio_lo") is None else f"{p['ratio_lo']:.3f}–{p['ratio_hi']:.3f}",
             cell_spec(p.get("d_mne_avg"), "+.4f"), cell_spec(p.get("d_mne_avg_noisy"), "+.4f"), cell_spec(p.get("bytes_ratio"), ".3f"),
             p["verdict"], "; ".join(p["reasons"])] for p in doc["pairs"]]


def summary_line(doc: dict) -> str:
    c = doc["counts"]
    return (f"compare {doc['a']['source']} -> {doc['b']['source']}: B is {doc['verdict'].upper()} "
            f"({c['worse']} worse, {c['better']} better, {c['same']} same within noise, "
            f"{c['not compared']} not compared; {doc['method']}; latency tolerance ±{100 * doc['latency_tol']:g} %)")


def comparison_table(doc: dict) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(c.replace("|", "/") for c in row) + " |" for row in comparison_rows(doc)]
    return "\n".join(lines + ["", summary_line(doc)])


def comparison_html(doc: dict) -> str:
    import html

    from harness.report.write import CSS
    e = html.escape
    cls = {"worse": "fail", "better": "pass"}
    rows = "".join("<tr>" + "".join(f"<td class='{cls.get(c, '')}'>{e(c)}</td>" for c in row) + "</tr>"
                   for row in comparison_rows(doc))
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>blendbench compare</title><style>{CSS}"
            f"</style></head><body><h1>blendbench compare</h1><p>A: {e(str(doc['a']['source']))}<br>"
            f"B: {e(str(doc['b']['source']))}</p><p><b>{e(summary_line(doc))}</b></p><table><tr>"
            + "".join(f"<th>{e(c)}</th>" for c in COLUMNS) + f"</tr>{rows}</table>"
            f"<p class='note'>ratio B/A: geometric mean of the per-repeat p50 ratios (paired) or ratio of the "
            f"median repeat p50s (unpaired), so it can differ from p50 B / p50 A of the pooled runs; interval "
            f"{e(doc['method'])}; ΔMNE = B − A in percentage "
            f"points (bound per precision from harness/gate/thresholds.toml)</p></body></html>")
