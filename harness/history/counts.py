"""Instruction counts in the history: which files a night counts, storing each count, and the exact comparison.

A count (``harness.timing.instructions.count_file``) is keyed by (model, variant, backend, valgrind ISA level):
not by device or machine, since the count of a file on one runtime is the same on any host whose valgrind shows
the same ISA (docs/regression.md), so a fresh machine with no wall-clock history compares its counts with
those another machine stored. Each new count is compared with the newest stored count of its key:

* a change of ``FINDING_PCT`` (0.5 %) or more is a finding: "regression" (more instructions) or "improvement",
  naming what changed (the file's sha256, the runtime version) with the kernels whose instructions moved most
  and the op counts before and after; a change that large with the same file and runtime is "not reproducible"
  (the count itself failed; never the build's);
* a smaller change is "same" (``AA_PCT``, 0.1 %, is what two counts of the same file must agree within).

The nightly's step (:func:`nightly_counts`, the rotating item ``instruction-counts`` of
``harness.timing.rotation``, due every full night) counts, on ``NIGHTLY_BACKENDS`` (LiteRT), the files whose sha256 or runtime version has no count
yet on this ISA level (those with a count to compare with first), and every file once a week in rotation (at most
``ceil(files / ROTATION_DAYS)`` a night, the oldest count first); no count starts after ``NIGHTLY_BUDGET_S``,
and what the budget leaves is counted the next night.
"""
from __future__ import annotations

import datetime as dt
import math
import time
from pathlib import Path

from harness.timing.rotation import register_rotating

FINDING_PCT = 0.5
AA_PCT = 0.1
ROTATION_DAYS = 7
NIGHTLY_BUDGET_S = 120.0    # no new count starts after this; a file takes 10-40 s on LiteRT here (2 cores)
# the nightly counts on LiteRT only: two counts of one file on ONNX Runtime differ by up to 5x (its thread pool's
# start), so a nightly count there is no figure to act on; ``blendbench count`` still counts ONNX files on request
NIGHTLY_BACKENDS = ("litert",)
CHANGED_KERNELS = 5          # kernels named per finding
STEP = "instruction-counts"

# every night: a changed file is counted the night it changes; the weekly share and the budget above bound it
register_rotating(STEP, every=1, cost_s=NIGHTLY_BUDGET_S,
                  what="valgrind instruction counts: changed files, every file once a week in rotation")


def counts_skip_reason(quick: bool, manifest: dict | None) -> str | None:
    """Why the nightly's instructions step does not run (None: it runs). Without valgrind: skipped on a user's
    machine, run (and failed) under CI, where valgrind is installed by scripts/install.sh."""
    import os

    from harness.timing.instructions import valgrind_version

    if quick:
        return "--quick: instruction counts run in full nightlies"
    if not manifest:
        return "no artifacts"
    if valgrind_version() is None and os.environ.get("CI", "").lower() not in ("1", "true", "yes"):
        return "valgrind not installed (apt-get install valgrind)"
    return None


def same_method(a: dict, b: dict) -> bool:
    """Whether two counts were made the same way (``harness.timing.instructions``: two runs, or between marks;
    the method is named on the count's ``valgrind`` field): counts of two methods are not compared."""
    from harness.timing.instructions import MARKED_TAG
    return str(a.get("valgrind", "")).endswith(MARKED_TAG) == str(b.get("valgrind", "")).endswith(MARKED_TAG)


def count_key(c: dict) -> tuple:
    return (c["model"], c["variant"], c["backend"], c["valgrind_isa"])


def count_targets(out_dir: str | Path, manifest: dict, variants: list[str] | None = None) -> list[dict]:
    """The manifest's files that get counted (TFLite on LiteRT, ONNX on ONNX Runtime), as ``{"model",
    "variant", "format", "precision", "sha256", "op_counts", "path", "backend"}``; ``variants``: only these names."""
    from harness.timing.instructions import counted_backend

    out = []
    for v in manifest.get("variants", []):
        backend = counted_backend(v)
        if backend is None or (variants and v["name"] not in variants):
            continue
        out.append({"model": v["model"], "variant": v["name"], "format": v["format"], "precision": v["precision"],
                    "sha256": v.get("sha256"), "op_counts": v.get("op_counts"),
                    "path": str(Path(out_dir) / v["path"]), "backend": backend})
    return out


