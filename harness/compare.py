"""``blendbench compare A B``: is release B better, worse or the same as release A?

A and B are stored runs (a run id in the history, a report folder, a run id under
``reports/``) or artifact folders. Two artifact folders are benchmarked together
in one interleaved run (their files copied side by side into one scratch folder,
names prefixed ``A:`` / ``B:``), so repeat i of both ran in the same pass and the
latency ratio is paired; two stored runs are compared unpaired (their repeats).

Rows are paired per (model, variant kind = format.precision, backend, threads);
a model whose kinds differ between the sides (ours vs MediaPipe's fp16 file) is
paired per (model, format, backend, threads) when one side has a single variant
of that format.

Latency, per pair: each repeat's statistic, the regression check's
(:func:`harness.history.statistic.repeat_stat`: p10 when every ok row compared has
it, else p50); ratio B/A with its 95 % interval (:func:`harness.imports.ratios.ratio_ci`):
paired per pass for two artifact folders; for two stored runs unpaired, its standard
error the within-run spread of both sides' repeats plus the run-to-run variance of
each run's level (:func:`harness.history.statistic.stored_run_sd` on the history's
last runs, else ``PRIOR_RUN_SD_PCT``: "run-to-run noise assumed"). Fewer than
``MIN_REPEATS`` repeats: no interval and no latency verdict ("not compared: one repeat").
The interval against 1 ± tol: ``worse`` above, ``better`` below, ``same`` inside,
``unknown`` across an edge.

Accuracy, per pair: deltas B − A (MNE avg / lips / eyes / noisy in pp, per-output
max/mean abs vs the reference), bytes. A verdict on the MNE deltas needs an interval:
rows carrying ``SAMPLE_FIELD`` ({metric: per-sample values whose mean is the row's
metric, at most a few hundred, in the held-out samples' order}) for the same samples
get a bootstrap interval of the paired differences, read against ± the precision's
ΔMNE bound (``harness/gate/thresholds.toml``) as latency is. Rows with aggregate
metrics only (what bench rows store today) get no accuracy verdict ("no interval:
aggregate metrics only") beyond each side's own bounds: B over its bounds where A is
within them is ``worse``. A pair's verdict: worse > not compared > unknown > better >
same over its parts. :func:`compare_sides` is pure on rows.
"""
from __future__ import annotations

import json
import math
import shutil
import statistics
import tempfile
import zlib
from pathlib import Path

from models.errors import BadInput

from harness.cells import cell_spec
from harness.history.findings import TRACKED, row_key
from harness.history.statistic import PRIOR_RUN_SD_PCT, prior_run_sd, repeat_medians, repeat_stat, stored_run_sd
from harness.imports.ratios import interval_verdict, paired_mean_ci, ratio_ci

DEFAULT_LATENCY_TOL = 0.05       # a ratio interval inside 1 ± 5 % is "same within noise"
ACCURACY_FIELDS = ("mne_avg", "mne_avg_noisy", "mne_lips", "mne_eyes", "real_value")
JUDGED = ("mne_avg", "mne_avg_noisy")     # the accuracy fields that make a verdict (bounds: findings.TRACKED)
# A Student t interval needs a sample variance: two repeats per side (one degree of freedom: t = 12.7 at 95 %,
# wide but honest). With one, the point ratio would be both ends of the "interval".
MIN_REPEATS = 2
SAMPLE_FIELD = "sample_errors"
N_BOOT = 2000
VERDICT_ORDER = ("worse", "not compared", "unknown", "better", "same")   # a pair's verdict: the first its parts give


def is_artifact_dir(arg: str) -> bool:
    return Path(arg).is_dir() and (Path(arg) / "manifest.json").is_file()


def load_run(arg: str, reports: str | Path = "reports", db: str | Path | None = None) -> dict:
    """``{"source", "run_id", "rows", "machine", "mode", "kind"}`` of a stored run: report folder, run id under
    ``reports``, or run id in the history database."""
    from harness.report.write import load_report, resolve_run
    try:
        rep = load_report(resolve_run(arg, reports))
        return {"source": arg, "run_id": rep["run_id"], "rows": rep["rows"], "machine": rep.get("machine"),
                "mode": rep.get("mode"), "kind": "run"}
    except BadInput as first:
        if db is not None and Path(db).is_file():
            from harness.history.store import History
            with History(db, create=False) as h:
                run = next((r for r in h.runs() if r["run_id"] == arg), None)
                if run is not None:
                    return {"source": arg, "run_id": arg, "rows": h.run_rows(arg), "machine": None,
                            "mode": run.get("mode"), "kind": "run"}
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


