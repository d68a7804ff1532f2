"""The report's first screen: per model one line that decides (pure on report.json).

Per model of our release (imported baselines are compared, not shipped):

* **verdict**: ``PASS``, or ``FAIL`` and why in a few words (failed rows, failed validation checks, a failed
  step of the run);
* **coverage**: measured N of M planned rows (``harness.gate.coverage``);
* **recommended per runtime**: the fastest ok row (within its bounds) of each backend, p50 at its thread
  count, the file's size and its accuracy (the metric closest to its bound, else ΔMNE);
* **vs release**: the release A/B of the run (``report["release_ab"]``: ``{"baseline", "summary",
  "models": {model: {"summary"}}}``) when the run has one, else "no release baseline";
* **30 FPS budget**: per device profile, the fastest full-pipeline entry holding this model and whether it
  fits the frame budget;
* **phone CPU**: the recommendation for a phone target, which runs XNNPACK's aarch64 kernels: among the TFLite
  variants whose ``litert-arm64`` row (``harness.timing.arm64``, qemu-user) is within its bounds tonight, the
  fastest on x86 LiteRT (ordered by x86 latency: emulated time is no phone's latency); faster variants that failed
  on aarch64, or were not checked there tonight (those rows rotate), are named.

Then the run's plan (what ran tonight, what rotated and when it last ran: ``report["plan"]``,
``harness.timing.rotation``).
"""
from __future__ import annotations

from collections import Counter, defaultdict

from harness.cells import cell

FIRST_SCREEN = "First screen: per model"
PLAN_TITLE = "Tonight's plan: what ran, what rotated"
MODEL_ORDER = ("detector", "landmarks", "blendshapes")


def _ours(r: dict) -> bool:
    return (r.get("release") or "ours") == "ours"


def models_of(rep: dict) -> list[str]:
    """The models of our release in the run, in pipeline order."""
    found = {r["model"] for r in rep.get("rows", []) if _ours(r) and r.get("model")}
    found |= {a["model"] for a in rep.get("artifacts") or [] if a.get("model") and "." not in a["model"]}
    return [m for m in MODEL_ORDER if m in found] + sorted(found - set(MODEL_ORDER))


def _first_reason(rows: list[dict]) -> str:
    r = rows[0]
    what = (r.get("reason") or "no reason").splitlines()[0]
    return f"{r.get('variant', '?').split('.', 1)[-1]} on {r.get('backend')}: {what[:60]}"


def model_verdict(rep: dict, model: str) -> tuple[bool, str]:
    """(passed, why in a few words) of one model."""
    rows = [r for r in rep.get("rows", []) if r.get("model") == model and _ours(r)]
    failed = [r for r in rows if r.get("status") == "failed"]
    checks = [v for v in (rep.get("validation") or {}).get("variants", [])
              if v.get("model") == model and v.get("passed") is False and v.get("gating", True)]
    steps = [s["name"] for s in rep.get("steps", []) if s.get("status") == "failed"]
    why = []
    if failed:
        why.append(f"{len(failed)} row(s) failed ({_first_reason(failed)})")
    if checks:
        why.append(f"{len(checks)} validation check(s) failed ({checks[0].get('name', '?').split('.', 1)[-1]})")
    if steps:
        why.append("failed step(s): " + ", ".join(steps))
    if not rows:
        why.append("no bench rows")
    ok = sum(r.get("status") == "ok" for r in rows)
    return (not why, "; ".join(why) if why else f"{ok} row(s) within bounds, none failed")


def _accuracy_text(r: dict) -> str:
    lim = r.get("limiting") or {}
    if lim.get("metric") and lim.get("value") is not None:
        bound = lim.get("threshold", lim.get("bound"))
        return f"{lim['metric']} {lim['value']:.3g}" + (f" (bound {bound:.3g})" if isinstance(bound, (int, float))
                                                        else "")
    if r.get("dmne") is not None:
        return f"ΔMNE {r['dmne']:+.3f} pp"
    return "–"