def _age_days(created: str, now: dt.datetime) -> float:
    t = dt.datetime.fromisoformat(created)
    t = t if t.tzinfo else t.replace(tzinfo=dt.timezone.utc)
    return (now - t).total_seconds() / 86400


def due_counts(targets: list[dict], stored: list[dict], versions: dict[str, str], isa: str,
               now: dt.datetime | None = None) -> list[tuple[dict, str]]:
    """The targets a night counts, in order, each with why: first those whose file or runtime version has no count
    on ``isa`` yet (new, changed), then the weekly rotation's share (counts older than ``ROTATION_DAYS``, oldest
    first, at most ``ceil(len(targets) / ROTATION_DAYS)``). ``stored``: the history's counts; ``versions``:
    backend -> the runtime version this night runs. Pure."""
    now = now or dt.datetime.now(dt.timezone.utc)
    newest: dict[tuple, dict] = {}
    for c in stored:
        if c["valgrind_isa"] == isa:
            newest[count_key(c)] = c                           # stored is oldest first: the last one wins
    changed, weekly = [], []
    for t in targets:
        prev = newest.get((t["model"], t["variant"], t["backend"], isa))
        ver = versions.get(t["backend"])
        if prev is None:
            changed.append((t, "never counted on " + isa))
        elif prev.get("sha256") != t.get("sha256"):
            changed.append((t, f"file changed (sha256 {str(prev.get('sha256'))[:12]} -> {str(t.get('sha256'))[:12]})"))
        elif prev.get("runtime_version") != ver:
            changed.append((t, f"{t['backend']} {prev.get('runtime_version')} -> {ver}"))
        elif (age := _age_days(prev["created"], now)) >= ROTATION_DAYS:
            weekly.append((age, t))
    share = math.ceil(len(targets) / ROTATION_DAYS)
    weekly.sort(key=lambda at: -at[0])
    changed.sort(key=lambda tw: tw[1].startswith("never"))    # a count with a previous one to compare first
    return changed + [(t, f"weekly rotation (last count {age:.0f} days ago)") for age, t in weekly[:share]]


def count_record(target: dict, result: dict, run_id: str | None = None, device: str | None = None,
                 machine: dict | None = None) -> dict:
    """What :meth:`harness.history.store.History.store_count` stores for one counted target."""
    keep = ("model", "variant", "format", "precision", "sha256", "op_counts")
    return {**{k: target.get(k) for k in keep}, **result, "run_id": run_id, "device": device,
            "machine": {k: (machine or {}).get(k) for k in ("cpu", "isa", "cores_logical")},
            "path": Path(target["path"]).name}


def _kernel_deltas(old: dict, new: dict) -> list[tuple[str, float]]:
    a, b = dict(map(tuple, old.get("kernels") or [])), dict(map(tuple, new.get("kernels") or []))
    d = {fn: b.get(fn, 0.0) - a.get(fn, 0.0) for fn in set(a) | set(b)}
    return sorted(d.items(), key=lambda kv: -abs(kv[1]))[:CHANGED_KERNELS]


def _op_delta(old: dict, new: dict) -> str:
    a, b = old.get("op_counts") or {}, new.get("op_counts") or {}
    parts = [f"{op} {a.get(op, 0)}->{b.get(op, 0)}" for op in sorted(set(a) | set(b)) if a.get(op, 0) != b.get(op, 0)]
    return ", ".join(parts) or "the same op counts"


def count_finding(new: dict, prev: dict | None) -> dict | None:
    """The comparison of a new count with the newest stored one of its key (module docstring); None without one."""
    if prev is None:
        return None
    pct = 100.0 * (new["ir_per_invoke"] / prev["ir_per_invoke"] - 1.0)
    what = [w for w, changed in (
        (f"file sha256 {str(prev.get('sha256'))[:12]} -> {str(new.get('sha256'))[:12]}",
         prev.get("sha256") != new.get("sha256")),
        (f"{new['backend']} {prev.get('runtime_version')} -> {new.get('runtime_version')}",
         prev.get("runtime_version") != new.get("runtime_version"))) if changed]
    if abs(pct) < FINDING_PCT:
        verdict = "same"
    elif not what:
        verdict = "not reproducible"
    else:
        verdict = "regression" if pct > 0 else "improvement"
    kernels = "; ".join(f"{fn[:60]} {d / 1e6:+.3f} M" for fn, d in _kernel_deltas(prev, new) if d)
    detail = (f"{prev['ir_per_invoke'] / 1e6:.3f} M -> {new['ir_per_invoke'] / 1e6:.3f} M instructions per invoke "
              f"({pct:+.2f} %, valgrind {new['valgrind_isa']}, kernels {new.get('kernel_isa')}); "
              f"{', '.join(what) or 'same file and runtime'}")
    if verdict != "same":
        detail += f"; ops: {_op_delta(prev, new)}; kernels: {kernels or 'no change in the top kernels'}"
    return {"kind": "instructions", "model": new["model"], "variant": new["variant"], "backend": new["backend"],
            "threads": 1, "baseline": prev["ir_per_invoke"], "current": new["ir_per_invoke"],
            "change_pct": round(pct, 4), "verdict": verdict, "detail": detail}


