"""The report's release A/B section: each current file against its counterpart in the baseline release.

:func:`ab_rows` gives one dict per row (model, variant, backend, threads, ratio, interval, verdict, accuracy,
note) from a report's ``"release_ab"`` (``harness.release.ab.release_ab``'s document), for any screen that
wants them; :func:`release_ab_tables` is the section both renderers show; :func:`ab_table` the plain-text table
of ``blendbench release ab``.
"""
from __future__ import annotations

from harness.cells import cell_spec

COLUMNS = ["model", "variant", "backend", "threads", "ratio B/A", "interval", "verdict", "workers", "pairs",
           "A ms", "B ms", "accuracy B − A", "accuracy", "note"]
ORDER = {"SLOWER": 0, "failed": 1, "UNKNOWN": 2, "FASTER": 3, "SAME": 4, "machine": 5}


def ab_rows(doc: dict | None) -> list[dict]:
    """Per A/B row, worst verdict first: ``{"model", "variant", "backend", "threads", "ratio", "lo", "hi",
    "verdict", "shipped", "accuracy_verdict", "note"}``."""
    from harness.release.ab import shipped
    out = []
    for r in (doc or {}).get("rows", []):
        acc = r.get("accuracy") or {}
        out.append({"model": r["model"], "variant": r["variant"], "backend": r["backend"], "threads": r["threads"],
                    "ratio": r.get("ratio"), "lo": r.get("lo"), "hi": r.get("hi"), "verdict": r["verdict"],
                    "workers": r.get("workers"), "pairs": r.get("pairs"), "shipped": shipped(r),
                    "a_ms": _mid(r.get("a_ms")), "b_ms": _mid(r.get("b_ms")), "accuracy_delta": acc.get("delta"),
                    "accuracy_lo": acc.get("lo"), "accuracy_hi": acc.get("hi"),
                    "accuracy_verdict": acc.get("verdict"), "note": r.get("note") or acc.get("note") or ""})
    return sorted(out, key=lambda x: (ORDER.get(x["verdict"], 9), x["model"], x["variant"], x["backend"],
                                      x["threads"]))


def _mid(xs):
    return sorted(xs)[len(xs) // 2] if xs else None


def _cells(x: dict) -> list[str]:
    iv = "–" if x["lo"] is None else f"[{x['lo']:.3f}, {x['hi']:.3f}]"
    acc = "–" if x["accuracy_delta"] is None else (
        f"{x['accuracy_delta']:+.2e}" + ("" if x["accuracy_lo"] is None else
                                         f" [{x['accuracy_lo']:+.2e}, {x['accuracy_hi']:+.2e}]"))
    return [x["model"], x["variant"], x["backend"], str(x["threads"]), cell_spec(x["ratio"], ".3f"), iv,
            x["verdict"], cell_spec(x["workers"], "d"), cell_spec(x["pairs"], "d"), cell_spec(x["a_ms"], ".3f"),
            cell_spec(x["b_ms"], ".3f"), acc, x["accuracy_verdict"] or "–", x["note"]]


def summary(doc: dict) -> str:
    c, rel = doc["counts"], doc["release"]
    s = doc.get("settings") or {}
    head = (f"against release {rel.get('name')} (tagged {rel.get('created')}, isa {rel.get('isa')}): "
            + ", ".join(f"{n} {v}" for v, n in c.items() if n) + f"; {doc['seconds']:.0f} s")
    rule = (f"ratio B/A = exp(mean over workers of each worker's median per-pair log ratio), 95 % t interval over "
            f"workers; SLOWER above 1 + {s.get('margin', 0.03):g}, FASTER below 1/(1 + {s.get('margin', 0.03):g}), "
            f"SAME inside, UNKNOWN across (docs/regression.md, 'Release A/B')")
    bad = doc.get("slower_shipped") or []
    return head + (f"; SLOWER shipped rows (exit 1): {', '.join(bad)}" if bad else "") + ". " + rule


def release_ab_tables(rep: dict) -> list[tuple[str, list[str], list[list[str]], str]]:
    """(title, header, rows, note) of the section, or nothing when the run had no release A/B."""
    doc = rep.get("release_ab")
    if not doc or not doc.get("rows"):
        return []
    return [("Release A/B", COLUMNS, [_cells(x) for x in ab_rows(doc)], summary(doc))]


def ab_table(doc: dict) -> str:
    rows = [_cells(x) for x in ab_rows(doc)]
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(c.replace("|", "/") for c in row) + " |" for row in rows]
    return "\n".join(lines + ["", summary(doc)])