def recommended_rows(rep: dict, model: str) -> list[dict]:
    """Per backend the fastest ok row of our release: {"backend", "variant", "threads", "p50_ms", "mb", "accuracy"}."""
    best: dict[str, dict] = {}
    for r in rep.get("rows", []):
        if r.get("model") != model or not _ours(r) or r.get("status") != "ok" or r.get("p50_ms") is None:
            continue
        if r["backend"] not in best or r["p50_ms"] < best[r["backend"]]["p50_ms"]:
            best[r["backend"]] = r
    out = [{"backend": b, "variant": r["variant"].split(".", 1)[-1], "threads": r.get("threads"),
            "p50_ms": r["p50_ms"], "mb": (r.get("bytes") or 0) / 1e6 or None, "accuracy": _accuracy_text(r)}
           for b, r in best.items()]
    return sorted(out, key=lambda x: x["p50_ms"])


def release_change(rep: dict, model: str) -> str:
    ab = rep.get("release_ab")
    if not ab:
        return "no release baseline"
    per = ((ab.get("models") or {}).get(model) or {}).get("summary")
    head = f"vs {ab.get('baseline', 'release')}: "
    return head + (per or ab.get("summary") or "compared, no change found")


def budget_verdicts(rep: dict, model: str | None = None) -> list[dict]:
    """Per device profile the fastest budget entry of our full pipeline (holding ``model`` when given):
    {"device", "pipeline", "variant", "backend", "threads", "p90_ms", "budget_ms", "passed"}."""
    entries = [e for e in rep.get("budget") or [] if (e.get("release") or "ours") == "ours"]
    if model is not None:
        entries = [e for e in entries if model in (e.get("stages") or {})]
    multi = [e for e in entries if len(e.get("stages") or {}) > 1]
    entries = multi or entries
    by_dev: dict[str, dict] = {}
    for e in entries:
        d = e.get("device") or rep.get("device") or "?"
        if d not in by_dev or e["p90_ms"] < by_dev[d]["p90_ms"]:
            by_dev[d] = {**e, "device": d}
    return [by_dev[d] for d in sorted(by_dev)]


def _budget_text(b: dict) -> str:
    word = "PASS" if b["passed"] else "FAIL"
    return (f"{word} {b['device']}: {b['pipeline']} {b['variant']} on {b['backend']} t={b['threads']}, "
            f"p90 {b['p90_ms']:.1f} of {b['budget_ms']:.1f} ms")


ARM64 = "litert-arm64"


def phone_recommendation(rep: dict, model: str) -> str:
    """The phone-CPU cell (module docstring): aarch64 verdicts decide, x86 LiteRT latency orders."""
    arm = {r["variant"]: r for r in rep.get("rows", []) if r.get("model") == model and _ours(r)
           and r.get("backend") == ARM64 and r.get("status") not in (None, "skipped", "unsupported")}
    x86 = sorted((r for r in rep.get("rows", []) if r.get("model") == model and _ours(r)
                  and r.get("backend") == "litert" and r.get("status") == "ok" and r.get("p50_ms") is not None),
                 key=lambda r: r["p50_ms"])
    if not arm:
        return "no aarch64 row tonight"
    failed_faster, skipped = [], []
    for r in x86:
        v, a = r["variant"], arm.get(r["variant"])
        short = v.split(".", 1)[-1]
        if a is None:
            skipped.append(short)
        elif a.get("status") == "ok":
            cpu = a.get("qemu_cpu") or "?"
            head = f"{short} (aarch64 kernels within bounds, qemu {cpu}; x86 LiteRT t={r.get('threads')} " \
                   f"{r['p50_ms']:.2f} ms)"
            faster = ([f"failed on aarch64: {', '.join(failed_faster)}"] if failed_faster else []) + \
                     ([f"not checked on aarch64 tonight: {', '.join(skipped)}"] if skipped else [])
            return head + "".join(f"; {x}" for x in faster)
        else:
            failed_faster.append(short)
    failed = [v.split(".", 1)[-1] for v, a in arm.items() if a.get("status") != "ok"]
    return ("no variant within bounds on aarch64 tonight" + (f" (failed: {', '.join(sorted(failed))})" if failed
                                                             else ""))


def first_screen_lines(rep: dict) -> list[dict]:
    """Per model: {"model", "passed", "why", "coverage", "recommended", "release", "budget"} (data for both renderers)."""
    from harness.gate.coverage import coverage
    out = []
    for m in models_of(rep):
        passed, why = model_verdict(rep, m)
        cov = coverage([r for r in rep.get("rows", []) if r.get("model") == m and _ours(r)])
        out.append({"model": m, "passed": passed, "why": why, "coverage": f"{cov['measured']} of {cov['planned']}",
                    "recommended": recommended_rows(rep, m), "release": release_change(rep, m),
                    "budget": budget_verdicts(rep, m), "phone": phone_recommendation(rep, m)})
    return out