def _run_var(noise) -> tuple[float, dict, dict, bool]:
    """(log variance of the two runs' levels, SD per side in %, stored runs per side, whether the prior was
    assumed) from ``noise`` = ((SD or None, runs), (SD or None, runs)) of side A and side B."""
    sds, runs, assumed = {}, {}, False
    for side, (sd, n) in zip("ab", noise):
        if sd is None:
            sd, assumed = prior_run_sd(), True
        sds[side], runs[side] = sd, n
    pct = {s: round(100 * math.expm1(v), 3) for s, v in sds.items()}
    return sds["a"] ** 2 + sds["b"] ** 2, pct, runs, assumed


def judge_latency(a: dict, b: dict, paired: bool, stat: str, tol: float, noise=None) -> dict:
    """The latency part of a pair: levels, ratio B/A, interval, repeats, statistic, noise and verdict. Pure."""
    ra, rb = repeat_medians(a, stat), repeat_medians(b, stat)
    n = min(len(ra), len(rb))
    out = {"statistic": stat, "repeats": n, "level_a_ms": statistics.median(ra) if ra else None,
           "level_b_ms": statistics.median(rb) if rb else None, "ratio": None, "ratio_lo": None,
           "ratio_hi": None, "interval": None, "notes": []}
    run_var = 0.0
    if not paired:
        run_var, out["run_sd_pct"], out["noise_runs"], assumed = _run_var(noise or ((None, 0), (None, 0)))
        out["run_noise"] = "assumed" if assumed else "history"
        if assumed:
            out["notes"].append(f"run-to-run noise assumed ({PRIOR_RUN_SD_PCT:g} % per run)")
    if n == 0:
        return {**out, "latency_verdict": "not compared: no repeats"}
    ci = ratio_ci(rb, ra, paired=paired, run_var=run_var)
    out.update(ratio=ci["ratio"], se_log=ci["se"])
    if n < MIN_REPEATS or ci["lo"] is None:
        few = "one repeat" if n == 1 else f"{n} repeats (an interval needs {MIN_REPEATS})"
        return {**out, "latency_verdict": f"not compared: {few}"}
    lo, hi = ci["lo"], ci["hi"]
    out.update(ratio_lo=lo, ratio_hi=hi, interval=[lo, hi], latency_verdict=interval_verdict(lo, hi, 1 - tol, 1 + tol))
    word = {"worse": f"above 1 + {tol:g}", "better": f"below 1 − {tol:g}", "unknown": f"across 1 ± {tol:g}"}
    if out["latency_verdict"] in word:
        out["notes"].insert(0, f"latency ×{ci['ratio']:.3f} ({stat}; interval [{lo:.3f}, {hi:.3f}] "
                               f"{word[out['latency_verdict']]})")
    return out


def _samples(a: dict, b: dict, field: str) -> tuple[list | None, list | None, str]:
    """Both rows' per-sample values of ``field`` when they are of the same samples, else (None, None, why)."""
    sa, sb = (a.get(SAMPLE_FIELD) or {}).get(field), (b.get(SAMPLE_FIELD) or {}).get(field)
    if not sa or not sb:
        return None, None, "no interval: aggregate metrics only"
    if len(sa) != len(sb) or a.get("accuracy_n") != b.get("accuracy_n"):
        return None, None, f"no interval: per-sample errors of different samples ({len(sa)} vs {len(sb)})"
    return sa, sb, ""


def judge_accuracy(a: dict, b: dict, bounds: dict, seed: int = 0) -> list[dict]:
    """Per judged field: delta B − A (of the stored metrics), the bootstrap interval of the paired per-sample
    differences with its verdict against ± the field's bound, or why there is none. Pure."""
    out = []
    for f in JUDGED:
        d, bound = _delta(a.get(f), b.get(f)), bounds.get(TRACKED[f], bounds.get("dmne_clean"))
        if d is None:
            continue
        sa, sb, why = _samples(a, b, f)
        entry = {"metric": f, "delta": d, "bound": bound, "lo": None, "hi": None, "samples": None, "verdict": None}
        if sa is None:
            out.append({**entry, "note": why})
            continue
        ci = paired_mean_ci(sa, sb, n_boot=N_BOOT, seed=seed)
        entry.update(lo=ci["lo"], hi=ci["hi"], samples=ci["n"])
        if ci["lo"] is None:
            entry["note"] = "no interval: one sample"
        elif bound is None:
            entry["note"] = "no bound for this precision"
        else:
            entry["verdict"] = interval_verdict(ci["lo"], ci["hi"], -bound, bound)
        out.append(entry)
    return out