def count_and_store(db: str, targets: list[tuple[dict, str]], budget_s: float | None = None,
                    run_id: str | None = None, device: str | None = None, log=print, counter=None) -> dict:
    """Count each ``(target, why)`` in order, store it, compare it with the key's previous count; stop starting
    new counts once ``budget_s`` has passed. ``counter(path, backend)``: the count (default
    ``harness.timing.instructions.count_file``). ``{"counted": [record], "findings": [...], "failed": [{...}],
    "left": [variant x backend], "seconds"}``."""
    from harness.history.store import History
    from harness.machine import machine_info
    from harness.timing import instructions

    count_file = counter or instructions.count_file
    t0, out = time.perf_counter(), {"counted": [], "findings": [], "failed": [], "left": []}
    machine = machine_info()
    for i, (t, why) in enumerate(targets):
        if budget_s is not None and time.perf_counter() - t0 >= budget_s:
            out["left"] = [f"{x['variant']} x {x['backend']}" for x, _ in targets[i:]]
            break
        log(f"  counting {t['variant']} on {t['backend']} ({why})")
        try:
            res = count_file(t["path"], t["backend"])
        except (RuntimeError, OSError, ValueError) as e:
            out["failed"].append({"variant": t["variant"], "backend": t["backend"], "reason": str(e)[:300]})
            continue
        rec = {**count_record(t, res, run_id, device, machine), "why": why}
        with History(db) as h:
            stored = [s for s in h.counts(rec["model"], rec["variant"], rec["backend"], rec["valgrind_isa"])
                      if same_method(s, rec)]
            h.store_count(rec)
        f = count_finding(rec, stored[-1] if stored else None)
        log(f"    {rec['ir_per_invoke'] / 1e6:.4f} M per invoke, {res['seconds']:.0f} s"
            + (f": {f['verdict']} ({f['change_pct']:+.2f} %)" if f else ": first count"))
        out["counted"].append(rec)
        if f:
            out["findings"].append(f)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def nightly_counts(db: str, out_dir: str | Path, manifest: dict, run_id: str, device: str,
                   budget_s: float = NIGHTLY_BUDGET_S, log=print) -> dict:
    """The nightly's instructions step (module docstring): the due files counted and compared."""
    from harness.history.store import History
    from harness.timing.instructions import ValgrindUnavailable, runtime_version, valgrind_isa, valgrind_version

    if valgrind_version() is None:
        raise ValgrindUnavailable("valgrind not installed (apt-get install valgrind)")
    targets = [t for t in count_targets(out_dir, manifest) if t["backend"] in NIGHTLY_BACKENDS]
    versions = {b: runtime_version(b) for b in {t["backend"] for t in targets}}
    with History(db) as h:
        stored = h.counts()
    due = due_counts(targets, stored, versions, valgrind_isa())
    res = count_and_store(db, due, budget_s, run_id, device, log)
    return {**res, "due": len(due), "files": len(targets)}


def merge_counts(db: str, run_id: str, comparison: dict, counts: dict) -> dict:
    """The run's comparison with the instruction findings added (a "regression" counts as one), stored again."""
    from harness.history.store import History

    found = [f for f in counts["findings"] if f["verdict"] != "same"]
    n_reg = sum(f["verdict"] == "regression" for f in found)
    cmp_ = {**comparison, "findings": [*comparison.get("findings", []), *found],
            "regressions": comparison.get("regressions", 0) + n_reg}
    if found:
        cmp_["summary"] = (cmp_.get("summary") or "") + f"; instructions: {len(found)} change(s) >= {FINDING_PCT} %"
    with History(db) as h:
        h.set_comparison(run_id, cmp_)
    return cmp_