def first_screen_table(rep: dict) -> tuple[str, list[str], list[list[str]], str]:
    rows = []
    for x in first_screen_lines(rep):
        rec = "; ".join(f"{r['backend']}: {r['variant']} t={r['threads']} {r['p50_ms']:.2f} ms, "
                        f"{cell(r['mb'], 1)} MB, {r['accuracy']}" for r in x["recommended"][:6])
        rows.append([x["model"], ("PASS" if x["passed"] else "FAIL"), x["why"], x["coverage"], rec or "no ok row",
                     x["release"], "; ".join(_budget_text(b) for b in x["budget"]) or "no budget entry",
                     x["phone"]])
    note = ("recommended: per runtime the fastest row within its bounds (p50 at its thread count, file size, "
            "the accuracy metric closest to its bound); 30 FPS budget: the fastest full-pipeline entry per device "
            "profile (p90 of the stages + pre/post-processing); phone CPU: the fastest x86 LiteRT variant whose "
            "aarch64-kernel row (qemu-user) is within its bounds tonight. Details per model below.")
    return (FIRST_SCREEN, ["model", "verdict", "why", "measured", "recommended per runtime", "vs release",
                           "30 FPS budget", "phone CPU (aarch64 verdict)"], rows, note)


def plan_table(rep: dict) -> tuple[str, list[str], list[list[str]], str] | None:
    plan = rep.get("plan")
    if not plan or not plan.get("items"):
        return None
    rest = "full nightlies only" if plan.get("mode") == "quick" else "rotated"
    rows = [[name, "ran" if it.get("runs") else rest, it.get("why", ""), it.get("last_ran") or "never",
             cell(it.get("every")), cell(it.get("seconds", it.get("estimate_s")), 0)]
            for name, it in sorted(plan["items"].items(), key=lambda kv: (not kv[1].get("runs"), kv[0]))]
    for extra in plan.get("always") or []:
        rows.append([extra["name"], "ran", extra.get("why", ""), "this run", "1", cell(extra.get("seconds"), 0)])
    budget = plan.get("budget_s") or 0
    note = (f"{plan.get('mode')} run; budget {budget:.0f} s; planned {plan.get('estimate_s', 0):.0f} s "
            f"(fixed work {plan.get('fixed_s', 0):.0f} s" + (", a first night: exports, held-out renders and "
                                                             "reference outputs are made once" if
                                                             plan.get("first_night") else "") +
            "); rule: harness.timing.rotation. seconds: tonight's where it ran, else the estimate" +
            "".join(f"; once: {x}" for x in plan.get("once") or []))
    if plan.get("mode") == "quick":
        note = note.replace(f"quick run; budget {budget:.0f} s", "quick run: nothing rotates (a smoke run runs the "
                                                                   "items registered for it, the others wait for a "
                                                                   "full nightly)")
    elif not budget:
        note = note.replace(f"budget {budget:.0f} s", "no budget")
    return (PLAN_TITLE, ["item", "tonight", "why", "last ran", "every N nights", "seconds"], rows, note)


def group_by_model(header: list[str], rows: list[list[str]]) -> dict[str, list[list[str]]]:
    """A table's rows by their "model" column (release-prefixed models stay apart); {} without one."""
    if "model" not in header:
        return {}
    i = header.index("model")
    out: dict[str, list] = defaultdict(list)
    for r in rows:
        out[str(r[i])].append(r)
    return dict(out)


def _missing_reason(why: str, status: str, n: int = 100) -> str:
    """A missing row's status and reason in at most ``n`` characters, cut at a word (the status said once)."""
    text = why if why.startswith(status) else f"{status}: {why}"
    return text if len(text) <= n else text[:n].rsplit(" ", 1)[0] + " …"


def coverage_line(rep: dict) -> str:
    """The report's first line: ``measured N of M planned rows`` and what is missing, by reason."""
    from harness.gate.coverage import coverage, coverage_text
    cov = coverage(rep.get("rows") or [])
    why = Counter(_missing_reason(m["why"], m["status"]) for m in cov["missing"])
    missing = "; ".join(f"{n} × {w}" for w, n in why.most_common(6)) + (
        f"; +{len(why) - 6} other reasons" if len(why) > 6 else "")
    return coverage_text(cov) + (f"; not measured: {missing}" if missing else "; every planned row measured")