def _side_bound(r: dict) -> str:
    return "over bound" if r.get("failures") else "within bound"


def _pair_head(a: dict, b: dict, how: str) -> dict:
    return {"model": a["model"], "kind": _kind(a) if how == "same kind" else f"{_kind(a)} vs {_kind(b)}",
            "backend": a["backend"], "threads": int(a["threads"]), "a": a["variant"], "b": b["variant"],
            "paired_by": how, "status_a": a.get("status"), "status_b": b.get("status"),
            "bytes_a": a.get("bytes"), "bytes_b": b.get("bytes"),
            "bytes_ratio": b["bytes"] / a["bytes"] if a.get("bytes") and b.get("bytes") else None,
            "p50_a": a.get("p50_ms"), "p50_b": b.get("p50_ms"), "reasons": [], "notes": []}


def judge_pair(a: dict, b: dict, how: str, paired: bool, thresholds: dict, tol: float = DEFAULT_LATENCY_TOL,
               stat: str | None = None, noise=None) -> dict:
    """One pair's numbers and verdict (see the module docstring). ``stat``: the per-repeat statistic (default
    :func:`repeat_stat` of the two rows); ``noise``: ((SD, runs) of A's row, of B's) for two stored runs. Pure."""
    from harness.gate.bounds import bounds_for
    out = _pair_head(a, b, how)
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
        return {**out, "verdict": "worse" if worse else "not compared", "reasons": bad, "accuracy": []}
    lat = judge_latency(a, b, paired, stat or repeat_stat([[a], [b]]), tol, noise)
    out.update({**lat, "notes": out["notes"] + lat["notes"]})
    bounds = bounds_for(thresholds, b["model"], b["precision"]) or {}
    out["accuracy"] = judge_accuracy(a, b, bounds, seed=zlib.crc32(repr((a["variant"], b["variant"])).encode()))
    out["mne_bound"] = bounds.get("dmne_clean")
    out["accuracy_a"], out["accuracy_b"] = _side_bound(a), _side_bound(b)
    for f in ACCURACY_FIELDS:
        out[f"d_{f}"] = _delta(a.get(f), b.get(f))
    for e in out["accuracy"]:
        if e["verdict"] in ("worse", "better", "unknown"):
            out["reasons"].append(f"{e['metric']} {e['delta']:+.4f} pp (interval [{e['lo']:+.4f}, {e['hi']:+.4f}] "
                                  f"{e['verdict']} against ±{e['bound']:g})")
    per_a, per_b = a.get("per_output") or {}, b.get("per_output") or {}
    out["per_output"] = {k: {m: _delta(per_a[k].get(m), per_b[k].get(m)) for m in ("max_abs", "mean_abs")}
                         for k in per_a if k in per_b}
    parts = [lat["latency_verdict"].split(":")[0]] + [e["verdict"] for e in out["accuracy"] if e["verdict"]]
    if out.get("wrong_numbers_b") and a.get("status") == "ok":
        parts.append("worse")
    first = next(v for v in VERDICT_ORDER if v in parts)
    out["verdict"] = lat["latency_verdict"] if first == "not compared" else first
    return out


def _noise_of(rows: list[dict], history: list[dict] | None, stat: str) -> dict:
    return stored_run_sd(rows, history, stat) if history else {}


def compare_sides(a: dict, b: dict, thresholds: dict, tol: float = DEFAULT_LATENCY_TOL,
                  history: list[dict] | None = None) -> dict:
    """The comparison document (``--json``): sides, pairs with verdicts, counts and the overall verdict.
    ``history``: stored runs (``[{"run_id", "rows"}]``) that measure the run-to-run noise of two stored runs."""
    paired = a["kind"] == b["kind"] == "artifacts"
    history = None if paired else history
    stat = repeat_stat([a["rows"], b["rows"], *[run["rows"] for run in history or []]])
    na, nb = _noise_of(a["rows"], history, stat), _noise_of(b["rows"], history, stat)
    pairs = [judge_pair(x, y, how, paired, thresholds, tol, stat,
                        None if paired else (na.get(row_key(x), (None, 0)), nb.get(row_key(y), (None, 0))))
             for x, y, how in pair_rows(a["rows"], b["rows"])]
    if not pairs:
        raise BadInput(f"{a['source']} and {b['source']}: no configuration (model, format, backend, threads) "
                       f"was measured on both sides")
    count = {v: sum(p["verdict"].startswith(v) for p in pairs) for v in VERDICT_ORDER}
    overall = next((v for v in ("worse", "unknown", "better", "same") if count[v]), "not compared")
    side = lambda s: {k: s.get(k) for k in ("source", "kind", "run_id")} | {  # noqa: E731
        "loadavg": (s.get("machine") or {}).get("loadavg")}
    noise = (f"{PRIOR_RUN_SD_PCT:g} % assumed: no history" if history is None else
             f"measured on the history's last {len(history)} stored runs where >= 3 hold the row, else "
             f"{PRIOR_RUN_SD_PCT:g} % assumed")
    return {"a": side(a), "b": side(b), "paired": paired, "latency_tol": tol, "pairs": pairs, "counts": count,
            "verdict": overall, "statistic": f"{stat} per repeat", "min_repeats": MIN_REPEATS,
            "method": ("one interleaved run, paired per pass" if paired else
                       f"two stored runs, unpaired: within-run spread plus each run's run-to-run noise ({noise})")}


COLUMNS = ["model", "kind", "backend", "thr", "A", "B", "stat", "A ms", "B ms", "ratio B/A", "interval", "reps",
           "latency", "ΔMNE avg", "ΔMNE noisy", "bytes B/A", "verdict", "why"]


def _accuracy_cell(p: dict, metric: str) -> str:
    e = next((x for x in p.get("accuracy") or [] if x["metric"] == metric), None)
    if e is None:
        return "–"
    if e["lo"] is None:
        return f"{e['delta']:+.4f} (no interval)"
    return f"{e['delta']:+.4f} [{e['lo']:+.4f}, {e['hi']:+.4f}]"


def comparison_rows(doc: dict) -> list[list[str]]:
    out = []
    for p in doc["pairs"]:
        iv = "–" if p.get("ratio_lo") is None else f"[{p['ratio_lo']:.3f}, {p['ratio_hi']:.3f}]"
        notes = list(p["reasons"]) + list(p.get("notes") or [])
        bare = [e["metric"] for e in p.get("accuracy") or [] if (e.get("note") or "").startswith("no interval: agg")]
        if bare:
            notes.append(f"{', '.join(bare)}: no interval: aggregate metrics only (A {p['accuracy_a']}, "
                         f"B {p['accuracy_b']})")
        out.append([p["model"], p["kind"], p["backend"], str(p["threads"]), p["a"], p["b"], p.get("statistic") or "–",
                    cell_spec(p.get("level_a_ms"), ".3f"), cell_spec(p.get("level_b_ms"), ".3f"),
                    cell_spec(p.get("ratio"), ".3f"), iv, str(p.get("repeats", "–")), p.get("latency_verdict", "–"),
                    _accuracy_cell(p, "mne_avg"), _accuracy_cell(p, "mne_avg_noisy"),
                    cell_spec(p.get("bytes_ratio"), ".3f"), p["verdict"], "; ".join(notes)])
    return out


def summary_line(doc: dict) -> str:
    c = doc["counts"]
    return (f"compare {doc['a']['source']} -> {doc['b']['source']}: B is {doc['verdict'].upper()} "
            f"({c['worse']} worse, {c['better']} better, {c['same']} same within noise, {c['unknown']} unknown, "
            f"{c['not compared']} not compared; {doc['statistic']}; {doc['method']}; "
            f"latency tolerance ±{100 * doc['latency_tol']:g} %)")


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
            f"<p class='note'>stat: each repeat's statistic ({e(doc['statistic'])}, the regression check's); "
            f"ratio B/A: geometric mean of the per-repeat ratios (paired) or ratio of the median repeats "
            f"(unpaired), so it can differ from p50 B / p50 A of the pooled runs; 95 % interval {e(doc['method'])}; "
            f"no latency verdict under {doc['min_repeats']} repeats; ΔMNE = B − A in percentage points, its interval "
            f"a bootstrap of paired per-sample errors where both rows store them (bound per precision from "
            f"harness/gate/thresholds.toml)</p></body></html>")
